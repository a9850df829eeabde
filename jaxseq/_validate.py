"""One validator family for every input the library or the application reads.

Every reader (the experiment and sweep TOML of :mod:`jaxseq.app._config` and
:mod:`jaxseq.app._sweep`, the instance JSON of :mod:`jaxseq._problem`, a run's summary in
:mod:`jaxseq.app._export`, and :class:`jaxseq.OptimizerSettings` built in Python) reports bad
input through one callable ``fail(msg) -> NoReturn``: it raises the reader's own error with
the file (or object) it names in front of ``msg``, and ``msg`` starts with the key
(``"optimizer.dk0: must be ..."``).  So every message has one form and a check written
here serves every reader.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any, Callable, NoReturn

Fail = Callable[[str], NoReturn]


def type_name(x) -> str:
    """``x``'s kind as a user wrote it: ``"an integer"``, ``"a table"``, ..."""
    if x == "":
        return "an empty string"
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
            list: "an array", dict: "a table"}.get(type(x), type(x).__name__)


def show(x: Any, limit: int = 40) -> str:
    """``x`` as it was written (JSON), shortened to ``limit`` characters."""
    s = repr(x) if isinstance(x, float) else json.dumps(x, allow_nan=True)
    return s if len(s) <= limit else s[: limit - 3] + "..."


def is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def raise_value_error(msg: str) -> NoReturn:
    """The ``fail`` of a value built in Python: a :class:`ValueError` with ``msg``."""
    raise ValueError(msg)


@dataclasses.dataclass(frozen=True)
class Spec:
    """What one scalar key accepts: the schema entry :meth:`Checker.value` checks, so that
    every key of every section fails in the same one-line form (``KEY: expected ..., got
    ...`` for a wrong type, ``KEY: must be ..., got ...`` out of range)."""

    kind: str  # "integer" | "number" | "boolean" | "string"
    lo: float | None = None
    lo_open: bool = False
    hi: float | None = None  # closed
    multiple_of: int | None = None
    choices: tuple | None = None  # strings only


class Checker:
    """Scalar checks that report through ``fail`` (each returns the checked value)."""

    def __init__(self, fail: Fail):
        self.fail = fail

    def string(self, x, key: str) -> str:
        if not isinstance(x, str) or not x:
            self.fail(f"{key}: expected a non-empty string, got {type_name(x)}")
        return x

    def value(self, x, key: str, spec: Spec):
        """``x`` checked against ``spec`` (see :class:`Spec`)."""
        if spec.kind == "boolean":
            if not isinstance(x, bool):
                self.fail(f"{key}: expected a boolean, got {type_name(x)}")
            return x
        if spec.kind == "string":
            if spec.choices is not None and not isinstance(x, str):
                self.fail(f"{key}: expected one of {', '.join(spec.choices)}, got {type_name(x)}")
            x = self.string(x, key)
            if spec.choices is not None and x not in spec.choices:
                self.fail(f"{key}: expected one of {', '.join(spec.choices)}, got {x!r}")
            return x
        if spec.kind == "integer":
            x = self.integer(x, key, lo=-math.inf if spec.lo is None else spec.lo)
        else:
            x = self.number(x, key, lo=spec.lo, lo_open=spec.lo_open)
        if spec.hi is not None and x > spec.hi:
            low = "" if spec.lo is None else f"{'(' if spec.lo_open else '['}{spec.lo:g}, "
            self.fail(f"{key}: must be {'in ' + low if low else '<= '}{spec.hi:g}{']' if low else ''}, got {x:g}")
        if spec.multiple_of and x % spec.multiple_of:
            self.fail(f"{key}: must be a multiple of {spec.multiple_of}, got {x}")
        return x

    def number(self, x, key: str, lo=None, lo_open=False) -> float:
        if not is_number(x):
            self.fail(f"{key}: expected a number, got {type_name(x)}")
        if not math.isfinite(x):
            self.fail(f"{key}: expected a finite number, got {x}")
        if lo is not None and (x <= lo if lo_open else x < lo):
            self.fail(f"{key}: must be {'>' if lo_open else '>='} {lo:g}, got {x:g}")
        return float(x)

    def integer(self, x, key: str, lo: int) -> int:
        if not isinstance(x, int) or isinstance(x, bool):
            self.fail(f"{key}: expected an integer, got {type_name(x)}")
        if x < lo:
            self.fail(f"{key}: must be >= {lo:g}, got {x}")
        return x

    def positive_vector(self, x, key: str, n: int) -> tuple[float, ...]:
        if not isinstance(x, list) or len(x) != n:
            got = f"an array of {len(x)}" if isinstance(x, list) else type_name(x)
            self.fail(f"{key}: expected an array of {n} numbers, got {got}")
        return tuple(self.number(v, f"{key}[{i}]", lo=0.0, lo_open=True) for i, v in enumerate(x))
