"""`microbench learn`: build the bench, task, learner and sinks from a configuration, run."""

from __future__ import annotations

import asyncio
import uuid
from dataclasses import dataclass

import tomllib

from drivers.backends import open_bench
from learners import LEARNERS, distance_initial_values, make_learner

from .checkpoint import Checkpoint
from .config import Config, config_from_dict, config_to_toml
from .session import Session, SessionResult
from .sinks import ProgressSink, RecorderSink
from .task import PushTask

# Generic configuration keys -> the learner parameter they set, where the learner has it.
_PARAM_KEYS = ("gamma", "epsilon", "alpha", "memory", "planning_steps", "q0")


def learner_params(config: Config, task: PushTask) -> dict:
    """The parameters of `config.learner` that its learner accepts; an unset key (None, or
    memory 0) leaves the learner's own default, so `stmq-mbie` keeps its optimistic q0 = 1
    and epsilon = 0, and Dyna-Q its 20 planning updates.

    `stmq-goal` gets its initial values from each state's distance to the goal pixel, in units
    of half the long push's length in pixels (the typical progress a push makes); `stmq-local`
    gets the goal state and every state's pixel (it lends displacements between nearby pixels)."""
    cls = LEARNERS[config.learner.name] if config.learner.name in LEARNERS else None
    if cls is None:
        return {}
    accepted = set(cls.param_specs())
    params = {}
    for key in _PARAM_KEYS:
        value = getattr(config.learner, key)
        if key not in accepted or value is None or (key == "memory" and value == 0):
            continue
        if key == "q0" and config.learner.name == "stmq-goal":
            continue
        params[key] = value
    if config.learner.name == "stmq-goal":
        step_px = 0.5 * config.push.long_push_mm * config.geometry.px_per_mm
        params["q0"] = distance_initial_values(task.distances_to_goal_px(), task.n_actions,
                                               config.learner.gamma, step_px)
    if config.learner.name == "stmq-local":
        params["goal_state"] = task.goal_state
        params["state_pixels"] = task.state_pixels
    return params


def build_learner(config: Config, task: PushTask):
    return make_learner(config.learner.name, n_states=task.n_states, n_actions=task.n_actions,
                        seed=config.seed, **learner_params(config, task))


@dataclass
class LearnOutcome:
    result: SessionResult
    config: Config
    n_states: int
    recording: str | None
    checkpoint: str | None
    session_id: str

    def to_json(self) -> dict:
        r = self.result
        return {"steps_per_episode": r.steps_per_episode, "reached_goal": r.reached_goal,
                "n_states": self.n_states, "learner": self.config.learner.name,
                "seed": self.config.seed, "backend": self.config.backend,
                "q_sha256": r.q_sha256, "recording": self.recording,
                "checkpoint": self.checkpoint, "interrupted": r.interrupted,
                "steps": r.global_step, "wall_s": round(r.wall_s, 3),
                "steps_per_s": round(r.global_step / r.wall_s, 1) if r.wall_s > 0 else None,
                "session_id": self.session_id}


def learn(config: Config, *, record: str | None = None, checkpoint: str | None = None,
          resume: str | None = None, progress: bool = True, extra_sinks=(),
          session_hook=None) -> LearnOutcome:
    """Run a session (or resume one from `resume`, a checkpoint file) and return its outcome.

    `session_hook`, if given, is called with the `Session` before it runs (experiments use it
    to give a sink access to the learner and to `request_stop`)."""
    restored = None
    session_id = uuid.uuid4().hex
    if resume is not None:
        restored = Checkpoint.load(resume)
        config = config_from_dict(tomllib.loads(restored.meta["config_toml"]), f"{resume} (configuration)")
        session_id = restored.meta["session_id"]
        checkpoint = checkpoint or resume
    bench = open_bench(config.backend, config.bench, seed=config.seed)
    sinks = []
    try:
        task = PushTask(bench.geometry, config.task)
        learner = build_learner(config, task)
        session = Session(bench, task, learner, config, session_id=session_id,
                          checkpoint_path=checkpoint)
        sink_states = session.restore(restored) if restored is not None else {}
        recorder_state = sink_states.get("recorder")
        if recorder_state is not None or record:
            sinks.append(RecorderSink(record or recorder_state["first_path"], session_id=session_id,
                                      config_toml=config_to_toml(config), seed=config.seed,
                                      learner=config.learner.name, resume_state=recorder_state))
        sinks.append(ProgressSink(enabled=progress))
        sinks.extend(extra_sinks)
        session.sinks = sinks
        if session_hook is not None:
            session_hook(session)
        result = asyncio.run(session.run())
        recording = str(sinks[0].path) if sinks and isinstance(sinks[0], RecorderSink) else None
        return LearnOutcome(result=result, config=config, n_states=task.n_states,
                            recording=recording, checkpoint=session.checkpoint_path,
                            session_id=session_id)
    finally:
        for sink in sinks:
            sink.close()
        bench.close()
