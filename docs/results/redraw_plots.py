"""Draw the README's experiment pictures again from the data beside them, running nothing.
Run from the repository root (a second or two per picture):

    .venv/bin/python docs/results/redraw_plots.py

It writes, with the code that `microbench experiment` plots with (microbench.experiments.plots):

- epsilon-model-world.png from epsilon-model-world.csv (Fig. 6, model world);
- push-length.png from push-length-model-world.csv (Fig. 7, model world);
- compare.png from compare-model-world.csv and compare-sim.png from compare-sim.csv (Fig. 8);
- efficiency.png from efficiency.csv and efficiency-runs.csv;
- value-map.png from value-map.npy (Fig. 10: STM-Q, seed 1, 50 episodes on the simulator).

tuning_tradeoff.py draws tuning-tradeoff.png; docs/rerun_screenshot.py and
`microbench sim --snapshot` the two pictures in docs/.
"""

from __future__ import annotations

from pathlib import Path

from microbench.experiments.plots import redraw_curves, redraw_efficiency, redraw_value_map

HERE = Path(__file__).resolve().parent
#: picture -> (its CSV, the world its runs learnt in)
CURVES = {"epsilon-model-world.png": ("epsilon-model-world.csv", "model"),
          "push-length.png": ("push-length-model-world.csv", "model"),
          "compare.png": ("compare-model-world.csv", "model"),
          "compare-sim.png": ("compare-sim.csv", "sim")}


def main() -> None:
    for png, (data, world) in CURVES.items():
        redraw_curves(HERE / data, HERE / png, world)
        print(f"wrote {HERE / png} from {data}")
    redraw_efficiency(HERE / "efficiency.csv", HERE / "efficiency-runs.csv",
                      HERE / "efficiency.png")
    print(f"wrote {HERE / 'efficiency.png'} from efficiency.csv and efficiency-runs.csv")
    redraw_value_map(HERE / "value-map.npy", HERE / "value-map.png", episodes=50)
    print(f"wrote {HERE / 'value-map.png'} from value-map.npy")


if __name__ == "__main__":
    main()
