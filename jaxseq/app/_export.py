"""Robot programs from a run folder: ``jaxseq export RUN_DIR --format krl|csv``.

The tour in ``RUN_DIR/summary.json`` (written by ``jaxseq run``) becomes

* ``krl``: a KUKA KRL module, ``NAME.src`` (the ``DEF NAME( )`` program) and ``NAME.dat``
  (its data list), for KSS 8.x.  Every target is an ``E6AXIS`` joint position declared in the
  ``.dat``; the ``.src`` runs the standard BASISTECH INI fold (``BAS(#INITMOV,0)``), sets
  ``$VEL_AXIS``/``$ACC_AXIS`` to 100 % (the synchronous full-speed PTP that jaxseq's time
  metric models), moves ``PTP`` to HOME if the run has one, then to every entry point in tour
  order, and closes the tour: back to HOME, or without one back to the first entry point.
* ``csv``: ``joint_targets.csv``, one row per target in tour order (HOME first, index 0, when
  the run has one; entry points 1..n), joints in degrees and radians.

**Joint convention: jaxseq's joint vector is the KUKA axis vector.**  The shipped MJCF carries
the controller's convention (DESIGN.md §3): its joint values are A1..A6 as a KRC shows them and a
KRL ``E6AXIS`` takes them (KUKA's mastering pose, upper arm vertical and forearm horizontal, is
A = (0, -90, 90, 0, 0, 0) deg), so the export converts radians to degrees and nothing else.  A
summary says so with ``"joint_convention": "kuka"``; a summary without that key was written by an
older jaxseq whose joint vector was not the axis vector, and is refused.

``tests/test_export.py`` holds the convention to an independent KUKA-convention kinematic chain:
the parsed ``.dat`` angles put the flange on every ``goal`` of the summary.  The program's angles
are checked against the KR 30 L16-2 axis ranges (:data:`KUKA_LIMITS_DEG`, the datasheet's), which
are also the MJCF's joint ranges, so every run's configuration is one the real robot can take.
External axes E1..E6 are written as 0.0.  Joint targets do not depend on ``$TOOL``/``$BASE``.  (The
model's flange frame is KUKA's ``$FLANGE`` turned 180 deg about its z axis: irrelevant to joint
targets, but mind it before sending the summary's ``goal`` frames as Cartesian targets.)

**Precision.** Angles are written with 6 decimals (5e-7°).  KRL ``REAL`` is 32-bit, so the
controller keeps about 3e-5° at 350°: far below the 1e-3° the export is tested to.

**Validation.** Before anything is written, the summary is checked: every key the export
reads is present with the right type and length, every number finite, the KUKA axis angles
inside the KR 30 L16-2 ranges, and, where the summary gives an entry point's ``goal``, MuJoCo's
FK of its ``q`` lands on it (the tolerances of :mod:`jaxseq.app._report`), so the program moves
the robot where the summary says.  Any problem is an :class:`ExportError` whose one-line
message names the file and the key.  Files are written all-or-nothing (temporary folder,
then rename).
"""

from __future__ import annotations

import csv
import functools
import io
import json
import math
import pathlib
import re
from typing import Any, NamedTuple

import numpy as np

from ._report import ResultError
from .._validate import is_number, show

FORMATS = ("krl", "csv")
SUMMARY = "summary.json"
CSV_NAME = "joint_targets.csv"
DOF = 6
AXES = tuple(f"A{j + 1}" for j in range(DOF))
EXTERNAL_AXES = tuple(f"E{j + 1}" for j in range(6))
JOINT_CONVENTION = "kuka"  # summary.json's "joint_convention": q is the KUKA axis vector A1..A6
# KR 30 L16-2 axis ranges, KUKA convention (datasheet; DESIGN.md §3)
KUKA_LIMITS_DEG = np.array([[-185.0, 185.0], [-135.0, 35.0], [-120.0, 158.0],
                            [-350.0, 350.0], [-130.0, 130.0], [-350.0, 350.0]])
