"""Tabular learners over integer states and actions: no I/O, no devices.

See ``learners.base`` for the protocol every learner follows and ``learners.registry`` for
building one by name::

    from learners import make_learner
    learner = make_learner("stmq", n_states=3000, n_actions=6, seed=1, memory=15)
"""

from .base import Learner
from .defaults import (
    DEFAULT_ALPHA,
    DEFAULT_EPSILON,
    DEFAULT_GAMMA,
    DEFAULT_MEMORY,
    DEFAULT_PLANNING_STEPS,
    DEFAULT_VALUE_FLOOR,
)
from .errors import LearnerConfigError, LearnerError, LearnerPluginError, LearnerStateError
from .goal_directed import distance_initial_values
from .local_model import STMQLocal
from .registry import (LEARNERS, available_learners, learner_class, learner_distribution,
                       learner_names, load_learner, make_learner)

__all__ = [
    "Learner",
    "LEARNERS",
    "learner_names",
    "learner_class",
    "available_learners",
    "learner_distribution",
    "make_learner",
    "load_learner",
    "distance_initial_values",
    "STMQLocal",
    "LearnerError",
    "LearnerConfigError",
    "LearnerPluginError",
    "LearnerStateError",
    "DEFAULT_ALPHA",
    "DEFAULT_EPSILON",
    "DEFAULT_GAMMA",
    "DEFAULT_MEMORY",
    "DEFAULT_PLANNING_STEPS",
    "DEFAULT_VALUE_FLOOR",
]
