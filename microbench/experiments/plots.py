"""The experiments' pictures: learning curves (paper Fig. 6, 7, 8 and the memory sizes), the
value map (Fig. 10) and the efficiency curves, all drawn alike.

Each picture says in its title what it shows and where it was learnt (the simulator, or its
empirical model with `--world model`), names learners and settings as the README does
(`stmq (STM-Q, the paper's)`, `ε = 0.1`, `L = 0.4 mm`), gives its axes' units, shades the
spread over runs around a mean, and draws the paper's figures where it compares with them.
Colours are Okabe and Ito's palette, told apart with the common colour-vision deficiencies; a
learner keeps its colour (and line style) in every picture.

The pictures can be drawn again without running anything: the curves from an experiment's CSV
(`redraw_curves`), the value map from its `.npy` (`redraw_value_map`), the efficiency curves
from its two CSVs (`redraw_efficiency`).
"""

from __future__ import annotations

import contextlib
import csv
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

import numpy as np

from .runs import RunResult, RunSpec

#: Okabe and Ito's colours (less their yellow, too pale on white), for settings in order.
PALETTE = ("#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9", "#000000")
#: Each learner's colour, line style and width, the same in every picture.
LEARNER_STYLES = {
    "stmq": ("#0072B2", "-", 2.0),
    "qlearning": ("#E69F00", "--", 1.6),
    "dynaq": ("#009E73", "-.", 1.6),
    "prioritized": ("#56B4E9", ":", 2.0),
    "stmq-mbie": ("#CC79A7", "-", 1.4),
    "stmq-goal": ("#000000", (0, (6, 2, 1, 2, 1, 2)), 1.2),
    "stmq-local": ("#D55E00", "-", 2.0),
}
#: What each learner is, as the README's experiments table says.
LEARNER_NAMES = {
    "stmq": "STM-Q, the paper's",
    "stmq-reference": "STM-Q in plain Python",
    "qlearning": "Q-learning",
    "dynaq": "Dyna-Q",
    "prioritized": "prioritized sweeping",
    "stmq-mbie": "STM-Q + MBIE-EB",
    "stmq-goal": "goal-directed STM-Q",
    "stmq-local": "STM-Q with a local model",
}
#: Where an experiment's runs learnt, for the pictures' subtitles.
WORLD_PHRASES = {"sim": "on the simulator",
                 "model": "on the model world (--world model: the simulator's empirical model)"}
#: How each experiment's groups are named in a legend.
GROUP_LABELS: dict[str, Callable[[str], str]] = {
    "epsilon": lambda g: f"ε = {g}",
    "memory": lambda g: f"M_max = {g}",
    "push-length": lambda g: f"L = {g} mm",
    "compare": lambda g: learner_label(g),
}
PAPER_MARKER = dict(marker="*", markersize=15, markeredgecolor="k", markeredgewidth=0.9,
                    linestyle="none", zorder=5)
#: The paper's episodes whose figures are drawn (Fig. 7: the first and the 50th).
PAPER_EPISODES = (1, 50)
FONT = {"font.size": 11, "axes.titlesize": 12, "axes.labelsize": 11, "legend.fontsize": 10,
        "xtick.labelsize": 10, "ytick.labelsize": 10, "figure.titlesize": 13}


def learner_label(name: str) -> str:
    """`stmq (STM-Q, the paper's)`: the name to type, and what it is."""
    return f"{name} ({LEARNER_NAMES[name]})" if name in LEARNER_NAMES else name


def world_phrase(world: str) -> str:
    """Where the runs learnt, for a subtitle ("on the simulator")."""
    return WORLD_PHRASES.get(world, f"on the {world} world")


@contextlib.contextmanager
def _pyplot() -> Iterator[object]:
    """matplotlib's pyplot on the Agg backend, with this module's font sizes."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    with plt.rc_context(FONT):
        yield plt


def _style(name: str, index: int) -> tuple[str, object, float]:
    """A learner's own colour, line style and width; other groups take the palette in order."""
    return LEARNER_STYLES.get(name, (PALETTE[index % len(PALETTE)], "-", 1.7))


