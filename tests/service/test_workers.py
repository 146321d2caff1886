"""Two `larpose serve` workers: a scrape of either reports the sum over both (multiprocess metrics)."""

import time

import httpx

from tests.service.conftest import larpose_serve, metric_samples

REQUESTS = 12
LOCALIZED = ("larpose_http_requests_total", (("method", "POST"), ("route", "/v1/localize"), ("status", "200")))


def _scrape(base: str) -> dict:
    with httpx.Client(base_url=base, timeout=10) as fresh:  # a new connection: any worker may answer
        return metric_samples(fresh.get("/metrics").text)


def test_metrics_are_summed_over_two_workers(tiny_bundle, sample_png):
    with larpose_serve(tiny_bundle, "--workers", "2", "--threads", "1") as served:
        base = served.base
        deadline = time.monotonic() + 90
        while _scrape(base).get(("larpose_workers_ready", ()), 0) < 2:  # /readyz answers with the first worker
            assert time.monotonic() < deadline, "the second worker never became ready"
            time.sleep(0.3)
        for i in range(REQUESTS):
            r = httpx.post(f"{base}/v1/localize", params={"iterations": 1}, content=sample_png,
                           headers={"content-type": "image/png", "connection": "close"}, timeout=30)
            assert r.status_code == 200, r.text
        for _ in range(4):
            samples = _scrape(base)
            assert samples[("larpose_workers_ready", ())] == 2
            assert samples[LOCALIZED] == REQUESTS
            assert samples[("larpose_stage_duration_seconds_count", (("stage", "refine"),))] == REQUESTS
            assert samples[("larpose_inference_slots_in_use", ())] == 0
