"""The files of a learning session: which may be written, and where a resumed one records.

Contracts (`learn` applies them before the bench opens, so a mistake costs nothing):
- A new session never replaces a file: an existing recording, one of its segment files
  (`run.seg1.mcap`, ...) or an existing checkpoint raises `SessionFileError` naming the file,
  its session and what to do, unless `force`; with `force` the old segment files must be
  removed (they would read as part of the new session otherwise) and the others replaced, but
  only once the bench is open: `check_new_session` returns those segments, and `learn` removes
  them (`remove_segments`) just before the new recording starts, so a bench that fails to open
  leaves the old session whole. The
  checkpoint may not be the recording.
- A checkpoint keeps the recording's first file relative to the checkpoint's own folder
  (`RECORDING_BASE`), so a session folder can be moved as a whole; `recording_path` resolves
  it (an older checkpoint's path, kept as typed, against the working directory).
- A resumed session needs its first file where the checkpoint expects it, and writes the next
  segment file, which must not exist yet (unless `force`): `CheckpointError` /
  `SessionFileError` otherwise.
"""

from __future__ import annotations

import os
from pathlib import Path

from .checkpoint import Checkpoint, CheckpointError
from .outputs import check_output_file

#: `first_path_base` of a recorder's checkpoint state: the first file is relative to the
#: checkpoint's folder. (States without the key are older: as typed, against the working folder.)
RECORDING_BASE = "checkpoint"


class SessionFileError(ValueError):
    """A session file that would be overwritten or cannot be used; the message names it."""


def _short(session_id: str) -> str:
    return session_id[:8] + "…" if len(session_id) > 8 else session_id


def recording_session(path: Path) -> str:
    """'session 5f29…' for a recording's first file, or why its session is unknown."""
    from replay import RecordingError
    from replay.reader import _read_head
    try:
        return f"session {_short(_read_head(path).session['session_id'])}"
    except RecordingError:
        return "not a readable recording"


def checkpoint_session(path: Path) -> tuple[str | None, str]:
    """(session id or None, a description such as 'session 5f29…, 3/50 episodes')."""
    try:
        meta = Checkpoint.load(path).meta
    except CheckpointError:
        return None, "not a readable checkpoint"
    sid = str(meta.get("session_id", ""))
    done = meta.get("progress", {}).get("episode", "?")
    return sid, f"session {_short(sid)}, {done} episodes done"


def _same(a: str | Path, b: str | Path) -> bool:
    return os.path.abspath(a) == os.path.abspath(b)


def check_new_session(record: str | None, checkpoint: str | None, force: bool) -> list[Path]:
    """Refuse to overwrite (module docstring); with `force`, return the old segment files
    that the new session must remove once its bench is open (else [])."""
    from replay import find_segments
    if record and checkpoint and _same(record, checkpoint):
        raise SessionFileError(f"--checkpoint {checkpoint} is the --record file; give the "
                               "checkpoint another name (by default RUN.ckpt.npz beside RUN.mcap)")
    if record:
        check_output_file(record, "--record")
        first = Path(record)
        later = find_segments(first)[1:]
        if not force:
            if first.exists():
                hint = (f"resume it with 'microbench learn --resume {checkpoint}'"
                        if checkpoint and Path(checkpoint).exists() else "recover or move it")
                raise SessionFileError(f"{first} exists ({recording_session(first)}); {hint}, "
                                       "pick another --record, or pass --force to replace it")
            if later:
                raise SessionFileError(f"{later[0]} exists, a segment of an earlier session "
                                       f"recorded as {first}; move it away, pick another "
                                       "--record, or pass --force to replace that session")
    else:
        later = []
    if checkpoint:
        check_output_file(checkpoint, "--checkpoint")
        if Path(checkpoint).exists() and not force:
            _, what = checkpoint_session(Path(checkpoint))
            raise SessionFileError(f"{checkpoint} exists ({what}); resume it with 'microbench "
                                   f"learn --resume {checkpoint}', pick another --checkpoint, "
                                   "or pass --force to replace it")
    return later


def remove_segments(paths: list[Path]) -> None:
    """Remove an old session's later segment files (those `check_new_session` returned)."""
    for path in paths:
        path.unlink(missing_ok=True)


def check_resume_checkpoint(checkpoint: str, resume: str, session_id: str, force: bool) -> None:
    """A resumed session may write its checkpoints to another file, unless that file holds
    another session's checkpoint (then only with `force`)."""
    check_output_file(checkpoint, "--checkpoint")
    if _same(checkpoint, resume) or not Path(checkpoint).exists() or force:
        return
    sid, what = checkpoint_session(Path(checkpoint))
    if sid != session_id:
        raise SessionFileError(f"--checkpoint {checkpoint} exists ({what}), another session than "
                               f"{resume}'s; pick another --checkpoint or pass --force to replace it")


def stored_recording_path(first: Path, checkpoint: str | Path | None) -> str:
    """The recording's first file as a checkpoint keeps it: relative to its folder."""
    base = Path(checkpoint).parent if checkpoint else Path(".")
    return os.path.relpath(os.path.abspath(first), os.path.abspath(base))


def recording_path(state: dict, checkpoint: str | Path) -> Path:
    """The first file of the recording a checkpoint's recorder state refers to."""
    first = Path(state["first_path"])
    if state.get("first_path_base") == RECORDING_BASE and not first.is_absolute():
        first = Path(checkpoint).parent / first
    return first


def check_resumed_recording(state: dict, checkpoint: str, session_id: str,
                            force: bool) -> Path:
    """The first file of a resumed session's recording, once it is there and the next
    segment file is free (module docstring)."""
    from replay.records import RecorderPosition
    from replay.writer import segment_path
    first = recording_path(state, checkpoint)
    if not first.is_file():
        raise CheckpointError(
            f"{checkpoint}: the session's recording is expected at {first} and is not there; "
            "put it back (a session folder moves as a whole: keep the recording and its "
            "checkpoint side by side)")
    segment = RecorderPosition.from_dict(state["position"]).segment + 1
    following = segment_path(first, segment)
    if following.exists() and not force:
        raise SessionFileError(
            f"{following} exists: session {_short(session_id)} was resumed from {checkpoint} "
            "before and that run stopped before its first checkpoint; move that file aside and "
            "resume again (its steps are not in the checkpoint), or pass --force to replace it")
    check_output_file(following, "the next segment")
    return first
