"""Strict replay: a bench that answers a push only if it is the recorded one.

`StrictReplayBench(recording)` satisfies what the session loop (`microbench.session.Session`)
asks of a bench, so the loop, the task, the learner and the sinks run unchanged on a recorded
session; only the devices are replaced by the recording:

- `reset_part(x_mm, y_mm)` returns the next recorded reset frame (a recording of a bench
  that places the part, sim or hil); `can_place_part` says whether the recording's episodes
  start that way, else the session resets by pushes, which are checked like any push;
- `push(action)` returns the recorded push report and the frame after it, if `action` is
  the recorded one; any other action raises `ReplayDivergence` naming the episode, the step
  and both actions. A reset where the recording pushed, or a push where it reset, or a push
  past the end of the recording, are divergences too;
- every frame handed out is located again by the bench's `PartLocator` (the vision under
  test), never taken from the recorded centroid: a frame the locator can no longer read
  raises `ReplayDivergence`; `frames_located` counts them, and `max_location_error_px` is
  the largest distance between a re-located centroid and the recorded one. The session then
  computes the states; whoever runs the session compares them with the recorded ones
  (microbench/replay_cmd.py);
- time is the recording's: `clock_ns()` is the log time of the last item handed out, and
  `virtual_time` is True (nothing blocks).

- a lost push (`LostPush`: the part not found after it, or aborted by a stop request) is
  checked like any push, then `push` raises `PartNotFound` (with the recorded report), as the
  bench did: the loop spends the learner's choice on it and observes again, and `observe()`
  hands out the frame the part was found in again;
- where the recording observed the part again within an episode (`Reobserved`: the session
  was resumed on a physical bench), `observation_stale` is True and `observe()` hands out that
  frame, so that the loop takes the state the resumed session took.

A recording with gaps (damaged records `microbench recover --skip-damaged` skipped) is
refused with `RecordingError` naming the file and the first gap: the recorded learner cannot be
re-run across a missing step (counterfactual and open-loop replay read across it).

The recording is streamed (one frame decoded at a time), so a day-long session replays in
constant memory. Recordings of schema version 1 hold no lost push (the loop of that version
recorded nothing of them): such a recording diverges at the step after one.
"""

from __future__ import annotations

import math

import numpy as np

from drivers.errors import NotFoundKind, PartNotFound
from drivers.locator import PartLocator
from drivers.types import Action, Frame, Location, Observation, PushReport

from .errors import ReplayDivergence
from .reader import Recording, gaps_error
from .script import EpisodeEnd, LostPush, Reobserved, ResetFrame, ResetPush, Step, iter_script
from .settings import bench_settings_from_toml, recording_geometry


def refuse_gaps(recording: Recording) -> None:
    """RecordingError if `recording` has gaps (`recover --skip-damaged` skipped damaged
    records in it): strict replay re-runs the recorded learner through every recorded step in
    turn, and cannot cross a missing one. The error names the file and the first gap."""
    if recording.gaps:
        raise gaps_error(recording.gaps, "strict replay re-runs the recorded learner through "
                         "the recorded steps one after the other and cannot cross a missing "
                         "one: `microbench replay --mode counterfactual` or `--mode open-loop` "
                         "(with `--learner` for another learner) read it across the gaps")


