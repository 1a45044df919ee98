"""The paper's experiments: which runs each makes, and how its results are tabulated and drawn.

Each experiment writes `DIR/<name>.csv` (one row per run and episode), `DIR/<name>.png` and a
section of `DIR/report.md`. Defaults: 20 runs, 50 episodes, the paper's parameters.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .plots import GROUP_LABELS, learner_label, plot_curves, plot_value_map, world_phrase
from .runs import RunResult, RunSpec

#: The paper's Fig. 7 table: long push length (mm) -> (first episode, 50th episode), mean steps.
PAPER_PUSH_LENGTH = {0.2: (83157.0, 49.0), 0.3: (34348.0, 57.3), 0.4: (1875.8, 41.95),
                     1.0: (1551.8, 36.35)}
#: Learners of the push-length experiment: the paper's, and ours that does better.
PUSH_LENGTH_LEARNERS = ("stmq", "stmq-local")
EPSILONS = (0.05, 0.1, 0.2, 0.3)
#: STM-Q memory sizes M_max tried to choose the default (the paper does not give it).
MEMORIES = (4, 8, 15, 30)
#: Learners compared; `stmq-reference` is left out: it is `stmq` bit for bit, 400 times slower.
COMPARED_LEARNERS = ("stmq", "qlearning", "dynaq", "prioritized", "stmq-mbie", "stmq-goal", "stmq-local")
#: A policy is "good" once the moving mean of 5 episodes is at most this many steps.
GOOD_POLICY_STEPS = 100


@dataclass(frozen=True)
class Experiment:
    name: str
    title: str
    make_specs: Callable[[int, int], list[RunSpec]]
    #: (results, folder, world) -> the report section; writes the plot into the folder
    report: Callable[[list[RunResult], Path, str], str]


def _seeds(runs: int) -> range:
    return range(1, runs + 1)


def specs_epsilon(runs: int, episodes: int) -> list[RunSpec]:
    return [RunSpec("epsilon", f"{eps:g}", "stmq", seed, episodes, {"learner_epsilon": eps})
            for eps in EPSILONS for seed in _seeds(runs)]


def specs_push_length(runs: int, episodes: int) -> list[RunSpec]:
    return [RunSpec("push-length", f"{length:g}", learner, seed, episodes,
                    {"push_long_push_mm": length})
            for learner in PUSH_LENGTH_LEARNERS for length in PAPER_PUSH_LENGTH
            for seed in _seeds(runs)]


def specs_memory(runs: int, episodes: int) -> list[RunSpec]:
    return [RunSpec("memory", str(m), "stmq", seed, episodes, {"learner_memory": m})
            for m in MEMORIES for seed in _seeds(runs)]


def specs_compare(runs: int, episodes: int) -> list[RunSpec]:
    return [RunSpec("compare", learner, learner, seed, episodes)
            for learner in COMPARED_LEARNERS for seed in _seeds(runs)]


def specs_value_map(runs: int, episodes: int) -> list[RunSpec]:
    return [RunSpec("value-map", "stmq", "stmq", 1, episodes, keep_q=True)]


# --- tables -------------------------------------------------------------------------------
def group_steps(results: list[RunResult]) -> dict[str, np.ndarray]:
    """Group -> array runs x episodes of steps (runs sorted by seed)."""
    groups: dict[str, list[RunResult]] = {}
    for r in results:
        groups.setdefault(r.spec.group, []).append(r)
    return {g: np.array([r.steps_per_episode for r in sorted(rs, key=lambda r: r.spec.seed)],
                        dtype=float)
            for g, rs in groups.items()}


#: Episodes whose moving mean decides "a good policy" (`pushes_to_good_policy`).
GOOD_POLICY_WINDOW = 5


def pushes_to_good_policy(steps: list[int], window: int = GOOD_POLICY_WINDOW,
                          threshold: float = GOOD_POLICY_STEPS) -> float:
    """Real pushes until the moving mean of `window` episodes first falls to `threshold`
    (counting every push of those episodes); NaN if it never does."""
    s = np.asarray(steps, dtype=float)
    for end in range(window, len(s) + 1):
        if s[end - window:end].mean() <= threshold:
            return float(s[:end].sum())
    return math.nan


def write_csv(results: list[RunResult], path: Path) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["experiment", "group", "learner", "seed", "episode", "steps", "reached_goal"])
        for r in sorted(results, key=lambda r: (r.spec.group, r.spec.seed)):
            for k, (steps, reached) in enumerate(zip(r.steps_per_episode, r.reached_goal), 1):
                w.writerow([r.spec.experiment, r.spec.group, r.spec.learner, r.spec.seed, k,
                            steps, int(reached)])


def _long_push_mm(results: list[RunResult]) -> float | None:
    """The long push every run made (mm), or None if they differ."""
    from ..config import Config
    default = Config().push.long_push_mm
    lengths = {float(r.spec.overrides.get("push_long_push_mm", default)) for r in results}
    return lengths.pop() if len(lengths) == 1 else None


def _paper_at(results: list[RunResult], group: str) -> dict[str, tuple[float, float]]:
    """The paper's STM-Q figures (Fig. 7) to draw beside `group`'s curve, where the runs
    pushed as the paper did at one of its lengths (the default, 1 mm); none otherwise."""
    length = _long_push_mm(results)
    return {group: PAPER_PUSH_LENGTH[length]} if length in PAPER_PUSH_LENGTH else {}


def _plot_one_panel(experiment: str, results: list[RunResult], path: Path, world: str,
                    title: str, paper_group: str | None = None, paper_label: str = "") -> None:
    """One panel of mean steps per episode, a curve per group, the paper's STM-Q beside
    `paper_group`'s curve if given (`_paper_at`)."""
    plot_curves({"": group_steps(results)}, path, label=GROUP_LABELS[experiment], title=title,
                subtitle=f"learnt {world_phrase(world)}",
                paper={"": _paper_at(results, paper_group)} if paper_group else None,
                paper_label=paper_label)


