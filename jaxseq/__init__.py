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
    # load: an experiment file (the application's TOML layer), an instance, the robot
    **dict.fromkeys(("Config", "ConfigError", "load_config", "optimizer_settings"), ".app._config"),
    **dict.fromkeys(("Problem", "ProblemError", "load_problem"), "._problem"),
    **dict.fromkeys(("random_instance", "low_near_instance", "benchmark_instance", "fidelity_instance",
                     "write_instance"), "._random_instances"),  # seeded instances to test on
    **dict.fromkeys(("ModelError", "Robot", "load_robot"), "._robot"),
    **dict.fromkeys(("Contour", "ContourError", "part_instance", "pose_matrix", "read_contours"), ".app._part"),
    # configure: the settings types (the one way: OptimizerSettings; the stage objects derive from it)
    **dict.fromkeys(("CollisionSettings", "OptimizerSettings", "StopRule"), "._settings"),
    **dict.fromkeys(("IKConfig", "IKSolutions", "add_2pi_variants", "ik_refine", "ik_solve"), "._ik"),
    **dict.fromkeys(("Objective", "exact_metrics"), "._objective"),
    **dict.fromkeys(("OrientationSettings",), "._orientation"),
    **dict.fromkeys(("PositionSettings",), "._position"),
    **dict.fromkeys(("PolishSettings", "polish"), "._polish"),
    **dict.fromkeys(("GridSettings", "global_initial_solution"), "._global"),
    # optimise: the pipeline and its parts
    **dict.fromkeys(("optimize",), "._optimize"),
    **dict.fromkeys(("Phases",), "._phases"),
    **dict.fromkeys(("Result",), "._result"),
    **dict.fromkeys(("start",), "._pipeline"),
    **dict.fromkeys(("InitialSolution", "StartDeviation", "initial_solution"), "._initial"),
    **dict.fromkeys(("collision_arrays", "problem_arrays"), "._arrays"),
    **dict.fromkeys(("EntryPoints", "ProblemArrays"), "._entry_points"),
    **dict.fromkeys(("RubberBand", "Status"), "._rubber_band"),
    **dict.fromkeys(("compile_batch", "run_batch"), "._batch"),
    **dict.fromkeys(("get_goal",), "._goal"),
    **dict.fromkeys(("fk", "fk_jacobian"), "._kinematics"),
    # sweep, report, export
    **dict.fromkeys(("SweepConfig", "load_sweep", "run_sweep"), ".app._sweep"),
    **dict.fromkeys(("ResultError", "write_run"), ".app._report"),
    **dict.fromkeys(("OutputError",), ".app._outdir"),
    **dict.fromkeys(("ExportError", "load_tour"), ".app._export"),
    **dict.fromkeys(("RenderError",), ".app._render"),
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


__all__ = sorted(_EXPORTS)
__version__ = "0.1.0"
