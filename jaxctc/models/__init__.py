"""Example models in natural coordinates, each returning a ready-to-run `Example`.

    >>> import jaxctc.models
    >>> jaxctc.models.available()
    ('cartpole', 'crane', 'fivebar', 'planar_arm', 'trolley_crane')
    >>> ex = jaxctc.models.get("crane", m_payload=5.0)

Each model lives in a module of the same name (``jaxctc.models.crane``) holding a function of
the same name (``jaxctc.models.crane.crane(**overrides)``) whose docstring is the model's figure:
coordinates, constraints, inputs, parameter values and where they come from.  Each builds its
`Example` with `example` (model, default task, initial state, horizon and metadata, checked),
which is also how to make a model of your own usable like these (see its docstring).

Shipped gain-tuning problems on these models (`jaxctc.tune`): `baumgarte_problem`,
`servo_problem`, `crane_servo_problem`, each a `TuningProblem` (``problem.run(steps=...)``).
"""

from __future__ import annotations

from ._base import Example, circle_intersection, example, rest_to_rest, smoothstep9
from . import cartpole, crane, fivebar, planar_arm, trolley_crane
from ._registry import available, get
from ._tuning import TuningProblem, baumgarte_problem, crane_servo_problem, servo_problem

__all__ = ["Example", "example", "available", "get", "rest_to_rest", "smoothstep9", "circle_intersection",
           "TuningProblem", "baumgarte_problem", "servo_problem", "crane_servo_problem"]
