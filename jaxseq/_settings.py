"""The library's settings types: what a run is told, however it was configured.

:class:`OptimizerSettings` is the one way to configure the optimiser: the flat
``[optimizer]`` table of an experiment file (read by :func:`jaxseq.app._config.optimizer_settings`)
or :meth:`OptimizerSettings.for_pipeline` in Python.  The stage objects the rubber band
runs with (:class:`~jaxseq.RubberBand` with its :class:`~jaxseq.PositionSettings` and
:class:`~jaxseq.OrientationSettings`, :class:`~jaxseq.PolishSettings`, the grid DP's
``GridSettings``) are derived from it (:meth:`OptimizerSettings.rubber_band`, ...).
:class:`CollisionSettings` and :class:`StopRule` are the ``[collision]`` and ``[stop]``
tables.  Nothing here reads a file.
"""

from __future__ import annotations

import dataclasses
import math

from ._orientation import STARTS, OrientationSettings
from ._position import PositionSettings
from ._validate import Checker, Fail, Spec, raise_value_error

PIPELINES = ("paper", "jaxseq")

# keys whose default depends on the pipeline (the dataclass defaults are the paper's)
PIPELINE_DEFAULTS = {
    "paper": {},
    "jaxseq": {"cspace_weight": 0.01, "orientation_start": "current", "polish": True},
}


@dataclasses.dataclass(frozen=True)
class StopRule:
    """``[stop]``: the optimiser stops at the first rule met (None: no such rule)."""

    max_iterations: int | None = 100
    max_time_s: float | None = None
    rel_tol: float = 0.0


@dataclasses.dataclass(frozen=True)
class CollisionSettings:
    """``[collision]``: a configuration is valid when the robot's capsules keep ``margin_m``
    (m) from the instance's environment and the base, and, with ``self_check``, from each
    other (the model's self pairs, :mod:`jaxseq._collision`)."""

    enabled: bool = True
    margin_m: float = 0.01
    self_check: bool = True


_POS = dict(lo=0.0, lo_open=True)
# every field of OptimizerSettings: what it accepts (OptimizerSettings.check)
OPTIMIZER_SPECS = {
    "pipeline": Spec("string", choices=PIPELINES),
    "samples_per_contour": Spec("integer", lo=3),
    "dk0": Spec("number", **_POS, hi=1.0),
    "dk_min": Spec("number", **_POS),
    "stall_rtol": Spec("number", lo=0.0),
    "orientation_tol_deg": Spec("number", **_POS),
    "orientation_max_iters": Spec("integer", lo=1),
    "orientation_start": Spec("string", choices=STARTS),
    "cspace_weight": Spec("number", lo=0.0),
    "surrogate_temperature": Spec("number", lo=0.0),
    "grid_n_k": Spec("integer", lo=1),
    "grid_n_a": Spec("integer", lo=1),
    "grid_n_b": Spec("integer", lo=1),
    "grid_n_c": Spec("integer", lo=1),
    "grid_coarse_to_fine": Spec("integer", lo=0),
    "grid_ik_chunk": Spec("integer", lo=1),
    "polish": Spec("boolean"),
    "polish_rounds": Spec("integer", lo=1),
    "polish_restarts": Spec("integer", lo=1),
    "polish_max_steps": Spec("integer", lo=1),
    "polish_learning_rate": Spec("number", **_POS),
    "polish_temperature": Spec("number", **_POS),
    "polish_seed": Spec("integer", lo=0),
}


