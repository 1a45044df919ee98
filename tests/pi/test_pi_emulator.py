"""The emulator's controller logic on a fake clock, its hooks for hil, and its entry points."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from drivers.motion import NS_PER_S, Motion
from drivers.pi.emulator import AxisConfig, EmulatorServer, PIControllerEmulator, run_emulator, scaled_clock
from drivers.pi.gcs import GCSConnection

pytestmark = pytest.mark.timeout(20)
REPO = Path(__file__).resolve().parents[2]


class FakeClock:
    def __init__(self) -> None:
        self.now_ns = 1_000

    def __call__(self) -> int:
        return self.now_ns

    def advance(self, seconds: float) -> None:
        self.now_ns += int(seconds * NS_PER_S)


@pytest.fixture
def clock():
    return FakeClock()


@pytest.fixture
def ctl(clock):
    return PIControllerEmulator(2, clock_ns=clock)


def test_referencing_and_motion_follow_the_clock(ctl, clock):
    assert ctl.handle_line("SVO 1 1") is None
    ctl.handle_line("FRF 1")
    assert ctl.handle_byte(0x07) == "\xb0\n"
    assert ctl.handle_line("FRF? 1") == "1=0\n"
    clock.advance(1.0)  # 1.5 mm of the 4.5 mm to the switch
    assert ctl.handle_line("POS? 1") == "1=1.5000000\n"  # counted from power-on
    clock.advance(2.0)
    assert ctl.handle_byte(0x07) == "\xb1\n"
    assert ctl.handle_line("FRF? 1 2") == "1=1 \n2=0\n"
    assert ctl.handle_line("POS? 1") == "1=7.5000000\n"  # absolute once referenced
    ctl.handle_line("VEL 1 0.5")
    ctl.handle_line("MOV 1 8.5")
    assert ctl.handle_byte(0x05) == "1\n" and ctl.handle_line("ONT? 1") == "1=0\n"
    clock.advance(1.0)
    assert ctl.handle_line("POS? 1") == "1=8.0000000\n"
    ctl.handle_line("MVR 1 -1")  # relative to the commanded target
    assert ctl.handle_line("MOV? 1") == "1=7.5000000\n"
    clock.advance(1.0)
    assert ctl.handle_line("POS? 1") == "1=7.5000000\n" and ctl.handle_line("ONT?") == "1=1 \n2=1\n"
    assert ctl.handle_line("ERR?") == "0\n"


def test_invalid_query_sets_the_error_and_is_not_answered(ctl):
    assert ctl.handle_line("POS? 7") is None
    assert ctl.handle_line("FOO?") is None
    assert ctl.handle_line("ERR?") == "2\n"  # the last error
    assert ctl.handle_line("POS? 7") is None
    assert ctl.handle_line("ERR?") == "15\n"
    assert ctl.handle_line("ERR?") == "0\n"


def test_stop_commands(ctl, clock):
    ctl.handle_line("SVO 1 1 2 1")
    ctl.handle_line("FRF")
    clock.advance(5)
    ctl.handle_line("MOV 1 10 2 10")
    clock.advance(1)
    ctl.handle_line("HLT 2")
    assert ctl.handle_line("ERR?") == "10\n"
    assert ctl.handle_byte(0x05) == "1\n"
    assert ctl.handle_line("MOV? 2") == "2=9.0000000\n"
    assert ctl.handle_byte(0x18) is None
    assert ctl.handle_byte(0x05) == "0\n" and ctl.error == 10
    assert ctl.handle_line("STP 1") is None and ctl.handle_line("ERR?") == "24\n"


def test_listener_and_axis_motion_for_the_simulated_world(clock):
    heard: list[tuple[int, str, Motion]] = []
    ctl = PIControllerEmulator(1, address=3, clock_ns=clock, listener=lambda *a: heard.append(a))
    ctl.handle_line("SVO 1 1")
    ctl.handle_line("FNL 1")
    assert heard[-1][:2] == (3, "1") and heard[-1][2] == ctl.axis_motion("1")
    assert heard[-1][2].target_mm == 0.0 and heard[-1][2].start_mm == 3.0  # physical mm
    clock.advance(3)
    ctl.handle_line("MOV 1 1.5")
    motion = ctl.axis_motion("1")
    assert (motion.start_mm, motion.target_mm, motion.start_ns) == (0.0, 1.5, clock.now_ns)
    clock.advance(0.5)
    ctl.stall("1")
    assert ctl.axis_motion("1") == heard[-1][2] and not ctl.axis_motion("1").is_moving(clock.now_ns)
    assert ctl.is_moving("1") and ctl.handle_line("ONT? 1") == "1=0\n"  # reports moving
    ctl.stall("1", False)
    assert ctl.axis_motion("1").is_moving(clock.now_ns)
    clock.advance(2)
    assert ctl.position_mm("1") == 1.5


def test_axis_config_is_validated():
    with pytest.raises(ValueError):
        AxisConfig(min_mm=5, max_mm=1)
    with pytest.raises(ValueError):
        AxisConfig(velocity_mm_s=3.0, max_velocity_mm_s=2.0)
    ctl = PIControllerEmulator(2, axis_config=[AxisConfig(), AxisConfig(min_mm=-5, max_mm=5, reference_mm=0, power_on_mm=0)])
    assert ctl.handle_line("TMN?") == "1=0.0000000 \n2=-5.0000000\n"


def test_scaled_clock_runs_faster():
    base = [0]
    clock = scaled_clock(10.0, base=lambda: base[0])
    base[0] = 1_000
    assert clock() == 10_000
    with pytest.raises(ValueError):
        scaled_clock(0)


def test_server_closes_cleanly_and_threads_end():
    before = threading.active_count()
    server = EmulatorServer.create(2, daisy_chain=True).start()
    assert server.ports[0] == server.ports[1] and os.path.exists(server.port(2))
    server.close()
    server.close()
    assert threading.active_count() == before


def test_run_emulator_prints_the_ports_and_serves_until_stopped():
    import io

    out, stop = io.StringIO(), threading.Event()
    thread = threading.Thread(target=run_emulator, args=(2,), kwargs={"daisy_chain": True, "out": out, "stop": stop})
    thread.start()
    try:
        deadline = time.monotonic() + 5
        while out.getvalue().count("\n") < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        lines = out.getvalue().splitlines()
        assert [line.split(":")[0] for line in lines] == ["controller 1", "controller 2"]
        path = lines[1].split(": ", 1)[1]
        with GCSConnection(path, timeout_s=0.5, daisy_chain=True) as conn:
            assert "C-863" in conn.query_one("*IDN?", 2)
    finally:
        stop.set()
        thread.join(timeout=5)
    assert not thread.is_alive()


def test_python_dash_m_entry_point_stops_on_sigterm():
    proc = subprocess.Popen(
        [sys.executable, "-m", "drivers.pi.emulator", "--axes", "3", "--daisy-chain", "--time-scale", "5"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        lines = [proc.stdout.readline() for _ in range(3)]
        assert [line.split(":")[0] for line in lines] == ["controller 1", "controller 2", "controller 3"]
        path = lines[0].split(": ", 1)[1].strip()
        with GCSConnection(path, timeout_s=1.0, daisy_chain=True) as conn:
            assert conn.query("SAI?", 3) == ["1"]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("scale", ["0", "-1", "nan", "inf"])
def test_a_time_scale_that_is_not_positive_is_refused_with_exit_2(scale, capsys):
    from click.testing import CliRunner

    from drivers.pi.emulator import main as emulator_main
    from microbench.cli import main

    result = CliRunner().invoke(main, ["emulate", "pi", "--time-scale", scale])
    assert result.exit_code == 2 and "Invalid value for '--time-scale'" in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)
    with pytest.raises(SystemExit) as info:
        emulator_main(["--time-scale", scale])
    assert info.value.code == 2 and "--time-scale must be a positive number" in capsys.readouterr().err


def test_a_server_refused_for_duplicate_addresses_leaves_no_pty_open():
    """Two controllers on their own ptys with one address: refused, and the ptys opened for
    them before the check are closed again."""
    fds = lambda: len(os.listdir("/proc/self/fd"))  # noqa: E731
    before = fds()
    for _ in range(3):
        with pytest.raises(ValueError, match="address 1"):
            EmulatorServer([PIControllerEmulator(1, address=1), PIControllerEmulator(1, address=1)])
    assert fds() == before


def test_the_command_log_keeps_its_last_commands_indexed_from_the_first():
    """A controller polled for days (about 200 commands a second while a stage moves) keeps
    a bounded log; marks taken with len() still slice what came since."""
    from drivers.pi.emulator import CommandLog
    log = CommandLog(kept=10)
    for k in range(25):
        log.append(f"POS? {k}")
    assert len(log) == 25  # every command counted
    assert len(list(log)) <= 20 and list(log)[-1] == "POS? 24"  # at most twice kept held
    mark = len(log)
    log.append("HLT")
    log.append("#24")
    assert log[mark:] == ["HLT", "#24"] and log[-1] == "#24" and log[-2] == "HLT"
    assert log[mark] == "HLT" and "HLT" in log and log.count("#24") == 1
    assert log[20:22] == ["POS? 20", "POS? 21"]
    with pytest.raises(IndexError, match="no longer held: the log keeps the last 10"):
        log[0]
    with pytest.raises(IndexError, match="no longer held"):
        log[0:]
    with pytest.raises(IndexError):
        log[27]
    for k in range(1000):  # and stays bounded
        log.append("ONT? 1")
    assert len(log) == 1027 and len(list(log)) < 20
