"""jaxseq: shorter supporting moves for robotic task sequences with freedom of execution.

Alatartsev & Ortmeier (IROS 2014) in JAX: a rubber-band sweep over the tasks with nested
pattern searches over the entry point (Stage 1), the tool orientation (Stage 2) and an
exhaustive choice of IK branch (Stage 3).  See DESIGN.md and the README.
"""

import os as _os

# Compiling the IK kernels makes XLA log a harmless "algebraic simplifier is likely stuck"
# ERROR line each time; unless the user set a level, keep XLA's C++ log to fatal messages
# (XLA failures that matter still raise Python exceptions).  Effective when jaxseq is
# imported before jax, as in the `jaxseq` command.
_os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
# MuJoCo picks its OpenGL backend from MUJOCO_GL once, when it is first imported (here,
# through _robot): headless EGL unless the user chose, so `jaxseq render` works without a
# display.  A missing EGL library only disables rendering (MuJoCo catches the ImportError).
_os.environ.setdefault("MUJOCO_GL", "egl")

from ._batch import run_batch
from ._config import CollisionSettings, Config, ConfigError, load_config
from ._entry_points import EntryPoints, ProblemArrays
from ._goal import get_goal
from ._ik import IKConfig, IKSolutions, add_2pi_variants, ik_refine, ik_solve
from ._kinematics import fk, fk_jacobian
from ._objective import Objective
from ._optimize import OptimizerSettings, Result, optimize
from ._orientation import OrientationSettings
from ._part import Contour, ContourError, part_instance, pose_matrix, read_contours
from ._polish import PolishSettings, polish
from ._position import PositionSettings
from ._problem import Problem, ProblemError, load_problem
from ._report import ResultError, write_run
from ._robot import ModelError, Robot, load_robot
from ._rubber_band import RubberBand, Status

__all__ = [
    "CollisionSettings", "Config", "ConfigError", "Contour", "ContourError", "EntryPoints", "IKConfig", "IKSolutions",
    "ModelError", "Objective",
    "OptimizerSettings", "OrientationSettings", "PolishSettings", "PositionSettings", "Problem", "ProblemArrays",
    "ProblemError", "Result", "ResultError", "Robot", "RubberBand", "Status", "add_2pi_variants",
    "fk", "fk_jacobian", "get_goal", "ik_refine", "ik_solve", "load_config", "load_problem",
    "load_robot", "optimize", "part_instance", "polish", "pose_matrix", "read_contours", "run_batch", "write_run",
]
__version__ = "0.1.0"
