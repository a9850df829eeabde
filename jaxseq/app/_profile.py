"""Where a process's wall clock goes: host phases, and inside each JAX's tracing, compiling
and persistent-cache loads.

``jaxseq run --profile`` prints :meth:`Profile.table` and writes ``profile.json``;
``scripts/bench_startup.py`` collects it from fresh processes.  The library marks its
phases with :class:`jaxseq._phases.Phases` (the run's one clock and progress lines), which
reports each phase here while a profile is active.

JAX reports its work through :mod:`jax.monitoring` as durations that end when the listener
is called; nested jits report nested (overlapping) intervals, so each kind is the *union*
of its intervals, never their sum.  A phase's row is split into ``trace`` (jaxpr tracing
and lowering to StableHLO), ``compile`` (XLA compilation, cache loads excluded),
``cache load`` (reading executables from the persistent cache) and ``run`` (the rest:
host work and device compute).  The rows, ``import`` included, sum to the wall clock from
interpreter start (the first row is the interpreter's own start-up and imports).
"""

from __future__ import annotations

import contextlib
import json
import time
from typing import Iterator, Optional

_TRACE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration")
_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"  # includes persistent-cache reads
_CACHE_EVENT = "/jax/compilation_cache/cache_retrieval_time_sec"
_HIT_EVENT = "/jax/compilation_cache/cache_hits"
_MISS_EVENT = "/jax/compilation_cache/cache_misses"
KINDS = ("trace", "compile", "cache load")

def _union_within(intervals, lo: float, hi: float) -> float:
    """Length of the union of ``(start, end)`` intervals clipped to ``[lo, hi]`` (s)."""
    spans = sorted((max(a, lo), min(b, hi)) for a, b in intervals if b > lo and a < hi)
    total, cur_a, cur_b = 0.0, None, None
    for a, b in spans:
        if cur_b is None or a > cur_b:
            if cur_b is not None:
                total += cur_b - cur_a
            cur_a, cur_b = a, b
        else:
            cur_b = max(cur_b, b)
    return total + (cur_b - cur_a if cur_b is not None else 0.0)


def worth_a_line(row: dict) -> bool:
    """Whether a table prints ``row``: gaps between phases under 5 ms stay in the total only."""
    return row["phase"] != "other" or row["wall"] >= 5e-3


class Profile:
    """Phase timers plus JAX's compile events, for one process.

    ``t_start``: the process's start on the :func:`time.perf_counter` clock
    (:func:`process_start` counts the interpreter's start-up and imports as the ``import``
    row); default: when the profile starts.
    """

    def __init__(self, t_start: Optional[float] = None):
        self.t_start = time.perf_counter() if t_start is None else t_start
        self.t_begin = time.perf_counter()
        self.phases: list[tuple[str, float, float]] = []  # (name, start, end), perf_counter s
        self.events: dict[str, list[tuple[float, float]]] = {k: [] for k in KINDS}
        self.counts = {"traces": 0, "compiles": 0, "cache hits": 0, "cache misses": 0}

    # -- JAX listeners
    def _on_duration(self, event: str, duration: float, **_) -> None:
        end = time.perf_counter()
        if event in _TRACE_EVENTS:
            self.events["trace"].append((end - duration, end))
            self.counts["traces"] += event == _TRACE_EVENTS[0]
        elif event == _COMPILE_EVENT:
            self.events["compile"].append((end - duration, end))
            self.counts["compiles"] += 1
        elif event == _CACHE_EVENT:
            self.events["cache load"].append((end - duration, end))

    def _on_event(self, event: str, **_) -> None:
        if event == _HIT_EVENT:
            self.counts["cache hits"] += 1
        elif event == _MISS_EVENT:
            self.counts["cache misses"] += 1

    def start(self) -> "Profile":
        import jax.monitoring

        jax.monitoring.register_event_duration_secs_listener(self._on_duration)
        jax.monitoring.register_event_listener(self._on_event)
        return self

    # -- phases
    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.phases.append((name, t0, time.perf_counter()))

    def rows(self, t_end: Optional[float] = None) -> list[dict]:
        """One row per phase in time order, gaps as ``other``; seconds.  Every row splits
        into ``trace + compile + cache load + run``; the rows sum to ``wall``."""
        t_end = time.perf_counter() if t_end is None else t_end
        # compile events hold the cache loads: count those once, as cache load
        cache = self.events["cache load"]
        spans, t = [("import", self.t_start, self.t_begin)], self.t_begin
        for name, a, b in sorted(self.phases, key=lambda p: p[1]):
            if a < t:  # a nested phase: its parent's row already covers it
                continue
            if a > t:  # every gap is a row, so the rows sum to the wall exactly
                spans.append(("other", t, a))
            spans.append((name, a, b))
            t = b
        if t_end > t:
            spans.append(("other", t, t_end))
        out = []
        for name, a, b in spans:
            tr = _union_within(self.events["trace"], a, b)
            ld = _union_within(cache, a, b)
            co = max(_union_within(self.events["compile"], a, b) - ld, 0.0)
            wall = b - a
            out.append({"phase": name, "wall": wall, "trace": tr, "compile": co, "cache load": ld,
                        "run": max(wall - tr - co - ld, 0.0)})
        return out

    def summary(self) -> dict:
        rows = self.rows()
        return {"rows": rows, "wall": sum(r["wall"] for r in rows), "counts": dict(self.counts)}

    def table(self) -> str:
        s = self.summary()
        cols = ("wall", "trace", "compile", "cache load", "run")
        lines = [f"{'phase':<22}" + "".join(f"{c:>11}" for c in cols)]
        for r in filter(worth_a_line, s["rows"]):
            lines.append(f"{r['phase']:<22}" + "".join(f"{r[c]:>10.2f}s" for c in cols))
        tot = {c: sum(r[c] for r in s["rows"]) for c in cols}
        lines.append(f"{'total':<22}" + "".join(f"{tot[c]:>10.2f}s" for c in cols))
        lines.append(", ".join(f"{k} {v}" for k, v in s["counts"].items()))
        return "\n".join(lines)

    def json(self) -> str:
        return json.dumps(self.summary(), indent=1)


def process_start() -> float:
    """This process's start on the :func:`time.perf_counter` clock (Linux ``/proc``; else now)."""
    try:
        import os

        with open(f"/proc/{os.getpid()}/stat") as f:
            ticks = int(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            up = float(f.read().split()[0])
        age = up - ticks / os.sysconf("SC_CLK_TCK")
        return time.perf_counter() - age
    except (OSError, ValueError, IndexError):
        return time.perf_counter()
