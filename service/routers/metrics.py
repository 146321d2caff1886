"""``GET /metrics``: the app's Prometheus registry in the text exposition format."""

from __future__ import annotations

from fastapi import APIRouter, Response
from prometheus_client import CONTENT_TYPE_LATEST

from service.deps import ServiceDep

router = APIRouter(tags=["metrics"])


@router.get("/metrics", response_class=Response)
async def metrics(service: ServiceDep) -> Response:
    """Requests by route and status, per-stage latency histograms (seconds), requests in flight,
    inference slots in use, workers ready, rejections by problem code, bundle info, and (one
    worker only) process metrics. With several workers: the sum over all of them."""
    return Response(service.metrics.exposition(), media_type=CONTENT_TYPE_LATEST)
