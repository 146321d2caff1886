"""Errors as RFC 9457 ``application/problem+json``, with a stable ``code`` per failure.

Every problem document has ``type`` (``urn:larpose:problem:<code>``), ``title``, ``status``,
``detail``, ``instance`` (the request path), and the extension members ``code``,
``request_id`` and ``error`` (a copy of ``detail``, so Open Inference Protocol clients that read
``{"error": ...}`` work too). Validation problems add ``errors`` (location and message of each).
No stack trace or exception text of unexpected errors ever reaches the client.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import Scope

from larpose.errors import LarposeError
from service.imaging import ImageDecodeError

PROBLEM_MEDIA_TYPE = "application/problem+json"
log = logging.getLogger(__name__)

CODES: dict[str, tuple[int, str]] = {
    "bad_request": (400, "Malformed request"),
    "invalid_inference_request": (400, "Malformed inference request"),
    "batch_too_large": (400, "Too many images in one request"),
    "unauthorized": (401, "Missing or wrong bearer token"),
    "benchmark_disabled": (403, "Benchmark disabled"),
    "cross_origin": (403, "Cross-origin request refused"),
    "foreign_host": (403, "Host header is not this server's"),
    "not_found": (404, "Not found"),
    "method_not_allowed": (405, "Method not allowed"),
    "payload_too_large": (413, "Request body too large"),
    "image_too_large": (413, "Image dimensions too large"),
    "request_timeout": (408, "Request not received in time"),
    "unsupported_media_type": (415, "Unsupported media type"),
    "validation_error": (422, "Invalid request parameters"),
    "missing_image": (422, "No image in the request"),
    "empty_image": (422, "Empty image"),
    "invalid_image": (422, "Not a decodable image"),
    "truncated_image": (422, "Truncated image"),
    "aspect_ratio_too_large": (422, "Image too elongated"),
    "iterations_out_of_range": (422, "Iterations out of range"),
    "unknown_scene": (422, "Unknown scene"),
    "invalid_prior_pose": (422, "Invalid prior pose"),
    "no_reference_views": (422, "The bundle has no reference views to match against"),
    "overloaded": (503, "Server busy"),
    "benchmark_busy": (503, "A benchmark is already running"),
    "not_ready": (503, "Not ready"),
    "internal_error": (500, "Internal server error"),
}
"""code -> (HTTP status, title): the API's error table."""

_HTTP_CODES = {400: "bad_request", 401: "unauthorized", 404: "not_found", 405: "method_not_allowed", 408: "request_timeout",
               413: "payload_too_large", 415: "unsupported_media_type"}


class Problem(BaseModel):
    """An RFC 9457 problem document (the schema of every error answer)."""

    type: str = Field(description="URI of the problem type: urn:larpose:problem:<code>")
    title: str = Field(description="short summary of the problem type")
    status: int = Field(description="HTTP status code")
    detail: str = Field(description="what went wrong with this request")
    instance: str = Field(description="the request path")
    code: str = Field(description="stable machine-readable error code")
    request_id: str = Field(description="the request's id (X-Request-ID)")
    error: str = Field(description="copy of detail, for Open Inference Protocol clients")
    errors: list[dict[str, Any]] | None = Field(default=None, description="per-field validation errors")


class ProblemError(Exception):
    """Raised by routes: answered as the problem `code` of CODES with this detail."""

    def __init__(self, code: str, detail: str, headers: Mapping[str, str] | None = None):
        if code not in CODES:
            raise ValueError(f"unknown problem code {code!r}")
        self.code = code
        self.detail = detail
        self.headers = dict(headers or {})
        super().__init__(detail)


def problem_responses(*codes: str) -> dict[int | str, dict[str, Any]]:
    """The ``responses=`` entry documenting a route's problem answers in OpenAPI."""
    out: dict[int | str, dict[str, Any]] = {}
    for code in codes:
        status, title = CODES[code]
        entry = out.setdefault(status, {"model": Problem, "content": {PROBLEM_MEDIA_TYPE: {}}, "description": ""})
        entry["description"] = "; ".join(filter(None, [entry["description"], f"`{code}`: {title}"]))
    return out


def request_id_of(scope: Scope) -> str:
    return scope.get("state", {}).get("request_id", "")


def problem_document(
    code: str, detail: str, instance: str, request_id: str, status: int | None = None,
    errors: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """The problem+json body for `code` (status from CODES unless given)."""
    default_status, title = CODES.get(code, (status or 500, HTTPStatus(status or 500).phrase))
    return Problem(
        type=f"urn:larpose:problem:{code}", title=title, status=status or default_status, detail=detail,
        instance=instance, code=code, request_id=request_id, error=detail, errors=errors,
    ).model_dump(exclude_none=True)


def problem_response(
    scope: Scope,
    code: str,
    detail: str,
    status: int | None = None,
    headers: Mapping[str, str] | None = None,
    errors: list[dict[str, Any]] | None = None,
) -> JSONResponse:
    """The problem+json answer for `code`; counts it in the app's rejection metric."""
    body = problem_document(code, detail, scope.get("path", ""), request_id_of(scope), status, errors)
    service = scope.get("state", {}).get("service")
    if service is not None:
        service.metrics.rejections.labels(code).inc()
    return JSONResponse(body, status_code=body["status"], headers=dict(headers or {}), media_type=PROBLEM_MEDIA_TYPE)


def _validation_errors(exc: RequestValidationError) -> list[dict[str, Any]]:
    return [{"loc": [str(p) for p in err.get("loc", ())], "msg": err.get("msg", "")} for err in exc.errors()]


def install_problem_handlers(app: FastAPI) -> None:
    """Register the handlers that turn every error into a problem document."""

    @app.exception_handler(ProblemError)
    async def _problem(request: Request, exc: ProblemError) -> JSONResponse:
        return problem_response(request.scope, exc.code, exc.detail, headers=exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = _validation_errors(exc)
        detail = "; ".join(f"{'.'.join(e['loc'])}: {e['msg']}" for e in errors)
        return problem_response(request.scope, "validation_error", detail, errors=errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = _HTTP_CODES.get(exc.status_code, f"http_{exc.status_code}")
        detail = exc.detail if isinstance(exc.detail, str) else HTTPStatus(exc.status_code).phrase
        return problem_response(request.scope, code, detail, status=exc.status_code, headers=exc.headers)

    @app.exception_handler(ImageDecodeError)
    async def _image(request: Request, exc: ImageDecodeError) -> JSONResponse:
        return problem_response(request.scope, exc.code, str(exc))

    @app.exception_handler(LarposeError)
    async def _larpose(request: Request, exc: LarposeError) -> JSONResponse:
        log.error("request %s failed: %s", request_id_of(request.scope), exc)
        return problem_response(request.scope, "internal_error", "the server failed to process the request")

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("request %s failed", request_id_of(request.scope))
        return problem_response(request.scope, "internal_error", "the server failed to process the request")
