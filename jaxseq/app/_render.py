"""``jaxseq render RUN_DIR``: pictures of the robot at work, by MuJoCo's offscreen renderer.

The scene is the run's robot model, the instance's environment
(:func:`jaxseq._scene.scene_xml`) and the contours as thin visual capsules (no
collision).  Writes into the run folder (or ``--out``):

* ``contact_sheet.png``: the robot at every entry point, in tour order (a matplotlib grid),
  each panel framed on its entry point (red sphere) from beside the arm, with the tool
  (orange, flange to entry point) and the contours (blue) drawn;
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

CONTOUR_RADIUS = 0.006  # m, visual capsules along the contours (visible in a close-up panel)
TOOL_RADIUS = 0.012  # m: the tool drawn from the flange to the entry point
PANEL_DISTANCE = 1.3  # m: camera distance of a contact-sheet panel from its entry point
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


def _camera(lookat, distance: float = 4.4, azimuth: float = 245.0, elevation: float = -16.0):
    """A free camera on ``lookat`` (m); default: the whole cell from the robot's right
    front, a little above (the arm, the workpiece and the clamps in view)."""
    import mujoco

    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = lookat
    cam.distance, cam.azimuth, cam.elevation = distance, azimuth, elevation
    return cam


def _panel_camera(entry, flange):
    """A contact-sheet panel's camera: on the point between the entry point and the flange
    (m), from beyond the workpiece looking back at the robot, and from above, so the
    wrist, the tool and the contour around the entry point fill the panel (side clamps
    and fixtures stay out of the line of sight)."""
    toward = float(np.degrees(np.arctan2(entry[1], entry[0])))  # base -> entry point, in x-y
    return _camera(0.6 * np.asarray(entry) + 0.4 * np.asarray(flange), PANEL_DISTANCE, toward + 180.0 + 25.0, -50.0)


def _add_marks(scene, tool_from, tool_to, entry=None):
    """The tool (a capsule ``tool_from`` -> ``tool_to``, m) and optionally a red sphere on the
    entry point, as extra geoms of the rendered scene (nothing of the model changes)."""
    import mujoco

    def geom(kind, rgba, size):
        if scene.ngeom >= scene.maxgeom:
            return None
        g = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(g, kind, np.array(size, np.float64), np.zeros(3), np.eye(3).ravel(),
                            np.array(rgba, np.float32))
        scene.ngeom += 1
        return g

    g = geom(mujoco.mjtGeom.mjGEOM_CAPSULE, (1.0, 0.55, 0.0, 1.0), (TOOL_RADIUS, 0, 0))
    if g is not None:
        mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_CAPSULE, TOOL_RADIUS, np.asarray(tool_from, np.float64),
                             np.asarray(tool_to, np.float64))
    if entry is not None:
        g = geom(mujoco.mjtGeom.mjGEOM_SPHERE, (0.9, 0.1, 0.1, 1.0), (2.2 * TOOL_RADIUS, 0, 0))
        if g is not None:
            g.pos[:] = entry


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
    from ._export import JOINT_CONVENTION

    if s.get("joint_convention") != JOINT_CONVENTION:  # its q would pose the model wrongly
        raise RenderError(f"{path}: joint_convention: expected {JOINT_CONVENTION!r}, got "
                          f"{s.get('joint_convention')!r}: a summary of an older jaxseq whose joint vector was "
                          "not the KUKA axis vector; rerun `jaxseq run`")
    return s, q, names


def _bar(total: int, progress: bool):
    """A frame counter on stderr (rendering the GIF takes a minute on a CPU renderer)."""
    import sys

    from tqdm import tqdm

    return tqdm(total=total, unit="frame", desc="render", file=sys.stderr, dynamic_ncols=True, disable=not progress)


class _Frames:
    """Pictures of one scene (``model``): the robot at ``q``, the flange and tool marks."""

    def __init__(self, model, width: int, height: int, tool_local: np.ndarray):
        import mujoco

        self.mujoco, self.model, self.tool_local = mujoco, model, tool_local
        self.data = mujoco.MjData(model)
        self.renderer = _renderer(model, width, height)
        self.site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "flange")

    def flange(self, qk) -> np.ndarray:
        self.data.qpos[:] = qk
        self.mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self.site].copy()

    def picture(self, qk, camera, entry=None) -> np.ndarray:
        flange = self.flange(qk)
        R = self.data.site_xmat[self.site].reshape(3, 3)
        self.renderer.update_scene(self.data, camera=camera)
        _add_marks(self.renderer.scene, flange, flange + R @ self.tool_local, entry)
        return self.renderer.render().copy()


def _scene_of_run(run_dir: pathlib.Path, s: dict, names: list):
    """``(problem, scene model, contours, tool in the flange frame (3,), entry points (n, 3))`` of a run."""
    import mujoco

    from .._problem import load_problem
    from .._robot import load_robot
    from .._scene import scene_xml

    try:  # the tool in the flange frame, from the first entry point's goal and node frame
        goal0, node0 = (np.array(s["entry_points"][0][k], np.float64) for k in ("goal", "node_frame"))
        entries = np.array([e["node_frame"] for e in s["entry_points"]], np.float64)[:, :3, 3]
    except (KeyError, TypeError, ValueError) as e:
        raise RenderError(f"{run_dir / 'summary.json'}: entry points without goal/node_frame ({e})") from None
    tool_local = goal0[:3, :3].T @ (node0[:3, 3] - goal0[:3, 3])
    problem = load_problem(s["instance_path"])
    robot = load_robot(s.get("robot_model"))
    contours = [problem.points[problem.task_names.index(n)] for n in names]
    model = mujoco.MjModel.from_xml_string(scene_xml(robot, problem.environment, _contour_geoms(contours)))
    model.vis.headlight.ambient[:] = 0.35
    model.vis.headlight.diffuse[:] = 0.55
    return problem, model, contours, tool_local, entries


def _stops(s: dict, q) -> list:
    """The joint vectors the animation moves between: the closed tour, from and to home when there is one."""
    if s.get("home") is not None:
        return [np.asarray(s["home"])] + list(q) + [np.asarray(s["home"])]
    return list(q) + [q[0]]


def render_run(run_dir, out_dir=None, width: int = 480, height: int = 360, frames_per_move: int = FRAMES_PER_MOVE,
               animation: bool = True, progress: bool = False) -> list:
    """Render the run in ``run_dir``; returns the paths written (module docstring).
    ``progress``: a frame counter on stderr."""
    from ._outdir import write_outputs

    run_dir = pathlib.Path(run_dir)
    out_dir = pathlib.Path(out_dir) if out_dir else run_dir
    s, q, names = _load_run(run_dir)
    problem, model, contours, tool_local, entries = _scene_of_run(run_dir, s, names)
    model.vis.global_.offwidth, model.vis.global_.offheight = width, height
    cam = _camera(np.concatenate(contours).mean(axis=0) * np.array([0.55, 1.0, 1.0]) + np.array([0.0, 0.0, 0.45]))
    frames = _Frames(model, width, height, tool_local)
    stops = _stops(s, q)
    n_frames = len(q) + (frames_per_move * (len(stops) - 1) + 1 if animation else 0)
    bar = _bar(n_frames, progress)
    try:
        shots = []
        for qk, e in zip(q, entries):
            shots.append(frames.picture(qk, _panel_camera(e, frames.flange(qk)), e))
            bar.update(1)
        written = [out_dir / "contact_sheet.png"]
        sheet = _contact_sheet(shots, [f"{i + 1}: {n}" for i, n in enumerate(names)], problem.name)
        gif = None
        if animation:
            movie = []
            for a, b in zip(stops[:-1], stops[1:]):
                for t in np.linspace(0.0, 1.0, frames_per_move, endpoint=False):
                    movie.append(frames.picture((1.0 - t) * a + t * b, cam))
                    bar.update(1)
            movie.append(frames.picture(stops[-1], cam))
            bar.update(1)
            gif = _gif(movie)
            written.append(out_dir / "tour.gif")
    finally:
        bar.close()
        frames.renderer.close()
    # the run folder gains its pictures in one atomic swap under its lock, like every jaxseq write
    files = {"contact_sheet.png": sheet, **({} if gif is None else {"tour.gif": gif})}
    write_outputs(out_dir, files)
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
    fig.suptitle(f"{name}: the robot at each entry point (tour order); red: entry point, orange: tool, "
                 "blue: contours", fontsize=10)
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
                       frames_per_move=args.frames, animation=not args.no_animation, progress=True)
    for p in paths:
        print(f"wrote {p}")
    return 0