def mean_and_band(steps: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Mean over runs (rows) of each episode, and the band of ± 1 standard error around it
    (None for a single run: no spread to show). The band is clipped at 1 step, the shortest an
    episode can be, so that it stays on a log axis."""
    mean = steps.mean(axis=0)
    if steps.shape[0] < 2:
        return mean, None, None
    error = steps.std(axis=0, ddof=1) / np.sqrt(steps.shape[0])
    return mean, np.maximum(mean - error, 1.0), mean + error


def plot_curves(panels: Mapping[str, Mapping[str, np.ndarray]], path: Path, *, title: str,
                subtitle: str, label: Callable[[str], str] = str,
                paper: Mapping[str, Mapping[str, tuple[float, float]]] | None = None,
                paper_label: str = "paper's STM-Q (Fig. 7)") -> None:
    """Mean steps per episode (log scale), ± 1 standard error shaded, one panel per title of
    `panels` (group -> runs x episodes of steps), side by side, sharing one legend below.
    `paper[panel][group]` = (first, 50th episode) draws the paper's figures as stars in that
    group's colour (the 50th only for runs of 50 episodes or more), `paper_label` their legend
    (the episodes drawn are added)."""
    with _pyplot() as plt:
        width_in = 7.6 if len(panels) == 1 else 5.0 * len(panels) + 1.0
        fig, axes = plt.subplots(1, len(panels), figsize=(width_in, 5.2), dpi=110, sharey=True,
                                 squeeze=False, layout="constrained")
        handles: dict[str, object] = {}
        for ax, (panel, groups) in zip(axes[0], panels.items()):
            for handle in _draw_panel(ax, groups, label, (paper or {}).get(panel, {}), paper_label):
                handles.setdefault(handle.get_label(), handle)
            if len(panels) > 1:
                ax.set_title(panel)
        runs = {steps.shape[0] for groups in panels.values() for steps in groups.values()}
        over = (f"mean of {_runs_text(runs)}, shaded ± 1 standard error" if max(runs) > 1
                else "1 run")
        fig.suptitle(f"{title}\n" + _lines([subtitle, over], width_in))
        _legend_below(fig, list(handles.values()))
        fig.savefig(path, bbox_inches="tight")
        plt.close(fig)


def _legend_below(fig, handles: list) -> None:
    """One legend for the whole figure, below its panels, in as many columns as fit across."""
    renderer = fig.canvas.get_renderer()
    for ncol in range(len(handles), 0, -1):
        legend = fig.legend(handles=handles, loc="outside lower center", frameon=False, ncol=ncol)
        if ncol == 1 or legend.get_window_extent(renderer).width <= 0.97 * fig.bbox.width:
            return
        legend.remove()


def _lines(parts: list[str], width_in: float, font_pt: float = 12.0) -> str:
    """`parts` joined by ", " on one line where they fit across `width_in` inches at
    `font_pt`, each on its own line otherwise."""
    line = ", ".join(parts)
    return line if len(line) * 0.58 * font_pt <= width_in * 72 else "\n".join(parts)


def _runs_text(runs: set[int]) -> str:
    """ "20 runs", "1 run", or "1-20 runs" when the groups differ."""
    low, high = min(runs), max(runs)
    count = f"{low}" if low == high else f"{low}-{high}"
    return f"{count} run" + ("" if high == 1 else "s")


def _draw_panel(ax, groups: Mapping[str, np.ndarray], label: Callable[[str], str],
                paper: Mapping[str, tuple[float, float]], paper_label: str) -> list:
    """One panel of `plot_curves`: a curve and its band per group, the paper's stars, axes;
    returns the legend's handles."""
    from matplotlib.lines import Line2D
    from matplotlib.ticker import MaxNLocator
    handles = []
    n_episodes = 1
    for index, (name, steps) in enumerate(groups.items()):
        colour, line_style, width = _style(name, index)
        episodes = np.arange(1, steps.shape[1] + 1)
        n_episodes = max(n_episodes, steps.shape[1])
        mean, low, high = mean_and_band(steps)
        (line,) = ax.plot(episodes, mean, color=colour, ls=line_style, lw=width,
                          label=label(name))
        handles.append(line)
        if low is not None:
            ax.fill_between(episodes, low, high, color=colour, alpha=0.13, lw=0)
        if name in paper:
            shown = [(e, v) for e, v in zip(PAPER_EPISODES, paper[name]) if e <= steps.shape[1]]
            ax.plot(*zip(*shown), color=colour, **PAPER_MARKER)
    if paper:
        drawn = [str(e) for e in PAPER_EPISODES if e <= n_episodes]
        which = f"episode{'s' if len(drawn) > 1 else ''} {', '.join(drawn)}"
        handles.append(Line2D([], [], color="white", **{**PAPER_MARKER, "zorder": 1},
                              label=f"{paper_label}: {which}"))
    ax.set_yscale("log")
    ax.set_xlabel("episode")
    ax.set_ylabel("steps to the goal (pushes)")
    ax.yaxis.set_tick_params(labelleft=True)  # also beside a second panel, whose y it shares
    ax.xaxis.set_major_locator(MaxNLocator(integer=True, steps=[1, 2, 5, 10]))
    ax.set_xlim(0, n_episodes + 1)  # room for the paper's stars at the first and last
    ax.grid(True, which="both", alpha=0.3)
    return handles


def plot_value_map(image: np.ndarray, geometry, goal_px: tuple[int, int], travel_mm: float,
                   path: Path, *, title: str, subtitle: str) -> None:
    """V(x) over the camera's pixels (`image`: NaN where a pixel is no state) on a log colour
    scale, white where V = 0 or no state, inside the outline of the states; each pusher's axis
    over its travel, numbered at its home as in `microbench sim --snapshot`, and the goal."""
    from matplotlib.colors import LogNorm

    from ..overlay import PUSHER_COLOURS_BGR
    with _pyplot() as plt:
        fig, ax = plt.subplots(figsize=(6.6, 6.4), dpi=110)
        positive = image[np.isfinite(image) & (image > 0)]
        low = max(float(positive.min()), 1e-12) if positive.size else 1e-12
        high = max(float(positive.max()), 1.0) if positive.size else 1.0
        shown = ax.imshow(np.where(image > 0, image, np.nan), cmap="viridis", origin="upper",
                          norm=LogNorm(vmin=low, vmax=high), interpolation="nearest")
        for i, axis in enumerate(geometry.pushers):
            b, g, r = PUSHER_COLOURS_BGR[i % len(PUSHER_COLOURS_BGR)]
            colour = (r / 255, g / 255, b / 255)
            home = axis.tip_px(0.0, geometry.px_per_mm)
            end = axis.tip_px(travel_mm, geometry.px_per_mm)
            ax.plot([home[0], end[0]], [home[1], end[1]], color=colour, lw=1.2,
                    label=f"pusher {i}'s axis")
            ax.annotate(str(i), home, xytext=(3, 3), textcoords="offset points", color=colour,
                        fontsize=11, fontweight="bold")
        reach = geometry.centroid_radius_mm * geometry.px_per_mm + 0.5  # to the pixels' edges
        angle = np.linspace(0.0, 2 * np.pi, 361)
        ax.plot(geometry.centre_px[0] + reach * np.cos(angle),
                geometry.centre_px[1] + reach * np.sin(angle), color="0.6", lw=0.8,
                label="outline of the states (where the part's centre goes)")
        ax.plot(*goal_px, marker="s", color="yellow", markersize=7, markeredgecolor="k",
                linestyle="none", label=f"goal pixel {tuple(int(v) for v in goal_px)}")
        ax.set_xlim(-0.5, geometry.frame_width_px - 0.5)
        ax.set_ylim(geometry.frame_height_px - 0.5, -0.5)
        ax.set_xlabel("x (px)")
        ax.set_ylabel("y (px)")
        ax.set_title(f"{title}\n{subtitle}", fontsize=11)
        bar = fig.colorbar(shown, ax=ax, fraction=0.046, pad=0.03)
        ticks = [t for t in (0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0) if low <= t <= high]
        bar.set_ticks(ticks, labels=[f"{t:g}" for t in ticks])
        bar.set_label("V(x), log scale (white: V = 0, or not a state)")
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2, frameon=False,
                  fontsize=9)
        fig.tight_layout()
        fig.savefig(path, bbox_inches="tight")
        plt.close(fig)