class StrictReplayBench:
    """The bench of a recorded session, answering only the recorded pushes (module doc).
    A recording with gaps is refused (`refuse_gaps`)."""

    virtual_time = True

    def __init__(self, recording: Recording, *, locator_config=None, name: str | None = None) -> None:
        refuse_gaps(recording)
        self.recording = recording
        self.path = str(recording.paths[0])
        self.settings = bench_settings_from_toml(recording.config_toml, self.path)
        self.geometry = recording_geometry(recording)
        self.push_config = self.settings.push
        self.locator = PartLocator(self.geometry, locator_config or self.settings.locator)
        self.name = name or f"strict replay of {self.path}"
        self.last_observation: Observation | None = None
        self.steps_replayed = 0
        self.frames_located = 0
        self.max_location_error_px = 0.0
        self._time_ns = 0
        self._episode = 0  # the episode of the next item
        self._consumed = 0
        self._items = None
        self._peeked = None
        self._handout: Observation | None = None  # the frame after a lost push, for observe()
        self._open()
        first = self._peek()
        self._can_place = isinstance(first, ResetFrame)

    # --- the recorded script ----------------------------------------------------------
    def _open(self) -> None:
        self._items = iter_script(self.recording)
        self._peeked = None
        self._consumed = 0

    def _peek(self):
        """The next item that concerns the bench (episode ends are skipped), or None."""
        while self._peeked is None:
            item = next(self._items, None)
            if item is None:
                return None
            self._consumed += 1
            if isinstance(item, EpisodeEnd):
                self._time_ns = max(self._time_ns, int(item.record.time_ns))
                self._episode = int(item.record.index) + 1
                continue
            if isinstance(item, (Step, ResetPush)):
                self._episode = int(item.push.episode)
            self._peeked = item
        return self._peeked

    def _take(self):
        item = self._peek()
        self._peeked = None
        return item

    def _locate(self, frame: Frame, recorded: tuple[float, float] | None, episode: int,
                step: int) -> Observation:
        try:
            location = self.locator.locate(frame)
        except PartNotFound as exc:
            raise ReplayDivergence(
                episode=episode, step=step, global_step=None, recorded_action=None,
                chosen_action=None, path=self.path,
                detail=f"the locator no longer finds the part in recorded frame {frame.sequence} "
                       f"({exc.reason}); the recording located it"
                       + (f" at ({recorded[0]:.2f}, {recorded[1]:.2f}) px" if recorded else "")
                       + ": the vision changed") from None
        self.frames_located += 1
        if recorded is not None:
            error = math.hypot(location.x_px - recorded[0], location.y_px - recorded[1])
            self.max_location_error_px = max(self.max_location_error_px, error)
        self._time_ns = max(self._time_ns, int(frame.time_ns))
        self.last_observation = Observation(frame=frame, location=location)
        return self.last_observation

    # --- the bench contract -----------------------------------------------------------
    def clock_ns(self) -> int:
        return self._time_ns

    @property
    def can_place_part(self) -> bool:
        return self._can_place

    @property
    def observation_stale(self) -> bool:
        """True where the recording observed the part again before the next push."""
        return self._handout is None and isinstance(self._peek(), Reobserved)

    def observe(self) -> Observation:
        """After a lost push, the frame the part was found in again; where the recording
        observed the part again (`Reobserved`), that frame; else the last observation handed
        out; before any, one synthesized from the recorded centroid of the first step (a
        bench that cannot place the part records no frame before its first push)."""
        if self._handout is not None:
            observation, self._handout = self._handout, None
            return observation
        item = self._peek()
        if isinstance(item, Reobserved):
            self._take()
            return self._locate(item.frame, None, self._episode, -1)
        if self.last_observation is not None:
            return self.last_observation
        if isinstance(item, ResetFrame):
            return self._locate(self._take().frame, None, self._episode, -1)
        if isinstance(item, Step):
            x_px, y_px = item.record.x_px, item.record.y_px
            sequence, time_ns = item.record.frame_sequence, int(item.push.report.start_time_ns)
        else:
            x_px, y_px = self.geometry.centre_px
            sequence, time_ns = 0, 0
        x_mm, y_mm = self.geometry.px_to_mm(x_px, y_px)
        image = np.zeros((self.geometry.frame_height_px, self.geometry.frame_width_px), np.uint8)
        self.last_observation = Observation(
            frame=Frame(image=image, time_ns=time_ns, sequence=sequence),
            location=Location(x_px=float(x_px), y_px=float(y_px), x_mm=x_mm, y_mm=y_mm,
                              area_px=self.geometry.part_area_px()))
        return self.last_observation

    def reset_part(self, x_mm: float, y_mm: float) -> Observation:
        item = self._peek()
        if not isinstance(item, ResetFrame) or isinstance(item, Reobserved):
            raise self._unexpected(item, "placed the part for a new episode")
        self._take()
        return self._locate(item.frame, None, self._episode, -1)

    def push(self, action) -> tuple[PushReport, Observation]:
        if not isinstance(action, Action):
            action = Action.from_index(int(action))
        item = self._peek()
        if not isinstance(item, (Step, ResetPush)):
            raise self._unexpected(item, f"pushed {action}", chosen=action.index)
        push = item.push
        recorded = push.report.action.index
        if recorded != action.index:
            raise ReplayDivergence(
                episode=push.episode, step=push.step,
                global_step=item.record.global_step if isinstance(item, Step) else None,
                recorded_action=recorded, chosen_action=action.index, path=self.path)
        self._take()
        self._time_ns = max(self._time_ns, int(push.report.end_time_ns))
        if isinstance(item, LostPush):
            self._handout = self._locate(item.frame, None, push.episode, push.step)
            raise PartNotFound("the recording lost the part after this push", report=push.report,
                               kind=NotFoundKind.RECORDED)
        if isinstance(item, Step):
            after = self._locate(item.frame, (item.record.next_x_px, item.record.next_y_px),
                                 push.episode, push.step)
            self.steps_replayed += 1
        else:
            after = self._locate(item.frame, None, push.episode, push.step)
        return push.report, after

    def _unexpected(self, item, what: str, chosen: int | None = None) -> ReplayDivergence:
        if item is None:
            return ReplayDivergence(
                episode=self._episode, step=self.steps_replayed, global_step=self.steps_replayed,
                recorded_action=None, chosen_action=chosen, path=self.path,
                detail=f"the recording ends after {self.steps_replayed} steps, the session "
                       f"{what}: replay at most the recorded episodes")
        if isinstance(item, Reobserved):
            return ReplayDivergence(
                episode=self._episode, step=-1, global_step=self.steps_replayed, recorded_action=None,
                chosen_action=chosen, path=self.path,
                detail=f"after {self.steps_replayed} steps the recording observed the part again "
                       f"(a resumed session), the session {what}")
        if isinstance(item, ResetFrame):
            return ReplayDivergence(
                episode=self._episode, step=-1, global_step=self.steps_replayed, recorded_action=None,
                chosen_action=chosen, path=self.path,
                detail=f"after {self.steps_replayed} steps the recording starts a new episode "
                       f"(placed the part), the session {what}: its episode ended elsewhere "
                       "(a state or the step limit differs)")
        push = item.push
        return ReplayDivergence(
            episode=push.episode, step=push.step,
            global_step=item.record.global_step if isinstance(item, Step) else None,
            recorded_action=push.report.action.index, chosen_action=chosen, path=self.path,
            detail=f"the recording pushed {push.report.action} (action "
                   f"{push.report.action.index}), the session {what}: its episode ended "
                   "elsewhere (a state or the step limit differs)")

    # --- checkpoints and shutdown -----------------------------------------------------------
    def state_dict(self) -> dict:
        """Where the replay stands: the script items consumed, and the last location."""
        state = {"replay_items": self._consumed - (1 if self._peeked is not None else 0),
                 "steps_replayed": self.steps_replayed}
        if self.last_observation is not None:
            state.update(self.last_observation.to_state())
        return state

    def load_state_dict(self, state: dict, last_image=None) -> None:
        self._open()
        for _ in range(int(state.get("replay_items", 0))):
            item = next(self._items, None)
            if item is None:
                break
            self._consumed += 1
        self.steps_replayed = int(state.get("steps_replayed", 0))
        if "last_location" in state:
            image = last_image if last_image is not None else np.zeros(
                (self.geometry.frame_height_px, self.geometry.frame_width_px), np.uint8)
            self.last_observation = Observation.from_state(state, image)
            self._time_ns = self.last_observation.frame.time_ns

    def stop(self) -> None:
        """Nothing moves in a replay."""

    def close(self) -> None:
        self._items = None
        self._peeked = None

    def __enter__(self) -> "StrictReplayBench":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
