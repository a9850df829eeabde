"""Seeded random instances: small ones for the tests, varied ones for ``scripts/bench_quality.py``.

They write instance JSON (:mod:`jaxseq._problem`): circles and ellipses on tilted planes in
front of the KR 30 L16, inside its reach.  The same seed gives the same instance.
:func:`low_near_instance` puts them low and close to the robot, where the
window-middle orientation is often infeasible (joint ranges, self-collision) while other
orientations of the window are not.
"""

from __future__ import annotations

import json

import numpy as np


def _ellipse(centre, tilt, az, ra, rb, n_points):
    """Points ``(n_points, 3)`` m of an ellipse with semi-axes ``ra, rb`` around ``centre``
    on the plane whose normal is tilted by ``tilt`` rad from +z towards azimuth ``az``."""
    normal = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
    u = np.cross(normal, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    s = np.linspace(0, 2 * np.pi, n_points, endpoint=False)
    return centre + ra * np.cos(s)[:, None] * u + rb * np.sin(s)[:, None] * v, normal


def _small_tasks(rng, n_tasks: int, n_points: int, centre) -> list:
    """Circles and ellipses of 20-60 mm on planes tilted up to 25 deg around ``centre(rng)``
    (3,) m, one draw per task (the draw order of every instance made with it)."""
    tasks = []
    for t in range(n_tasks):
        c = centre(rng)
        tilt = np.radians(rng.uniform(0, 25))
        az = rng.uniform(0, 2 * np.pi)
        ra, rb = rng.uniform(0.01, 0.03, size=2)
        pts, normal = _ellipse(c, tilt, az, ra, rb, n_points)
        tasks.append({"name": f"t{t}", "points": pts.tolist(), "normals": [normal.tolist()] * n_points,
                      "window_deg": None})
    return tasks


def _instance(name: str, tool_length: float, window, tasks: list) -> dict:
    return {
        "name": name,
        "tool_length": float(tool_length),
        "window_deg": window or {"a": [30, 150], "b": [-15, 15], "c": [0, 10]},
        "home": None,
        "tasks": tasks,
        "sequence": None,
    }


def random_instance(seed: int, n_tasks: int = 4, n_points: int = 24, window=None) -> dict:
    """Circles and ellipses of 20-60 mm on tilted planes in front of the KR30, as instance JSON."""
    rng = np.random.default_rng(seed)
    centre = lambda g: np.array([g.uniform(1.35, 1.75), g.uniform(-0.45, 0.45), g.uniform(0.45, 0.75)])
    tasks = _small_tasks(rng, n_tasks, n_points, centre)
    return _instance(f"random_{seed}", rng.uniform(0.2, 0.3), window, tasks)


def low_near_instance(seed: int, n_tasks: int = 4, n_points: int = 24, window=None,
                      tool_length: float = 0.25) -> dict:
    """Circles and ellipses of 20-60 mm low and close to the KR30, as instance JSON.

    Contour centres 1.0-1.3 m from the base axis (A1), at azimuths within +-35 deg of the
    x axis, 0.2-0.7 m high; planes tilted up to 25 deg; the paper's window unless
    ``window`` is given; ``tool_length`` m (the README's low-near cell: 0.25 m).
    """

    def centre(g):
        r, phi = g.uniform(1.0, 1.3), np.radians(g.uniform(-35.0, 35.0))
        return np.array([r * np.cos(phi), r * np.sin(phi), g.uniform(0.2, 0.7)])

    tasks = _small_tasks(np.random.default_rng(20_000 + seed), n_tasks, n_points, centre)
    return _instance(f"low_near_{seed}", tool_length, window, tasks)


def write_instance(path, data: dict):
    path.write_text(json.dumps(data))
    return path


def benchmark_instance(seed: int, n_tasks: int) -> dict:
    """A varied instance of ``n_tasks`` contours for the quality benchmark.

    Contours of 10-60 mm radius (circles, ellipses, 16-40 points) spread over a 0.6 m x
    1.2 m x 0.4 m box in front of the robot, planes tilted up to 35 deg; every task gets
    its own window: polar angle a from [15-45, 120-160] deg, azimuth b +-(0-30) deg and
    roll c [0, 0-20] deg (a zero-width range fixes that angle).
    """
    rng = np.random.default_rng(10_000 + seed)
    tasks = []
    for t in range(n_tasks):
        centre = np.array([rng.uniform(1.2, 1.8), rng.uniform(-0.6, 0.6), rng.uniform(0.35, 0.75)])
        tilt = np.radians(rng.uniform(0, 35))
        az = rng.uniform(0, 2 * np.pi)
        ra = rng.uniform(0.01, 0.06)
        rb = ra * rng.uniform(0.4, 1.0)
        n_points = int(rng.integers(16, 41))
        pts, normal = _ellipse(centre, tilt, az, ra, rb, n_points)
        half_b = float(rng.choice([0.0, 10.0, 15.0, 30.0]))
        window = {"a": [float(rng.uniform(15, 45)), float(rng.uniform(120, 160))],
                  "b": [-half_b, half_b], "c": [0.0, float(rng.choice([0.0, 10.0, 20.0]))]}
        tasks.append({"name": f"t{t}", "points": pts.tolist(), "normals": [normal.tolist()] * n_points,
                      "window_deg": window})
    return _instance(f"bench_{seed}_{n_tasks}", rng.uniform(0.2, 0.3), None, tasks)


REACHABLE_MIN = 0.75  # fidelity_instance: fraction of k at which a task's window middle must be reachable


def _reachable_fraction(ik, points, normal, window: dict, tool_length: float, n_k: int = 16) -> float:
    """Fraction of ``n_k`` evenly spaced k where the window-middle goal has an in-limit IK solution."""
    from .reference import Contour, goal_pose

    con = Contour(points, np.broadcast_to(normal, points.shape))
    mid = np.radians([0.5 * sum(window[x]) for x in "abc"])
    hits = sum(len(ik.solutions(*goal_pose(*con.frame(k), *mid, tool_length), include_2pi=False)) > 0
               for k in np.arange(n_k) / n_k)
    return hits / n_k


def fidelity_instance(seed: int, n_tasks: int, n_points: int = 24, robot=None) -> dict:
    """An instance spread over the KR30's workspace for ``scripts/bench_fidelity.py``.

    Contour centres at an azimuth of +-75 deg around the base axis, in three kinds drawn in
    turn: low and close (1.0-1.3 m from the base axis, 0.2-0.7 m high: the arm folded down
    near its A2 / A3 limits, where warm-started IK loses branches), far (1.6-2.1 m, 0.3-1.3 m
    high: the arm nearly stretched) and mid-range on planes tilted 30-60 deg.  Circles and
    ellipses of 15-60 mm radius, ``n_points`` points each (one count: instances of one task
    count share every compiled shape); every task its own window as in :func:`benchmark_instance`.
    With ``robot``, a task whose window middle is reachable at under ``REACHABLE_MIN`` of its
    contour (closed-form IK of :mod:`jaxseq.reference`) is drawn again (the initial solution needs
    a reachable window middle).
    """
    rng = np.random.default_rng(20_000 + seed)
    tool_length = float(rng.uniform(0.2, 0.3))
    ik = None
    if robot is not None:
        from .reference import ClosedFormIK

        ik = ClosedFormIK.from_robot(robot)
    tasks = []
    t = 0
    while len(tasks) < n_tasks:
        t += 1
        if t > 50 * n_tasks:
            raise RuntimeError(f"fidelity_instance({seed}, {n_tasks}): no reachable tasks drawn")
        kind = (len(tasks) + seed) % 3
        rho, z, tilt_deg = {
            0: (rng.uniform(1.0, 1.3), rng.uniform(0.2, 0.7), rng.uniform(0, 30)),
            1: (rng.uniform(1.6, 2.1), rng.uniform(0.3, 1.3), rng.uniform(0, 30)),
            2: (rng.uniform(1.2, 1.8), rng.uniform(0.3, 1.0), rng.uniform(30, 60)),
        }[kind]
        phi = np.radians(rng.uniform(-75, 75))
        centre = np.array([rho * np.cos(phi), rho * np.sin(phi), z])
        # tilted towards the robot or sideways, not away from it (the tool must reach the face)
        az = phi + np.pi + rng.uniform(-np.pi / 2, np.pi / 2)
        ra = rng.uniform(0.015, 0.06)
        rb = ra * rng.uniform(0.4, 1.0)
        pts, normal = _ellipse(centre, np.radians(tilt_deg), az, ra, rb, n_points)
        half_b = float(rng.choice([0.0, 10.0, 15.0, 30.0]))
        window = {"a": [float(rng.uniform(15, 45)), float(rng.uniform(120, 160))],
                  "b": [-half_b, half_b], "c": [0.0, float(rng.choice([0.0, 10.0, 20.0]))]}
        if ik is not None and _reachable_fraction(ik, pts, normal, window, tool_length) < REACHABLE_MIN:
            continue
        tasks.append({"name": f"t{len(tasks)}", "points": pts.tolist(), "normals": [normal.tolist()] * n_points,
                      "window_deg": window})
    return _instance(f"fidelity_{seed}_{n_tasks}", tool_length, None, tasks)