def plot_efficiency(results: list[dict], optimum: float, path: Path) -> None:
    """One panel per learner, on shared log axes: its greedy policy's mean pushes to the goal
    against the real pushes made, each run thin and their mean thick. A run stops once it is
    within 10 % of the optimum; its policy then stays as it was, so its last value is carried
    to the end of the longest run, and a dot marks where it got there."""
    order = {name: i for i, name in enumerate(LEARNER_STYLES)}
    learners = sorted({r["learner"] for r in results if r["curve"]},
                      key=lambda n: (order.get(n, len(order)), n))
    columns = min(3, max(1, len(learners)))
    rows = -(-(len(learners) + 1) // columns)  # and a cell for the legend
    with _pyplot() as plt:
        fig, axes = plt.subplots(rows, columns, figsize=(3.1 * columns + 0.6, 2.9 * rows + 0.9),
                                 dpi=110, sharex=True, sharey=True, squeeze=False,
                                 layout="constrained")
        cells = list(axes.flat)
        runs = set()
        for index, (ax, learner) in enumerate(zip(cells, learners)):
            mine = [r for r in results if r["learner"] == learner and r["curve"]]
            runs.add(len(mine))
            _efficiency_panel(ax, learner, index, mine, optimum)
        for ax in cells[len(learners):]:
            ax.axis("off")
        for index in range(len(learners)):  # the lowest panel of each column keeps its x
            if index + columns >= len(learners):
                cells[index].xaxis.set_tick_params(labelbottom=True)
        _efficiency_legend(cells[len(learners)] if len(learners) < len(cells) else None,
                           fig, optimum)
        count = _runs_text(runs) if runs else "no runs"
        fig.suptitle("How soon each learner's greedy policy gets near the optimum\n" + _lines(
            ["learnt on the simulator", "each policy evaluated exactly on its empirical model",
             f"{count} per learner"], 3.1 * columns + 0.6))
        fig.supxlabel("real pushes made while learning")
        fig.supylabel("greedy policy: mean pushes to the goal")
        fig.savefig(path, bbox_inches="tight")
        plt.close(fig)


def _efficiency_panel(ax, learner: str, index: int, runs: list[dict], optimum: float) -> None:
    """One learner's runs (thin), their mean (thick), the dots of those within 10 %, and the
    optimum and its 10 % line."""
    from matplotlib.ticker import LogLocator
    colour = _style(learner, index)[0]
    longest = max((r["curve"] for r in runs), key=len)
    pushes = [p for p, _ in longest]
    values = np.array([[m for _, m in r["curve"]]
                       + [r["curve"][-1][1]] * (len(longest) - len(r["curve"])) for r in runs])
    for run in values:
        ax.plot(pushes, run, color=colour, lw=0.7, alpha=0.45)
    ax.plot(pushes, values.mean(axis=0), color=colour, lw=2.0)
    reached = [(r["pushes_to_near_optimal"], r["curve"][-1][1]) for r in runs
               if r["pushes_to_near_optimal"]]
    if reached:
        ax.plot(*zip(*reached), "o", ms=6, color=colour, markeredgecolor="k", zorder=4)
    ax.axhline(optimum, color="0.3", lw=1.1, ls="--")
    ax.axhline(1.1 * optimum, color="0.3", lw=0.9, ls=":")
    ax.set_yscale("log")
    ax.yaxis.set_major_locator(LogLocator(subs=(1, 2, 5)))
    ax.yaxis.set_major_formatter(lambda y, _pos: f"{y:g}")
    ax.set_title(learner_label(learner), fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.xaxis.set_major_formatter(lambda x, _pos: f"{x / 1000:g}k" if x else "0")


def _efficiency_legend(ax, fig, optimum: float) -> None:
    """What the lines and dots are, in the free cell `ax` (or below the panels if none)."""
    from matplotlib.lines import Line2D
    handles = [Line2D([], [], color="0.2", lw=0.7, alpha=0.6, label="one run"),
               Line2D([], [], color="0.2", lw=2.0, label="mean of the runs"),
               Line2D([], [], color="0.3", marker="o", ms=6, markeredgecolor="k", ls="none",
                      label="a run within 10 %\n(kept from there on)"),
               Line2D([], [], color="0.3", lw=1.1, ls="--",
                      label=f"optimum ({optimum:.2f} pushes)"),
               Line2D([], [], color="0.3", lw=0.9, ls=":", label="optimum + 10 %")]
    if ax is None:
        fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), frameon=False)
    else:
        ax.legend(handles=handles, loc="center", frameon=False)


