"""Experiment configuration files (TOML, DESIGN.md §4).

Schema (every key optional unless marked; relative paths are relative to the
TOML file, except ``output.dir``, which is relative to the working directory)::

    name = "test_b"              # run name; default: the file's stem
    metric = "time"              # objective: "tspace" | "cspace" | "time"
    seed = 0                     # integer >= 0, for every random choice of the run

    [instance]
    path = "instances/test_b.json"                            # REQUIRED
    window_deg = {a = [30, 150], b = [-15, 15], c = [0, 10]}  # replaces every task's window

    [stop]                       # the optimiser stops at the first rule met
    max_iterations = 100         # iterations, one task each (the paper's Fig. 4), integer >= 1
    max_time_s = 600.0           # wall clock, > 0
    rel_tol = 0.0                # a sweep improving the cost by less than this fraction, >= 0

    [ik]                         # fields of jaxseq._ik.IKConfig (ranges: IK_SPECS); omitted ones keep their defaults

    [robot]
    model = "path/to/robot.xml"  # MJCF; default: the shipped KR 30 L16
    v_max_deg_s = [100, 80, 80, 230, 165, 249]   # axis speed limits, deg/s
    a_max_deg_s2 = [1000, 800, 800, 2300, 1650, 2490]  # axis accelerations, deg/s^2
    accel_time_s = 0.1           # or: a_max = v_max / accel_time_s (not with a_max_deg_s2)

    [output]
    dir = "runs/test_b"          # default: runs/<name>

    [collision]                  # collision-aware validity
    enabled = true               # false: no collision check at all
    margin_m = 0.01              # clearance every checked pair must keep, m, >= 0
    self = true                  # count self-collision between non-adjacent links

    [optimizer]                  # jaxseq.OptimizerSettings, checked by optimizer_settings (OPTIMIZER_SPECS)

Every problem is a :class:`ConfigError` whose one-line message names the file and
the key.
"""

from __future__ import annotations

import dataclasses
import pathlib
import tomllib
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np

from .._metrics import check_metric
from .._problem import parse_window
from .._settings import OPTIMIZER_SPECS, PIPELINE_DEFAULTS, CollisionSettings, OptimizerSettings, StopRule
from .._validate import Checker, Spec, is_number, type_name


class ConfigError(ValueError):
    """A configuration file is missing, malformed, or holds an out-of-range value."""


@dataclasses.dataclass(frozen=True)
class RobotSettings:
    """Robot overrides.  Speeds deg/s, accelerations deg/s² (as users write them)."""

    model: pathlib.Path | None = None
    v_max_deg_s: tuple[float, ...] | None = None
    a_max_deg_s2: tuple[float, ...] | None = None
    accel_time_s: float | None = None


@dataclasses.dataclass(frozen=True)
class Config:
    """A loaded experiment.  ``instance`` and ``robot.model`` are absolute paths."""

    path: pathlib.Path
    name: str
    metric: str
    seed: int
    instance: pathlib.Path
    window_deg: tuple[tuple[float, float], ...] | None  # (3, 2): a, b, c; None = instance's
    stop: StopRule
    ik: Mapping[str, Any]  # IKConfig field overrides
    robot: RobotSettings
    output_dir: pathlib.Path
    optimizer: Mapping[str, Any]
    collision: CollisionSettings = CollisionSettings()

    def ik_config(self):
        """The :class:`jaxseq._ik.IKConfig` with this file's overrides."""
        from .._ik import IKConfig

        return IKConfig()._replace(**self.ik)

    def settings(self) -> OptimizerSettings:
        """The checked :class:`OptimizerSettings` of this file's ``[optimizer]`` table."""
        return optimizer_settings(self.optimizer, self.path)

    def rubber_band(self, settings: OptimizerSettings | None = None):
        """The :class:`~jaxseq.RubberBand` of this file: ``settings`` (default: the file's)
        with this file's metric, ``[ik]`` and ``[stop]``."""
        return (settings or self.settings()).rubber_band(self.metric, self.ik_config(), self.stop)

    def load_problem(self, dtype=None):
        """The instance, with this file's window override applied."""
        from .._problem import load_problem

        return load_problem(self.instance, self.window_deg, dtype=dtype)

    def load_robot(self):
        """The robot model with this file's speed/acceleration overrides (converted to rad)."""
        from .._robot import load_robot

        robot = load_robot(self.robot.model)
        v = None if self.robot.v_max_deg_s is None else np.radians(self.robot.v_max_deg_s)
        a = None if self.robot.a_max_deg_s2 is None else np.radians(self.robot.a_max_deg_s2)
        if self.robot.accel_time_s is not None:
            a = (robot.v_max if v is None else v) / self.robot.accel_time_s
        return robot.with_limits(v_max=v, a_max=a)


