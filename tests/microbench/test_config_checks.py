"""Checks across configuration keys, as `microbench config --config` reports them: the file,
the key, the value and what is allowed, exit 2, before `learn` would meet the problem."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from microbench.cli import main


def mb(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def assert_error(result, status, *words):
    assert result.exit_code == status, result.output
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("error: "), result.stderr
    for word in words:
        assert word in result.stderr, (word, result.stderr)
    assert "Traceback" not in result.output


@pytest.mark.parametrize("text, words", [
    ("[push]\nlong_push_mm = 2\n", ["push.long_push_mm = 2", "geometry.travel_mm = 6", "at most 1.59"]),
    ("[push]\nshort_push_mm = 2\nlong_push_mm = 1\n", ["push.short_push_mm = 2", "push.long_push_mm = 1"]),
    ('[learner]\nname = "nosuch"\n', ["learner.name = 'nosuch'", "stmq", "qlearning"]),
    ('backend = "nosuch"\n', ["backend = 'nosuch'", "sim", "replay"]),
    ('[learner]\nname = "prioritized"\nplanning_steps = 0\n',
     ["learner.planning_steps = 0", "'prioritized'", "[1,"]),
    ("[learner]\nmemory = 3.5\n", ["learner.memory = 3.5", "a whole number in [0, 10000]"]),
    ("[real]\nports = 5\n", ["real.ports = 5", "[[real.ports]]"]),
    ("[learner]\nname = 5\n", ["learner.name = 5", "stmq-local"]),
])
def test_config_check_catches_what_learn_would_meet(tmp_path, text, words):
    path = tmp_path / "i.toml"
    path.write_text(text)
    assert_error(mb("config", "--config", path), 2, f"{path}: ", *words)
    assert_error(mb("learn", "--config", path, "--episodes", "1"), 2, *words)


def test_the_farthest_contact_leaves_room_for_the_documented_long_pushes(tmp_path):
    for length in (1.5, 1.0, 0.2):
        path = tmp_path / "ok.toml"
        path.write_text(f"[push]\nlong_push_mm = {length}\n")
        assert mb("config", "--config", path).exit_code == 0


def test_bom_and_non_utf8_configurations(tmp_path):
    bom = tmp_path / "bom.toml"
    bom.write_bytes(b"\xef\xbb\xbf[push]\nlong_push_mm = 1.5\n")
    result = mb("config", "--config", bom)
    assert result.exit_code == 0 and "long_push_mm = 1.5" in result.stdout
    latin = tmp_path / "latin.toml"
    latin.write_bytes(b"\xff[push]\n")
    assert_error(mb("config", "--config", latin), 2, str(latin), "not UTF-8", "0xff")
