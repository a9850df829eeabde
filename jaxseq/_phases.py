"""The wall clock of one command split into phases, and their progress lines.

One clock (:func:`time.perf_counter`) from the moment the :class:`Phases` object is made:
the library marks its phases only here, and ``jaxseq run --profile``'s
:class:`jaxseq.app._profile.Profile`, when given as ``profile``, receives the same phases and splits each into
JAX's tracing, compiling and cache loads.
each phase is a ``with phases("name"):`` block, phases do not nest (an inner block
inside an open phase is timed by the outer one only, so nothing is counted twice), and
the remainder of the wall clock that no phase covered is reported as ``other``.  The
parts of :meth:`Phases.breakdown` therefore sum to :meth:`Phases.elapsed` exactly.
"""

from __future__ import annotations

import contextlib
import time
from typing import Optional, TextIO


class Phases:
    """Timed phases of a command.  ``out``: where progress lines go (None: silent);
    ``profile``: a started :class:`jaxseq.app._profile.Profile` that times the same phases."""

    def __init__(self, out: Optional[TextIO] = None, clock=time.perf_counter, profile=None):
        self.out, self.clock, self.profile = out, clock, profile
        self.t0 = clock()
        self.parts: list = []  # [(name, seconds)] in the order the phases ran
        self._open: Optional[str] = None
        self.on_end = None  # callable(name) run as each phase ends (the CLI closes its progress bar)

    def say(self, text: str) -> None:
        """One progress line (stderr in the CLI), when not silent."""
        if self.out is not None:
            print(f"jaxseq: {text}", file=self.out, flush=True)

    @contextlib.contextmanager
    def __call__(self, name: str, detail: str = "", announce: bool = True):
        """Time the block as phase ``name``; prints ``name detail ...`` before and
        ``name: S s`` after it (``announce=False``: timed only).  Inside another open phase
        the block is not timed apart.  A block that raises is timed but not announced as
        finished: the error's one line follows instead."""
        if self._open is not None:
            yield
            return
        self._open = name
        if announce:
            self.say(f"{name}{' ' + detail if detail else ''} ...")
        t = self.clock()
        profiled = self.profile.phase(name) if self.profile is not None else contextlib.nullcontext()
        ok = False
        try:
            with profiled:
                yield
            ok = True
        finally:
            s = self.clock() - t
            self._open = None
            self.parts.append((name, s))
            if self.on_end is not None:
                self.on_end(name)
            if announce and ok:
                self.say(f"{name}: {s:.1f} s")

    def elapsed(self) -> float:
        """Seconds since the object was made."""
        return self.clock() - self.t0

    def breakdown(self) -> list:
        """``[(name, seconds)]``: the phases (a name that ran more than once summed, in
        first-run order), then ``other`` (the wall clock no phase covered); they sum to
        :meth:`elapsed` at the time of the call."""
        total = self.elapsed()
        parts = merged(self.parts)
        return parts + [("other", total - sum(s for _, s in parts))]

    def line(self) -> str:
        """``'wall 81.2 s = initial solution 12.0 + ... + other 0.3'``."""
        parts = self.breakdown()
        total = sum(s for _, s in parts)
        return f"wall {total:.1f} s = " + " + ".join(f"{name} {s:.1f}" for name, s in parts)


def merged(parts) -> list:
    """``[(name, s)]`` with a name that ran more than once summed, in first-run order."""
    out: dict = {}
    for name, s in parts:
        out[name] = out.get(name, 0.0) + s
    return list(out.items())


# ----------------------------------------------------------------------------- compile time

_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"  # an XLA compile or persistent-cache load
_compiles = [0, False]  # compilations this process counted so far, listener registered


def _on_duration(event: str, duration: float, **_) -> None:
    if event == _COMPILE_EVENT:
        _compiles[0] += 1


def compilations() -> int:
    """Executables this process has compiled (or loaded from the persistent cache) so far,
    counted from :mod:`jax.monitoring`'s events since the first call of this function:
    a difference of two readings says whether the code between them compiled anything."""
    if not _compiles[1]:
        import jax.monitoring

        jax.monitoring.register_event_duration_secs_listener(_on_duration)
        _compiles[1] = True
    return _compiles[0]


def compile_excess(first_s: float, again_s: float, compiled: bool) -> float:
    """The compile seconds (s) inside a first call that took ``first_s`` where the same
    call, compiled, took ``again_s`` (0 when there was none): their difference when the
    first call ``compiled`` (two readings of :func:`compilations` differ), else 0.  The one
    way the library separates compile time from run time."""
    return max(0.0, first_s - again_s) if compiled else 0.0
