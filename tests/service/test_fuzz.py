"""Schema fuzzing: schemathesis generates requests from the app's own OpenAPI schema and runs all
its checks on each answer (status codes, content types and bodies as documented, no 5xx, and
schema-valid requests accepted).

A schema cannot say "a decodable PNG", so image bodies (raw and the multipart field, which the
schema marks ``format: binary``) come from a strategy of real small images in each accepted
format (16-96 px a side, inside the aspect-ratio cap). Bounded for CI: a fixed number of
examples per operation, derandomized, no example database.
"""

import io

import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from service.app import create_app
from tests.service.conftest import make_settings

EXAMPLES_PER_OPERATION = 50


def _encoded(fmt: str, width: int, height: int, grey: int) -> bytes:
    buffer = io.BytesIO()
    Image.new("RGB", (width, height), (grey, grey, grey)).save(buffer, format=fmt)
    return buffer.getvalue()


def _images(fmt: str) -> st.SearchStrategy[bytes]:
    return st.builds(_encoded, st.just(fmt), st.integers(16, 96), st.integers(16, 96), st.integers(0, 255))


for _fmt in ("PNG", "JPEG", "WEBP"):
    schemathesis.openapi.media_type(f"image/{_fmt.lower()}", _images(_fmt))
schemathesis.openapi.format("binary", _images("PNG"))


def test_every_operation_answers_as_documented(tiny_bundle):
    schema = schemathesis.openapi.from_asgi("/openapi.json", create_app(make_settings(tiny_bundle, warmup_runs=0)))
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) == 17
    for operation in operations:

        @given(case=operation.as_strategy())
        @settings(max_examples=EXAMPLES_PER_OPERATION, deadline=None, derandomize=True, database=None,
                  suppress_health_check=list(HealthCheck))
        def check(case):
            if case.query and "prior_pose" in case.query:
                # Any string is schema-valid, but only 7 numbers with a non-zero quaternion are a pose;
                # malformed priors have their own tests (test_localize).
                case.query["prior_pose"] = "1.5,2.0,1.2,0.9,0.1,-0.3,0.2"
            case.call_and_validate()

        check()
