"""Pipeline choice: `jaxseq run --compare` end to end on a tiny config, and the pipeline defaults."""

import json

import pytest

from jaxseq.app import cli
from jaxseq import ConfigError, optimizer_settings
from jaxseq import OptimizerSettings
from random_instances import low_near_instance, random_instance, write_instance


def test_pipeline_defaults_and_overrides():
    paper = OptimizerSettings.for_pipeline("paper")
    assert paper.cspace_weight == 0.0 and not paper.polish and paper.orientation_start == "middle"
    ours = OptimizerSettings.for_pipeline("jaxseq")
    assert ours.cspace_weight == 0.01 and ours.polish and ours.orientation_start == "current"
    assert OptimizerSettings.for_pipeline("jaxseq", cspace_weight=0.05, polish=False).cspace_weight == 0.05
    with pytest.raises(ConfigError, match="optimizer.polish: expected a boolean"):
        optimizer_settings({"polish": 1}, "x.toml")
    with pytest.raises(ConfigError, match="optimizer.polish_restarts: must be >= 1"):
        optimizer_settings({"polish_restarts": 0}, "x.toml")
    with pytest.raises(ValueError, match="optimizer.polish_restarts: must be >= 1"):
        OptimizerSettings.for_pipeline("jaxseq", polish_restarts=0)


def _compare_config(tmp_path, instance):
    write_instance(tmp_path / "inst.json", instance)
    cfg = tmp_path / "exp.toml"
    cfg.write_text("""
name = "compare_test"
metric = "time"
[instance]
path = "inst.json"
[stop]
max_iterations = 4
[ik]
include_2pi = true
[optimizer]
grid_n_k = 4
grid_n_a = 2
grid_n_b = 1
grid_n_c = 1
grid_ik_chunk = 256
polish_max_steps = 50
polish_restarts = 3
polish_learning_rate = 0.01
""")
    return cfg


def test_compare_runs_both_pipelines(tmp_path, capsys):
    cfg = _compare_config(tmp_path, random_instance(11))
    out = tmp_path / "cmp"
    assert cli.main(["run", str(cfg), "--out", str(out), "--quiet", "--compare"]) == 0
    text = capsys.readouterr().out
    for row in ("T-space (m)", "Time (s)", "C-space (rad)", "optimisation time", "paper final", "jaxseq grid DP",
                "jaxseq final", "Calculation time: wall "):
        assert row in text
    paper = json.loads((out / "paper" / "summary.json").read_text())
    ours = json.loads((out / "jaxseq" / "summary.json").read_text())
    assert paper["pipeline"] == "paper" and paper["cspace_weight"] == 0.0 and paper["polish"] == []
    assert ours["pipeline"] == "jaxseq" and ours["cspace_weight"] == 0.01 and len(ours["polish"]) >= 1
    assert "0.01 x cspace" in ours["objective"]
    assert ours["paper_initial"] == pytest.approx(paper["initial"], rel=1e-6)  # the same CIH start
    # the printed finals are the written ones
    assert f"{paper['final']['time']:.3f}" in text and f"{ours['final']['time']:.3f}" in text
    # every % against the paper's initial solution, the grid-DP start among them
    time_row = next(line for line in text.splitlines() if line.startswith("Time (s)")).split()
    assert time_row[6] == f"{100 * ours['initial']['time'] / paper['initial']['time']:.1f}%"
    assert time_row[8] == f"{100 * ours['final']['time'] / paper['initial']['time']:.1f}%"


def test_low_near_instance_runs_in_both_pipelines(tmp_path, capsys):
    """issue 14: contours low and close to the robot (the paper's window, 0.25 m tool, collision
    on) where task t0's window middle collides at every k.  Neither pipeline refuses; the paper
    start takes t0's nearest feasible orientation and says so, printed and in summary.json.
    (The default grid and polish are cut down here for time; they do not decide feasibility:
    the paper start's orientation is a goal of the grid.)"""
    cfg = _compare_config(tmp_path, low_near_instance(1, 4))
    out = tmp_path / "cmp"
    assert cli.main(["run", str(cfg), "--out", str(out), "--quiet", "--compare"]) == 0
    text = capsys.readouterr().out
    for pipeline in ("paper", "jaxseq"):
        s = json.loads((out / pipeline / "summary.json").read_text())
        assert s["collision"]["enabled"] and s["final"]["time"] <= s["initial"]["time"]
        dev = s["start_deviations"]
        assert [d["task"] for d in dev] == ["t0"], dev
        assert dev[0]["middle_deg"] == pytest.approx([90.0, 0.0, 5.0])
        assert dev[0]["abc_deg"] != pytest.approx(dev[0]["middle_deg"])
        assert dev[0]["why"].startswith("collision: every in-range IK solution collides")
        assert f"{pipeline} pipeline, paper start off the window middle: task 't0' at k {dev[0]['k']:.4f}" in text
        # written results are validated (ranges, goal, MuJoCo clearance); and every task is there
        assert sorted(e["task"] for e in s["entry_points"]) == ["t0", "t1", "t2", "t3"]
        assert all(e["min_clearance_m"] >= s["collision"]["margin_m"] - 1e-5 for e in s["entry_points"])
