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
