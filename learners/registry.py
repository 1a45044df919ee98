"""Learners by name: the one place that maps configuration names to classes."""

from __future__ import annotations

import os
from typing import Any

from .base import Learner, _entry, _int_entry, _param_value, _str_entry, read_state_dict
from .defaults import MAX_SEED
from .dynaq import DynaQ
from .errors import LearnerConfigError, LearnerStateError
from .goal_directed import STMQGoal
from .local_model import STMQLocal
from .mbie import STMQMBIE
from .prioritized import PrioritizedSweeping
from .qlearning import QLearning
from .stmq import STMQ
from .stmq_reference import STMQReference

__all__ = ["LEARNERS", "learner_names", "make_learner", "load_learner"]

LEARNERS: dict[str, type[Learner]] = {
    cls.name: cls
    for cls in (
        QLearning,
        DynaQ,
        STMQ,
        STMQReference,
        PrioritizedSweeping,
        STMQMBIE,
        STMQGoal,
        STMQLocal,
    )
}


def learner_names() -> list[str]:
    """The registered learner names, in registration order."""
    return list(LEARNERS)


def make_learner(name: str, *, n_states: int, n_actions: int, seed: int, **params: Any) -> Learner:
    """Build the learner registered as ``name``.

    Raises ``LearnerConfigError`` (a ``ValueError``) for an unknown name, an unknown parameter
    or an invalid value; the message names the learner, the parameter, the value and what is
    allowed.
    """
    try:
        cls = LEARNERS[name]
    except (KeyError, TypeError):
        allowed = ", ".join(LEARNERS)
        raise LearnerConfigError(
            f"unknown learner {name!r}; allowed learners: {allowed}",
            learner=str(name),
            parameter="name",
            value=name,
            allowed=allowed,
        ) from None
    return cls(n_states=n_states, n_actions=n_actions, seed=seed, **params)


def load_learner(path: str | os.PathLike[str]) -> Learner:
    """Rebuild a learner from a checkpoint written by ``Learner.save`` (no pickle)."""
    d = read_state_dict(path)
    where = f"checkpoint {str(path)!r}"
    try:
        name = _entry(d, "learner", _str_entry, "a learner's name")
        n_states = _entry(d, "n_states", _int_entry(1, 2**63 - 1), "a number of states")
        n_actions = _entry(d, "n_actions", _int_entry(1, 2**63 - 1), "a number of actions")
        seed = _entry(d, "seed", _int_entry(0, MAX_SEED), "a seed")
    except LearnerStateError as exc:
        raise LearnerStateError(f"{where}: {exc}") from None
    if name not in LEARNERS:
        raise LearnerStateError(f"{where} is of unknown learner {name!r}")
    params = {k[len("param."):]: v for k, v in d.items() if k.startswith("param.")}
    try:
        params = {k: _param_value(v) for k, v in params.items()}
        learner = LEARNERS[name](n_states=n_states, n_actions=n_actions, seed=seed, **params)
    except (LearnerConfigError, ValueError) as exc:
        raise LearnerStateError(f"{where}: its parameters are invalid: {exc}") from exc
    try:
        learner.load_state_dict(d)
    except LearnerStateError as exc:
        raise LearnerStateError(f"{where}: {exc}") from exc
    return learner
