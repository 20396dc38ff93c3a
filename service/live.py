"""A live summary of the service's own Prometheus metrics: rates and percentiles over a window.

Prometheus counters and histograms only grow; a dashboard wants "requests a second now" and
"p99 over the last seconds". :class:`LiveMetrics` keeps a few timestamped snapshots of the
registry (taken when a summary is asked for, at most one per half second, so any number of
pollers share them) and answers from the difference between now and the snapshot about one
window ago. Percentiles are interpolated inside the histogram's buckets, so they are as fine
as the buckets (``service.metrics``): a value past the last finite bucket reads as that bound.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field

from service.metrics import Metrics

LOCALIZE_ROUTES = ("/localize", "/localize/batch")
# The dashboard's own polling and page loads are not the traffic it shows.
DASHBOARD_ROUTES = frozenset({"/", "/ui", "/ui/{name}", "/metrics", "/metrics/summary"})
_MIN_GAP_S = 0.5
_KEEP_S = 600.0


@dataclass
class _Hist:
    bounds: list[float] = field(default_factory=list)  # upper bounds, ascending, last is +inf
    cumulative: list[float] = field(default_factory=list)
    count: float = 0.0
    total: float = 0.0

    def minus(self, earlier: _Hist | None) -> _Hist:
        if earlier is None or earlier.bounds != self.bounds:
            return self
        return _Hist(self.bounds, [a - b for a, b in zip(self.cumulative, earlier.cumulative, strict=True)],
                     self.count - earlier.count, self.total - earlier.total)

    def plus(self, other: _Hist) -> _Hist:
        if not self.bounds:
            return other
        if other.bounds != self.bounds:
            return self
        return _Hist(self.bounds, [a + b for a, b in zip(self.cumulative, other.cumulative, strict=True)],
                     self.count + other.count, self.total + other.total)

    def quantile(self, q: float) -> float | None:
        """The q-quantile in the histogram's unit, linearly interpolated in its bucket."""
        if self.count <= 0:
            return None
        rank = q * self.count
        lower, below = 0.0, 0.0
        for bound, cum in zip(self.bounds, self.cumulative, strict=True):
            if cum >= rank:
                if math.isinf(bound):
                    return lower  # beyond the last finite bucket: its bound is all we know
                share = (rank - below) / (cum - below) if cum > below else 1.0
                return lower + (bound - lower) * share
            lower, below = bound, cum
        return lower


@dataclass
class _Snapshot:
    t: float
    latency: dict[str, _Hist]  # by route template
    requests: dict[tuple[str, str], float]  # (route, status) -> count
    encode: _Hist
    search: _Hist
    batch: _Hist
    overloaded: float
    gauges: dict[str, float]


def _snapshot(metrics: Metrics, t: float) -> _Snapshot:
    latency: dict[str, _Hist] = {}
    hists = {"rpr_encode_seconds": _Hist(), "rpr_search_seconds": _Hist(), "rpr_encode_batch_size": _Hist()}
    requests: dict[tuple[str, str], float] = {}
    overloaded = 0.0
    gauges: dict[str, float] = {}
    for family in metrics.registry.collect():
        for s in family.samples:
            if family.name == "rpr_requests":
                if s.name.endswith("_total"):
                    key = (s.labels["route"], s.labels["status"])
                    requests[key] = requests.get(key, 0.0) + s.value
                continue
            if family.name == "rpr_overloaded" and s.name.endswith("_total"):
                overloaded += s.value
                continue
            if family.type == "gauge":
                gauges[family.name] = s.value
                continue
            if family.type != "histogram":
                continue
            h = latency.setdefault(s.labels["route"], _Hist()) if family.name == "rpr_request_seconds" \
                else hists.get(family.name)
            if h is None:
                continue
            if s.name.endswith("_bucket"):
                h.bounds.append(float(s.labels["le"]))
                h.cumulative.append(s.value)
            elif s.name.endswith("_count"):
                h.count = s.value
            elif s.name.endswith("_sum"):
                h.total = s.value
    return _Snapshot(t, latency, requests, hists["rpr_encode_seconds"], hists["rpr_search_seconds"],
                     hists["rpr_encode_batch_size"], overloaded, gauges)


