"""Out of process: the service never imports torch, and a real `larpose serve` answers on loopback."""

import json
import socket
import subprocess
import sys
import textwrap

import httpx
import pytest

from tests.service.conftest import clean_env, larpose_serve

READY_TIMEOUT_S = 90


def test_service_never_imports_torch(tiny_bundle):
    script = textwrap.dedent(
        f"""
        import sys
        import numpy as np
        import service.app, service.cli
        from larpose.cli import build_parser
        from service.pipeline import Localizer
        build_parser().parse_args(["serve", "--port", "1"])
        service.app.create_app(service.app.Settings(bundle_dir={str(tiny_bundle)!r}))
        result = Localizer.from_bundle({str(tiny_bundle)!r}, threads=1).localize(
            np.zeros((64, 64, 3), np.uint8), iterations=1)
        assert result.iterations == 1
        # The command modules `larpose` registers (their packages, and the names they offer) are
        # torch-free by design.
        from larpose.cli import command_registrars
        modules = set(command_registrars())
        allowed = modules | {{m.rsplit(".", 1)[0] for m in modules}} | {{"training.names"}}
        heavy = sorted(m for m in sys.modules if m not in allowed and m.split(".")[0] in
                       ("torch", "models", "onnx", "onnxscript", "training", "export", "bench"))
        assert not heavy, heavy
        """
    )
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, env=clean_env())
    assert run.returncode == 0, run.stderr


def test_serve_refuses_a_missing_bundle(tmp_path):
    missing = tmp_path / "no-bundle"
    run = subprocess.run([sys.executable, "-m", "larpose.cli", "serve", "--bundle", str(missing)],
                         capture_output=True, text=True, timeout=60, env=clean_env())
    assert run.returncode == 1
    assert run.stderr.strip() == f"larpose: error: {missing}: bundle folder does not exist"


def _raw_exchange(port: int, data: bytes) -> tuple[bytes, bytes]:
    """Send `data` on a fresh connection, then read until the server closes it: (status line, body)."""
    with socket.create_connection(("127.0.0.1", port), timeout=30) as sock:
        sock.sendall(data)
        answer = b""
        while chunk := sock.recv(65536):
            answer += chunk
    head, _, body = answer.partition(b"\r\n\r\n")
    assert b"content-type: application/problem+json" in head.lower(), answer
    return head.split(b"\r\n")[0], body


def _slow_headers_after_answers(port: int) -> tuple[bytes, bytes]:
    """Two whole requests pipelined on a keep-alive connection, then headers that never end: (status
    line, body) of the third answer."""
    with socket.create_connection(("127.0.0.1", port), timeout=30) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n" * 2)
        answer = b""
        while answer.count(b'"ok"}') < 2:
            answer += sock.recv(65536)
        assert answer.startswith(b"HTTP/1.1 200") and answer.count(b"HTTP/1.1 200 OK") == 2, answer
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        answer = b""
        while chunk := sock.recv(65536):
            answer += chunk
    head, _, body = answer.partition(b"\r\n\r\n")
    return head.split(b"\r\n")[0], body


@pytest.mark.parametrize("http", ["httptools", "h11"])
def test_real_server(tiny_bundle, sample_png, http):
    with larpose_serve(tiny_bundle, "--http", http, "--threads", "1", "--max-body-bytes", "100000",
                       "--header-timeout", "1", "--body-timeout", "1", "--shutdown-timeout", "5",
                       ready_timeout_s=READY_TIMEOUT_S) as served:
        base, port = served.base, served.port
        r = httpx.post(f"{base}/v1/localize", params={"iterations": 1, "trace": "true"},
                       files={"image": ("q.png", sample_png, "image/png")}, headers={"X-Request-ID": "real-1"},
                       timeout=30)
        assert r.status_code == 200, r.text
        assert r.headers["x-request-id"] == "real-1" == r.json()["request_id"]
        assert r.json()["pose"] == r.json()["trace"][0]["pose"]

        too_big = httpx.post(f"{base}/v1/localize", content=b"\0" * 100_001, headers={"content-type": "image/png"},
                             timeout=30)
        assert (too_big.status_code, too_big.json()["code"]) == (413, "payload_too_large")

        # Slow headers, a body shorter than its Content-Length, a malformed Content-Length: problem
        # documents, then the connection closes (the reads above end only on close).
        line, body = _raw_exchange(port, b"POST /v1/localize HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        assert (line, json.loads(body)["code"]) == (b"HTTP/1.1 408 Request Timeout", "request_timeout")
        line, body = _raw_exchange(port, b"POST /v1/localize HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: image/png"
                                         b"\r\nContent-Length: 100000\r\n\r\n" + b"\0" * 50)
        assert (line[:12], json.loads(body)["code"]) == (b"HTTP/1.1 408", "request_timeout")
        line, body = _raw_exchange(port, b"POST /v1/localize HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: x\r\n\r\n")
        assert (line, json.loads(body)["code"]) == (b"HTTP/1.1 400 Bad Request", "bad_request")
        # The deadline is armed again once a kept-alive connection has answered all it was sent.
        line, body = _slow_headers_after_answers(port)
        assert (line, json.loads(body)["code"]) == (b"HTTP/1.1 408 Request Timeout", "request_timeout")

        metrics = httpx.get(f"{base}/metrics", timeout=10).text
        assert 'larpose_http_requests_total{method="POST",route="/v1/localize",status="200"} 1.0' in metrics
        assert httpx.get(f"{base}/v2/health/live", timeout=10).status_code == 200
    assert served.returncode == 0, served.log  # a clean drain exits 0, not 143
    assert "Traceback" not in served.log, served.log
    assert "Application shutdown complete." in served.log
