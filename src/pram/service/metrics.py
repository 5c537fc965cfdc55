"""Prometheus metrics of one service instance (its own registry, so tests can run several)."""
from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, disable_created_metrics, generate_latest
from prometheus_client import CONTENT_TYPE_LATEST  # noqa: F401 - re-exported for the app

disable_created_metrics()  # the *_created series only add noise to a small service

# localize latency buckets (s): a CPU localization takes 0.05-2 s, overload waits longer
LATENCY_BUCKETS = (0.025, 0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 5.0, 10.0, 30.0)


class ServiceMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("pram_requests", "HTTP requests answered", ["endpoint", "status"], registry=r)
        self.errors = Counter("pram_errors", "requests answered with an error, by kind", ["kind"], registry=r)
        self.localizations = Counter("pram_localizations", "localizations run", ["map", "result"], registry=r)
        self.latency = Histogram("pram_localize_latency_seconds", "POST /v1/localize time, upload to answer",
                                 buckets=LATENCY_BUCKETS, registry=r)
        self.queue_depth = Gauge("pram_queue_depth", "localizations waiting for a worker", registry=r)
        self.busy_workers = Gauge("pram_busy_workers", "workers localizing now", registry=r)
        self.reloads = Counter("pram_map_reloads", "map reloads", ["map", "result"], registry=r)

    def render(self) -> bytes:
        return generate_latest(self.registry)
