"""Reading the uploaded image: a multipart file field ``image`` or a raw image body."""

from __future__ import annotations

from fastapi import Request
from starlette.datastructures import UploadFile

from service.imaging import ALLOWED_MEDIA_TYPES
from service.problems import ProblemError

MULTIPART = "multipart/form-data"
FIELD = "image"
MAX_OTHER_FIELDS = 8
"""Form fields besides the image that a multipart upload may carry (ignored; more is a 400)."""

IMAGE_BODY_OPENAPI = {
    "requestBody": {
        "required": True,
        "description": f"the image as a multipart file field '{FIELD}', or as the raw body (JPEG, PNG or WEBP)",
        "content": {
            MULTIPART: {
                "schema": {"type": "object", "required": [FIELD], "maxProperties": 1 + MAX_OTHER_FIELDS,
                           "properties": {FIELD: {"type": "string", "format": "binary"}}}
            },
            **{media: {"schema": {"type": "string", "format": "binary"}} for media in ALLOWED_MEDIA_TYPES},
        },
    }
}


def _unsupported(media: str) -> ProblemError:
    return ProblemError(
        "unsupported_media_type",
        f"Content-Type {media or '(none)'} is not accepted: send {MULTIPART} with a file field '{FIELD}', "
        f"or a raw body of type {', '.join(ALLOWED_MEDIA_TYPES)}",
    )


async def read_image_upload(request: Request, required: bool = True) -> bytes | None:
    """The uploaded image's bytes; None when not `required` and the request carries no image.

    Problems: unsupported_media_type (415) for other request or part types, missing_image (422)
    when a form has no file field 'image'. The size limit is enforced by BodySizeLimitMiddleware.
    """
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if media == MULTIPART:
        async with request.form(max_files=1, max_fields=MAX_OTHER_FIELDS) as form:
            part = form.get(FIELD)
            if part is None and not required:
                return None
            if not isinstance(part, UploadFile):
                raise ProblemError("missing_image", f"the form has no file field '{FIELD}'")
            part_media = (part.content_type or "").split(";")[0].strip().lower()
            if part_media not in ("", "application/octet-stream", *ALLOWED_MEDIA_TYPES):
                raise _unsupported(part_media)
            return await part.read()
    if media in ALLOWED_MEDIA_TYPES:
        return await request.body()
    if not required and not media and not await request.body():
        return None
    raise _unsupported(media)
