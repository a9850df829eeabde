"""``jaxseq render RUN_DIR``: pictures of the robot at work, by MuJoCo's offscreen renderer.

The scene is the run's robot model, the instance's environment
(:func:`jaxseq._scene.scene_xml`) and the contours as thin visual capsules (no
collision).  Writes into the run folder (or ``--out``):

* ``contact_sheet.png``: the robot at every entry point, in tour order (a matplotlib grid);
* ``tour.gif``: the closed tour through its PTP moves, joint-space linear interpolation
  between consecutive configurations (home first and last when the instance has one),
  written with Pillow (matplotlib's own dependency).

OpenGL: MuJoCo picks its backend from ``MUJOCO_GL`` when it is first imported; the
``jaxseq`` package sets ``MUJOCO_GL=egl`` unless the variable is set (headless EGL;
``osmesa`` is the software alternative).  ``scripts/setup_render.sh`` installs the Debian
packages.  Without a working backend :func:`render_run` raises :class:`RenderError`
with one line (the CLI exits 2); ``JAXSEQ_NO_GL=1`` forces that path (tests).
"""

from __future__ import annotations

import io
import json
import os
import pathlib

import numpy as np

CONTOUR_RADIUS = 0.004  # m, visual capsules along the contours
SHEET_COLUMNS = 4
FRAMES_PER_MOVE = 10  # animation frames per PTP move
FRAME_MS = 80  # ms per animation frame


class RenderError(RuntimeError):
    """Rendering is impossible here (no OpenGL backend) or the run folder is unusable."""


def _contour_geoms(points) -> str:
    out = []
    for t, pts in enumerate(points):
        closed = np.vstack([pts, pts[:1]])
        for j, (a, b) in enumerate(zip(closed[:-1], closed[1:])):
            ft = " ".join(f"{x:.6f}" for x in (*a, *b))
            out.append(f'<geom name="contour_{t}_{j}" type="capsule" fromto="{ft}" size="{CONTOUR_RADIUS}" '
                       'contype="0" conaffinity="0" rgba="0.1 0.4 0.9 1"/>')
    return "\n".join(out)


def _renderer(model, width: int, height: int):
    if os.environ.get("JAXSEQ_NO_GL"):
        raise RenderError("no OpenGL backend (JAXSEQ_NO_GL is set)")
    import gc
    import sys

    import mujoco

    # A backend that fails half-way (osmesa without libOSMesa) leaves a GLContext whose
    # __del__ raises AttributeError, which Python prints as an "Exception ignored" traceback
    # under our one-line error: let it be collected here, with that report silenced.
    hook = sys.unraisablehook
    sys.unraisablehook = lambda _unraisable: None
    try:
        try:
            return mujoco.Renderer(model, height, width)
        except Exception as e:  # any backend failure: missing library, no display, bad MUJOCO_GL
            first = (str(e).splitlines() or [type(e).__name__])[0]
            msg = (f"no working OpenGL backend (MUJOCO_GL={os.environ.get('MUJOCO_GL', 'unset')}: "
                   f"{type(e).__name__}: {first}); run scripts/setup_render.sh and set MUJOCO_GL=egl or osmesa")
        gc.collect()  # the failed exception (and its half-made context) is gone once the except ends
    finally:
        sys.unraisablehook = hook
    raise RenderError(msg)


def _camera(lookat):
    import mujoco

    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = lookat
    # from the robot's right front, a little above: the arm, the workpiece and the clamps in view
    cam.distance, cam.azimuth, cam.elevation = 4.4, 245.0, -16.0
    return cam


def _load_run(run_dir: pathlib.Path):
    path = run_dir / "summary.json"
    if not path.is_file():
        raise RenderError(f"{path}: not found (is {run_dir} the output folder of `jaxseq run`?)")
    try:
        s = json.loads(path.read_text())
        q = np.array([e["q"] for e in s["entry_points"]], np.float64)
        names = [e["task"] for e in s["entry_points"]]
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise RenderError(f"{path}: not a jaxseq summary ({type(e).__name__}: {e})") from None
    return s, q, names


def render_run(run_dir, out_dir=None, width: int = 480, height: int = 360, frames_per_move: int = FRAMES_PER_MOVE,
               animation: bool = True) -> list:
    """Render the run in ``run_dir``; returns the paths written (module docstring)."""
    import mujoco

    from ._problem import load_problem
    from ._robot import load_robot
    from ._scene import scene_xml

    run_dir = pathlib.Path(run_dir)
    out_dir = pathlib.Path(out_dir) if out_dir else run_dir
    s, q, names = _load_run(run_dir)
    problem = load_problem(s["instance_path"])
    robot = load_robot(s.get("robot_model"))
    contours = [problem.points[problem.task_names.index(n)] for n in names]
    model = mujoco.MjModel.from_xml_string(scene_xml(robot, problem.environment, _contour_geoms(contours)))
    model.vis.global_.offwidth, model.vis.global_.offheight = width, height
    data = mujoco.MjData(model)
    cam = _camera(np.concatenate(contours).mean(axis=0) * np.array([0.55, 1.0, 1.0]) + np.array([0.0, 0.0, 0.45]))
    model.vis.headlight.ambient[:] = 0.35
    model.vis.headlight.diffuse[:] = 0.55
    renderer = _renderer(model, width, height)

    def frame(qk):
        data.qpos[:] = qk
        mujoco.mj_kinematics(model, data)
        renderer.update_scene(data, camera=cam)
        return renderer.render().copy()

    try:
        shots = [frame(qk) for qk in q]
        written = [out_dir / "contact_sheet.png"]
        sheet = _contact_sheet(shots, [f"{i + 1}: {n}" for i, n in enumerate(names)], problem.name)
        gif = None
        if animation:
            stops = list(q) + [q[0]]
            if s.get("home") is not None:
                stops = [np.asarray(s["home"])] + list(q) + [np.asarray(s["home"])]
            frames = []
            for a, b in zip(stops[:-1], stops[1:]):
                for t in np.linspace(0.0, 1.0, frames_per_move, endpoint=False):
                    frames.append(frame((1.0 - t) * a + t * b))
            frames.append(frame(stops[-1]))
            gif = _gif(frames)
            written.append(out_dir / "tour.gif")
    finally:
        renderer.close()
    out_dir.mkdir(parents=True, exist_ok=True)
    written[0].write_bytes(sheet)
    if gif is not None:
        written[1].write_bytes(gif)
    return written


def _contact_sheet(images, titles, name: str) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(images)
    cols = min(SHEET_COLUMNS, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, img, title in zip(axes.ravel(), images, titles):
        ax.imshow(img)
        ax.set_title(title, fontsize=8)
    fig.suptitle(f"{name}: the robot at each entry point (tour order)", fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()


def _gif(frames) -> bytes:
    from PIL import Image

    imgs = [Image.fromarray(f) for f in frames]
    buf = io.BytesIO()
    imgs[0].save(buf, format="GIF", save_all=True, append_images=imgs[1:], duration=FRAME_MS, loop=0)
    return buf.getvalue()


RENDER_HELP = "render the robot at each entry point (contact sheet PNG, tour GIF)"


def run_cli(args) -> int:
    if min(args.width, args.height, args.frames) < 1:
        raise RenderError("--width, --height and --frames must be >= 1")
    paths = render_run(args.run_dir, args.out, width=args.width, height=args.height,
                       frames_per_move=args.frames, animation=not args.no_animation)
    for p in paths:
        print(f"wrote {p}")
    return 0
