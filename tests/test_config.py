"""Experiment TOML files: the shipped ones and every validation error."""

import pathlib
import re

import numpy as np
import pytest

from jaxseq.app._config import Config, ConfigError, load_config

ROOT = pathlib.Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
INSTANCE_A = CONFIGS / "instances" / "test_a.json"
PAPER_WINDOW = ((30.0, 150.0), (-15.0, 15.0), (0.0, 10.0))
TOL = 1e-12  # deg -> rad conversions of O(10) values


@pytest.mark.parametrize("name", ["test_a", "test_b", "default"])
def test_shipped_configs_load(name):
    cfg = load_config(CONFIGS / f"{name}.toml")
    assert isinstance(cfg, Config) and cfg.name == name
    assert cfg.instance.is_file() and cfg.instance.parent == CONFIGS / "instances"
    assert cfg.window_deg == PAPER_WINDOW
    assert cfg.metric == "time" and cfg.seed == 0
    assert cfg.stop.max_iterations >= 1
    assert cfg.output_dir == pathlib.Path(f"runs/{name}")
    assert cfg.ik_config().include_2pi


def test_default_is_test_b():
    d, b = load_config(CONFIGS / "default.toml"), load_config(CONFIGS / "test_b.toml")
    assert d.instance == b.instance and d.metric == b.metric == "time"
    assert (d.window_deg, d.stop, dict(d.ik), d.robot, d.seed) == (b.window_deg, b.stop, dict(b.ik), b.robot, b.seed)


def test_shipped_config_builds_problem_and_robot():
    cfg = load_config(CONFIGS / "test_a.toml")
    prob = cfg.load_problem()
    assert prob.n_tasks == 6
    np.testing.assert_array_equal(prob.windows_deg[0], PAPER_WINDOW)
    robot = cfg.load_robot()
    np.testing.assert_allclose(robot.a_max, robot.v_max / 0.1, rtol=TOL)


