"""Prometheus metrics of the API process, plus a collector that exports what workers record in the
job store (stage durations, frames and points processed, jobs by state, queue depth, workers).

Names follow prometheus.io naming practice: ``himo_`` prefix, base units, ``_total`` counters, no
unbounded labels (job ids go to logs, never to labels).
"""

from __future__ import annotations

import re
from typing import Any, Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily

from ..store import STAGE_BUCKETS, Store

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300, 600)
SIZE_BUCKETS = tuple(float(1 << k) for k in range(10, 31, 2))  # 1 KiB .. 1 GiB


class ApiMetrics:
    def __init__(self, store: Store, queue_depth: Callable[[], dict], estimator: str, version: str,
                 model: Any = None) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("himo_http_requests_total", "HTTP requests", ["route", "method", "code"],
                                registry=r)
        self.latency = Histogram("himo_request_duration_seconds", "HTTP request latency",
                                 ["route", "method"], buckets=LATENCY_BUCKETS, registry=r)
        self.in_flight = Gauge("himo_requests_in_flight", "HTTP requests being served", ["route"], registry=r)
        self.payload = Histogram("himo_request_payload_bytes", "request body size", ["route", "encoding"],
                                 buckets=SIZE_BUCKETS, registry=r)
        self.validation = Counter("himo_validation_failures_total", "rejected inputs", ["reason"], registry=r)
        self.shed = Counter("himo_shed_total", "requests refused for capacity", ["reason"], registry=r)
        info = Gauge("himo_build_info", "default estimator and code version", ["estimator", "version"],
                     registry=r)
        info.labels(estimator, version).set(1)
        # the served trained model (services.models.ServedModel; none: no series): name, version =
        # sha256 of the file, backend, preset. One series per deployment: a bounded label set
        minfo = Gauge("himo_model_info", "the trained model this deployment serves",
                      ["name", "version", "backend", "preset"], registry=r)
        if model is not None:
            d = model.public()
            minfo.labels(str(d.get("name")), str(d.get("version")), str(d.get("backend")), str(d.get("preset"))).set(1)
        r.register(_StoreCollector(store, queue_depth))


_FIELD = re.compile(r"^([a-z_]+)((?:\|[a-z_]+=[^|]*)*)$")


def _parse(field: str):
    m = _FIELD.match(field)
    if not m:
        return None, {}
    labels = dict(kv.split("=", 1) for kv in m.group(2).split("|")[1:])
    return m.group(1), labels


class _StoreCollector:
    def __init__(self, store: Store, queue_depth: Callable[[], dict]) -> None:
        self.store = store
        self.queue_depth = queue_depth

    def collect(self):
        try:
            stats = self.store.stats()
            active = self.store.active_counts()
            depth = self.queue_depth()
            workers = self.store.workers()
        except Exception:  # store down: export nothing from it (readiness reports the outage)
            return
        jobs = GaugeMetricFamily("himo_jobs", "jobs currently queued or running", labels=["state"])
        for s, n in active.items():
            jobs.add_metric([s], n)
        yield jobs
        q = GaugeMetricFamily("himo_queue_depth", "messages waiting per queue", labels=["queue"])
        for name, n in depth.items():
            q.add_metric([name], n)
        yield q
        wg = GaugeMetricFamily("himo_workers_ready", "worker processes with a fresh heartbeat", labels=["queue"])
        per_q: dict[str, int] = {}
        for w in workers:
            for name in w.get("queues", []):
                per_q[name] = per_q.get(name, 0) + 1
        for name, n in per_q.items():
            wg.add_metric([name], n)
        yield wg
        counters = {"jobs_total": ("himo_jobs_finished_total", "jobs that reached a final state", ["state"]),
                    "frames_processed_total": ("himo_frames_processed", "frames through a stage", ["stage"]),
                    "points_processed_total": ("himo_points_processed", "points through a stage", ["stage"]),
                    "dead_letter_total": ("himo_dead_letter", "inputs quarantined", ["stage"]),
                    "task_redeliveries_total": ("himo_task_redeliveries", "stage re-executions", ["stage"]),
                    "reconciled_total": ("himo_reconciled", "items whose lost task was sent again", ["stage"])}
        fams = {k: CounterMetricFamily(n, h, labels=lbl) for k, (n, h, lbl) in counters.items()}
        hist: dict[str, dict] = {}
        for field, v in stats.items():
            name, labels = _parse(field)
            if name in fams:
                lbl = counters[name][2]
                fams[name].add_metric([labels.get(k, "") for k in lbl], v)
            elif name in ("stage_seconds_bucket", "stage_seconds_sum", "stage_seconds_count"):
                h = hist.setdefault(labels.get("stage", ""), {"buckets": {}, "sum": 0.0, "count": 0.0})
                if name == "stage_seconds_bucket":
                    h["buckets"][float(labels["le"])] = v
                elif name == "stage_seconds_sum":
                    h["sum"] = v
                else:
                    h["count"] = v
        yield from fams.values()
        sd = HistogramMetricFamily("himo_stage_duration_seconds", "pipeline stage duration", labels=["stage"])
        for stage, h in hist.items():
            buckets = [(str(le), h["buckets"].get(le, 0.0)) for le in STAGE_BUCKETS] + [("+Inf", h["count"])]
            sd.add_metric([stage], buckets, h["sum"])
        yield sd
