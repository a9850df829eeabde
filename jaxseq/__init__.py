"""jaxseq: shorter supporting moves for robotic task sequences with freedom of execution.

Alatartsev & Ortmeier (IROS 2014) in JAX: a rubber-band sweep over the tasks with nested
pattern searches over the entry point (Stage 1), the tool orientation (Stage 2) and an
exhaustive choice of IK branch (Stage 3).  See DESIGN.md and the README.
"""

import os as _os

# MuJoCo picks its OpenGL backend from MUJOCO_GL once, when it is first imported: headless
# EGL unless the user chose, so `jaxseq render` works without a display.  This is the one
# import-time side effect, and it must stay one: a library user's first `import mujoco`
# (through any jaxseq module) fixes the backend, so setting it later, in the renderer, is too
# late.  A missing EGL library only disables rendering (MuJoCo catches the ImportError).
_os.environ.setdefault("MUJOCO_GL", "egl")

# The public API is imported on first use (PEP 562): `import jaxseq` loads no jax, MuJoCo
# or matplotlib, so the `jaxseq` command can configure XLA before jax starts and its
# subcommands load only what they use.
_EXPORTS = {  # public name -> the private module that defines it
    **dict.fromkeys(("run_batch",), "._batch"),
    **dict.fromkeys(("CollisionSettings", "Config", "ConfigError", "load_config"), "._config"),
    **dict.fromkeys(("EntryPoints", "ProblemArrays"), "._entry_points"),
    **dict.fromkeys(("get_goal",), "._goal"),
    **dict.fromkeys(("IKConfig", "IKSolutions", "add_2pi_variants", "ik_refine", "ik_solve"), "._ik"),
    **dict.fromkeys(("fk", "fk_jacobian"), "._kinematics"),
    **dict.fromkeys(("Objective",), "._objective"),
    **dict.fromkeys(("OptimizerSettings", "Result", "optimize"), "._optimize"),
    **dict.fromkeys(("OrientationSettings",), "._orientation"),
    **dict.fromkeys(("Contour", "ContourError", "part_instance", "pose_matrix", "read_contours"), "._part"),
    **dict.fromkeys(("PolishSettings", "polish"), "._polish"),
    **dict.fromkeys(("PositionSettings",), "._position"),
    **dict.fromkeys(("Problem", "ProblemError", "load_problem"), "._problem"),
    **dict.fromkeys(("ResultError", "write_run"), "._report"),
    **dict.fromkeys(("ModelError", "Robot", "load_robot"), "._robot"),
    **dict.fromkeys(("RubberBand", "Status"), "._rubber_band"),
}


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'jaxseq' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))


__all__ = [
    "CollisionSettings", "Config", "ConfigError", "Contour", "ContourError", "EntryPoints", "IKConfig", "IKSolutions",
    "ModelError", "Objective",
    "OptimizerSettings", "OrientationSettings", "PolishSettings", "PositionSettings", "Problem", "ProblemArrays",
    "ProblemError", "Result", "ResultError", "Robot", "RubberBand", "Status", "add_2pi_variants",
    "fk", "fk_jacobian", "get_goal", "ik_refine", "ik_solve", "load_config", "load_problem",
    "load_robot", "optimize", "part_instance", "polish", "pose_matrix", "read_contours", "run_batch", "write_run",
]
__version__ = "0.1.0"