SECTIONS = {"instance", "stop", "ik", "robot", "output", "optimizer", "collision"}
COLLISION_KEYS = {"enabled", "margin_m", "self"}
TOP_SCALARS = {"name", "metric", "seed"}
INSTANCE_KEYS = {"path", "window_deg"}
STOP_KEYS = {"max_iterations", "max_time_s", "rel_tol"}
ROBOT_KEYS = {"model", "v_max_deg_s", "a_max_deg_s2", "accel_time_s"}
OUTPUT_KEYS = {"dir"}


# [ik]: fields of jaxseq._ik.IKConfig.  The ranges are what the solver can use: DLS needs at
# least one iteration (0 makes every pose "unreachable"), seeds come in whole arm patterns of 8
IK_SPECS = {
    "n_seeds": Spec("integer", lo=8, multiple_of=8),
    "max_iters": Spec("integer", lo=1),
    "refine_iters": Spec("integer", lo=1),  # full 6-DOF DLS steps polishing discovery
    "warm_iters": Spec("integer", lo=1),  # the warm start's only DLS steps
    "warm_outside": Spec("boolean"),
    "warm_early_stop": Spec("boolean"),
    "tol_pos": Spec("number", lo=0.0, lo_open=True),
    "tol_rot": Spec("number", lo=0.0, lo_open=True),
    "max_branches": Spec("integer", lo=1),
    "include_2pi": Spec("boolean"),
    "max_solutions": Spec("integer", lo=1),
    "n_wrist_seeds": Spec("integer", lo=1),
}


class _Reader(Checker):
    """The checks of :mod:`jaxseq._validate`, failing as :class:`ConfigError` naming
    ``path``, plus what a TOML file needs (tables, files)."""

    def __init__(self, path: pathlib.Path):
        self.path = path
        super().__init__(self._fail)

    def _fail(self, msg: str):
        raise ConfigError(f"{self.path}: {msg}")

    def toml(self, what: str, allowed: set[str]) -> dict:
        """The file's TOML, whose top-level keys must be in ``allowed``."""
        if not self.path.is_file():
            self.fail(f"{what} file not found")
        try:
            data = tomllib.loads(self.path.read_text())
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
            self.fail(f"not valid TOML: {str(e).splitlines()[0]}")
        for key in sorted(data):
            if key not in allowed:
                self.fail(f"{key}: unknown key (expected {', '.join(sorted(allowed))})")
        return data

    def table(self, data, key: str, allowed: set[str] | None = None) -> dict:
        """``data[key]`` (default empty), a table whose keys are in ``allowed`` (None: any)."""
        t = data.get(key, {})
        if not isinstance(t, dict):
            self.fail(f"{key}: expected a table, got {type_name(t)}")
        unknown = sorted(set(t) - allowed) if allowed is not None else []
        if unknown:
            self.fail(f"{key}.{unknown[0]}: unknown key (expected {', '.join(sorted(allowed))})")
        return t

    def file(self, x, key: str) -> pathlib.Path:
        p = pathlib.Path(self.string(x, key))
        if not p.is_absolute():
            p = self.path.parent / p
        if p.is_dir():
            self.fail(f"{key}: a folder, not a file: {p}")
        if not p.is_file():
            self.fail(f"{key}: file not found: {p}")
        return p.resolve()


def _ik_overrides(r: _Reader, table: dict) -> dict:
    """Validate ``[ik]`` against :data:`IK_SPECS` (a field without one: its default's type)."""
    if not table:
        return {}
    from .._ik import IKConfig, _check_config

    fields = IKConfig()._asdict()
    out = {}
    for key, value in table.items():
        if key not in fields:
            r.fail(f"ik.{key}: unknown key (expected {', '.join(sorted(fields))})")
        ref = fields[key]
        where = f"ik.{key}"
        if key in IK_SPECS:
            value = r.value(value, where, IK_SPECS[key])
        elif isinstance(ref, bool):
            value = r.value(value, where, Spec("boolean"))
        elif isinstance(ref, int):
            value = r.integer(value, where, lo=0)
        elif isinstance(ref, float):
            value = r.number(value, where, lo=0.0)
        elif isinstance(ref, str):
            value = r.string(value, where)
        elif ref is None:
            if is_number(value):
                value = r.number(value, where)
        elif type(value) is not type(ref):
            r.fail(f"{where}: expected {type_name(ref)}, got {type_name(value)}")
        out[key] = value
    try:
        _check_config(IKConfig()._replace(**out))
    except (TypeError, ValueError) as e:
        r.fail(f"ik: {str(e).splitlines()[0]}")
    return out


