"""``GET /metrics``: the app's Prometheus registry in the text exposition format."""

from __future__ import annotations

from fastapi import APIRouter, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from service.deps import ServiceDep

router = APIRouter(tags=["metrics"])


@router.get("/metrics", response_class=Response)
async def metrics(service: ServiceDep) -> Response:
    """Requests by route and status, per-stage latency histograms (seconds), requests in flight,
    inference slots in use, rejections by problem code, process metrics, bundle info."""
    return Response(generate_latest(service.metrics.registry), media_type=CONTENT_TYPE_LATEST)