# --- drawing again from the written data ----------------------------------------------------
#: The columns `results_from_csv` reads (`definitions.write_csv` writes them).
_RUN_COLUMNS = ("experiment", "group", "learner", "seed", "episode", "steps", "reached_goal")


def results_from_csv(path: Path) -> list[RunResult]:
    """The learning runs an experiment's CSV holds (`definitions.write_csv`), in the order the
    experiment makes them: learners as `LEARNER_STYLES`, groups by value, seeds."""
    runs: dict[tuple[str, str, str, int], list[tuple[int, int, bool]]] = {}
    with Path(path).open(newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in _RUN_COLUMNS if c not in (reader.fieldnames or ())]
        if missing:
            raise ValueError(f"{path}: not an experiment's runs CSV (no column "
                             f"{', '.join(missing)}); give the CSV of epsilon, memory, "
                             "push-length or compare")
        for row in reader:
            key = (row["experiment"], row["group"], row["learner"], int(row["seed"]))
            runs.setdefault(key, []).append((int(row["episode"]), int(row["steps"]),
                                             row["reached_goal"] == "1"))
    order = {name: i for i, name in enumerate(LEARNER_STYLES)}

    def rank(key):
        experiment, group, learner, seed = key
        value = _number(group)
        return (order.get(learner, len(order)), learner, value is None,
                order.get(group, len(order)) if value is None else value, group, seed)

    results = []
    for key in sorted(runs, key=rank):
        experiment, group, learner, seed = key
        episodes = sorted(runs[key])
        results.append(RunResult(spec=RunSpec(experiment, group, learner, seed, len(episodes)),
                                 steps_per_episode=[s for _, s, _ in episodes],
                                 reached_goal=[r for _, _, r in episodes], q_sha256="",
                                 wall_s=0.0))
    return results


