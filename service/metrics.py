"""Prometheus metrics, kept in a registry per app so several apps (tests) never collide."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.exposition import CONTENT_TYPE_LATEST, generate_latest

_LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class Metrics:
    """The service's counters, histograms and gauges.

    Attributes:
        requests: requests by route template, method and status.
        latency: request seconds by route template.
        encode: seconds per encoder call.
        batch_size: clouds per encoder call.
        search: seconds per index search (with metadata).
        queue_depth: clouds waiting for the encoder (read at scrape time).
        encoders_busy: encoder calls in flight (read at scrape time).
    """

    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("rpr_requests_total", "HTTP requests", ["route", "method", "status"],
                                registry=r)
        self.latency = Histogram("rpr_request_seconds", "HTTP request latency", ["route"],
                                 buckets=_LATENCY_BUCKETS, registry=r)
        self.encode = Histogram("rpr_encode_seconds", "Encoder call time", buckets=_LATENCY_BUCKETS,
                                registry=r)
        self.batch_size = Histogram("rpr_encode_batch_size", "Clouds per encoder call",
                                    buckets=(1, 2, 4, 8, 16, 32, 64, 128), registry=r)
        self.search = Histogram("rpr_search_seconds", "Index search time",
                                buckets=(0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.5),
                                registry=r)
        self.queue_depth = Gauge("rpr_queue_depth", "Clouds waiting for the encoder", registry=r)
        self.encoders_busy = Gauge("rpr_encoders_busy", "Encoder calls in flight", registry=r)
        self.rejected = Counter("rpr_overloaded_total", "Requests refused with 503 (queue full)",
                                registry=r)

    def observe_batch(self, size: int, seconds: float) -> None:
        """Record one encoder call (the batcher's callback)."""
        self.encode.observe(seconds)
        self.batch_size.observe(size)

    def render(self) -> bytes:
        """The text exposition format."""
        return generate_latest(self.registry)
