"""``jaxseq export``: KUKA KRL ``.src``/``.dat`` and CSV joint targets from a run folder.

No optimiser runs here.  Inputs are synthetic summaries (random configurations inside the
KR 30 L16-2 ranges, goals from MuJoCo's FK) and the stored summary of a real
``jaxseq run configs/test_a.toml`` (``tests/data/summary_test_a.json``).  The KRL is read
back with the small regex parser below, not with the exporter's code, and the recovered
KUKA axis angles are held to an independent kinematic chain written in KUKA's own axis
convention (zero = arm stretched forward, A1/A4/A6 about the downward/inward axes, as in
ROS-Industrial's ``kuka_experimental`` URDFs).
"""

from __future__ import annotations

import csv
import json
import math
import pathlib
import re
import shutil

import mujoco
import numpy as np
import pytest

from jaxseq.app import _export
from jaxseq.app._export import ExportError, cmd_export, krl_name

DATA = pathlib.Path(__file__).parent / "data" / "summary_test_a.json"
# deg: what the issue asks the parsed KRL to recover; the exporter writes 6 decimals (5e-7)
KRL_ANGLE_TOL_DEG = 1e-3
# m / rad: the run accepts IK to 1e-5 m / 1e-4 rad of the goal (jaxseq.app._report); 1e-3 deg of
# rounding at 3.3 m reach adds < 6e-5 m, so the KUKA chain must land within these
GOAL_POS_TOL = 1e-4
GOAL_ROT_TOL = 2e-4
# deg: CSV floats are shortest-repr round trips; only the deg conversion itself rounds
CSV_DEG_TOL = 1e-9
N_SYNTH = 7

# ---------------------------------------------------------------- independent references

# KR 30 L16-2 in KUKA's axis convention, product of exponentials from the stretched zero
# pose (datasheet lengths, DESIGN.md §3): joint points and axes in the base frame at A = 0.
_KUKA_JOINTS = (
    ((0.0, 0.0, 0.0), (0.0, 0.0, -1.0)),
    ((0.35, 0.0, 0.815), (0.0, 1.0, 0.0)),
    ((1.55, 0.0, 0.815), (0.0, 1.0, 0.0)),
    ((1.55, 0.0, 0.96), (-1.0, 0.0, 0.0)),
    ((3.095, 0.0, 0.96), (0.0, 1.0, 0.0)),
    ((3.095, 0.0, 0.96), (-1.0, 0.0, 0.0)),
)
_P_FLANGE_ZERO = np.array([3.253, 0.0, 0.96])
# jaxseq's flange site at A = 0: z (tool axis) forward along the arm, x up
_R_FLANGE_ZERO = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])


def _rodrigues(axis, angle):
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]], np.float64)
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def kuka_fk(a_deg):
    """Flange pose ``(p (3,), R (3, 3))`` of KUKA axis angles (deg)."""
    R, p = np.eye(3), np.zeros(3)
    for (o, axis), a in zip(_KUKA_JOINTS, np.radians(a_deg)):
        Ri, o = _rodrigues(axis, a), np.asarray(o)
        p, R = p + R @ (o - Ri @ o), R @ Ri
    return p + R @ _P_FLANGE_ZERO, R @ _R_FLANGE_ZERO


_E6AXIS = re.compile(r"^\s*DECL\s+E6AXIS\s+([A-Za-z_]\w*)\s*=\s*\{([^}]*)\}", re.I | re.M)
_PTP = re.compile(r"^\s*PTP\s+([A-Za-z_]\w*)\s*$", re.I | re.M)


def parse_dat(text):
    """``{point: {component: float}}`` of every ``DECL E6AXIS`` in a ``.dat`` text."""
    points = {}
    for name, body in _E6AXIS.findall(text):
        comps = dict((c.upper(), float(v)) for c, v in re.findall(r"([AE][1-6])\s+([-+0-9.eE]+)", body))
        assert name not in points, f"{name} declared twice"
        points[name] = comps
    return points


