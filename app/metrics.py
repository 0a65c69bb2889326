"""Prometheus metrics, one registry per app (so tests can build many apps in one process)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector
from starlette.types import ASGIApp, Message, Receive, Scope, Send

_LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "unitt_http_requests",
            "HTTP requests served.",
            ["method", "route", "status"],
            registry=r,
        )
        self.latency = Histogram(
            "unitt_http_request_duration_seconds",
            "HTTP request latency.",
            ["method", "route"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.inference = Histogram(
            "unitt_inference_seconds",
            "Model time per inference call.",
            ["kind"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.rejected = Counter(
            "unitt_inference_rejected", "Requests refused because the queue was full.", registry=r
        )
        self.ready = Gauge(
            "unitt_model_ready", "1 when a model is loaded and warmed up.", registry=r
        )

    def track_queue(self, waiting: Callable[[], int], running: Callable[[], int]) -> None:
        Gauge(
            "unitt_inference_queue_depth",
            "Requests waiting for an inference thread.",
            registry=self.registry,
        ).set_function(waiting)
        Gauge(
            "unitt_inference_in_flight", "Requests being computed now.", registry=self.registry
        ).set_function(running)

    def track_jobs(self, counts: Callable[[], dict[str, int]], states: Iterable[str]) -> None:
        self.registry.register(_JobStates(counts, tuple(states)))


class _JobStates(Collector):
    """`unitt_jobs{state=...}` read from the job store at scrape time."""

    def __init__(self, counts: Callable[[], dict[str, int]], states: tuple[str, ...]) -> None:
        self._counts, self._states = counts, states

    def collect(self) -> Iterable[GaugeMetricFamily]:
        family = GaugeMetricFamily("unitt_jobs", "Training jobs by state.", labels=["state"])
        counts = self._counts()
        for state in self._states:
            family.add_metric([state], counts.get(state, 0))
        yield family


class MetricsMiddleware:
    """Counts requests and times them, labelled by route template (bounded cardinality)."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start, status = time.perf_counter(), 500

        async def send_wrapper(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = _route_label(scope)
            self.metrics.requests.labels(scope["method"], route, str(status)).inc()
            self.metrics.latency.labels(scope["method"], route).observe(time.perf_counter() - start)


def _route_label(scope: Scope) -> str:
    route = scope.get("route")
    path = getattr(route, "path", None)
    if path:
        return str(path)
    url_path = scope.get("path", "")
    for prefix in ("/ui", "/static"):
        if url_path == prefix or url_path.startswith(prefix + "/"):
            return prefix
    return "unmatched"