def _write(tmp_path, text, name="exp.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


MINIMAL = f'[instance]\npath = "{INSTANCE_A}"\n'


def test_minimal_config_defaults(tmp_path):
    cfg = load_config(_write(tmp_path, MINIMAL))
    assert (cfg.name, cfg.metric, cfg.seed, cfg.window_deg) == ("exp", "time", 0, None)
    assert (cfg.stop.max_iterations, cfg.stop.max_time_s, cfg.stop.rel_tol) == (100, None, 0.0)
    assert dict(cfg.ik) == {} and dict(cfg.optimizer) == {}
    assert cfg.output_dir == pathlib.Path("runs/exp")
    assert cfg.robot.model is None and cfg.robot.v_max_deg_s is None
    assert (cfg.collision.enabled, cfg.collision.margin_m, cfg.collision.self_check) == (True, 0.01, True)


def test_relative_instance_path_is_relative_to_the_file(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "inst.json").write_text(INSTANCE_A.read_text())
    cfg = load_config(_write(tmp_path, '[instance]\npath = "sub/inst.json"\n'))
    assert cfg.instance == (tmp_path / "sub" / "inst.json").resolve()


def test_full_config(tmp_path):
    text = MINIMAL + """window_deg = {a = [60, 120], b = [-5, 5], c = [0, 0]}
[stop]
max_iterations = 7
max_time_s = 12
rel_tol = 1e-4
[ik]
n_seeds = 16
tol_pos = 1e-6
include_2pi = true
[robot]
v_max_deg_s = [50, 40, 40, 115, 82.5, 124.5]
a_max_deg_s2 = [500, 400, 400, 1150, 825, 1245]
[output]
dir = "out/x"
[collision]
enabled = true
margin_m = 0.025
self = false
[optimizer]
cspace_weight = 0.01
schedule = {start = 1, list = [1, 2]}
"""
    cfg = load_config(_write(tmp_path, "name = 'x'\nmetric = 'cspace'\nseed = 3\n" + text))
    assert (cfg.name, cfg.metric, cfg.seed) == ("x", "cspace", 3)
    assert cfg.window_deg == ((60.0, 120.0), (-5.0, 5.0), (0.0, 0.0))
    assert (cfg.stop.max_iterations, cfg.stop.max_time_s, cfg.stop.rel_tol) == (7, 12.0, 1e-4)
    ik = cfg.ik_config()
    assert (ik.n_seeds, ik.tol_pos, ik.include_2pi) == (16, 1e-6, True)
    assert cfg.output_dir == pathlib.Path("out/x")
    assert (cfg.collision.enabled, cfg.collision.margin_m, cfg.collision.self_check) == (True, 0.025, False)
    assert cfg.optimizer["cspace_weight"] == 0.01 and cfg.optimizer["schedule"]["list"] == (1, 2)
    robot = cfg.load_robot()
    np.testing.assert_allclose(robot.v_max, np.radians([50, 40, 40, 115, 82.5, 124.5]), rtol=TOL)
    np.testing.assert_allclose(robot.a_max, np.radians([500, 400, 400, 1150, 825, 1245]), rtol=TOL)
    prob = cfg.load_problem()
    np.testing.assert_array_equal(prob.windows_deg, np.broadcast_to([[60, 120], [-5, 5], [0, 0]], (6, 3, 2)))
    with pytest.raises(TypeError):  # frozen
        cfg.optimizer["new"] = 1


# (id, file text, pattern of the one-line message after "<path>: ")
BAD_CASES = [
    ("unknown top key", "metrik = 'time'\n" + MINIMAL, r"^metrik: unknown key"),
    ("unknown section key", MINIMAL + "[stop]\nmax_iters = 3\n", r"^stop\.max_iters: unknown key"),
    ("unknown instance key", MINIMAL + "tool = 1\n", r"^instance\.tool: unknown key"),
    ("unknown ik key", MINIMAL + "[ik]\nseeds = 3\n", r"^ik\.seeds: unknown key"),
    ("unknown robot key", MINIMAL + "[robot]\nspeed = 1\n", r"^robot\.speed: unknown key"),
    ("section not a table", "stop = 3\n" + MINIMAL, r"^stop: expected a table"),
    ("metric type", "metric = 3\n" + MINIMAL, r"^metric: expected one of tspace, cspace, time, got an integer"),
    ("metric name", "metric = 'energy'\n" + MINIMAL, r"^metric: expected one of tspace, cspace, time"),
    ("seed type", "seed = 1.5\n" + MINIMAL, r"^seed: expected an integer"),
    ("seed negative", "seed = -1\n" + MINIMAL, r"^seed: must be >= 0"),
    ("iterations zero", MINIMAL + "[stop]\nmax_iterations = 0\n", r"^stop\.max_iterations: must be >= 1"),
    ("iterations bool", MINIMAL + "[stop]\nmax_iterations = true\n", r"^stop\.max_iterations: expected an integer"),
    ("time nan", MINIMAL + "[stop]\nmax_time_s = nan\n", r"^stop\.max_time_s: expected a finite number"),
    ("time inf", MINIMAL + "[stop]\nmax_time_s = inf\n", r"^stop\.max_time_s: expected a finite number"),
    ("time zero", MINIMAL + "[stop]\nmax_time_s = 0\n", r"^stop\.max_time_s: must be > 0"),
    ("rel_tol string", MINIMAL + "[stop]\nrel_tol = '1e-3'\n", r"^stop\.rel_tol: expected a number"),
    ("ik type", MINIMAL + "[ik]\nn_seeds = 2.5\n", r"^ik\.n_seeds: expected an integer"),
    ("ik bool type", MINIMAL + "[ik]\ninclude_2pi = 1\n", r"^ik\.include_2pi: expected a boolean"),
    ("ik nan", MINIMAL + "[ik]\ntol_pos = nan\n", r"^ik\.tol_pos: expected a finite number"),
    ("ik invalid value", MINIMAL + "[ik]\ntol_pos = 0.0\n", r"^ik\.tol_pos: must be > 0"),
    ("missing instance path", "[instance]\n", r"^instance\.path: missing"),
    ("missing instance file", '[instance]\npath = "nowhere.json"\n', r"^instance\.path: file not found"),
    ("missing model file", MINIMAL + '[robot]\nmodel = "no.xml"\n', r"^robot\.model: file not found"),
    ("instance is a folder", '[instance]\npath = "."\n', r"^instance\.path: a folder, not a file"),
    ("window a outside", MINIMAL + "window_deg = {a = [0, 190], b = [0, 0], c = [0, 0]}\n",
     r"^instance\.window_deg\.a: .* leaves \[0, 180\]"),
    ("window b wider", MINIMAL + "window_deg = {a = [0, 90], b = [-200, 200], c = [0, 0]}\n",
     r"^instance\.window_deg\.b: .* wider than 360"),
    ("window lower > upper", MINIMAL + "window_deg = {a = [0, 90], b = [0, 0], c = [5, -5]}\n",
     r"^instance\.window_deg\.c: lower 5 > upper -5"),
    ("window nan", MINIMAL + "window_deg = {a = [0, 90], b = [nan, 0], c = [0, 0]}\n",
     r"^instance\.window_deg\.b\[0\]: expected a finite number"),
    ("window missing c", MINIMAL + "window_deg = {a = [0, 90], b = [0, 0]}\n", r"^instance\.window_deg\.c: missing"),
    ("speeds length", MINIMAL + "[robot]\nv_max_deg_s = [1, 2, 3]\n", r"^robot\.v_max_deg_s: expected an array of 6"),
    ("speed zero", MINIMAL + "[robot]\nv_max_deg_s = [1, 2, 3, 4, 5, 0]\n", r"^robot\.v_max_deg_s\[5\]: must be > 0"),
    ("accel both", MINIMAL + "[robot]\naccel_time_s = 0.1\na_max_deg_s2 = [1, 1, 1, 1, 1, 1]\n",
     r"^robot\.accel_time_s: give robot\.a_max_deg_s2 or robot\.accel_time_s, not both"),
    ("output type", MINIMAL + "[output]\ndir = 3\n", r"^output\.dir: expected a non-empty string"),
    ("output empty", MINIMAL + "[output]\ndir = ''\n", r"^output\.dir: expected a non-empty string, got an empty string$"),
    ("optimizer not a table", "optimizer = 1\n" + MINIMAL, r"^optimizer: expected a table"),
    ("invalid toml", "metric = \n" + MINIMAL, r"^not valid TOML"),
    ("collision unknown key", MINIMAL + "[collision]\nmargin = 0.01\n", r"^collision\.margin: unknown key"),
    ("collision margin negative", MINIMAL + "[collision]\nmargin_m = -0.01\n", r"^collision\.margin_m: must be >= 0"),
    ("collision margin nan", MINIMAL + "[collision]\nmargin_m = nan\n", r"^collision\.margin_m: expected a finite"),
    ("collision self type", MINIMAL + "[collision]\nself = 1\n", r"^collision\.self: expected a boolean"),
    ("collision enabled type", MINIMAL + "[collision]\nenabled = 'yes'\n", r"^collision\.enabled: expected a boolean"),
]


@pytest.mark.parametrize("case", BAD_CASES, ids=[c[0] for c in BAD_CASES])
def test_invalid_config_one_line_error(tmp_path, case):
    _, text, pattern = case
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    msg = str(err.value)
    assert "\n" not in msg
    prefix = f"{path}: "
    assert msg.startswith(prefix), msg
    assert re.search(pattern, msg[len(prefix):]), msg


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match=r"none\.toml: config file not found"):
        load_config(tmp_path / "none.toml")