LIMIT_TOL_DEG = 1e-7  # deg: float rounding of a joint the optimiser left exactly on its bound
KRL_NAME_MAX = 24  # KRL identifiers: at most 24 characters
KRL_DECIMALS = 6  # deg; 5e-7 deg, well past KRL's 32-bit REAL (~3e-5 deg at 350 deg)
HOME_POINT = "XJSHOME"  # not XHOME: that is $config.dat's global home, which a local would shadow
POINT_PREFIX = "XP"  # XP1.. as in KUKA's inline forms
# KRL keywords and system modules a module name must not shadow (KRL is case-insensitive)
_KRL_RESERVED = frozenset("""
AND ANIN ANOUT B_AND B_EXOR B_NOT B_OR BOOL BRAKE CASE CAST_FROM CAST_TO CHAR CIRC CIRC_REL CONST
CONTINUE C_DIS C_ORI C_PTP C_VEL DECL DEF DEFAULT DEFDAT DEFFCT DELAY DIGIN DO ELSE END ENDDAT
ENDFCT ENDFOR ENDIF ENDLOOP ENDSWITCH ENDWHILE ENUM EXIT EXOR EXT EXTFCT FALSE FOR GLOBAL GOTO HALT
IF IMPORT INT INTERRUPT IS LIN LIN_REL LOOP MAXIMUM MINIMUM NOT OFF ON OR PRIO PTP PTP_REL PUBLIC
PULSE REAL REPEAT RESUME RETURN SEC SIGNAL SPLINE STRUC SWITCH THEN TO TRIGGER TRUE UNTIL WAIT WHEN
WHILE BAS IR_STOPM P00 SPS CELL E6AXIS E6POS AXIS POS FRAME XHOME HOME
""".split())

EXPORT_HELP = "write a run's tour as a KUKA KRL program (.src/.dat) or a CSV of joint targets"
EXPORT_DESCRIPTION = (
    "Read RUN_DIR/summary.json (written by `jaxseq run`) and write the tour as robot "
    "targets. --format krl: a KUKA KRL module NAME.src/NAME.dat for KSS 8.x (NAME from the "
    "instance name), PTP moves to E6AXIS joint targets in degrees, HOME first and last if the "
    "run has one, else the tour closes on its first entry point. --format csv: "
    f"{CSV_NAME}, one row per target in tour order, KUKA axis angles in degrees and "
    "radians (jaxseq's joint vector is the KUKA axis vector A1..A6). The summary is validated first (keys, "
    "finite numbers, KR 30 L16 axis ranges, FK against the recorded goals); nothing is "
    "written half-way."
)


class ExportError(ResultError):
    """A run folder cannot be exported (missing or malformed ``summary.json``); nothing was written."""


def kuka_axes_deg(q):
    """KUKA axis angles ``(*batch, 6)`` in deg of jaxseq joint vectors ``q`` ``(*batch, 6)`` in rad.

    The identity up to units: jaxseq's joint vector is the KUKA axis vector (module docstring).
    """
    return np.degrees(np.asarray(q, np.float64))


class Target(NamedTuple):
    """One joint target of the program, in tour order.

    ``q``: ``(6,)`` rad, jaxseq's joint angles; ``axes_deg``: ``(6,)`` the KUKA axis angles
    A1..A6 in deg.  ``task`` is None for HOME, as are ``k`` and ``a_deg, b_deg, c_deg``.
    """

    index: int  # 0 for HOME, 1..n for the entry points in tour order
    point: str  # KRL variable name in the .dat
    task: str | None
    q: np.ndarray
    axes_deg: np.ndarray
    k: float | None
    a_deg: float | None
    b_deg: float | None
    c_deg: float | None


class Tour(NamedTuple):
    """A validated tour: the program's targets, HOME (if any) first."""

    instance: str
    targets: tuple[Target, ...]
    has_home: bool
    header: tuple[str, ...]  # plain-text facts for the program's comment header

    @property
    def visits(self) -> list[str]:
        """Point names in the order the program moves to them, the closing move included."""
        names = [t.point for t in self.targets]
        return names + [names[0]]


# ---------------------------------------------------------------- reading and validation


_show = functools.partial(show, limit=60)


def _finite(x: Any, key: str, fail) -> float:
    if not is_number(x):
        fail(f"{key}: expected a number, got {_show(x)}")
    v = float(x)
    if not math.isfinite(v):
        fail(f"{key}: not finite: {_show(x)}")
    return v


def _vector(x: Any, n: int, key: str, fail) -> np.ndarray:
    if not isinstance(x, list) or len(x) != n:
        fail(f"{key}: expected a list of {n} numbers, got {_show(x)}")
    return np.array([_finite(v, f"{key}[{j}]", fail) for j, v in enumerate(x)], np.float64)


def _matrix(x: Any, shape: tuple[int, int], key: str, fail) -> np.ndarray:
    if not isinstance(x, list) or len(x) != shape[0]:
        fail(f"{key}: expected a {shape[0]}x{shape[1]} matrix, got {_show(x)}")
    return np.stack([_vector(row, shape[1], f"{key}[{i}]", fail) for i, row in enumerate(x)])


