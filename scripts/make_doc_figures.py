"""Draw ``docs/frame.png``: a node frame, the angles a, b, c and the orientation window.

Usage: ``python scripts/make_doc_figures.py [OUT_DIR]`` (default ``docs``).  Pure geometry,
deterministic; the picture is in the node frame of one contour point (docs/problem.md):
``X_w`` the outward surface normal (up), ``Z_w`` the contour tangent, ``Y_w = Z_w x X_w``.
"""

from __future__ import annotations

import pathlib
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
WINDOW = ((30.0, 150.0), (-15.0, 15.0))  # the paper's a and b ranges, deg
EXAMPLE = (60.0, 25.0)  # a, b of the drawn tool axis, deg (b outside the window to read the angle)
R_TOOL = 1.0  # drawn tool length
RHO = 0.6  # radius of the drawn contour
# node (X_w, Y_w, Z_w) -> plot (x, y, z): the normal up, the tangent to the right
TO_PLOT = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])


def _p(v) -> np.ndarray:
    """Node-frame points ``(..., 3)`` in plot coordinates."""
    return np.asarray(v, np.float64) @ TO_PLOT.T


def direction(a_deg, b_deg) -> np.ndarray:
    """Approach direction (sin a cos b, sin a sin b, cos a) in the node frame."""
    a, b = np.radians(a_deg), np.radians(b_deg)
    return np.stack(np.broadcast_arrays(np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), np.cos(a)), axis=-1)


def _arc(u, v, radius, n=40):
    """Points of the arc from unit ``u`` to unit ``v`` (node frame) at ``radius``."""
    ang = np.arccos(np.clip(u @ v, -1, 1))
    w = v - (u @ v) * u
    w /= np.linalg.norm(w)
    t = np.linspace(0, ang, n)[:, None]
    return radius * (np.cos(t) * u + np.sin(t) * w)


