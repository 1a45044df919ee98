"""`microbench sim` as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2


def _run(*args):
    out = subprocess.run([sys.executable, "-m", "microbench.cli", *args], capture_output=True,
                         text=True, timeout=300)
    return out


def test_sim_json_and_snapshot(tmp_path):
    snapshot = tmp_path / "last.png"
    out = _run("sim", "--pushes", "300", "--seed", "3", "--json", "--snapshot", str(snapshot))
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    for key in ("n_states", "pushes", "misses", "states_visited", "steps_per_s", "trajectory_sha256"):
        assert key in result
    assert result["pushes"] == 300
    assert 2500 <= result["n_states"] <= 3500
    assert 0 < result["misses"] < 300
    assert result["states_visited"] > 10
    picture = cv2.imread(str(snapshot))
    assert picture is not None and picture.shape[0] >= 128 and picture.shape[2] == 3
    # overlays are coloured: the pusher axes are not grey
    assert (picture[:, :, 0].astype(int) - picture[:, :, 2].astype(int)).__abs__().max() > 100


def test_sim_text_counts_in_english():
    """The summary line counts as the JSON does, in the singular for one (seed 0's first five
    pushes miss once)."""
    from click.testing import CliRunner

    from microbench.cli import main
    for pushes in ("1", "5"):
        text = CliRunner().invoke(main, ["sim", "--pushes", pushes, "--seed", "0"])
        data = json.loads(CliRunner().invoke(main, ["sim", "--pushes", pushes, "--seed", "0",
                                                    "--json"]).stdout.splitlines()[-1])
        line = text.stdout.splitlines()[0]
        misses = "1 miss" if data["misses"] == 1 else f"{data['misses']} misses"
        assert line.startswith(f"{pushes} push{'es' if pushes != '1' else ''} on the simulated "
                               f"bench ({data['n_states']} states): {misses}, "
                               f"{data['states_visited']} states visited, "), line
        assert data["misses"] == (1 if pushes == "5" else 0)


def test_same_seed_same_trajectory_other_seed_different():
    hashes = []
    for seed in (5, 5, 6):
        out = _run("sim", "--pushes", "120", "--seed", str(seed), "--json")
        assert out.returncode == 0, out.stderr
        hashes.append(json.loads(out.stdout.strip().splitlines()[-1])["trajectory_sha256"])
    assert hashes[0] == hashes[1] != hashes[2]


def test_bad_config_is_a_clear_error(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[push]\nlong_push_mm = 0\n")
    out = _run("sim", "--config", str(path), "--pushes", "5")
    assert out.returncode == 2
    assert "push.long_push_mm" in out.stderr and str(path) in out.stderr
    assert "Traceback" not in out.stderr