def _kuka_checked(q: np.ndarray, key: str, fail) -> np.ndarray:
    axes = kuka_axes_deg(q)
    for j in range(DOF):
        lo, hi = KUKA_LIMITS_DEG[j]
        if not (lo - LIMIT_TOL_DEG <= axes[j] <= hi + LIMIT_TOL_DEG):
            fail(f"{key}[{j}]: {AXES[j]} = {axes[j]:.6f} deg outside the KR 30 L16-2 range [{lo:g}, {hi:g}]")
    return axes


def _check_goal(q: np.ndarray, goal: np.ndarray, key: str, robot, data, fail) -> None:
    import mujoco

    from ._report import GOAL_TOL_POS, GOAL_TOL_ROT, _rot_angle

    data.qpos[:] = q
    mujoco.mj_kinematics(robot.mj_model, data)
    p_world_flange = data.site_xpos[robot.site_id]
    R_world_flange = data.site_xmat[robot.site_id].reshape(3, 3)
    dp = float(np.linalg.norm(p_world_flange - goal[:3, 3]))
    dr = _rot_angle(R_world_flange, goal[:3, :3])
    if dp > GOAL_TOL_POS or dr > GOAL_TOL_ROT:
        fail(f"{key}: FK of q by {robot.path.name} misses the goal by {dp:.3g} m / {dr:.3g} rad "
             f"(a run with another robot model, or an edited q?)")


