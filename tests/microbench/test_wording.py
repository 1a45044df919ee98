"""Counts in messages read as English: one episode, two episodes."""

from microbench.cli import _recovery_text
from microbench.wording import counted
from replay import schema as S
from replay.recover import RecoveryReport


def test_a_count_of_one_is_singular_and_any_other_plural():
    assert counted(1, "episode") == "1 episode"
    assert [counted(n, "episode") for n in (0, 2, 81)] == ["0 episodes", "2 episodes",
                                                           "81 episodes"]
    assert counted(1, "push", "pushes") == "1 push" and counted(3, "push", "pushes") == "3 pushes"
    assert counted("?", "episode") == "? episodes"  # a damaged checkpoint's unknown count


def test_recover_says_what_it_kept_in_counts_that_read():
    report = RecoveryReport("run.mcap", "fixed.mcap", "complete", None, "", steps_kept=1,
                            steps_dropped=0, kept={S.TOPIC_FRAME: 2, S.TOPIC_EPISODE: 1})
    assert _recovery_text(report) == ("fixed.mcap: kept 1 step (2 frames, 1 episode), dropped 0; "
                                      "run.mcap ended properly")


def test_a_session_stopped_in_its_first_episode_is_summarised_by_name_in_counts_that_read(capsys):
    """Ctrl-C within the first episode printed 'interrupted after 1 steps' and a summary of
    indented lines under no heading: the learner, the backend and the pushes went unsaid."""
    from types import SimpleNamespace

    from microbench.learn_cmd import _print_learn_summary, interrupted_text
    assert interrupted_text(1, "run.ckpt.npz") == (
        "interrupted after 1 step; every axis stopped. Resume with:\n"
        "  microbench learn --resume run.ckpt.npz")
    assert interrupted_text(510, None).startswith(
        "interrupted after 510 steps; every axis stopped. No checkpoint was kept")
    out = {"steps_per_episode": [], "learner": "stmq", "backend": "hil", "n_states": 3112,
           "seed": 0, "steps": 1, "run_steps": 1, "steps_per_s": 2.0, "q_sha256": "ab",
           "recording": "run.mcap"}
    _print_learn_summary(out, SimpleNamespace(recording_first=None, checkpoint="run.ckpt.npz"))
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "stmq on hil (3112 states), seed 0: 0 episodes, 1 push, 2.0 pushes/s"
    assert lines[1:] == ["  final Q sha256 ab", "  recording run.mcap (see `microbench info run.mcap`)",
                         "  checkpoint run.ckpt.npz"]
