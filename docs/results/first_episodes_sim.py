"""The first episode of STM-Q (Q0 = 0: a random walk from a uniform start) on the simulator
itself, 30 seeds at long pushes of 0.4 and 1 mm: the README's "simulator, 30 random walks"
column. Run from the repository root:

    .venv/bin/python docs/results/first_episodes_sim.py [RUNS]

It writes docs/results/first-episodes-sim.csv (length, seed, first-episode pushes) and prints
the mean and its standard error per length. About 2 minutes on 2 cores.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np

from microbench.experiments import LocalExecutor, RunSpec, run_learning

LENGTHS_MM = (0.4, 1.0)


def main(runs: int = 30) -> None:
    specs = [RunSpec("first-episode", f"{length:g}", "stmq", seed, 1,
                     {"push_long_push_mm": length})
             for length in LENGTHS_MM for seed in range(1, runs + 1)]
    results = [None] * len(specs)
    with LocalExecutor() as executor:
        for index, result in executor.imap(run_learning, specs):
            results[index] = result
    out = Path(__file__).with_name("first-episodes-sim.csv")
    with open(out, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["long_push_mm", "seed", "first_episode_pushes"])
        for r in results:
            writer.writerow([r.spec.group, r.spec.seed, r.steps_per_episode[0]])
    for length in LENGTHS_MM:
        firsts = np.array([r.steps_per_episode[0] for r in results
                           if r.spec.group == f"{length:g}"])
        sd = firsts.std(ddof=1)
        print(f"L = {length:g} mm: {firsts.mean():,.0f} ± {sd / np.sqrt(firsts.size):,.0f} pushes "
              f"(mean ± standard error of {firsts.size} first episodes; sd {sd:,.0f}, "
              f"median {np.median(firsts):,.0f})")
    print(f"wrote {out}")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 30)