def parse_src(text):
    """``(module name, PTP targets in program order)`` of a ``.src`` text."""
    code = [ln.split(";", 1)[0] for ln in text.splitlines()]
    m = re.search(r"^\s*DEF\s+([A-Za-z_]\w*)\s*\(\s*\)", "\n".join(code), re.I | re.M)
    assert m, "no DEF line"
    assert re.search(r"^\s*END\s*$", "\n".join(code), re.I | re.M), "no END line"
    return m.group(1), _PTP.findall("\n".join(code))


def _axes(point):
    return np.array([point[f"A{j + 1}"] for j in range(6)])


# ---------------------------------------------------------------- fixtures


def _fk(robot, q):
    d = mujoco.MjData(robot.mj_model)
    d.qpos[:] = q
    mujoco.mj_kinematics(robot.mj_model, d)
    T = np.eye(4)
    T[:3, :3] = d.site_xmat[robot.site_id].reshape(3, 3)
    T[:3, 3] = d.site_xpos[robot.site_id]
    return T


def synthetic_summary(robot, n, home, seed=0):
    """A summary.json dict like ``jaxseq run`` writes: random configurations inside the
    KR 30 L16-2 ranges (5 deg margin), their MuJoCo flange poses as goals."""
    rng = np.random.default_rng(seed)
    lim = _export.KUKA_LIMITS_DEG
    kuka = rng.uniform(lim[:, 0] + 5.0, lim[:, 1] - 5.0, size=(n + 1, 6))
    q = np.radians(kuka)  # jaxseq's joint vector is the KUKA axis vector
    names = [f"slot_{i}x{10 + i}" for i in range(n)]
    eps = []
    for i in range(n):
        T = _fk(robot, q[i])
        eps.append(dict(task=names[i], k=float(rng.uniform(0, 1)), a_deg=float(rng.uniform(30, 150)),
                        b_deg=float(rng.uniform(-15, 15)), c_deg=float(rng.uniform(0, 10)),
                        q=q[i].tolist(), node_frame=np.eye(4).tolist(), goal=T.tolist(),
                        goal_error_m=0.0, goal_error_rad=0.0))
    return dict(instance="synth-cell 01", joint_convention="kuka", metric="time", final={"tspace": 1.0, "cspace": 2.0, "time": 3.0},
                sequence=names, tool_length=0.25, home=q[n].tolist() if home else None, entry_points=eps)


def write_run(tmp_path, summary, name="run"):
    run = tmp_path / name
    run.mkdir()
    (run / "summary.json").write_text(json.dumps(summary, allow_nan=True))
    return run


@pytest.fixture(params=[False, True], ids=["no_home", "home"])
def synth_run(request, tmp_path, robot):
    summary = synthetic_summary(robot, N_SYNTH, home=request.param, seed=int(request.param))
    return write_run(tmp_path, summary), summary


@pytest.fixture
def real_run(tmp_path):
    run = tmp_path / "test_a"
    run.mkdir()
    shutil.copy(DATA, run / "summary.json")
    return run, json.loads(DATA.read_text())


def _expected_visits(summary):
    pts = [f"XP{i + 1}" for i in range(len(summary["entry_points"]))]
    if summary["home"] is not None:
        return ["XJSHOME", *pts, "XJSHOME"]
    return [*pts, pts[0]]