# Every key of the schema: (a value of the wrong type, [values out of its range]).  Written
# here, not derived from the validator's tables, so a range the validator forgets fails.
SCHEMA_BAD = {
    "name": (1, [""]),
    "metric": (1, ["energy"]),
    "seed": ("0", [-1]),
    "instance.path": (1, ["nowhere.json"]),
    "instance.window_deg": ("wide", [{"a": [0, 190], "b": [0, 0], "c": [0, 0]}]),
    "stop.max_iterations": (1.5, [0]),
    "stop.max_time_s": ("1", [0, -1]),
    "stop.rel_tol": ("0", [-0.1]),
    "robot.model": (1, ["no.xml"]),
    "robot.v_max_deg_s": ("fast", [[1, 2, 3], [1, 2, 3, 4, 5, 0]]),
    "robot.a_max_deg_s2": ("fast", [[1, 1, 1, 1, 1, -1]]),
    "robot.accel_time_s": ("0.1", [0]),
    "output.dir": (3, [""]),
    "collision.enabled": ("yes", []),
    "collision.margin_m": ("0", [-0.01]),
    "collision.self": (1, []),
    "ik.n_seeds": (2.5, [0, 5, 12, -8]),
    "ik.max_iters": (1.5, [0]),
    "ik.refine_iters": ("3", [0]),
    "ik.warm_iters": ("10", [0]),
    "ik.warm_outside": (1, []),
    "ik.warm_early_stop": ("yes", []),
    "ik.tol_pos": ("1e-5", [0.0, -1e-5]),
    "ik.tol_rot": (True, [0.0]),
    "ik.max_branches": (8.0, [0]),
    "ik.include_2pi": (1, []),
    "ik.max_solutions": ("48", [0]),
    "ik.n_wrist_seeds": (2.5, [0]),
    "optimizer.pipeline": (1, ["fast"]),
    "optimizer.samples_per_contour": (64.5, [2]),
    "optimizer.dk0": ("0.25", [0, 1.5]),
    "optimizer.dk_min": ("1e-4", [0, 0.5]),  # 0.5 > the default dk0 0.25
    "optimizer.stall_rtol": ("0", [-1e-3]),
    "optimizer.orientation_tol_deg": ("1", [0]),
    "optimizer.orientation_max_iters": (2.5, [0]),
    "optimizer.orientation_start": (1, ["left"]),
    "optimizer.cspace_weight": ("0", [-0.01]),
    "optimizer.surrogate_temperature": ("0", [-1]),
    "optimizer.grid_n_k": ("24", [0]),
    "optimizer.grid_n_a": (3.0, [0]),
    "optimizer.grid_n_b": (True, [-1]),
    "optimizer.grid_n_c": ([2], [0]),
    "optimizer.grid_coarse_to_fine": (1.5, [-1]),
    "optimizer.grid_ik_chunk": ("2048", [0]),
    "optimizer.polish": (1, []),
    "optimizer.polish_rounds": (3.5, [0]),
    "optimizer.polish_restarts": ("8", [0]),
    "optimizer.polish_max_steps": (300.5, [0]),
    "optimizer.polish_learning_rate": ("0.003", [0, -0.1]),
    "optimizer.polish_temperature": ("0.005", [0]),
    "optimizer.polish_seed": (0.5, [-1]),
}


