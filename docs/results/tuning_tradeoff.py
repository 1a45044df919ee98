"""The trade-off of the tuning passes in one picture: for each simulator setting screened,
the first-episode rise from L = 0.4 to 0.2 mm (x) against STM-Q's late episodes at 0.4 mm
(mean of episodes 41-50, y), beside the paper's point and the 25-70 band. A setting that met
the issue's criteria would sit right of the rise line and inside the band. Run from the
repository root:

    .venv/bin/python docs/results/tuning_tradeoff.py

It reads docs/results/tuning-tradeoff.csv (figures transcribed from docs/sim-tuning.md, each
row naming its pass) and writes docs/results/tuning-tradeoff.png.
"""

from __future__ import annotations

import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

HERE = Path(__file__).resolve().parent
PAPER = {"first_0.2": 83157.0, "first_0.4": 1875.8, "episode_50_0.4": 41.95}
MARKERS = {"physics fixed": ("D", "tab:purple"), "adhesion fixed": ("o", "tab:blue"), "release step only": ("s", "tab:gray"),
           "before the fix": ("^", "tab:gray")}


#: Where a point's number may go, in points from it, tried in order until it is clear of the
#: numbers already placed.
LABEL_OFFSETS = ((5, 4), (5, -12), (-13, 4), (-13, -12), (8, 12), (-16, 12), (-4, 10),
                 (-4, -16))


def _place_number(ax, text: str, xy: tuple[float, float], placed: list, dots: list) -> None:
    """Write a point's number beside it where it overlaps no number placed before and no
    other point (`dots`, in display coordinates)."""
    x, y = ax.transData.transform(xy)
    points = ax.figure.dpi / 72

    def clear(where) -> bool:
        centre = (where[0] + 4 * points, where[1] + 4 * points)  # the number's middle
        return (all(abs(where[0] - u) > 14 * points or abs(where[1] - v) > 11 * points
                    for u, v in placed)
                and all(abs(centre[0] - u) > 9 * points or abs(centre[1] - v) > 8 * points
                        for u, v in dots if (u, v) != (x, y)))
    dx, dy = next(((dx, dy) for dx, dy in LABEL_OFFSETS
                   if clear((x + dx * points, y + dy * points))), LABEL_OFFSETS[0])
    placed.append((x + dx * points, y + dy * points))
    ax.annotate(text, xy, textcoords="offset points", xytext=(dx, dy), fontsize=9)


def main() -> None:
    with open(HERE / "tuning-tradeoff.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    fig, (ax, key) = plt.subplots(1, 2, figsize=(12, 6.2), gridspec_kw={"width_ratios": [2.0, 1]})
    ax.axhspan(25, 70, color="tab:green", alpha=0.12, label="late-episode band, 25-70 steps")
    ax.set_xscale("log")
    ax.set_xlim(1, 100)
    ax.set_ylim(0, 300)
    shown = set()
    lines = []
    points = []
    for number, row in enumerate(rows, start=1):
        rise = float(row["first_episode_0.2mm"]) / float(row["first_episode_0.4mm"])
        late = float(row["episodes_41_50_at_0.4mm"])
        marker, colour = MARKERS[row["physics"]]
        label = None if row["physics"] in shown else f"simulator settings ({row['physics']})"
        shown.add(row["physics"])
        ax.scatter(rise, late, marker=marker, color=colour, s=60 if number == 1 else 40,
                   label=label, zorder=3)
        points.append((str(number), (rise, late)))
        when = row["pass"] if " " in row["pass"] else f"{row['pass']} pass"
        lines.append(f"{number:>2}  {row['setting']} ({when})")
    placed: list = []
    dots = [tuple(ax.transData.transform(xy)) for _, xy in points]
    for text, xy in points:
        _place_number(ax, text, xy, placed, dots)
    paper_rise = PAPER["first_0.2"] / PAPER["first_0.4"]
    ax.scatter(paper_rise, PAPER["episode_50_0.4"], marker="*", s=200, color="tab:red",
               edgecolor="k", linewidth=0.6, label="paper (Fig. 7; y: its 50th episode)", zorder=4)
    ax.axvline(10, color="tab:red", linestyle=":", linewidth=1)
    ax.text(10.5, 10, "a sharp rise: 10x and more", color="tab:red", fontsize=9)
    ax.set_xticks([1, 2, 5, 10, 20, 50, 100], labels=["1", "2", "5", "10", "20", "50", "100"])
    ax.minorticks_off()
    ax.set_xlabel("first episode at 0.2 mm / first episode at 0.4 mm (random walk; x times)")
    ax.set_ylabel("STM-Q at 0.4 mm: mean steps (pushes) of episodes 41-50")
    ax.set_title(f"{len(rows)} simulator settings screened: first-episode rise against late "
                 "episodes")
    ax.legend(loc="upper right", fontsize=9)
    key.axis("off")
    key.text(0, 1, "\n".join(lines), va="top", fontsize=9, family="monospace",
             transform=key.transAxes)
    fig.tight_layout()
    out = HERE / "tuning-tradeoff.png"
    fig.savefig(out, dpi=110, bbox_inches="tight")
    print(f"wrote {out} ({len(rows)} settings)")


if __name__ == "__main__":
    main()
