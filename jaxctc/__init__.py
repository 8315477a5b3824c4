"""jaxctc: computed torque control of multibody systems in redundant coordinates, in JAX."""

from ._config import enable_x64 as _enable_x64

__version__ = "0.1.0"

X64 = _enable_x64()

from ._status import SolverError, Status  # noqa: E402
from ._model import Dims, Model, ServoConstraint  # noqa: E402
from ._kinematics import Levels, baumgarte_rhs, constraint_levels, levels, servo_levels  # noqa: E402
from ._dynamics import forward_dynamics  # noqa: E402
from ._simulate import (  # noqa: E402
    Plant,
    ProjectedState,
    Rollout,
    Trajectory,
    closed_loop,
    consistent_initial_conditions,
    simulate,
)
from ._newton import NewtonSolution, newton  # noqa: E402
from ._ctc import (  # noqa: E402
    Coupling,
    DiscretizationCTC,
    LagrangeCTC,
    coupling,
    ctc_accelerations,
    inverse_dynamics,
)
from ._tasks import TaskSet  # noqa: E402
from ._evaluate import BatchResult, evaluate, load  # noqa: E402
from ._tune import (  # noqa: E402
    TuneResult,
    constraint_drift_loss,
    effort_loss,
    input_rate_loss,
    tracking_loss,
    tune,
    weighted,
)
from . import models, natural, plot  # noqa: E402
from .models import Example  # noqa: E402
from .natural import Mechanism  # noqa: E402

__all__ = [
    "BatchResult",
    "Coupling",
    "Dims",
    "DiscretizationCTC",
    "Example",
    "LagrangeCTC",
    "Levels",
    "Mechanism",
    "Model",
    "NewtonSolution",
    "Plant",
    "ProjectedState",
    "Rollout",
    "ServoConstraint",
    "SolverError",
    "Status",
    "TaskSet",
    "Trajectory",
    "TuneResult",
    "baumgarte_rhs",
    "closed_loop",
    "consistent_initial_conditions",
    "constraint_drift_loss",
    "constraint_levels",
    "coupling",
    "ctc_accelerations",
    "effort_loss",
    "evaluate",
    "forward_dynamics",
    "input_rate_loss",
    "inverse_dynamics",
    "levels",
    "load",
    "models",
    "natural",
    "newton",
    "plot",
    "servo_levels",
    "simulate",
    "tracking_loss",
    "tune",
    "weighted",
]
