"""The experiments' pictures drawn again from their written data, as the experiments draw them."""

from __future__ import annotations

import csv

import cv2
from microbench.experiments.definitions import COMPARED_LEARNERS, write_csv
from microbench.experiments.plots import redraw_curves, redraw_efficiency, results_from_csv
from microbench.experiments.runs import RunResult, RunSpec


def _run(experiment: str, group: str, learner: str, seed: int, steps: list[int]) -> RunResult:
    return RunResult(RunSpec(experiment, group, learner, seed, len(steps)), steps,
                     [True] * len(steps), "", 0.0)


def test_a_csv_gives_back_its_runs_in_the_order_the_experiment_made_them(tmp_path):
    """write_csv sorts by group name (dynaq first, "1" after "0.4"); read back, the learners
    come in the experiment's order and the push lengths by value, so that a redrawn picture
    has the colours and legend of the first."""
    made = [_run("compare", learner, learner, seed, [100 * i + seed, 10 + i, 5])
            for i, learner in enumerate(COMPARED_LEARNERS) for seed in (1, 2)]
    write_csv(list(reversed(made)), tmp_path / "compare.csv")
    read = results_from_csv(tmp_path / "compare.csv")
    assert [(r.spec.learner, r.spec.seed) for r in read] == [(r.spec.learner, r.spec.seed)
                                                             for r in made]
    assert [r.steps_per_episode for r in read] == [r.steps_per_episode for r in made]
    lengths = [_run("push-length", g, learner, 1, [7, 3]) for learner in ("stmq", "stmq-local")
               for g in ("0.2", "0.3", "0.4", "1")]
    write_csv(lengths, tmp_path / "push-length.csv")
    assert [(r.spec.learner, r.spec.group) for r in results_from_csv(tmp_path / "push-length.csv")] \
        == [(r.spec.learner, r.spec.group) for r in lengths]


def test_pictures_are_redrawn_from_one_short_run_within_their_width(tmp_path):
    """A CSV of one run of a few episodes (no spread, no 50th episode to set the paper's
    beside) redraws, and every legend fits across its figure rather than widening it."""
    write_csv([_run("compare", learner, learner, 1, [40, 12, 9]) for learner in COMPARED_LEARNERS],
              tmp_path / "compare.csv")
    write_csv([_run("push-length", g, learner, 1, [40, 12]) for learner in ("stmq", "stmq-local")
               for g in ("0.2", "1")], tmp_path / "push-length.csv")
    for name, width_in in (("compare", 7.6), ("push-length", 11.0)):
        redraw_curves(tmp_path / f"{name}.csv", tmp_path / f"{name}.png", world="model")
        picture = cv2.imread(str(tmp_path / f"{name}.png"))
        assert picture is not None and picture.shape[1] <= width_in * 110 + 20, name
    with (tmp_path / "efficiency.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["learner", "seed", "pushes", "mean_steps_to_goal", "optimum"])
        w.writerows([["stmq", 1, 500, 900.0, 17.5], ["stmq", 1, 1000, 19.0, 17.5],
                     ["qlearning", 1, 500, 800.0, 17.5]])
    with (tmp_path / "efficiency-runs.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["learner", "seed", "first_episode", "pushes", "pushes_to_near_optimal"])
        w.writerows([["stmq", 1, 300, 1000, 1000], ["qlearning", 1, 300, 500, ""]])
    redraw_efficiency(tmp_path / "efficiency.csv", tmp_path / "efficiency-runs.csv",
                      tmp_path / "efficiency.png")
    assert cv2.imread(str(tmp_path / "efficiency.png")) is not None


def test_redrawing_from_a_csv_that_has_no_curves_names_the_file(tmp_path):
    """A value-map CSV, or another table, given to redraw_curves raised a bare KeyError."""
    import pytest
    write_csv([_run("value-map", "stmq", "stmq", 1, [9, 4])], tmp_path / "value-map.csv")
    with pytest.raises(ValueError, match=r"value-map.csv: runs of value-map, which has no "
                                         r"learning-curve picture"):
        redraw_curves(tmp_path / "value-map.csv", tmp_path / "v.png")
    (tmp_path / "other.csv").write_text("L_mm,first_episode\n0.2,83157\n")
    with pytest.raises(ValueError, match=r"other.csv: not an experiment's runs CSV \(no column "
                                         r"experiment, group, learner, seed, episode, steps"):
        redraw_curves(tmp_path / "other.csv", tmp_path / "o.png")
    assert not list(tmp_path.glob("*.png"))