def optimizer_settings(table: Mapping[str, Any], path) -> OptimizerSettings:
    """The :class:`OptimizerSettings` of a file's ``[optimizer]`` table: every key checked
    against :data:`jaxseq._settings.OPTIMIZER_SPECS` (a :class:`ConfigError` naming
    ``path`` and the key); keys it does not set take the pipeline's defaults."""
    r = _Reader(pathlib.Path(path))
    fields = {f.name: f for f in dataclasses.fields(OptimizerSettings)}
    kw = {}
    for key, val in table.items():
        if key not in fields:
            r.fail(f"optimizer.{key}: unknown key (expected {', '.join(fields)})")
        val = r.value(val, f"optimizer.{key}", OPTIMIZER_SPECS[key])
        kw[key] = type(fields[key].default)(val)
    pipeline = kw.get("pipeline", OptimizerSettings.pipeline)
    for key, val in PIPELINE_DEFAULTS.get(pipeline, {}).items():
        kw.setdefault(key, val)
    return OptimizerSettings(**kw).check(r.fail)


def _freeze(x):
    if isinstance(x, dict):
        return MappingProxyType({k: _freeze(v) for k, v in x.items()})
    if isinstance(x, list):
        return tuple(_freeze(v) for v in x)
    return x


def _instance(r: _Reader, data: dict):
    """``[instance]``: the instance file and the window override (or None)."""
    inst = r.table(data, "instance", INSTANCE_KEYS)
    if "path" not in inst:
        r.fail("instance.path: missing")
    instance = r.file(inst["path"], "instance.path")
    window = None
    if "window_deg" in inst:
        w = parse_window(inst["window_deg"], "instance.window_deg", r.fail)
        window = tuple((float(lo), float(hi)) for lo, hi in w)
    return instance, window


def _stop(r: _Reader, data: dict) -> StopRule:
    st = r.table(data, "stop", STOP_KEYS)
    return StopRule(
        max_iterations=r.integer(st["max_iterations"], "stop.max_iterations", lo=1)
        if "max_iterations" in st else StopRule.max_iterations,
        max_time_s=r.number(st["max_time_s"], "stop.max_time_s", lo=0.0, lo_open=True)
        if "max_time_s" in st else StopRule.max_time_s,
        rel_tol=r.number(st["rel_tol"], "stop.rel_tol", lo=0.0) if "rel_tol" in st else StopRule.rel_tol,
    )


def _robot(r: _Reader, data: dict) -> RobotSettings:
    rb = r.table(data, "robot", ROBOT_KEYS)
    if "a_max_deg_s2" in rb and "accel_time_s" in rb:
        r.fail("robot.accel_time_s: give robot.a_max_deg_s2 or robot.accel_time_s, not both")
    return RobotSettings(
        model=r.file(rb["model"], "robot.model") if "model" in rb else None,
        v_max_deg_s=r.positive_vector(rb["v_max_deg_s"], "robot.v_max_deg_s", 6) if "v_max_deg_s" in rb else None,
        a_max_deg_s2=r.positive_vector(rb["a_max_deg_s2"], "robot.a_max_deg_s2", 6)
        if "a_max_deg_s2" in rb else None,
        accel_time_s=r.number(rb["accel_time_s"], "robot.accel_time_s", lo=0.0, lo_open=True)
        if "accel_time_s" in rb else None,
    )


def _collision(r: _Reader, data: dict) -> CollisionSettings:
    co = r.table(data, "collision", COLLISION_KEYS)
    for key in ("enabled", "self"):
        if key in co:
            r.value(co[key], f"collision.{key}", Spec("boolean"))
    return CollisionSettings(
        enabled=co.get("enabled", CollisionSettings.enabled),
        margin_m=r.number(co["margin_m"], "collision.margin_m", lo=0.0) if "margin_m" in co
        else CollisionSettings.margin_m,
        self_check=co.get("self", CollisionSettings.self_check),
    )


def load_config(path) -> Config:
    """Load and validate an experiment TOML file (schema in this module's docstring)."""
    path = pathlib.Path(path)
    r = _Reader(path)
    data = r.toml("config", SECTIONS | TOP_SCALARS)
    name = r.string(data.get("name", path.stem), "name")
    metric = check_metric(data.get("metric", "time"), "metric", r.fail)
    seed = r.integer(data.get("seed", 0), "seed", lo=0)
    instance, window = _instance(r, data)
    stop = _stop(r, data)
    ik = _ik_overrides(r, r.table(data, "ik"))
    robot = _robot(r, data)
    out = r.table(data, "output", OUTPUT_KEYS)
    output_dir = pathlib.Path(r.string(out.get("dir", f"runs/{name}"), "output.dir"))
    collision = _collision(r, data)
    opt = r.table(data, "optimizer")
    return Config(path=path, name=name, metric=metric, seed=seed, instance=instance, window_deg=window, stop=stop,
                  ik=_freeze(ik), robot=robot, output_dir=output_dir, optimizer=_freeze(opt), collision=collision)


__all__ = ["CollisionSettings", "Config", "ConfigError", "RobotSettings", "Spec", "StopRule", "load_config",
           "optimizer_settings"]
