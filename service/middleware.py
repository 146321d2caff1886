"""Pure ASGI middleware: request ids, the streaming body-size limit and request metrics.

Order on the app, outermost first: RequestIdMiddleware -> MetricsMiddleware ->
BodySizeLimitMiddleware -> FastAPI's exception handling and routes.
"""

from __future__ import annotations

import re
import uuid

import anyio
from starlette.responses import Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.problems import problem_response

REQUEST_ID_HEADER = "x-request-id"
_REQUEST_ID_RE = re.compile(r"[A-Za-z0-9._:\-]{1,128}")


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", ()):
        if key == name:
            return value.decode("latin-1")
    return None


class RequestIdMiddleware:
    """Echo a client's X-Request-ID (1-128 chars of [A-Za-z0-9._:-]) or make a uuid4 hex one.

    The id lands in ``scope["state"]["request_id"]`` (``request.state.request_id``) and in the
    response's X-Request-ID header.
    """

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        sent = _header(scope, REQUEST_ID_HEADER.encode())
        request_id = sent if sent is not None and _REQUEST_ID_RE.fullmatch(sent) else uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = request_id

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = [(k, v) for k, v in message.get("headers", []) if k != REQUEST_ID_HEADER.encode()]
                message["headers"] = [*headers, (REQUEST_ID_HEADER.encode(), request_id.encode())]
            await send(message)

        await self.app(scope, receive, send_with_id)


class MetricsMiddleware:
    """Count answered requests by route template, method and status; track requests in flight."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        service = scope.get("state", {}).get("service")
        if scope["type"] != "http" or service is None:
            await self.app(scope, receive, send)
            return
        metrics = service.metrics
        status = 500

        async def send_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        metrics.in_flight.inc()
        try:
            await self.app(scope, receive, send_status)
        finally:
            metrics.in_flight.dec()
            route = scope.get("route")
            metrics.requests.labels(getattr(route, "path", "unmatched"), scope["method"], str(status)).inc()


class _BodyTooLarge(Exception):
    pass


class _BodyTimeout(Exception):
    pass


class BodySizeLimitMiddleware:
    """Answer 413 ``payload_too_large`` for bodies above `max_body_bytes` and 408
    ``request_timeout`` (then close) for bodies not complete `body_timeout_s` after the request began.

    A Content-Length above the limit is refused before the app runs; otherwise bytes are counted
    as the app receives them (chunked uploads too), and the first chunk past the limit, or a
    receive past the deadline, aborts the request. FastAPI and uvicorn have neither limit.
    """

    def __init__(self, app: ASGIApp, max_body_bytes: int, body_timeout_s: float):
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.body_timeout_s = body_timeout_s

    def _too_large(self, scope: Scope, size: str) -> Response:
        return problem_response(
            scope, "payload_too_large", f"request body is {size} bytes, above the limit of {self.max_body_bytes}"
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = _header(scope, b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_body_bytes:
            await self._too_large(scope, declared)(scope, receive, send)
            return
        deadline = anyio.current_time() + self.body_timeout_s
        received = 0
        body_done = False
        started = False

        async def counting_receive() -> Message:
            nonlocal received, body_done
            if body_done:
                return await receive()
            try:
                with anyio.fail_after(max(0.0, deadline - anyio.current_time())):
                    message = await receive()
            except TimeoutError:
                raise _BodyTimeout from None
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_body_bytes:
                    raise _BodyTooLarge
                body_done = not message.get("more_body", False)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except _BodyTooLarge:
            if started:
                raise
            await self._too_large(scope, f"more than {self.max_body_bytes}")(scope, receive, send)
        except _BodyTimeout:
            if started:
                raise
            response = problem_response(scope, "request_timeout",
                                        f"the request body did not arrive within {self.body_timeout_s:g} s",
                                        headers={"Connection": "close"})
            await response(scope, receive, send)
