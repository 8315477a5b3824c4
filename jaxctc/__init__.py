"""jaxctc: computed torque control of multibody systems in redundant coordinates, in JAX."""

from ._config import enable_x64 as _enable_x64

X64 = _enable_x64()

from .status import SolverError, Status  # noqa: E402
from .model import Dims, Model, ServoConstraint  # noqa: E402
from .kinematics import Levels, baumgarte_rhs, constraint_levels, levels, servo_levels  # noqa: E402
from .dynamics import forward_dynamics  # noqa: E402
from .simulate import ProjectedState, Trajectory, consistent_initial_conditions, simulate  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "Dims",
    "Levels",
    "Model",
    "ProjectedState",
    "ServoConstraint",
    "SolverError",
    "Status",
    "Trajectory",
    "baumgarte_rhs",
    "consistent_initial_conditions",
    "constraint_levels",
    "forward_dynamics",
    "levels",
    "servo_levels",
    "simulate",
]