def plot_epsilon(results: list[RunResult], path: Path, world: str) -> None:
    """Fig. 6: STM-Q's steps per episode for each epsilon, the paper's at its 0.1."""
    _plot_one_panel("epsilon", results, path, world,
                    "STM-Q's steps per episode by exploration rate ε (paper Fig. 6)",
                    "0.1", "paper's STM-Q (Fig. 7, ε = 0.1, L = 1 mm)")


def plot_memory(results: list[RunResult], path: Path, world: str) -> None:
    """STM-Q's steps per episode for each memory size (the paper does not give its own)."""
    _plot_one_panel("memory", results, path, world,
                    "STM-Q's steps per episode by memory size M_max (not in the paper)")


def plot_push_length(results: list[RunResult], path: Path, world: str) -> None:
    """Fig. 7: one panel per learner, a curve per long push length, the paper's figures at
    each length in its colour."""
    by_learner = {learner: group_steps([r for r in results if r.spec.learner == learner])
                  for learner in dict.fromkeys(r.spec.learner for r in results)}
    paper = {name: PAPER_PUSH_LENGTH[float(name)] for groups in by_learner.values()
             for name in groups if float(name) in PAPER_PUSH_LENGTH}
    plot_curves({learner_label(learner): groups for learner, groups in by_learner.items()}, path,
                label=GROUP_LABELS["push-length"],
                title="Steps per episode by long push length L (paper Fig. 7)",
                subtitle=f"learnt {world_phrase(world)}",
                paper={learner_label(learner): paper for learner in by_learner},
                paper_label="paper's STM-Q (Fig. 7) at each L")


def plot_compare(results: list[RunResult], path: Path, world: str) -> None:
    """Fig. 8: each learner's steps per episode, the paper's STM-Q beside ours."""
    _plot_one_panel("compare", results, path, world,
                    "Steps per episode of each learner (paper Fig. 8)",
                    "stmq", "paper's STM-Q (Fig. 7, L = 1 mm)")


