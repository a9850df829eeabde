"""`jaxseq run` / `jaxseq init` end to end on a small instance, and their one-line errors."""

import json

import numpy as np
import pytest

from jaxseq import cli
from random_instances import random_instance, write_instance


def _config(tmp_path, extra="", iterations=4, instance=None):
    write_instance(tmp_path / "inst.json", instance or random_instance(11))
    cfg = tmp_path / "exp.toml"
    cfg.write_text(f"""
name = "cli_test"
metric = "time"
[instance]
path = "inst.json"
[stop]
max_iterations = {iterations}
[ik]
include_2pi = true
[output]
dir = "{tmp_path / 'out'}"
{extra}
""")
    return cfg


def test_run_writes_results_and_table(tmp_path, capsys):
    cfg = _config(tmp_path)
    out = tmp_path / "run"
    assert cli.main(["run", str(cfg), "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    for row in ("T-space (m)", "Time (s)", "C-space (rad)", "Number of iterations: 4", "Calculation time"):
        assert row in text
    s = json.loads((out / "summary.json").read_text())
    assert s["metric"] == "time" and s["iterations"] == 4 and s["engine"] == "jax"
    assert s["final"]["time"] <= s["initial"]["time"]
    assert {p.name for p in out.iterdir()} == {"summary.json", "history.csv", "tour.png", "convergence.png"}
    # collision check on by default: counted, and every entry point clear by MuJoCo C
    assert "Collision check: margin 0.01 m" in text
    assert s["collision"]["enabled"] and s["collision"]["removed_initial"] >= 0
    assert s["environment"] == []
    assert all(e["min_clearance_m"] >= s["collision"]["margin_m"] - 1e-5 for e in s["entry_points"])


def test_run_reference_writes_results(tmp_path, capsys):
    """`--reference`: the same initial solution, jaxseq.reference as the rubber band, the same
    files, validated the same way (window, limits, FK, clearance by MuJoCo C)."""
    cfg = _config(tmp_path, extra="[collision]\nmargin_m = 0.02", iterations=5)
    out = tmp_path / "ref"
    assert cli.main(["run", str(cfg), "--out", str(out), "--quiet", "--reference"]) == 0
    text = capsys.readouterr().out
    assert "Engine: reference" in text and "Number of iterations: 5" in text
    assert {p.name for p in out.iterdir()} == {"summary.json", "history.csv", "tour.png", "convergence.png"}
    s = json.loads((out / "summary.json").read_text())
    assert s["engine"] == "reference" and s["pipeline"] == "paper" and s["status"] == "max_iterations"
    assert s["iterations"] == 5 and len(s["history"]) == 6
    cost = [r["objective"] for r in s["history"]]
    assert all(b <= a for a, b in zip(cost, cost[1:])) and s["final"]["time"] == cost[-1]
    assert s["collision"]["enabled"] and s["collision"]["margin_m"] == 0.02
    assert all(e["min_clearance_m"] >= 0.02 - 1e-5 for e in s["entry_points"])
    # the start is the JAX run's: the initial costs agree to float32 rounding
    jax_out = tmp_path / "jax"
    assert cli.main(["run", str(cfg), "--out", str(jax_out), "--quiet"]) == 0
    s_jax = json.loads((jax_out / "summary.json").read_text())
    assert s["sequence"] == s_jax["sequence"]
    assert s["initial"]["time"] == pytest.approx(s_jax["initial"]["time"], rel=1e-5)


@pytest.mark.parametrize("extra, args, key", [
    ('[optimizer]\npipeline = "jaxseq"', ["--reference"], "pipeline 'jaxseq'"),
    ("[optimizer]\npolish = true", ["--reference"], "polish"),
    ("", ["--reference", "--compare"], "--compare"),
])
def test_run_reference_refuses_what_it_does_not_implement(tmp_path, capsys, extra, args, key):
    cfg = _config(tmp_path, extra)
    assert cli.main(["run", str(cfg), "--quiet", "--out", str(tmp_path / "out"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--reference" in err[0] and key in err[0], err
    assert not (tmp_path / "out").exists()


def test_init_writes_initial_solution(tmp_path, capsys):
    cfg = _config(tmp_path)
    out = tmp_path / "init"
    assert cli.main(["init", str(cfg), "--out", str(out)]) == 0
    assert "initial solution of random_11" in capsys.readouterr().out
    s = json.loads((out / "summary.json").read_text())
    assert s["iterations"] == 0 and s["initial"] == s["final"]


@pytest.mark.parametrize("extra, key", [
    ("[optimizer]\nbogus = 1", "optimizer.bogus: unknown key"),
    ("[optimizer]\ndk0 = 2.0", "optimizer.dk0: must be in (0, 1]"),
    ("[optimizer]\norientation_start = 3", "optimizer.orientation_start: expected str"),
])
def test_bad_optimizer_keys_are_one_line_errors(tmp_path, capsys, extra, key):
    cfg = _config(tmp_path, extra)
    assert cli.main(["run", str(cfg), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(cfg) in err[0] and key in err[0]
    assert not (tmp_path / "out").exists()


def test_missing_config_is_a_one_line_error(tmp_path, capsys):
    assert cli.main(["run", str(tmp_path / "nope.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.toml" in err[0]


def test_unreachable_task_is_a_one_line_error(tmp_path, capsys):
    data = random_instance(12)
    for p in data["tasks"][2]["points"]:
        p[0] += 5.0  # 5 m further away: beyond the arm's reach
    cfg = _config(tmp_path, instance=data)
    assert cli.main(["run", str(cfg), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "t2" in err[0] and "no reachable" in err[0]


def _box_around(point, half=0.35):
    return {"boxes": [{"name": "cage", "pos": [float(x) for x in point], "half_size": [half] * 3}]}


def test_task_where_everything_collides_is_a_one_line_error(tmp_path, capsys):
    data = random_instance(12)
    for p in data["tasks"][2]["points"]:
        p[1] -= 0.3  # 0.7 m from the other tasks, so the box below blocks t2 only
    t2 = np.asarray(data["tasks"][2]["points"])
    normal = np.asarray(data["tasks"][2]["normals"][0])
    # a box around the wrist's place above task t2 (tool along the normal): every branch hits it
    data["environment"] = _box_around(t2.mean(axis=0) + 0.41 * normal, 0.15)
    cfg = _config(tmp_path, instance=data)
    assert cli.main(["run", str(cfg), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'t2'" in err[0] and "every IK solution collides" in err[0], err
    assert not (tmp_path / "out").exists()


def test_run_refuses_a_colliding_result(tmp_path):
    """A result whose chosen configuration collides (here: an obstacle the optimiser did not
    see) is refused when written: ResultError naming the entry point, nothing written."""
    import dataclasses

    import mujoco

    import jaxseq
    from jaxseq._optimize import OptimizerSettings, optimize
    from jaxseq._report import ResultError, result_files, write_outputs

    cfg = jaxseq.load_config(_config(tmp_path))
    robot = cfg.load_robot()
    problem = cfg.load_problem()
    settings = OptimizerSettings.from_table(cfg.optimizer, str(cfg.path))
    res = optimize(problem, cfg, robot=robot, rba=settings.rubber_band(cfg.metric, cfg.ik_config(), cfg.stop),
                   settings=settings)
    d = mujoco.MjData(robot.mj_model)
    d.qpos[:] = np.asarray(res.final_eps.q[1], np.float64)
    mujoco.mj_kinematics(robot.mj_model, d)
    wrist = d.xpos[robot.mj_model.body("link_5").id]
    obstacle = jaxseq.load_problem  # the same instance, plus a box at entry point 1's wrist
    data = json.loads(cfg.instance.read_text())
    data["environment"] = _box_around(wrist, 0.05)
    path = write_instance(tmp_path / "with_box.json", data)
    bad = dataclasses.replace(res, problem=dataclasses.replace(problem, environment=obstacle(path).environment))
    out = tmp_path / "refused"
    with pytest.raises(ResultError, match=r"entry point 1 \(task '.*'\): the chosen configuration collides"):
        write_outputs(out, result_files(bad, robot, "x"))
    assert not out.exists()