def _read_summary(run_dir: pathlib.Path) -> tuple[pathlib.Path, dict]:
    if not run_dir.is_dir():
        raise ExportError(f"{run_dir}: run folder not found")
    path = run_dir / SUMMARY
    if not path.is_file():
        raise ExportError(f"{path}: not found (is {run_dir} the output folder of `jaxseq run`?)")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ExportError(f"{path}: not valid JSON: {str(e).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise ExportError(f"{path}: expected a JSON object at the top, got {type(data).__name__}")
    return path, data


def _check_top(data: dict, fail) -> tuple[str, list, list]:
    """The summary's ``(instance, entry_points, sequence)``, checked against each other."""
    convention = data.get("joint_convention")
    if convention != JOINT_CONVENTION:
        fail(f"joint_convention: expected {JOINT_CONVENTION!r}, got {_show(convention)}: a summary of an older "
             "jaxseq whose joint vector was not the KUKA axis vector; rerun `jaxseq run`")
    for key in ("instance", "sequence", "home", "entry_points"):
        if key not in data:
            fail(f"{key}: missing")
    instance = data["instance"]
    if not isinstance(instance, str) or not instance.strip():
        fail(f"instance: expected a non-empty name, got {_show(instance)}")
    eps = data["entry_points"]
    if not isinstance(eps, list) or not eps:
        fail(f"entry_points: expected a non-empty list, got {_show(eps)}")
    seq = data["sequence"]
    if not isinstance(seq, list) or not all(isinstance(s, str) for s in seq):
        fail(f"sequence: expected a list of task names, got {_show(seq)}")
    if len(seq) != len(eps):
        fail(f"sequence: {len(seq)} tasks but {len(eps)} entry_points")
    return instance, eps, seq


def _entry_target(i: int, ep, task_name: str, robot, mj_data, fail) -> Target:
    """Entry point ``i`` of the summary (the tour's ``task_name``) as point ``i + 1``."""
    key = f"entry_points[{i}]"
    if not isinstance(ep, dict):
        fail(f"{key}: expected an object, got {_show(ep)}")
    for field in ("task", "k", "a_deg", "b_deg", "c_deg", "q"):
        if field not in ep:
            fail(f"{key}.{field}: missing")
    task = ep["task"]
    if not isinstance(task, str):
        fail(f"{key}.task: expected a task name, got {_show(task)}")
    if task != task_name:
        fail(f"{key}.task: {task!r} but sequence[{i}] is {task_name!r}")
    k, a, b, c = (_finite(ep[f], f"{key}.{f}", fail) for f in ("k", "a_deg", "b_deg", "c_deg"))
    q = _vector(ep["q"], DOF, f"{key}.q", fail)
    axes = _kuka_checked(q, f"{key}.q", fail)
    if "goal" in ep:
        goal = _matrix(ep["goal"], (4, 4), f"{key}.goal", fail)
        _check_goal(q, goal, f"{key}.goal", robot, mj_data, fail)
    return Target(i + 1, f"{POINT_PREFIX}{i + 1}", task, q, axes, k, a, b, c)


def _header(data: dict, instance: str, n: int, has_home: bool, path: pathlib.Path) -> tuple:
    header = [f"jaxseq tour of instance {_ascii(instance)}: {n} entry points"
              + (", from and to HOME" if has_home else ", closed on entry point 1")]
    metric, final = data.get("metric"), data.get("final")
    # the objective the run minimised (e.g. "time + 0.01 x cspace"), not only its metric
    objective = data.get("objective") if isinstance(data.get("objective"), str) else metric
    if isinstance(objective, str) and isinstance(final, dict) and all(is_number(v) for v in final.values()):
        header.append(f"objective {_ascii(objective)}; final " + ", ".join(
            f"{_ascii(str(m))} {float(v):.6g}" for m, v in final.items()))
    header.append(f"from {_ascii(str(path.resolve()))}")
    return tuple(header)


def load_tour(run_dir: str | pathlib.Path, robot=None) -> Tour:
    """Read and validate ``RUN_DIR/summary.json`` into a :class:`Tour`.

    ``robot``: the :class:`~jaxseq._robot.Robot` whose MuJoCo FK checks each entry point's
    ``goal`` (default: the shipped KR 30 L16, whose ranges the KUKA check uses).
    Raises :class:`ExportError` naming the file and key.
    """
    path, data = _read_summary(pathlib.Path(run_dir))

    def fail(msg: str):
        raise ExportError(f"{path}: {msg}")

    instance, eps, seq = _check_top(data, fail)
    if robot is None:
        from .._robot import load_robot

        robot = load_robot()
    import mujoco

    mj_data = mujoco.MjData(robot.mj_model)
    targets = []
    home = data["home"]
    if home is not None:
        q_home = _vector(home, DOF, "home", fail)
        targets.append(Target(0, HOME_POINT, None, q_home, _kuka_checked(q_home, "home", fail),
                              None, None, None, None))
    targets += [_entry_target(i, ep, seq[i], robot, mj_data, fail) for i, ep in enumerate(eps)]
    return Tour(instance, tuple(targets), home is not None, _header(data, instance, len(eps), home is not None, path))


# ---------------------------------------------------------------- KRL


def krl_name(text: str) -> str:
    """A KRL module identifier from free text: letters, digits and ``_`` only, at most 24
    characters, not starting with a digit, not a KRL keyword or system module name.

    Runs of other characters become one ``_``; a name that would be empty, start with a
    digit, or collide with a reserved word or one of the program's point names gets the
    prefix ``JS_``.
    """
    name = re.sub(r"[^A-Za-z0-9_]+", "_", text.encode("ascii", "ignore").decode()).strip("_")
    if (not name or name[0].isdigit() or name.upper() in _KRL_RESERVED
            or re.fullmatch(rf"{POINT_PREFIX}\d+", name, re.I) or name.upper() == HOME_POINT):
        name = "JS_" + name
    return name[:KRL_NAME_MAX].rstrip("_")


def _ascii(text: str) -> str:
    """Comment-safe text: printable ASCII only (KSS files are single-byte, one line per comment)."""
    return "".join(ch if " " <= ch <= "~" else "?" for ch in text)


def _deg(x: float) -> str:
    s = f"{x:.{KRL_DECIMALS}f}"
    return s[1:] if re.fullmatch(r"-0\.0*", s) else s


def _e6axis(axes_deg: np.ndarray) -> str:
    parts = [f"{a} {_deg(float(v))}" for a, v in zip(AXES, axes_deg)] + [f"{e} 0.0" for e in EXTERNAL_AXES]
    return "{" + ",".join(parts) + "}"


def _describe(t: Target, n: int) -> str:
    if t.task is None:
        return "HOME"
    return (f"{t.index}/{n} task {_ascii(t.task)}: k {t.k:.6f}, "
            f"a {t.a_deg:.4f} deg, b {t.b_deg:.4f} deg, c {t.c_deg:.4f} deg")


def krl_module(tour: Tour, name: str | None = None) -> tuple[str, str, str]:
    """``(module name, .src text, .dat text)`` of a tour, lines ending in CRLF like KSS files."""
    name = krl_name(tour.instance if name is None else name)
    n = sum(t.task is not None for t in tour.targets)
    conv = "E6AXIS joint targets in deg: jaxseq's joint vector is the KUKA axis vector A1..A6 (no conversion)"
    dat = ["&ACCESS RVP", "&REL 1", f"DEFDAT {name}", *(f"; {h}" for h in tour.header), f"; {conv}"]
    for t in tour.targets:
        dat += [f"; {_describe(t, n)}", f"DECL E6AXIS {t.point}={_e6axis(t.axes_deg)}"]
    dat.append("ENDDAT")

    src = ["&ACCESS RVP", "&REL 1", f"DEF {name}( )", *(f"; {h}" for h in tour.header), f"; {conv}",
           ";FOLD INI",
           "  ;FOLD BASISTECH INI",
           "    GLOBAL INTERRUPT DECL 3 WHEN $STOPMESS==TRUE DO IR_STOPM ( )",
           "    INTERRUPT ON 3",
           "    BAS (#INITMOV,0 )",
           "  ;ENDFOLD (BASISTECH INI)",
           "  ;FOLD USER INI",
           "    ; jaxseq's time metric models synchronous PTP moves at full axis speed and",
           "    ; acceleration: 100 % here. Lower these (or the override) for a first run.",
           *(f"    $VEL_AXIS[{j + 1}]=100" for j in range(DOF)),
           *(f"    $ACC_AXIS[{j + 1}]=100" for j in range(DOF)),
           "  ;ENDFOLD (USER INI)",
           ";ENDFOLD (INI)",
           "",
           "; the first move is the BCO run: a PTP to a full joint position"]
    for t in tour.targets:
        src += [f"; {_describe(t, n)}", f"PTP {t.point}"]
        if t.task is not None:
            src.append(f"; task {_ascii(t.task)} runs from here (its contour is not part of this export)")
    src += ["", "; closing move of the tour: back to " + ("HOME" if tour.has_home else "entry point 1"),
            f"PTP {tour.targets[0].point}", "END"]
    return name, "\r\n".join(src) + "\r\n", "\r\n".join(dat) + "\r\n"


# ---------------------------------------------------------------- CSV

CSV_FIELDS = ("index", "point", "task", *(f"{a}_deg" for a in AXES), *(f"q{j + 1}_rad" for j in range(DOF)),
              "k", "a_deg", "b_deg", "c_deg")


def targets_csv(tour: Tour) -> str:
    """One row per target in tour order: ``A1_deg..A6_deg`` the KUKA axis angles (as in the
    ``.dat``), ``q1_rad..q6_rad`` jaxseq's joint angles (as in ``summary.json``).  Floats are
    Python's shortest round-trip repr; the HOME row (index 0) has empty task, k and angles."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_FIELDS)
    for t in tour.targets:
        extra = ["" if v is None else repr(v) for v in (t.k, t.a_deg, t.b_deg, t.c_deg)]
        w.writerow([t.index, t.point, t.task or "", *(repr(float(v)) for v in t.axes_deg),
                    *(repr(float(v)) for v in t.q), *extra])
    return buf.getvalue()


# ---------------------------------------------------------------- entry points


def export_files(tour: Tour, fmt: str, name: str | None = None) -> dict[str, bytes]:
    """The files of one format, rendered in memory: ``{file name: bytes}``."""
    if fmt == "krl":
        module, src, dat = krl_module(tour, name)
        return {f"{module}.src": src.encode("ascii"), f"{module}.dat": dat.encode("ascii")}
    if fmt == "csv":
        return {CSV_NAME: targets_csv(tour).encode("utf-8")}
    raise ExportError(f"--format: expected one of {', '.join(FORMATS)}, got {fmt!r}")


def cmd_export(run_dir: str | pathlib.Path, fmt: str, out: str | pathlib.Path | None = None, *,
               robot=None, name: str | None = None) -> list[pathlib.Path]:
    """Export the tour of ``run_dir`` as ``fmt`` (``"krl"`` or ``"csv"``) into ``out``
    (default: ``run_dir``); returns the written paths.

    ``robot``: for the FK check (see :func:`load_tour`); ``name``: KRL module name (default:
    from the instance name), sanitised by :func:`krl_name`.  Raises :class:`ExportError`
    before writing anything.
    """
    from ._report import write_outputs

    if fmt not in FORMATS:
        raise ExportError(f"--format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    tour = load_tour(run_dir, robot)
    files = export_files(tour, fmt, name)
    out_dir = pathlib.Path(run_dir if out is None else out)
    if out_dir.exists() and not out_dir.is_dir():
        raise ExportError(f"{out_dir}: --out exists and is not a folder")
    write_outputs(out_dir, files)
    return [out_dir / f for f in files]


def run_cli(args) -> int:
    """``jaxseq export`` behind argparse: ``args.run_dir``, ``args.fmt``, ``args.out``."""
    for p in cmd_export(args.run_dir, args.fmt, args.out):
        print(p)
    return 0
