"""uvicorn's HTTP protocols with a deadline for each request's line and headers, and problem+json 400s.

uvicorn has a keep-alive timeout but none for headers that trickle in (slowloris), and it answers
malformed requests (bad Content-Length, chunking, request line) with a text/plain 400. These
subclasses (of the httptools protocol, the default, and of the pure-Python h11 one) arm a timer
when a connection opens and after each answer; if the request line and headers are not complete
when it fires, they answer 408 ``request_timeout`` and close. Their 400s are ``bad_request``
problem documents. ``larpose serve`` passes one to uvicorn as ``http=`` (``--http``).
"""

from __future__ import annotations

import asyncio
import json
import uuid
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from service.problems import PROBLEM_MEDIA_TYPE, problem_document


def _problem_bytes(status_line: str, code: str, detail: str) -> bytes:
    body = json.dumps(problem_document(code, detail, "", uuid.uuid4().hex)).encode()
    head = (f"HTTP/1.1 {status_line}\r\ncontent-type: {PROBLEM_MEDIA_TYPE}\r\nconnection: close\r\n"
            f"content-length: {len(body)}\r\n\r\n")
    return head.encode("latin-1") + body


class _HeaderTimer:
    """The header deadline of one connection; the protocol says when headers are awaited."""

    def __init__(self, header_timeout_s: float):
        self.header_timeout_s = header_timeout_s
        self._header_timer: asyncio.TimerHandle | None = None

    def _arm_header_timer(self) -> None:
        self._cancel_header_timer()
        self._header_timer = self.loop.call_later(self.header_timeout_s, self._header_timeout)

    def _cancel_header_timer(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _awaiting_headers(self) -> bool:
        raise NotImplementedError

    def _header_timeout(self) -> None:
        self._header_timer = None
        if self._awaiting_headers() and not self.transport.is_closing():
            self.transport.write(_problem_bytes(
                "408 Request Timeout", "request_timeout",
                f"the request line and headers did not arrive within {self.header_timeout_s:g} s",
            ))
            self.transport.close()

    def send_400_response(self, msg: str) -> None:
        self._cancel_header_timer()
        self.transport.write(_problem_bytes("400 Bad Request", "bad_request", msg))
        self.transport.close()


class HeaderTimeoutHttpToolsProtocol(_HeaderTimer, HttpToolsProtocol):
    """HttpToolsProtocol plus `header_timeout_s`: the most seconds a request's line and headers may take."""

    def __init__(self, *args: Any, header_timeout_s: float, **kwargs: Any):
        HttpToolsProtocol.__init__(self, *args, **kwargs)
        _HeaderTimer.__init__(self, header_timeout_s)
        self._headers_pending = True

    def _awaiting_headers(self) -> bool:
        return self._headers_pending

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_header_timer()

    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._headers_pending = True

    def on_headers_complete(self) -> None:
        self._headers_pending = False
        self._cancel_header_timer()
        super().on_headers_complete()

    def on_response_complete(self) -> None:
        # A pipelined request already parsed (its headers complete) starts now: no deadline for it.
        pipelined = bool(self.pipeline)
        super().on_response_complete()
        if not pipelined and not self.transport.is_closing():
            self._headers_pending = True
            self._arm_header_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_header_timer()
        super().connection_lost(exc)


class HeaderTimeoutH11Protocol(_HeaderTimer, H11Protocol):
    """H11Protocol plus `header_timeout_s`: the most seconds a request's line and headers may take."""

    def __init__(self, *args: Any, header_timeout_s: float, **kwargs: Any):
        H11Protocol.__init__(self, *args, **kwargs)
        _HeaderTimer.__init__(self, header_timeout_s)

    def _awaiting_headers(self) -> bool:
        return self.conn.their_state is h11.IDLE

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_header_timer()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        if self.conn.their_state is not h11.IDLE:
            self._cancel_header_timer()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing() and self.conn.their_state is h11.IDLE:
            self._arm_header_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_header_timer()
        super().connection_lost(exc)


PROTOCOLS = {"httptools": HeaderTimeoutHttpToolsProtocol, "h11": HeaderTimeoutH11Protocol}
"""``Settings.http`` -> the protocol class ``larpose serve`` gives uvicorn."""
