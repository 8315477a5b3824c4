"""jaxctc: computed torque control of multibody systems in redundant coordinates, in JAX.

The theory the code implements, with the source text's equation numbers, is in docs/theory.md
("Computed torque control of systems with redundant coordinates", section 3.1).  Implementation
modules are private (``jaxctc._simulate`` ...); the public API is what this file re-exports, plus
the submodules `jaxctc.models`, `jaxctc.natural` and `jaxctc.plot`.
"""

from ._config import COMPILER_OPTIONS as COMPILER_OPTIONS, Float64Error as Float64Error
from ._version import __version__ as __version__

# status codes and errors
from ._status import SolverError as SolverError, Status as Status  # noqa: E402
from ._stepping import Divergence as Divergence  # noqa: E402
from ._options import LoopOptions as LoopOptions  # noqa: E402

# the model layer (3.1)-(3.3) and its kinematics (3.25)-(3.31)
from ._model import Dims as Dims, Model as Model, ServoConstraint as ServoConstraint  # noqa: E402
from ._kinematics import (
    Levels as Levels,
    baumgarte_rhs as baumgarte_rhs,
    constraint_levels as constraint_levels,
    levels as levels,
    servo_levels as servo_levels,
)

# forward dynamics (3.28)-(3.41) and simulation
from ._dynamics import (
    ClosedFormMultipliers as ClosedFormMultipliers,
    Formulation as Formulation,
    HyperMatrix as HyperMatrix,
    Projection as Projection,
    WeightedProjection as WeightedProjection,
    forward_dynamics as forward_dynamics,
)
from ._simulate import (
    Plant as Plant,
    ProjectedState as ProjectedState,
    Trajectory as Trajectory,
    closed_loop as closed_loop,
    consistent_initial_conditions as consistent_initial_conditions,
    simulate as simulate,
)
from ._numerics.newton import NewtonSolution as NewtonSolution, newton as newton  # noqa: E402

# inverse dynamics: one entry point, one method object per method (docs/theory.md, section 4)
from ._method.base import InverseDynamicsMethod as InverseDynamicsMethod  # noqa: E402
from ._method.inverse import inverse_dynamics as inverse_dynamics  # noqa: E402
from ._method.multipliers import (
    Coupling as Coupling,
    LagrangeCTC as LagrangeCTC,
    Multipliers as Multipliers,
    coupling as coupling,
    ctc_accelerations as ctc_accelerations,
)
from ._method.discretization import Discretization as Discretization  # noqa: E402
from ._method.discretization_ctc import DiscretizationCTC as DiscretizationCTC  # noqa: E402
from ._method.fully_actuated import FullyActuated as FullyActuated  # noqa: E402
from ._method.derivative_array import DerivativeArray as DerivativeArray  # noqa: E402
from ._method.derivative_array import DerivativeArrayCTC as DerivativeArrayCTC, relative_degree as relative_degree
from ._method.stable_inversion import PreviewWarning as PreviewWarning, stable_inversion as stable_inversion  # noqa: E402
from ._structure import TaskStructure as TaskStructure, task_structure as task_structure  # noqa: E402
from ._structure import NonMinimumPhaseWarning as NonMinimumPhaseWarning  # noqa: E402
from ._auto import auto_controller as auto_controller  # noqa: E402
from ._stability import (
    SampledStability as SampledStability,
    StabilityChart as StabilityChart,
    sampled_stability as sampled_stability,
    stability_chart as stability_chart,
)

# controllers
from ._controller import ControlOutput as ControlOutput, Controller as Controller  # noqa: E402
from ._feedforward import FeedforwardCTC as FeedforwardCTC  # noqa: E402
from ._bounds import InputBounds as InputBounds  # noqa: E402

# batches and tuning
from ._batch.tasks import TaskSet as TaskSet  # noqa: E402
from ._batch.evaluate import BatchResult as BatchResult, evaluate as evaluate, load as load  # noqa: E402
from ._batch.evaluate import DEFAULT_SETTLE_TOL as DEFAULT_SETTLE_TOL  # noqa: E402
from ._batch.feasibility import FeasibilityResult as FeasibilityResult, feasibility as feasibility  # noqa: E402
from ._batch.results import ResultFileError as ResultFileError  # noqa: E402
from ._batch.losses import (
    constraint_drift_loss as constraint_drift_loss,
    effort_loss as effort_loss,
    input_rate_loss as input_rate_loss,
    tracking_loss as tracking_loss,
    weighted as weighted,
)
from ._batch.tune import TuneResult as TuneResult, tune as tune, tuning_objective as tuning_objective  # noqa: E402

# public submodules
from . import models, natural, plot  # noqa: E402
from .models import Example as Example  # noqa: E402
from .natural import Mechanism as Mechanism  # noqa: E402

__all__ = [
    "BatchResult",
    "COMPILER_OPTIONS",
    "ClosedFormMultipliers",
    "ControlOutput",
    "Controller",
    "Coupling",
    "DerivativeArray",
    "DerivativeArrayCTC",
    "Dims",
    "Discretization",
    "DiscretizationCTC",
    "Example",
    "FeasibilityResult",
    "Float64Error",
    "Formulation",
    "FeedforwardCTC",
    "FullyActuated",
    "HyperMatrix",
    "InputBounds",
    "InverseDynamicsMethod",
    "LagrangeCTC",
    "Levels",
    "LoopOptions",
    "Mechanism",
    "Model",
    "Multipliers",
    "NewtonSolution",
    "NonMinimumPhaseWarning",
    "Plant",
    "ProjectedState",
    "Projection",
    "ResultFileError",
    "SampledStability",
    "ServoConstraint",
    "SolverError",
    "StabilityChart",
    "Status",
    "DEFAULT_SETTLE_TOL",
    "Divergence",
    "TaskSet",
    "TaskStructure",
    "Trajectory",
    "TuneResult",
    "WeightedProjection",
    "auto_controller",
    "baumgarte_rhs",
    "closed_loop",
    "consistent_initial_conditions",
    "constraint_drift_loss",
    "constraint_levels",
    "coupling",
    "ctc_accelerations",
    "effort_loss",
    "evaluate",
    "feasibility",
    "forward_dynamics",
    "input_rate_loss",
    "inverse_dynamics",
    "levels",
    "load",
    "models",
    "natural",
    "newton",
    "plot",
    "relative_degree",
    "sampled_stability",
    "servo_levels",
    "simulate",
    "stability_chart",
    "stable_inversion",
    "PreviewWarning",
    "task_structure",
    "tracking_loss",
    "tune",
    "tuning_objective",
    "weighted",
]
