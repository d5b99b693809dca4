"""Prometheus metrics of one app instance (its own registry, so several apps in one process do not clash)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128)
STAGES = ("decode", "preprocess", "queue", "inference", "search")


class ServiceMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "asa_requests", "HTTP requests by endpoint and status", ["endpoint", "status"], registry=r
        )
        self.latency = Histogram(
            "asa_request_seconds",
            "request latency by endpoint",
            ["endpoint"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.stage = Histogram(
            "asa_stage_seconds",
            "latency of each stage of a query",
            ["stage"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.batch_size = Histogram(
            "asa_batch_size", "images per inference micro-batch", buckets=BATCH_BUCKETS, registry=r
        )
        self.queue_depth = Gauge("asa_queue_depth", "requests waiting for inference", registry=r)
        self.rejected = Counter(
            "asa_rejected", "requests refused by the batcher", ["reason"], registry=r
        )  # reason: queue_full, timeout
        self.index_size = Gauge("asa_index_vectors", "vectors in each loaded index", ["view"], registry=r)
        self.index_info = Gauge(
            "asa_index_info", "the index build each view serves (1)", ["view", "version"], registry=r
        )
        self.setting = Gauge("asa_setting", "numeric service settings", ["name"], registry=r)
        self.ready = Gauge("asa_ready", "1 once model and indexes are loaded and warmed up", registry=r)

    def show_index(self, view: str, version: str, vectors: int, replaces: str | None = None) -> None:
        """The index a view serves now; `replaces`: the version it replaced, whose series goes."""
        if replaces is not None and replaces != version:
            self.index_info.remove(view, replaces)
        self.index_info.labels(view, version).set(1)
        self.index_size.labels(view).set(vectors)