def draw(out: pathlib.Path) -> None:
    fig = plt.figure(figsize=(7.6, 5.6), dpi=110)
    ax = fig.add_subplot(projection="3d")
    ax.set_proj_type("ortho")
    X, Y, Z = np.eye(3)

    # the surface around the point and the contour through it (centre on -Y_w: ccw about X_w)
    yy, zz = np.meshgrid(np.linspace(-1.4, 0.5, 2), np.linspace(-1.1, 1.1, 2))
    surf = _p(np.stack([0 * yy, yy, zz], axis=-1))
    ax.plot_surface(surf[..., 0], surf[..., 1], surf[..., 2], color="0.85", alpha=0.35, linewidth=0)
    t = np.linspace(0, 2 * np.pi, 200)
    contour = _p(np.stack([0 * t, -RHO + RHO * np.cos(t), RHO * np.sin(t)], axis=1))
    ax.plot(*contour.T, color="tab:orange", lw=2.2, label="contour $T$ (the surface in grey)")
    k_dir = _p([0, -RHO + RHO * np.cos(0.9), RHO * np.sin(0.9)])
    ax.quiver(*_p([0, 0, 0]), *k_dir, color="tab:orange", arrow_length_ratio=0.2, lw=2)
    ax.text(*(k_dir + _p([0, 0.1, 0.02])), "k increases", color="tab:orange", fontsize=9)

    # the orientation window: approach directions a in [30, 150], b in [-15, 15] on a sphere
    (a0, a1), (b0, b1) = WINDOW
    aa, bb = np.meshgrid(np.linspace(a0, a1, 30), np.linspace(b0, b1, 6))
    win = _p(R_TOOL * direction(aa, bb))
    ax.plot_surface(win[..., 0], win[..., 1], win[..., 2], color="tab:cyan", alpha=0.35, linewidth=0)
    ax.plot([], [], color="tab:cyan", lw=6, alpha=0.5, label="window a 30..150°, b -15..15° (tool positions)")

    # node frame
    for v, name, col in ((X, r"$X_w$ normal", "tab:red"), (Y, r"$Y_w = Z_w \times X_w$", "tab:green"),
                         (Z, r"$Z_w$ tangent", "tab:blue")):
        ax.quiver(*_p([0, 0, 0]), *_p(0.55 * v), color=col, arrow_length_ratio=0.15, lw=2)
        shift = {"tab:red": -0.3 * Z + 0.05 * X, "tab:green": -0.25 * Z, "tab:blue": 0.05 * Z}[col]
        ax.text(*_p(0.6 * v + shift), name, color=col, fontsize=10)

    # one tool axis at (a, b) of EXAMPLE, the flange at R along it, its z axis back at the point
    a, b = EXAMPLE
    d = direction(a, b)
    flange = R_TOOL * d
    ax.plot(*np.stack([_p([0, 0, 0]), _p(flange)]).T, color="k", lw=2.5, label="tool axis: contour point -> flange")
    ax.scatter(*_p(flange), color="k", s=30)
    ax.quiver(*_p(flange), *_p(-0.3 * d), color="0.3", arrow_length_ratio=0.3, lw=1.5)
    ax.text(*_p(flange + 0.1 * Z - 0.05 * X), "flange (its z axis\npoints at T(k))", fontsize=8)

    # a from Z_w to the tool axis
    arc_a = _p(_arc(Z, d, 0.42))
    ax.plot(*arc_a.T, color="tab:purple", lw=1.8)
    ax.text(*(arc_a[len(arc_a) // 2] * 1.12), "a", color="tab:purple", fontsize=13, weight="bold")
    # b from X_w to the tool axis's projection on the X_w Y_w plane
    proj = np.array([d[0], d[1], 0.0]) / np.hypot(d[0], d[1])
    ax.plot(*np.stack([_p([0, 0, 0]), _p(0.8 * proj), _p(flange)]).T, color="tab:purple", lw=0.8, ls="--")
    arc_b = _p(_arc(X, proj, 0.32))
    ax.plot(*arc_b.T, color="tab:purple", lw=1.8)
    ax.text(*(arc_b[len(arc_b) // 2] + _p([0.0, 0.1, -0.08])), "b", color="tab:purple", fontsize=13, weight="bold")
    # c: roll about the tool axis, drawn as a circle round it below the flange
    e1 = np.cross(d, Y)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    t = np.linspace(0.3, 2 * np.pi - 0.3, 60)[:, None]
    ring = _p(0.8 * flange + 0.1 * (np.cos(t) * e1 + np.sin(t) * e2))
    ax.plot(*ring.T, color="tab:purple", lw=1.5)
    ax.quiver(*ring[-2], *(ring[-1] - ring[-2]) * 3, color="tab:purple", arrow_length_ratio=1.0, lw=1.5)
    ax.text(*(ring[len(ring) // 4] + _p(0.05 * e1)), "c", color="tab:purple", fontsize=13, weight="bold")
    ax.text(*_p([0, 0, 0]) + np.array([-0.25, 0.0, -0.12]), "T(k)", fontsize=10)
    ax.plot([], [], color="tab:purple", lw=1.8, label="a: polar angle from $Z_w$;  b: azimuth from $X_w$ in the "
            "$X_w Y_w$ plane;\nc: roll about the tool axis")

    ax.set_xlim(-1.1, 1.1)
    ax.set_ylim(-0.8, 1.4)
    ax.set_zlim(-0.1, 1.1)
    ax.set_box_aspect((2.2, 2.2, 1.2), zoom=1.45)
    ax.view_init(elev=20, azim=-70)
    ax.set_axis_off()
    ax.legend(loc="lower left", fontsize=8, frameon=False)
    ax.set_title(f"Node frame, orientation window and the angles a, b, c (drawn: a = {a:g}°, b = {b:g}°)",
                 fontsize=10)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.95)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight", pad_inches=0.05)
    plt.close(fig)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out_dir = pathlib.Path(argv[0]) if argv else ROOT / "docs"
    draw(out_dir / "frame.png")
    print(f"wrote {out_dir / 'frame.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