def _schema_keys() -> set:
    import dataclasses

    from jaxseq.app._config import (COLLISION_KEYS, INSTANCE_KEYS, OUTPUT_KEYS, ROBOT_KEYS, STOP_KEYS,
                                TOP_SCALARS)
    from jaxseq._ik import IKConfig
    from jaxseq import OptimizerSettings

    sections = dict(instance=INSTANCE_KEYS, stop=STOP_KEYS, robot=ROBOT_KEYS, output=OUTPUT_KEYS,
                    collision=COLLISION_KEYS, ik=IKConfig._fields,
                    optimizer=[f.name for f in dataclasses.fields(OptimizerSettings)])
    return set(TOP_SCALARS) | {f"{s}.{k}" for s, keys in sections.items() for k in keys}


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml(x)}" for k, x in v.items()) + "}"
    return repr(v)


def _config_with(key: str, value) -> str:
    sections = {"instance": {"path": str(INSTANCE_A)}}
    section, _, name = key.rpartition(".")
    top = "" if section else f"{name} = {_toml(value)}\n"
    if section:
        sections.setdefault(section, {})[name] = value
    return top + "".join(f"[{s}]\n" + "".join(f"{k} = {_toml(v)}\n" for k, v in t.items())
                         for s, t in sections.items())


def test_schema_walk_covers_every_key():
    assert set(SCHEMA_BAD) == _schema_keys()


@pytest.mark.parametrize("key", sorted(SCHEMA_BAD))
def test_schema_walk_every_key_wrong_type_and_out_of_range(tmp_path, key):
    """Each bad value of each key is a ConfigError of one line that starts with the file and
    the key (the way `jaxseq run` reads a config: load_config, then the [optimizer] table)."""
    wrong, out_of_range = SCHEMA_BAD[key]
    for kind, value in [("type", wrong)] + [("range", v) for v in out_of_range]:
        path = _write(tmp_path, _config_with(key, value))
        with pytest.raises(ConfigError) as err:
            cfg = load_config(path)
            cfg.settings()
        msg = str(err.value)
        assert "\n" not in msg and msg.startswith(f"{path}: {key}"), (kind, value, msg)
        rest = msg[len(f"{path}: {key}"):]
        assert rest[0] in ":[." and "unknown key" not in rest, (kind, value, msg)
        if kind == "type":
            assert "expected" in rest, msg


def test_no_cspace_tie_breaker_on_the_cspace_metric():
    """The jaxseq pipeline's C-space tie-breaker (0.01 s/rad) applies to time and tspace;
    on cspace itself it would only scale the objective: the printed objective is "cspace"."""
    from jaxseq.app._config import StopRule
    from jaxseq._ik import IKConfig
    from jaxseq import OptimizerSettings

    s = OptimizerSettings.for_pipeline("jaxseq")
    assert s.rubber_band("cspace", IKConfig(), StopRule()).objective.describe() == "cspace"
    assert s.rubber_band("time", IKConfig(), StopRule()).objective.describe() == "time + 0.01 x cspace"