def _percentiles(h: _Hist, scale: float = 1e3) -> dict[str, float | None]:
    return {f"p{int(q * 100)}": None if (v := h.quantile(q)) is None else round(v * scale, 2)
            for q in (0.5, 0.9, 0.99)}


class LiveMetrics:
    """Windowed rates and percentiles of one app's :class:`Metrics`; thread-safe."""

    def __init__(self, metrics: Metrics, clock=time.monotonic):
        self.metrics = metrics
        self._clock = clock
        self._started = clock()
        self._lock = threading.Lock()
        # the baseline: nothing had happened when the app was made
        self._snaps: deque[_Snapshot] = deque([_Snapshot(self._started, {}, {}, _Hist(), _Hist(),
                                                         _Hist(), 0.0, {})])

    def summary(self, window_s: float = 10.0) -> dict:
        """Rates (per second) and percentiles (ms) over about the last ``window_s`` seconds.

        The window is shorter right after start (it is then the time since start), and
        longer by up to half a second when pollers are few; ``window_s`` in the answer says
        what it really was.
        """
        now = self._clock()
        with self._lock:
            latest = self._snaps[-1]
            if now - latest.t >= _MIN_GAP_S or len(self._snaps) == 1:
                latest = _snapshot(self.metrics, now)
                self._snaps.append(latest)
            while len(self._snaps) > 2 and latest.t - self._snaps[1].t > _KEEP_S:
                self._snaps.popleft()
            # the newest snapshot at least window_s old, else the oldest one kept
            base = self._snaps[0]
            for snap in self._snaps:
                if latest.t - snap.t >= window_s:
                    base = snap
                else:
                    break
        span = max(latest.t - base.t, 1e-9)

        def delta_requests(routes) -> tuple[float, float]:
            n = err = 0.0
            for (route, status), v in latest.requests.items():
                if routes(route):
                    d = v - base.requests.get((route, status), 0.0)
                    n += d
                    if status[:1] in ("4", "5"):
                        err += d
            return n, err

        def latency_of(routes) -> _Hist:
            out = _Hist()
            for route, h in latest.latency.items():
                if routes(route):
                    out = out.plus(h.minus(base.latency.get(route)))
            return out

        traffic = lambda r: r not in DASHBOARD_ROUTES  # noqa: E731 - a predicate, named once
        localize = lambda r: r in LOCALIZE_ROUTES  # noqa: E731
        n_all, err_all = delta_requests(traffic)
        n_loc, err_loc = delta_requests(localize)
        routes = []
        for route in sorted(r for r in latest.latency if traffic(r)):
            h = latest.latency[route].minus(base.latency.get(route))
            if h.count > 0:
                routes.append({"route": route, "requests": int(h.count),
                               "per_s": round(h.count / span, 3), "latency_ms": _percentiles(h)})
        batch = latest.batch.minus(base.batch)
        return {
            "window_s": round(span, 3),
            "uptime_s": round(now - self._started, 3),
            "requests": {"count": int(n_all), "per_s": round(n_all / span, 3),
                         "errors_per_s": round(err_all / span, 3)},
            "localize": {"count": int(n_loc), "per_s": round(n_loc / span, 3),
                         "errors_per_s": round(err_loc / span, 3),
                         "latency_ms": _percentiles(latency_of(localize))},
            "encode_ms": _percentiles(latest.encode.minus(base.encode)),
            "search_ms": _percentiles(latest.search.minus(base.search)),
            "batch_size_mean": round(batch.total / batch.count, 3) if batch.count else None,
            "overloaded_per_s": round((latest.overloaded - base.overloaded) / span, 3),
            "queue_depth": latest.gauges.get("rpr_queue_depth"),
            "encoders_busy": latest.gauges.get("rpr_encoders_busy"),
            "routes": routes,
        }
