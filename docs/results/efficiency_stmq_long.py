"""STM-Q given six times the efficiency experiment's budget: 300,000 pushes on seed 1, its
greedy policy evaluated every 2,500 pushes (the README's "Given 300,000 pushes on seed 1").
Run from the repository root:

    .venv/bin/python docs/results/efficiency_stmq_long.py [CACHE_DIR]

The dense model is built into CACHE_DIR (default out/efficiency-long; about a minute, then
cached). Writes docs/results/efficiency-stmq-300k.csv (pushes, mean steps of the greedy policy,
the optimum) and prints the best evaluation. About 6-8 minutes on one core.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from microbench.experiments import LocalExecutor
from microbench.experiments.efficiency import run_efficiency_experiment

BUDGET_PUSHES = 300_000
EVAL_EVERY = 2_500


def main(cache_dir: str = "out/efficiency-long") -> None:
    out = Path(cache_dir)
    out.mkdir(parents=True, exist_ok=True)
    with LocalExecutor(workers=1) as executor:
        summary = run_efficiency_experiment(runs=1, out=out, executor=executor, progress=True,
                                            eval_every=EVAL_EVERY, max_pushes=BUDGET_PUSHES,
                                            learners=("stmq",))
    (result,) = summary["results"]
    pushes, best = min(result["curve"], key=lambda point: point[1])
    optimum = summary["optimum"]
    kept = Path(__file__).with_name("efficiency-stmq-300k.csv")
    shutil.copyfile(out / "efficiency.csv", kept)
    print(f"stmq, seed 1, {result['pushes']:,} pushes: best greedy policy {best:.1f} mean steps "
          f"at {pushes:,} pushes ({best / optimum:.2f} times the optimum {optimum:.2f}); "
          f"within 10 %: {result['pushes_to_near_optimal'] or 'never'}")
    print(f"wrote {kept}")


if __name__ == "__main__":
    main(*sys.argv[1:2])