@dataclasses.dataclass(frozen=True)
class OptimizerSettings:
    """The optimiser's hyper-parameters (the ``[optimizer]`` table; every key optional).

    Build with :meth:`for_pipeline` (keys not given take the pipeline's defaults,
    :data:`PIPELINE_DEFAULTS`), or from a file's table with
    :func:`jaxseq.app._config.optimizer_settings`; both :meth:`check` the result.
    """

    pipeline: str = "paper"
    samples_per_contour: int = 64  # candidate entry points per contour for CIH
    dk0: float = PositionSettings().dk0
    dk_min: float = PositionSettings().dk_min
    stall_rtol: float = PositionSettings().stall_rtol
    orientation_tol_deg: float = OrientationSettings().tol_deg
    orientation_max_iters: int = OrientationSettings().max_iters
    orientation_start: str = OrientationSettings().start
    cspace_weight: float = 0.0  # s/rad (time) tie-breaker: objective + w * cspace
    surrogate_temperature: float = 0.0  # s: > 0 puts the log-sum-exp time into the rubber band's searches
    grid_n_k: int = 24  # jaxseq pipeline: k values per task of the global grid
    grid_n_a: int = 3
    grid_n_b: int = 3
    grid_n_c: int = 2
    grid_coarse_to_fine: int = 0  # extra refinement rounds of the grid DP
    grid_ik_chunk: int = 2048  # poses per jitted grid-IK call
    polish: bool = False  # gradient polish after the rubber band (jaxseq default: on)
    polish_rounds: int = 3  # polish / rubber-band-sweep alternations at most
    polish_restarts: int = 8  # R starts polished as one batch (restart 0 = the tour itself)
    polish_max_steps: int = 300
    polish_learning_rate: float = 0.003
    polish_temperature: float = 0.005  # s: log-sum-exp temperature of the polish objective
    polish_seed: int = 0

    @classmethod
    def for_pipeline(cls, pipeline: str, **overrides) -> "OptimizerSettings":
        """Settings of ``pipeline`` with its defaults, plus ``overrides`` (checked:
        :class:`ValueError` naming the key)."""
        names = {f.name for f in dataclasses.fields(cls)}
        for key in overrides:
            if key not in names:
                raise_value_error(f"optimizer.{key}: unknown key (expected {', '.join(names)})")
        kw = {**PIPELINE_DEFAULTS.get(pipeline, {}), **overrides}
        return cls(pipeline=pipeline, **kw).check()

    def check(self, fail: Fail = raise_value_error) -> "OptimizerSettings":
        """``self`` when every field is in range (:data:`OPTIMIZER_SPECS`) and ``dk_min <=
        dk0``; else ``fail(msg)`` with the key (``optimizer.KEY: ...``)."""
        c = Checker(fail)
        for key, spec in OPTIMIZER_SPECS.items():
            c.value(getattr(self, key), f"optimizer.{key}", spec)
        if self.dk_min > self.dk0:
            fail(f"optimizer.dk_min: must be in (0, dk0 = {self.dk0:g}], got {self.dk_min:g}")
        return self

    def grid(self):
        from ._global import GridSettings

        return GridSettings(n_k=self.grid_n_k, n_a=self.grid_n_a, n_b=self.grid_n_b, n_c=self.grid_n_c,
                            coarse_to_fine=self.grid_coarse_to_fine, ik_chunk=self.grid_ik_chunk).check()

    def polish_settings(self):
        from ._polish import PolishSettings

        return PolishSettings(temperature=self.polish_temperature, learning_rate=self.polish_learning_rate,
                              max_steps=self.polish_max_steps, restarts=self.polish_restarts,
                              seed=self.polish_seed).check()

    def rubber_band(self, metric: str, ik_config, stop: StopRule):
        """The :class:`~jaxseq.RubberBand` these settings describe, minimising ``metric``
        under ``ik_config`` (:class:`~jaxseq.IKConfig`) until ``stop``."""
        from ._objective import Objective
        from ._rubber_band import RubberBand

        # the C-space tie-breaker on the cspace metric would only scale it by (1 + w): none there
        weight = 0.0 if metric == "cspace" else self.cspace_weight
        return RubberBand(
            objective=Objective(metric, weight, self.surrogate_temperature),
            ik=ik_config,
            orientation=OrientationSettings(self.orientation_tol_deg, self.orientation_max_iters,
                                            self.orientation_start),
            position=PositionSettings(self.dk0, self.dk_min, self.stall_rtol),
            max_iterations=stop.max_iterations if stop.max_iterations is not None else 10**9,
            max_time_s=stop.max_time_s if stop.max_time_s is not None else math.inf,
            rel_tol=stop.rel_tol,
        )