def _check_krl(run, summary, robot, out=None):
    paths = cmd_export(run, "krl", out, robot=robot)
    src_path, dat_path = paths
    assert src_path.suffix == ".src" and dat_path.suffix == ".dat" and src_path.stem == dat_path.stem
    src, dat = src_path.read_bytes().decode("ascii"), dat_path.read_bytes().decode("ascii")
    module, visits = parse_src(src)
    assert module == src_path.stem
    assert re.search(rf"^DEFDAT\s+{module}\s*$", dat, re.M) and re.search(r"^ENDDAT\s*$", dat, re.M)
    assert re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]{0,23}", module)
    points = parse_dat(dat)

    # the .src visits every declared point once per visit, in tour order, then closes the tour
    assert visits == _expected_visits(summary)
    assert set(visits) == set(points)

    targets = [("XJSHOME", summary["home"], None)] if summary["home"] is not None else []
    targets += [(f"XP{i + 1}", ep["q"], ep) for i, ep in enumerate(summary["entry_points"])]
    for point, q, ep in targets:
        got = points[point]
        assert all(got[f"E{j + 1}"] == 0.0 for j in range(6))
        a = _axes(got)
        np.testing.assert_allclose(a, np.degrees(np.array(q)), rtol=0, atol=KRL_ANGLE_TOL_DEG)
        if ep is None:
            continue
        # the program's joint targets, run through KUKA's own kinematics, reach the goals
        p, R = kuka_fk(a)
        goal = np.array(ep["goal"])
        assert np.linalg.norm(p - goal[:3, 3]) < GOAL_POS_TOL
        cos = np.clip((np.trace(R.T @ goal[:3, :3]) - 1) / 2, -1, 1)
        assert math.acos(cos) < GOAL_ROT_TOL
        # each visit is commented with its task and k / a / b / c
        comment = re.search(rf"^; {point[2:]}/\d+ task (\S+): k ([-0-9.]+), a ([-0-9.]+) deg, "
                            rf"b ([-0-9.]+) deg, c ([-0-9.]+) deg\r?\nPTP {point}\s*$", src, re.M)
        assert comment and comment.group(1) == ep["task"]
        for g, key in zip(comment.groups()[1:], ("k", "a_deg", "b_deg", "c_deg")):
            assert abs(float(g) - ep[key]) < 1e-4
    assert "\r\n" in src and "\n" not in src.replace("\r\n", "")  # KSS files end lines in CRLF
    return paths


# ---------------------------------------------------------------- tests


def test_axis_convention_known_poses(robot):
    """jaxseq's joint vector is the KUKA axis vector: KUKA's mastering pose A = (0, -90, 90, 0,
    0, 0) deg puts the flange at (2.053, 0, 2.160) m (upper arm up, forearm forward), A = 0 is the
    arm stretched forward, the MJCF's ranges are the datasheet's, and the model's FK equals the
    independent KUKA chain on random axis vectors inside those ranges."""
    np.testing.assert_allclose(_fk(robot, np.radians([0, -90, 90, 0, 0, 0]))[:3, 3], [2.053, 0.0, 2.160], atol=1e-9)
    np.testing.assert_allclose(_fk(robot, np.zeros(6))[:3, 3], _P_FLANGE_ZERO, atol=1e-9)
    np.testing.assert_allclose(np.degrees(robot.q_lower), _export.KUKA_LIMITS_DEG[:, 0], atol=1e-9)
    np.testing.assert_allclose(np.degrees(robot.q_upper), _export.KUKA_LIMITS_DEG[:, 1], atol=1e-9)
    np.testing.assert_allclose(_export.kuka_axes_deg(np.radians([10, -20, 30, -40, 50, -60])),
                               [10, -20, 30, -40, 50, -60], atol=1e-12)
    rng = np.random.default_rng(3)
    lim = np.radians(_export.KUKA_LIMITS_DEG)
    for q in rng.uniform(lim[:, 0], lim[:, 1], size=(20, 6)):
        p, R = kuka_fk(np.degrees(q))
        T = _fk(robot, q)
        np.testing.assert_allclose(p, T[:3, 3], atol=1e-9)
        np.testing.assert_allclose(R, T[:3, :3], atol=1e-9)


def test_krl_synthetic(synth_run, robot):
    run, summary = synth_run
    paths = _check_krl(run, summary, robot)
    assert [p.name for p in paths] == ["synth_cell_01.src", "synth_cell_01.dat"]
    src = paths[0].read_text()
    assert "BAS (#INITMOV,0 )" in src and "$VEL_AXIS[1]=100" in src


def test_krl_real_run(real_run, robot, tmp_path):
    run, summary = real_run
    out = tmp_path / "programs" / "cell_1"
    paths = _check_krl(run, summary, robot, out=out)
    assert [p.name for p in paths] == ["test_a.src", "test_a.dat"] and all(p.parent == out for p in paths)


