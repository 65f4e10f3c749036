"""GET /metrics: Prometheus exposition of the app's registry (viewer key required)."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_PLAIN_0_0_4, CollectorRegistry
from prometheus_client.exposition import choose_encoder

from towerwatch.api.deps import ViewerKey

router = APIRouter(tags=["metrics"])


@router.get(
    "/metrics",
    summary="Prometheus metrics",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE_PLAIN_0_0_4: {}}}},
)
def metrics_route(_key: ViewerKey, request: Request) -> Response:
    """Alarms, cycles, cameras and views, evaluated now.

    Prometheus text format 0.0.4 by default; OpenMetrics when the scraper's Accept asks.
    """
    registry: CollectorRegistry = request.app.state.metrics_registry
    encode, content_type = choose_encoder(request.headers.get("accept", ""))
    return Response(encode(registry), media_type=content_type)
