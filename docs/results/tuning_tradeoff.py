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


def main() -> None:
    with open(HERE / "tuning-tradeoff.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    fig, (ax, key) = plt.subplots(1, 2, figsize=(11, 5.5), gridspec_kw={"width_ratios": [2.2, 1]})
    ax.axhspan(25, 70, color="tab:green", alpha=0.12, label="late-episode band, 25-70 steps")
    shown = set()
    lines = []
    for number, row in enumerate(rows, start=1):
        rise = float(row["first_episode_0.2mm"]) / float(row["first_episode_0.4mm"])
        late = float(row["episodes_41_50_at_0.4mm"])
        marker, colour = MARKERS[row["physics"]]
        label = None if row["physics"] in shown else f"simulator settings ({row['physics']})"
        shown.add(row["physics"])
        ax.scatter(rise, late, marker=marker, color=colour, s=40, label=label, zorder=3)
        ax.annotate(str(number), (rise, late), textcoords="offset points", xytext=(4, 3),
                    fontsize=8)
        when = row["pass"] if " " in row["pass"] else f"{row['pass']} pass"
        lines.append(f"{number:>2}  {row['setting']} ({when})")
    paper_rise = PAPER["first_0.2"] / PAPER["first_0.4"]
    ax.scatter(paper_rise, PAPER["episode_50_0.4"], marker="*", s=160, color="tab:red",
               label="paper (50th episode)", zorder=4)
    ax.axvline(10, color="tab:red", linestyle=":", linewidth=1)
    ax.text(10.5, 10, "a sharp rise: 10x and more", color="tab:red", fontsize=8)
    ax.set_xscale("log")
    ax.set_xticks([1, 2, 5, 10, 20, 50, 100], labels=["1", "2", "5", "10", "20", "50", "100"])
    ax.minorticks_off()
    ax.set_ylim(0, 300)
    ax.set_xlabel("first episode at 0.2 mm / first episode at 0.4 mm (random walk)")
    ax.set_ylabel("STM-Q at 0.4 mm: mean steps of episodes 41-50")
    ax.set_title("Settings screened: first-episode rise against late episodes")
    ax.legend(loc="upper right", fontsize=8)
    key.axis("off")
    key.text(0, 1, "\n".join(lines), va="top", fontsize=8, family="monospace",
             transform=key.transAxes)
    fig.tight_layout()
    out = HERE / "tuning-tradeoff.png"
    fig.savefig(out, dpi=110)
    print(f"wrote {out} ({len(rows)} settings)")


if __name__ == "__main__":
    main()