@pytest.mark.parametrize("which", ["synth", "real"])
def test_csv_round_trip(which, synth_run, real_run, robot):
    run, summary = synth_run if which == "synth" else real_run
    (path,) = cmd_export(run, "csv", robot=robot)
    assert path == run / "joint_targets.csv"
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    eps = summary["entry_points"]
    home = summary["home"]
    assert len(rows) == len(eps) + (home is not None)
    if home is not None:
        row = rows.pop(0)
        assert (row["index"], row["point"], row["task"], row["k"]) == ("0", "XJSHOME", "", "")
        assert [float(row[f"q{j + 1}_rad"]) for j in range(6)] == home
    for i, (row, ep) in enumerate(zip(rows, eps)):
        assert (int(row["index"]), row["point"], row["task"]) == (i + 1, f"XP{i + 1}", ep["task"])
        q = [float(row[f"q{j + 1}_rad"]) for j in range(6)]
        assert q == ep["q"]  # exact: shortest-repr floats
        a = np.array([float(row[f"A{j + 1}_deg"]) for j in range(6)])
        np.testing.assert_allclose(a, np.degrees(np.array(q)), rtol=0, atol=CSV_DEG_TOL)
        fields = ("k", "a_deg", "b_deg", "c_deg")
        assert [float(row[k]) for k in fields] == [ep[k] for k in fields]


def test_csv_matches_krl(synth_run, robot):
    run, _ = synth_run
    points = parse_dat(cmd_export(run, "krl", robot=robot)[1].read_text())
    with open(cmd_export(run, "csv", robot=robot)[0], newline="") as f:
        for row in csv.DictReader(f):
            a = np.array([float(row[f"A{j + 1}_deg"]) for j in range(6)])
            np.testing.assert_allclose(_axes(points[row["point"]]), a, rtol=0, atol=KRL_ANGLE_TOL_DEG)


@pytest.mark.parametrize("text, want", [
    ("test_a", "test_a"),
    ("synth-cell 01", "synth_cell_01"),
    ("12 Dashboard (left)", "JS_12_Dashboard_left"),
    ("Gehäuse/Oberteil", "Gehuse_Oberteil"),
    ("END", "JS_END"),
    ("xp3", "JS_xp3"),
    ("", "JS"),
    ("a_very_long_instance_name_beyond_24", "a_very_long_instance_nam"),
])
def test_krl_name(text, want):
    got = krl_name(text)
    assert got == want
    assert re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]{0,23}", got)


# ---------------------------------------------------------------- bad input


def _mutations():
    """(id, change to a valid summary, key the one-line error must name)."""
    def drop(key):
        return lambda s: s.pop(key)

    def ep(i, key, value):
        def f(s):
            s["entry_points"][i][key] = value
        return f

    def q_at(i, j, value):
        def f(s):
            s["entry_points"][i]["q"][j] = value
        return f

    def drop_ep(i, key):
        return lambda s: s["entry_points"][i].pop(key)

    def bad_home(s):
        s["home"] = [0.0] * 5

    def wrong_seq(s):
        s["sequence"][2] = "other"

    def far_goal(s):
        s["entry_points"][3]["goal"][0][3] += 0.01

    return [
        ("no_entry_points", drop("entry_points"), "entry_points: missing"),
        ("no_home_key", drop("home"), "home: missing"),
        ("no_instance", drop("instance"), "instance: missing"),
        ("no_task", drop_ep(1, "task"), "entry_points[1].task: missing"),
        ("no_q", drop_ep(0, "q"), "entry_points[0].q: missing"),
        ("q_len", ep(2, "q", [0.0] * 5), "entry_points[2].q"),
        ("q_nan", q_at(4, 2, float("nan")), "entry_points[4].q[2]"),
        ("q_str", q_at(4, 0, "1.0"), "entry_points[4].q[0]"),
        ("k_inf", ep(0, "k", float("inf")), "entry_points[0].k"),
        ("b_none", ep(5, "b_deg", None), "entry_points[5].b_deg"),
        ("home_len", bad_home, "home"),
        ("sequence", wrong_seq, "entry_points[2].task"),
        ("goal_shape", ep(1, "goal", [[1, 0, 0, 0]] * 3), "entry_points[1].goal"),
        ("goal_missed", far_goal, "entry_points[3].goal"),
        # just beyond the KR 30 L16-2 axis ranges (A2 -135/+35, A3 -120/+158 deg)
        ("a2_beyond_kuka", q_at(6, 1, math.radians(-135.5)), "entry_points[6].q[1]"),
        ("a3_beyond_kuka", q_at(0, 2, math.radians(158.5)), "entry_points[0].q[2]"),
        # a summary of the older jaxseq whose q was not the KUKA axis vector
        ("old_convention", drop("joint_convention"), "joint_convention"),
        ("empty", ep(0, "q", []), "entry_points[0].q"),
    ]


