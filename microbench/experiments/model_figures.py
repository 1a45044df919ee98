"""What the dense empirical models say by themselves, beside the learnings on them.

With `--world model` an experiment learns on one table per world setting it varies (the
push-length experiment: one per long push length). Each table also gives, exactly:

- the expected first episode of a learner with Q0 = 0, whose first episode is a random walk
  (every push equally likely): the mean first-passage time to the goal from uniform starts;
- the ε-greedy optimum: the least expected pushes of a policy run with the learner's ε
  (`efficiency.epsilon_greedy_optimal_steps`), the floor of its late episodes;
- the optimum (ε = 0);
- the discounted optimum: the policy the learner's Q converges to (greedy on the optimal
  values discounted by its γ, `efficiency.discounted_greedy_steps`), run with its ε. Its excess
  over the ε-greedy optimum is what the discount costs.

`model_figures` computes them for each group of an experiment, `write_model_csv` writes
`DIR/NAME-model.csv` and `model_table` the report's table. A mean that is infinite (a start
from which the goal cannot be reached) is written as `inf`.
"""

from __future__ import annotations

import csv
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from learners.defaults import DEFAULT_EPSILON

from .definitions import pushes_text, steps_text


@dataclass(frozen=True)
class ModelFigures:
    """One table's figures: mean expected pushes to the goal from uniform starts."""

    group: str
    random_walk_first_episode: float
    epsilon_optimum_steps: float
    optimum_steps: float
    discounted_optimum_steps: float
    epsilon: float
    gamma: float


def figures_of_table(group: str, model_path: str, overrides: dict,
                     epsilon: float = DEFAULT_EPSILON) -> ModelFigures:
    """The figures of the table at `model_path`, the model of the world `overrides` set
    (`Config.replace` keys; the task's set the goal, the learner's its γ)."""
    from drivers.geometry import BenchGeometry

    from ..config import Config
    from ..task import PushTask
    from .efficiency import (INFINITE, discounted_greedy_steps, epsilon_greedy_optimal_steps,
                             mean_from_uniform_starts, optimal_steps, policy_steps,
                             uniform_policy)
    from .model_world import _load_table
    config = Config().replace(**overrides)
    goal = PushTask(BenchGeometry.from_design(config.geometry), config.task).goal_state
    table = _load_table(str(model_path))
    n, n_actions, _ = table.shape
    walk = policy_steps(table, uniform_policy(n, n_actions), goal)

    def mean(steps: np.ndarray) -> float:  # uncapped: inf if a start cannot reach the goal
        return mean_from_uniform_starts(steps, goal, cap=INFINITE)
    return ModelFigures(
        group=group, random_walk_first_episode=mean(walk),
        epsilon_optimum_steps=mean(epsilon_greedy_optimal_steps(table, goal, epsilon)),
        optimum_steps=mean(optimal_steps(table, goal)),
        discounted_optimum_steps=mean(discounted_greedy_steps(table, goal, config.learner.gamma,
                                                              epsilon)),
        epsilon=epsilon, gamma=config.learner.gamma)


def model_figures(specs, paths: dict[tuple, str], key_of) -> list[ModelFigures]:
    """The figures of each table (`paths` by the sorted items of `key_of(overrides)`), in the
    order the worlds first appear in `specs`. An experiment that sets the learners' ε
    (`learner_epsilon`) gets a row per ε, with that ε's optimum; otherwise the learners' own
    default ε is used. A row is named by the group of its first spec where the experiment
    varies the world or ε (the push length, the epsilon), else "defaults"."""
    rows: dict[tuple, tuple[str, dict, tuple]] = {}
    for spec in specs:  # the spec's task keys (the goal) count too, its world keys pick the table
        world = tuple(sorted(key_of(spec.overrides).items()))
        epsilon = spec.overrides.get("learner_epsilon", DEFAULT_EPSILON)
        rows.setdefault((world, epsilon), (spec.group, spec.overrides, world))
    return [figures_of_table(group if len(rows) > 1 else "defaults", paths[world], overrides,
                             epsilon)
            for (_, epsilon), (group, overrides, world) in rows.items()]


def write_model_csv(figures: list[ModelFigures], path: Path) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(asdict(figures[0])))
        writer.writeheader()
        for row in figures:
            writer.writerow({k: (f"{v:.3f}" if isinstance(v, float) and np.isfinite(v) else v)
                             for k, v in asdict(row).items()})


def model_table(figures: list[ModelFigures], group_label: str, csv_name: str) -> list[str]:
    """Markdown lines: the models' own figures, one row per group."""
    epsilons = {row.epsilon for row in figures}
    epsilon = f"{figures[0].epsilon:g}" if len(epsilons) == 1 else "the row's ε"
    lines = [f"On the models themselves (exact, from uniform starts; `{csv_name}`): the "
             "expected first episode of a learner with Q0 = 0 (a random walk), and the least "
             f"expected pushes of a policy run with ε = {epsilon} (the floor of an ε-greedy "
             "learner's late episodes) and with ε = 0; and the policy a learner's values "
             f"converge to (greedy on the optimal values discounted by γ = {figures[0].gamma:g}), "
             f"run with ε = {epsilon}.", "",
             f"| {group_label} | expected first episode | ε-greedy optimum | optimum | "
             "discounted optimum, ε-greedy |", "|---|---|---|---|---|"]
    for row in figures:
        lines.append(f"| {row.group} | {pushes_text(row.random_walk_first_episode)} | "
                     f"{steps_text(row.epsilon_optimum_steps)} | {steps_text(row.optimum_steps)} | "
                     f"{steps_text(row.discounted_optimum_steps)} |")
    return lines