def _number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def redraw_curves(csv_path: Path, png_path: Path, world: str = "sim") -> None:
    """Draw an experiment's picture again from its CSV (epsilon, memory, push-length, compare),
    as the experiment draws it, for runs that learnt in `world` ("sim" or "model")."""
    from .definitions import CURVE_PLOTS
    results = results_from_csv(csv_path)
    if not results:
        raise ValueError(f"{csv_path}: no runs in it")
    experiment = results[0].spec.experiment
    if experiment not in CURVE_PLOTS:
        raise ValueError(f"{csv_path}: runs of {experiment}, which has no learning-curve "
                         f"picture (those of {', '.join(CURVE_PLOTS)} have; the value map "
                         "redraws from its .npy: redraw_value_map)")
    CURVE_PLOTS[experiment](results, Path(png_path), world)


def redraw_value_map(npy_path: Path, png_path: Path, *, episodes: int, learner: str = "stmq",
                     seed: int = 1, world: str = "sim") -> None:
    """Draw the value map again from its `.npy` (the default geometry and goal)."""
    from ..config import Config
    from .definitions import draw_value_map
    draw_value_map(np.load(npy_path, allow_pickle=False), Config(), Path(png_path),
                   episodes=episodes, learner=learner, seed=seed, world=world)


def redraw_efficiency(curve_csv: Path, runs_csv: Path, png_path: Path) -> None:
    """Draw the efficiency picture again from `efficiency.csv` (every evaluation) and
    `efficiency-runs.csv` (each run's pushes to within 10 %)."""
    results: dict[tuple[str, int], dict] = {}
    optimum = float("nan")
    with Path(runs_csv).open(newline="") as f:
        for row in csv.DictReader(f):
            reached = row["pushes_to_near_optimal"]
            results[(row["learner"], int(row["seed"]))] = {
                "learner": row["learner"], "seed": int(row["seed"]), "curve": [],
                "pushes_to_near_optimal": int(reached) if reached else None}
    with Path(curve_csv).open(newline="") as f:
        for row in csv.DictReader(f):
            key = (row["learner"], int(row["seed"]))
            if key not in results:
                raise ValueError(f"{curve_csv}: run {key[0]}/seed{key[1]} is not in {runs_csv}")
            results[key]["curve"].append((int(row["pushes"]), float(row["mean_steps_to_goal"])))
            optimum = float(row["optimum"])
    plot_efficiency(list(results.values()), optimum, Path(png_path))