_MUTATION_IDS = [m[0] for m in _mutations()]


@pytest.mark.parametrize("case", _MUTATION_IDS)
def test_malformed_summary(case, tmp_path, robot):
    summary = synthetic_summary(robot, N_SYNTH, home=True, seed=2)
    _, change, key = next(m for m in _mutations() if m[0] == case)
    change(summary)
    run = write_run(tmp_path, summary)
    before = sorted(p.name for p in run.iterdir())
    for fmt in _export.FORMATS:
        with pytest.raises(ExportError) as e:
            cmd_export(run, fmt, robot=robot)
        msg = str(e.value)
        assert "\n" not in msg and str(run / "summary.json") in msg and key in msg, msg
    assert sorted(p.name for p in run.iterdir()) == before  # nothing written, no temp left


def test_missing_run_dir_and_summary(tmp_path, robot):
    with pytest.raises(ExportError, match="run folder not found") as e:
        cmd_export(tmp_path / "nope", "krl", robot=robot)
    assert str(tmp_path / "nope") in str(e.value)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ExportError, match=r"summary\.json: not found") as e:
        cmd_export(tmp_path / "empty", "csv", robot=robot)
    assert str(tmp_path / "empty" / "summary.json") in str(e.value)
    assert list((tmp_path / "empty").iterdir()) == []


@pytest.mark.parametrize("text", ["{not json", "[1, 2]", ""])
def test_unreadable_summary(text, tmp_path, robot):
    run = tmp_path / "run"
    run.mkdir()
    (run / "summary.json").write_text(text)
    with pytest.raises(ExportError) as e:
        cmd_export(run, "krl", robot=robot)
    assert "\n" not in str(e.value) and str(run / "summary.json") in str(e.value)
    assert sorted(p.name for p in run.iterdir()) == ["summary.json"]


def test_bad_format_and_out(synth_run, tmp_path, robot):
    run, _ = synth_run
    with pytest.raises(ExportError, match="--format: expected one of krl, csv, got 'ls'"):
        cmd_export(run, "ls", robot=robot)
    (tmp_path / "file").write_text("x")
    with pytest.raises(ExportError, match="not a folder"):
        cmd_export(run, "krl", tmp_path / "file", robot=robot)


def test_failed_export_keeps_previous_files(synth_run, robot):
    """A later bad summary leaves an earlier export untouched (all-or-nothing writes)."""
    run, summary = synth_run
    src, dat = cmd_export(run, "krl", robot=robot)
    old = src.read_bytes(), dat.read_bytes()
    summary["entry_points"][0]["q"][0] = float("nan")
    (run / "summary.json").write_text(json.dumps(summary, allow_nan=True))
    with pytest.raises(ExportError):
        cmd_export(run, "krl", robot=robot)
    assert (src.read_bytes(), dat.read_bytes()) == old
    assert sorted(p.name for p in run.iterdir()) == sorted(["summary.json", src.name, dat.name])


def test_krl_header_names_the_objective_the_run_minimised(real_run, robot, tmp_path):
    """A jaxseq-pipeline run minimised time + 0.01 x cspace: the program header says so,
    not only the metric."""
    run, summary = real_run
    summary = dict(summary, metric="time", objective="time + 0.01 x cspace")
    (run / "summary.json").write_text(json.dumps(summary))
    src = cmd_export(run, "krl", tmp_path / "p", robot=robot)[0].read_text()
    assert "; objective time + 0.01 x cspace; final " in src
