"""Run a small sim session and SIGKILL this process after global step KILL_AT (a crash at a
known moment): python kill_at_step.py RECORD CHECKPOINT KILL_AT [--resume]. Not a test; used
by test_session_recovery.py. Prints the outcome's JSON if the session ends."""

import json
import os
import signal
import sys

from microbench.config import Config
from microbench.events import StatelessSink, StepDone
from microbench.learn import learn


def small_config() -> Config:
    """Three episodes cut at 400 steps (seed 8 does not reach the goal within them):
    checkpoints at 400 and 800 (the episode ends)."""
    return Config().replace(session_episodes=3, seed=8, learner_q0=0.5,
                            session_max_steps_per_episode=400)


class Killer(StatelessSink):
    name = "killer"

    def __init__(self, at: int) -> None:
        self.at = at

    def handle(self, event) -> None:
        if isinstance(event, StepDone) and event.record.global_step == self.at:
            os.kill(os.getpid(), signal.SIGKILL)


if __name__ == "__main__":
    record, checkpoint, kill_at = sys.argv[1], sys.argv[2], int(sys.argv[3])
    resume = "--resume" in sys.argv[4:]
    out = learn(small_config(), record=None if resume else record, checkpoint=checkpoint,
                resume=checkpoint if resume else None, progress=False,
                extra_sinks=[Killer(kill_at)] if kill_at >= 0 else [])
    print(json.dumps(out.to_json()))