#: How many of the last episodes the tables average ("mean of episodes 41-50").
TAIL_EPISODES = 10


def _tail_label(n_episodes: int) -> str:
    """What the tables' mean over the last `TAIL_EPISODES` is of, for runs of `n_episodes`:
    "mean of episodes 41-50", "mean of episodes 1-3" for shorter runs, "episode 1" for one."""
    first = max(1, n_episodes - TAIL_EPISODES + 1)
    return f"mean of episodes {first}-{n_episodes}" if first < n_episodes else f"episode {first}"


def pushes_text(pushes: float) -> str:
    """A count of pushes, or a mean of such counts (a first episode, a run's pushes, pushes to
    a good policy, a budget), as the reports write it: whole, thousands separated ("1,339")."""
    return f"{pushes:,.0f}"


def steps_text(steps: float) -> str:
    """The mean steps of a later episode or of a policy (the 50th episode, the late episodes'
    mean, an optimum) as the reports write them: one decimal ("44.3")."""
    return f"{steps:.1f}"


def _episode_figures(steps: np.ndarray) -> tuple[str, str, str]:
    """First episode, 50th episode ("-" if fewer) and mean of the last `TAIL_EPISODES`, means
    over runs."""
    n_ep = steps.shape[1]
    fiftieth = steps_text(steps[:, 49].mean()) if n_ep >= 50 else "-"
    return (pushes_text(steps[:, 0].mean()), fiftieth,
            steps_text(steps[:, max(0, n_ep - TAIL_EPISODES):].mean()))


def _episode_table(groups: dict[str, np.ndarray], label: str) -> list[str]:
    tail_label = _tail_label(next(iter(groups.values())).shape[1])
    lines = [f"| {label} | runs | first episode | 50th episode | {tail_label} | all pushes |",
             "|---|---|---|---|---|---|"]
    for name, steps in groups.items():
        first, fiftieth, tail = _episode_figures(steps)
        lines.append(f"| {name} | {steps.shape[0]} | {first} | {fiftieth} | {tail} | "
                     f"{pushes_text(steps.sum(axis=1).mean())} |")
    return lines


#: What the `group` column of each experiment's CSV holds, with its unit.
GROUP_COLUMNS = {"epsilon": "the exploration rate ε",
                 "push-length": "the long push length L (mm)",
                 "memory": "STM-Q's memory size M_max (outcomes kept per state-action pair)",
                 "compare": "the learner", "value-map": "the learner"}


def _data_line(name: str) -> str:
    """What the columns of experiment `name`'s CSV (`write_csv`) are, units included."""
    return (f"Data: `{name}.csv`, a row per run and episode: `experiment` is `{name}`, "
            f"`group` is {GROUP_COLUMNS[name]}, "
            "`learner` the learner's name, `seed` the run's seed, `episode` the episode's number "
            "from 1, `steps` its pushes (to the goal, or to the episode cap where "
            "`reached_goal` is 0).")


def report_epsilon(results: list[RunResult], out: Path, world: str = "sim") -> str:
    groups = group_steps(results)
    plot_epsilon(results, out / "epsilon.png", world)
    return "\n".join(["## epsilon: steps per episode for several epsilon (paper Fig. 6)", "",
                      *_episode_table(groups, "epsilon"), "", _data_line("epsilon"), "",
                      "![epsilon](epsilon.png)", ""])


def report_memory(results: list[RunResult], out: Path, world: str = "sim") -> str:
    groups = group_steps(results)
    plot_memory(results, out / "memory.png", world)
    worst = {g: steps[:, max(0, steps.shape[1] - TAIL_EPISODES):].mean(axis=1).max()
             for g, steps in groups.items()}
    lines = ["## memory: STM-Q's memory size M_max (not given by the paper)", "",
             *_episode_table(groups, "M_max"), "",
             f"Worst run, {_tail_label(next(iter(groups.values())).shape[1])}: "
             + ", ".join(f"M_max {g}: {steps_text(w)}" for g, w in worst.items()), "",
             _data_line("memory"), "", "![memory](memory.png)", ""]
    return "\n".join(lines)


