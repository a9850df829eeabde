"""The robot: the KR 30 L16 MJCF loaded through MuJoCo and put on device with MJX.

Everything kinematic in jaxseq is read from this one model: joint limits, axis
speed and acceleration limits (MJCF ``<custom>`` numerics), and the serial chain
(body offsets, joint axes, flange site) that :mod:`jaxseq._kinematics` compiles
into an element-wise FK kernel.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import importlib.resources
import io
import pathlib
from typing import NamedTuple

import mujoco
import numpy as np

DEFAULT_MODEL = "kr30l16.xml"
FLANGE_SITE = "flange"
_SNAP = 1e-12  # constants this close to 0 or +-1 are made exact, see ChainLink


class ModelError(ValueError):
    """The robot model file is missing, malformed, or not a serial 6-hinge arm."""


class ChainLink(NamedTuple):
    """One body of the serial chain, as float64 NumPy constants (static under jit).

    ``R_parent_body`` / ``p_parent_body``: the body's rest frame in its parent's frame.
    ``axis`` / ``anchor``: hinge axis (unit) and point on it, in the body frame.
    Entries within 1e-12 of 0 or +-1 are snapped to the exact value, which lets the
    kernel skip the zero terms while moving the model by far less than float64 FK
    tolerance (1e-9 m).
    """

    R_parent_body: np.ndarray  # (3, 3)
    p_parent_body: np.ndarray  # (3,)
    axis: np.ndarray  # (3,)
    anchor: np.ndarray  # (3,)


class Chain(NamedTuple):
    links: tuple[ChainLink, ...]  # A1..A6, base to flange
    R_body_site: np.ndarray  # (3, 3) flange site in the last body
    p_body_site: np.ndarray  # (3,)


def mjx_module():
    """``mujoco.mjx``, imported on first use.

    Importing MJX costs about a third of ``import jaxseq`` (it pulls in its collision and
    mesh code, trimesh included) and only the ``"mjx"`` FK backend (the reference the tests
    hold the chain kernel to) needs it.  mujoco-mjx prints "Failed to import warp" when the
    optional GPU backend is absent; jaxseq never uses it, so that line is swallowed.
    """
    with contextlib.redirect_stdout(io.StringIO()):
        from mujoco import mjx
    return mjx


@dataclasses.dataclass(frozen=True, eq=False)
class Robot:
    """A loaded robot model, a static jit argument that hashes and compares by value.

    Two loads of the same model file with the same limits are equal, so every kernel that
    takes the robot as a static argument is traced once per process however many times a
    caller (each CLI command, each test) loads it.  The value is ``model_sha256`` (the
    model file's bytes) and the limit vectors; the other fields are derived from the file.
    The arrays are read-only: they are part of the hash.

    Angles in rad, speeds in rad/s, accelerations in rad/s^2, lengths in m.
    """

    path: pathlib.Path
    mj_model: mujoco.MjModel
    joint_names: tuple[str, ...]
    q_lower: np.ndarray  # (6,)
    q_upper: np.ndarray  # (6,)
    v_max: np.ndarray  # (6,)
    a_max: np.ndarray  # (6,)
    site_id: int
    chain: Chain
    model_sha256: str  # hex digest of the model file's bytes

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    @functools.cached_property
    def mjx_model(self):
        """The model on device (``mjx.put_model``), built on first use (see :func:`mjx_module`).

        First use is often inside a jit trace (the ``"mjx"`` FK backend): the model is built
        eagerly there, so the cached arrays are concrete and not that trace's tracers.
        """
        import jax

        with jax.ensure_compile_time_eval():
            return mjx_module().put_model(self.mj_model)

    @functools.cached_property
    def _key(self) -> tuple:
        return (self.model_sha256, self.site_id,
                *(np.asarray(x, np.float64).tobytes() for x in (self.q_lower, self.q_upper, self.v_max, self.a_max)))

    def __hash__(self) -> int:
        return hash(self._key)

    def __eq__(self, other) -> bool:
        return self is other or (isinstance(other, Robot) and self._key == other._key)

    def with_limits(self, v_max=None, a_max=None) -> "Robot":
        """A copy with speed and/or acceleration limits overridden (config values)."""
        v = self.v_max if v_max is None else _positive_vector(v_max, "v_max", self.dof)
        a = self.a_max if a_max is None else _positive_vector(a_max, "a_max", self.dof)
        return dataclasses.replace(self, v_max=v, a_max=a)


def _positive_vector(x, name: str, n: int) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.shape != (n,) or not np.all(np.isfinite(x)) or np.any(x <= 0):
        raise ModelError(f"{name}: expected {n} positive finite numbers, got {x.tolist()}")
    return _frozen(x)


def _frozen(x: np.ndarray) -> np.ndarray:
    x = np.array(x, dtype=np.float64)
    x.flags.writeable = False  # part of Robot's hash
    return x


def _snap(x: np.ndarray) -> np.ndarray:
    x = np.array(x, dtype=np.float64)
    for v in (0.0, 1.0, -1.0):
        x[np.abs(x - v) < _SNAP] = v
    return x


def _quat_to_mat(quat: np.ndarray) -> np.ndarray:
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat, dtype=np.float64))
    return R.reshape(3, 3)


def _numeric(m: mujoco.MjModel, name: str, n: int, path) -> np.ndarray:
    try:
        data = np.array(m.numeric(name).data, dtype=np.float64)
    except KeyError:
        raise ModelError(f"{path}: missing <custom><numeric name=\"{name}\"> ({n} values)") from None
    return _positive_vector(data, f"{path}: numeric {name}", n)


def _chain_from_model(model, site_id: int, path) -> Chain:
    """Walk from the flange site's body to the world; one hinge per moving body.

    ``model`` is an ``mjx.Model`` or the ``mujoco.MjModel`` it was put from: both have
    the same fields.  ``load_robot`` passes the MjModel, whose arrays are float64,
    because ``mjx.put_model`` stores float32 unless x64 is enabled.
    """
    body_parent = np.asarray(model.body_parentid)
    body_jntnum = np.asarray(model.body_jntnum)
    body_jntadr = np.asarray(model.body_jntadr)
    jnt_type = np.asarray(model.jnt_type)
    bodies = []
    b = int(np.asarray(model.site_bodyid)[site_id])
    while b != 0:
        bodies.append(b)
        b = int(body_parent[b])
    bodies.reverse()
    links = []
    R_acc, p_acc = np.eye(3), np.zeros(3)  # fixed bodies are folded into the next link
    for b in bodies:
        R_b = _quat_to_mat(np.asarray(model.body_quat)[b])
        p_b = np.asarray(model.body_pos, dtype=np.float64)[b]
        R_off, p_off = R_acc @ R_b, R_acc @ p_b + p_acc
        if body_jntnum[b] == 0:
            R_acc, p_acc = R_off, p_off
            continue
        if body_jntnum[b] != 1 or jnt_type[body_jntadr[b]] != mujoco.mjtJoint.mjJNT_HINGE:
            raise ModelError(f"{path}: body {b} must carry exactly one hinge joint")
        j = body_jntadr[b]
        links.append(
            ChainLink(
                _snap(R_off),
                _snap(p_off),
                _snap(np.asarray(model.jnt_axis, dtype=np.float64)[j]),
                _snap(np.asarray(model.jnt_pos, dtype=np.float64)[j]),
            )
        )
        R_acc, p_acc = np.eye(3), np.zeros(3)
    R_s = R_acc @ _quat_to_mat(np.asarray(model.site_quat)[site_id])
    p_s = R_acc @ np.asarray(model.site_pos, dtype=np.float64)[site_id] + p_acc
    return Chain(tuple(links), _snap(R_s), _snap(p_s))


def load_robot(path: str | pathlib.Path | None = None) -> Robot:
    """Load an MJCF arm (default: the shipped KR 30 L16) into MuJoCo and MJX."""
    if path is None:
        path = pathlib.Path(str(importlib.resources.files("jaxseq") / "assets" / DEFAULT_MODEL))
    path = pathlib.Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: robot model file not found")
    try:
        m = mujoco.MjModel.from_xml_path(str(path))
    except Exception as e:  # MuJoCo raises ValueError with a multi-line message
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ModelError(f"{path}: cannot load MJCF: {first}") from None
    try:
        site_id = m.site(FLANGE_SITE).id
    except KeyError:
        raise ModelError(f"{path}: no site named '{FLANGE_SITE}'") from None
    if m.njnt != 6 or m.nq != 6:
        raise ModelError(f"{path}: expected 6 joints, found {m.njnt}")
    if not np.all(m.jnt_limited):
        raise ModelError(f"{path}: every joint needs a range")
    chain = _chain_from_model(m, site_id, path)
    if len(chain.links) != 6:
        raise ModelError(f"{path}: the flange site must sit at the end of a 6-hinge chain")
    rng = np.asarray(m.jnt_range, dtype=np.float64)
    return Robot(
        path=path,
        mj_model=m,
        joint_names=tuple(m.joint(i).name for i in range(m.njnt)),
        q_lower=_frozen(rng[:, 0]),
        q_upper=_frozen(rng[:, 1]),
        v_max=_numeric(m, "jaxseq_vmax", 6, path),
        a_max=_numeric(m, "jaxseq_amax", 6, path),
        site_id=site_id,
        chain=chain,
        model_sha256=hashlib.sha256(path.read_bytes()).hexdigest(),
    )
