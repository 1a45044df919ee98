"""Ctrl-C in any command: exit 130 with one line on stderr, never click's "Aborted!" (exit 1,
which means a replay that does not match its recording), never a traceback, and nothing
left behind that the next run would trip over."""

from __future__ import annotations

import os
import signal
import threading
from pathlib import Path

from click.testing import CliRunner

from microbench.cli import main

RECORDINGS = Path(__file__).resolve().parents[2] / "recordings"


def _interrupted(args, cwd: Path, after_s: float = 1.0):
    """Run the CLI in this process from `cwd`, with SIGINT `after_s` into it."""
    timer = threading.Timer(after_s, os.kill, args=(os.getpid(), signal.SIGINT))
    old = os.getcwd()
    os.chdir(cwd)
    timer.start()
    try:
        return CliRunner().invoke(main, [str(a) for a in args])
    finally:
        timer.cancel()
        os.chdir(old)


def _assert_interrupted(result, line: str) -> None:
    assert result.exit_code == 130, (result.exit_code, result.output, result.exception)
    assert line in result.stderr
    assert "Aborted!" not in result.output and "Traceback" not in result.output


def test_ctrl_c_in_sim_exits_130(tmp_path):
    _assert_interrupted(_interrupted(["sim", "--pushes", 10_000_000], tmp_path), "interrupted")


def test_ctrl_c_in_a_counterfactual_replay_exits_130_and_writes_nothing(tmp_path):
    """It ran the session loop with its signal handling: Ctrl-C ended the session, which was
    then reported as a replay done (exit 0) beside a stray interrupted-session checkpoint."""
    result = _interrupted(["replay", RECORDINGS / "sim-stmq-learning.mcap", "--mode",
                           "counterfactual", "--fallback", "sim", "--episodes", 100_000, "--json"],
                          tmp_path, after_s=2.0)
    _assert_interrupted(result, "interrupted: no result")
    assert list(tmp_path.iterdir()) == []


def test_ctrl_c_in_view_removes_the_cut_rrd(tmp_path, monkeypatch):
    """A cut .rrd is of no use, and `view` would refuse to replace it without -f."""
    import microbench.view
    out = tmp_path / "v.rrd"
    log_recording = microbench.view.log_recording

    def cut_short(recording, rec, progress):  # Ctrl-C once part of the session went to the file
        log_recording(recording, rec, progress)
        rec.flush()
        partial, = tmp_path.glob(".v.rrd.*.partial.rrd")  # written beside it until whole
        assert partial.stat().st_size > 0
        raise KeyboardInterrupt

    monkeypatch.setattr(microbench.view, "log_recording", cut_short)
    result = _interrupted(["view", RECORDINGS / "sim-stmq-learning.mcap", "--rrd", out],
                          tmp_path, after_s=60.0)
    _assert_interrupted(result, f"interrupted: {out} not written")
    assert not out.exists() and not list(tmp_path.glob("*.rrd")) and \
        not list(tmp_path.glob(".*.rrd"))
    out.write_bytes(b"yesterday's whole view")  # replaced with -f only once the new one is whole
    result = _interrupted(["view", RECORDINGS / "sim-stmq-learning.mcap", "--rrd", out, "-f"],
                          tmp_path, after_s=60.0)
    _assert_interrupted(result, f"interrupted: {out} left as it was")
    assert out.read_bytes() == b"yesterday's whole view" and not list(tmp_path.glob(".*.rrd"))


def test_calibrate_refuses_a_replay_backend_before_opening_it(tmp_path):
    result = CliRunner().invoke(main, ["calibrate", "--backend",
                                       f"replay:{RECORDINGS / 'sim-stmq-learning.mcap'}",
                                       "--out", str(tmp_path / "cal.json")])
    assert result.exit_code == 2, result.output
    assert "is a recording, which has no stages to probe" in result.stderr
    assert "Traceback" not in result.output and not (tmp_path / "cal.json").exists()


_SIGINT_WHILE_LOADING = """
import importlib.abc, os, signal, sys

class SigintOnCliImport(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "microbench.cli":  # a real SIGINT, delivered while the modules load
            os.kill(os.getpid(), signal.SIGINT)
        return None

sys.meta_path.insert(0, SigintOnCliImport())
sys.argv = ["microbench", "--version"]
import microbench_entry
microbench_entry.main()
"""


def test_ctrl_c_while_the_command_loads_exits_130_without_a_traceback():
    """The first second of `microbench ...` is spent importing numpy, numba, gymnasium and
    Rerun; a Ctrl-C then printed Python's KeyboardInterrupt traceback and exited 1."""
    import subprocess
    import sys
    done = subprocess.run([sys.executable, "-c", _SIGINT_WHILE_LOADING], capture_output=True,
                          text=True, timeout=120, cwd=Path(__file__).resolve().parents[2])
    assert done.returncode == 130, (done.returncode, done.stderr)
    assert done.stderr == "interrupted while starting: nothing was opened\n"


def test_the_microbench_command_starts_through_the_entry_that_catches_ctrl_c():
    from importlib.metadata import entry_points
    (command,) = entry_points(group="console_scripts", name="microbench")
    assert command.value == "microbench_entry:main"
