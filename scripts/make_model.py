"""Write the MJCF model of the KUKA KR 30 L16 from its public DH data.

The model file ``jaxseq/assets/kr30l16.xml`` is the one source of truth for the
kinematics at run time; this script only documents where its numbers come from
(DESIGN.md section 3) and regenerates it.  Run: ``python scripts/make_model.py``.

Body ``link_i`` carries joint ``A_i``.  Its frame is DH frame ``i-1`` turned by the
joint angle about ``z_{i-1}`` (plus the DH theta offset), so every hinge axis is
the local z axis and sits at the body origin.  The flange site in ``link_6`` is DH
frame 6.
"""

from __future__ import annotations

import math
import pathlib

import numpy as np

# Standard DH of the KR 30 L16-2 (DESIGN.md section 3).
D = [0.815, 0.0, 0.0, 1.545, 0.0, 0.158]
A = [0.350, 1.2, 0.145, 0.0, 0.0, 0.0]
ALPHA_DEG = [-90.0, 0.0, -90.0, 90.0, -90.0, 0.0]
# KUKA axis convention (the controller's A1..A6, DESIGN.md section 3): theta_i = sign_i * A_i + offset_i,
# so the MJCF joint values ARE the axis values a KRC shows, and the datasheet ranges apply to them.
THETA_SIGN = [-1.0, 1.0, 1.0, -1.0, 1.0, -1.0]
THETA_OFFSET_DEG = [0.0, 0.0, -90.0, 0.0, 0.0, 0.0]
LIMITS_DEG = [(-185, 185), (-135, 35), (-120, 158), (-350, 350), (-130, 130), (-350, 350)]
VMAX_DEG_S = [100.0, 80.0, 80.0, 230.0, 165.0, 249.0]
ACCEL_TIME_S = 0.1  # a_max = v_max / 0.1 s: not published, overridable in configs

# Rough collision capsules per body, in the body frame: (from, to, radius) in metres.
CAPSULES = {
    1: [((0.0, 0.0, 0.35), (0.0, 0.0, 0.62), 0.26), ((0.0, 0.0, 0.815), (0.35, 0.0, 0.815), 0.2)],
    2: [((0.0, 0.0, -0.18), (0.0, 0.0, 0.18), 0.19), ((0.0, 0.0, 0.0), (1.2, 0.0, 0.0), 0.13)],
    3: [((0.0, 0.0, -0.15), (0.0, 0.0, 0.15), 0.16), ((0.0, -0.25, 0.0), (0.145, 0.15, 0.0), 0.14)],
    # starts 0.25 m up the forearm: nearer, it would overlap the upper-arm capsule at the
    # elbow for every A3 (the elbow is covered by link 3's capsules instead)
    # and the wrist fork's drive side (the A5/A6 belt housing), beside the wrist on the
    # A5 axis's -z_5 = +y_4 side: it makes the two wrist-flip branches differ in geometry
    4: [((0.0, 0.0, 0.25), (0.0, 0.0, 1.40), 0.10), ((0.0, 0.16, 1.30), (0.0, 0.16, 1.50), 0.07)],
    5: [((0.0, 0.0, -0.08), (0.0, 0.0, 0.08), 0.085)],
    6: [((0.0, 0.0, 0.0), (0.0, 0.0, 0.13), 0.07)],
}


# The base is a box (0.6 x 0.6 x 0.35 m, the foot plate and turntable housing), not a
# cylinder: every Stage-3 probe checks links 2-6 against it, and a box has a loop-free exact
# capsule distance, a cylinder only the golden-section loop (5 ms of 13 ms per Stage-1 step).
# Body pairs whose contacts are never checked (MJCF <contact><exclude>): every parent and
# child (MuJoCo also filters those by default; explicit, so the model says it), and the
# wrist: the flange capsule starts at the wrist centre, 0.145 m past the forearm capsule's
# end, with radii summing to 0.17 m, so it touches the forearm in every configuration.
EXCLUDES = [(i, i + 1) for i in range(1, 6)] + [(4, 6)]


def _rot_x(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method)."""
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0] * 4
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q)
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def _fmt(v) -> str:
    return " ".join(f"{x:.12g}" if abs(x) > 1e-15 else "0" for x in v)


def build_xml() -> str:
    lines = []
    indent = "    "
    # Offset from body i to body i+1: the rest of DH row i, then row i+1's theta offset.
    depth = 2
    for i in range(6):
        if i == 0:
            pos, R = np.zeros(3), _rot_z(THETA_OFFSET_DEG[0])
        else:
            j = i - 1
            pos = np.array([A[j], 0.0, D[j]])
            R = _rot_x(ALPHA_DEG[j]) @ _rot_z(THETA_OFFSET_DEG[i])
        lo, hi = LIMITS_DEG[i]
        axis = (0.0, 0.0, THETA_SIGN[i])
        lines.append(f'{indent * depth}<body name="link_{i + 1}" pos="{_fmt(pos)}" quat="{_fmt(_quat(R))}">')
        lines.append(
            f'{indent * (depth + 1)}<joint name="A{i + 1}" axis="{_fmt(axis)}" range="{lo} {hi}"/>'
        )
        for n, (p0, p1, r) in enumerate(CAPSULES[i + 1]):
            lines.append(
                f'{indent * (depth + 1)}<geom name="link_{i + 1}_{n}" type="capsule" '
                f'fromto="{_fmt(p0 + p1)}" size="{r}"/>'
            )
        depth += 1
    site_pos = np.array([A[5], 0.0, D[5]])
    site_quat = _quat(_rot_x(ALPHA_DEG[5]))
    lines.append(f'{indent * depth}<site name="flange" pos="{_fmt(site_pos)}" quat="{_fmt(site_quat)}" size="0.02"/>')
    for d in range(depth - 1, 1, -1):
        lines.append(f"{indent * d}</body>")
    body = "\n".join(lines)
    excludes = "\n".join(f'    <exclude body1="link_{a}" body2="link_{b}"/>' for a, b in EXCLUDES)
    vmax = [math.radians(v) for v in VMAX_DEG_S]
    amax = [v / ACCEL_TIME_S for v in vmax]
    return f"""<!-- KUKA KR 30 L16 (KR 30 L16-2), generated by scripts/make_model.py from its public DH data.
     Joint angles in radians; limits, speeds and accelerations are per axis A1..A6. -->
<mujoco model="kuka_kr30_l16">
  <compiler angle="degree" autolimits="true"/>
  <option gravity="0 0 -9.81"/>
  <default>
    <joint limited="true" damping="1"/>
    <geom contype="1" conaffinity="1" rgba="1 0.45 0 1" density="500"/>
  </default>
  <custom>
    <numeric name="jaxseq_vmax" data="{_fmt(vmax)}"/>
    <numeric name="jaxseq_amax" data="{_fmt(amax)}"/>
  </custom>
  <worldbody>
    <light pos="0 0 5" dir="0 0 -1"/>
    <geom name="base" type="box" pos="0 0 0.175" size="0.3 0.3 0.175" rgba="0.2 0.2 0.2 1"/>
{body}
  </worldbody>
  <contact>
{excludes}
  </contact>
</mujoco>
"""


MODEL_PATH = pathlib.Path(__file__).resolve().parents[1] / "jaxseq" / "assets" / "kr30l16.xml"


def main() -> None:
    MODEL_PATH.write_text(build_xml())
    print(f"wrote {MODEL_PATH}")


if __name__ == "__main__":
    main()