def report_push_length(results: list[RunResult], out: Path, world: str = "sim") -> str:
    by_learner = {learner: group_steps([r for r in results if r.spec.learner == learner])
                  for learner in dict.fromkeys(r.spec.learner for r in results)}
    plot_push_length(results, out / "push-length.png", world)
    header = ["L (mm)", "runs"]
    for learner in by_learner:
        paper = ["paper"] if learner == "stmq" else []  # the paper's figures are its learner's
        tail_label = _tail_label(next(iter(by_learner[learner].values())).shape[1])
        header += [f"{learner}: first episode", *paper, "50th episode", *paper, tail_label]
    lines = ["## push-length: first and 50th episode against the long push length (paper Fig. 7)",
             "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    runs = {name: steps.shape[0] for name, steps in next(iter(by_learner.values())).items()}
    for name in sorted(runs, key=float):
        paper_first, paper_50 = PAPER_PUSH_LENGTH[float(name)]
        row = [name, str(runs[name])]
        for learner, groups in by_learner.items():
            first, fiftieth, tail = _episode_figures(groups[name])
            row += ([first, f"{paper_first:,g}", fiftieth, f"{paper_50:g}", tail]
                    if learner == "stmq" else [first, fiftieth, tail])
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join([*lines, "", _data_line("push-length"), "",
                      "![push length](push-length.png)", ""])


def report_compare(results: list[RunResult], out: Path, world: str = "sim") -> str:
    groups = group_steps(results)
    plot_compare(results, out / "compare.png", world)
    lines = ["## compare: every learner (paper Fig. 8)", "",
             f"Pushes to a good policy: real pushes until the mean of {GOOD_POLICY_WINDOW} "
             "consecutive episodes is "
             f"at most {GOOD_POLICY_STEPS} steps (median over runs; runs that never get there "
             "count as not reached).", "",
             f"| learner | runs | first episode | {_tail_label(next(iter(groups.values())).shape[1])} "
             "| all pushes | pushes to a good policy | reached |",
             "|---|---|---|---|---|---|---|"]
    by_group: dict[str, list[RunResult]] = {}
    for r in results:
        by_group.setdefault(r.spec.group, []).append(r)
    for name, steps in groups.items():
        good = [pushes_to_good_policy(r.steps_per_episode) for r in by_group[name]]
        reached = [g for g in good if not math.isnan(g)]
        tail = steps[:, max(0, steps.shape[1] - TAIL_EPISODES):].mean()
        if steps.shape[1] < GOOD_POLICY_WINDOW:  # too few episodes to tell, not "never"
            median, got_there = "-", "-"
        else:
            median = pushes_text(np.median(reached)) if reached else "never"
            got_there = f"{len(reached)}/{len(good)}"
        lines.append(f"| {name} | {steps.shape[0]} | {pushes_text(steps[:, 0].mean())} | "
                     f"{steps_text(tail)} | {pushes_text(steps.sum(axis=1).mean())} | {median} | "
                     f"{got_there} |")
    if next(iter(groups.values())).shape[1] < GOOD_POLICY_WINDOW:
        lines += ["", f"(\"-\": fewer than {GOOD_POLICY_WINDOW} episodes per run, too few to "
                  "tell whether a good policy was reached; run with more `--episodes`.)"]
    return "\n".join([*lines, "", _data_line("compare"), "", "![compare](compare.png)", ""])


def report_value_map(results: list[RunResult], out: Path, world: str = "sim") -> str:
    from drivers.geometry import BenchGeometry

    from ..config import Config
    from ..task import PushTask
    (result,) = results
    config = Config().replace(**result.spec.overrides)  # the world the values were learnt in
    geometry = BenchGeometry.from_design(config.geometry)
    task = PushTask(geometry, config.task)
    v = result.q.max(axis=1)
    image = np.full((geometry.frame_height_px, geometry.frame_width_px), np.nan)
    image[task.state_pixels[:, 1], task.state_pixels[:, 0]] = v
    np.save(out / "value-map.npy", image, allow_pickle=False)
    draw_value_map(image, config, out / "value-map.png",
                   episodes=len(result.steps_per_episode), learner=result.spec.learner,
                   seed=result.spec.seed, world=world)
    return "\n".join(["## value-map: the learnt V(x) over the camera's pixels (paper Fig. 10)", "",
                      f"One STM-Q learning (seed 1, {len(result.steps_per_episode)} episodes), "
                      "log colour scale (white: V = 0 or unreachable); pusher axes in red, green, "
                      "blue, the goal in yellow. The values: value-map.npy (V over the frame's pixels, "
                      "NaN where a pixel is no state).", "",
                      *_value_map_table(task, geometry, v),
                      "", _data_line("value-map"), "", "![value map](value-map.png)", ""])


def draw_value_map(image: np.ndarray, config, path: Path, *, episodes: int, learner: str,
                   seed: int, world: str) -> None:
    """Fig. 10's picture of `image` (V over the frame, NaN where no state), with the pusher
    axes and goal of `config` (a `Config`, the one the values were learnt in)."""
    from drivers.geometry import BenchGeometry

    from ..task import PushTask
    geometry = BenchGeometry.from_design(config.geometry)
    plot_value_map(image, geometry, PushTask(geometry, config.task).goal_px,
                   config.geometry.travel_mm, path,
                   title=r"Learnt values $V(x) = \mathrm{max}_u\, Q(x,u)$ over the camera's "
                         "pixels (paper Fig. 10)",
                   subtitle=f"{learner_label(learner)}, seed {seed}, after {episodes} "
                            f"episode{'s' if episodes != 1 else ''}, learnt {world_phrase(world)}")


#: Pixels whose centre lies within this many px of the edge of the part's reachable disc.
RIM_PX = 3.0


def _value_map_table(task, geometry, v: np.ndarray) -> list[str]:
    """Where the learnt values are: by the barrier (the rim of the reachable disc) and inside."""
    pixels = task.state_pixels.astype(float)
    radius_px = np.hypot(pixels[:, 0] - geometry.centre_px[0], pixels[:, 1] - geometry.centre_px[1])
    rim = radius_px >= geometry.centroid_radius_mm * geometry.px_per_mm - RIM_PX
    lines = ["| pixels | states | with a value (V > 0) | median V of those |", "|---|---|---|---|"]
    for name, where in ((f"within {RIM_PX:g} px of the barrier", rim), ("inside", ~rim)):
        valued = v[where & (v > 0)]
        median = f"{np.median(valued):.3g}" if valued.size else "-"
        lines.append(f"| {name} | {int(where.sum()):,} | {valued.size / max(1, where.sum()):.0%} "
                     f"| {median} |")
    return lines


EXPERIMENTS = {e.name: e for e in (
    Experiment("epsilon", "steps per episode for several epsilon", specs_epsilon, report_epsilon),
    Experiment("push-length", "first and 50th episode by long push length", specs_push_length,
               report_push_length),
    Experiment("memory", "STM-Q memory size", specs_memory, report_memory),
    Experiment("compare", "every learner", specs_compare, report_compare),
    Experiment("value-map", "V(x) of a learnt policy", specs_value_map, report_value_map),
)}

#: Each curve experiment's picture from its runs: (results, PNG path, world).
CURVE_PLOTS = {"epsilon": plot_epsilon, "memory": plot_memory, "push-length": plot_push_length,
               "compare": plot_compare}
