"""The `microbench` command line. Each command's help says what it does; with `--json` the
last line of standard output is one JSON object (progress goes to standard error)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from .config import ConfigError, config_docs, load_config
from .calibrate import calibrate
from .camera_cmd import camera
from .devices_cmd import devices
from .replay_cmd import replay
from .view_cmd import rerun_options, rerun_sinks, view


def _fail(message: str) -> None:
    click.echo(f"error: {message}", err=True)
    sys.exit(2)


def _load(config_path: str | None, **overrides):
    try:
        config = load_config(config_path)
        return config.replace(**overrides)
    except (ConfigError, ValueError) as exc:
        _fail(str(exc))


def _progress_bar(total: int, unit: str, quiet: bool):
    from tqdm import tqdm
    return tqdm(total=total, unit=unit, file=sys.stderr, disable=quiet or None,
                dynamic_ncols=True, leave=False)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="microbench")
def main() -> None:
    """Reinforcement learning on a micropositioning push bench (real, sim, hil, replay)."""


@main.command()
@click.option("--config", "config_path", type=click.Path(dir_okay=False), help="TOML configuration file.")
@click.option("--pushes", type=click.IntRange(1), default=1000, show_default=True, help="Random pushes to make.")
@click.option("--seed", type=click.IntRange(0), default=None, help="Seed (default: the configuration's).")
@click.option("--snapshot", type=click.Path(dir_okay=False), help="Write a PNG of the last frame with overlays.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object as the last line.")
def sim(config_path, pushes, seed, snapshot, as_json):
    """Random pushes on the simulated bench: throughput, misses, states visited."""
    from .random_pushes import run_random_pushes
    config = _load(config_path, seed=seed)
    if config.backend != "sim":
        config = config.replace(backend="sim")
    bar = _progress_bar(pushes, "push", quiet=as_json)
    done = [0]

    def progress(n: int) -> None:
        bar.update(n - done[0])
        done[0] = n

    try:
        result = run_random_pushes(config, pushes, progress=progress)
    finally:
        bar.close()
    if snapshot:
        _write_snapshot(Path(snapshot), config, result.last_observation)
    out = result.to_json()
    if as_json:
        click.echo(json.dumps(out))
    else:
        click.echo(f"{out['pushes']} pushes on the simulated bench ({out['n_states']} states): "
                   f"{out['misses']} misses, {out['states_visited']} states visited, "
                   f"{out['steps_per_s']:.0f} pushes/s")
        click.echo(f"trajectory sha256 {out['trajectory_sha256']}")
        if snapshot:
            click.echo(f"snapshot written to {snapshot}")


def _write_snapshot(path: Path, config, observation) -> None:
    import cv2

    from drivers.geometry import BenchGeometry

    from .overlay import draw_overlay
    from .task import PushTask
    geometry = BenchGeometry.from_design(config.geometry)
    task = PushTask(geometry, config.task)
    picture = draw_overlay(observation.frame.image, geometry, observation.location, task.goal_px,
                           config.geometry.travel_mm)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), picture):
        _fail(f"could not write the snapshot to {path} (is the folder writable, the name .png?)")


@main.command()
@click.option("--config", "config_path", type=click.Path(dir_okay=False), help="TOML configuration file.")
@click.option("--backend", help="sim (default), hil, real, replay:PATH.")
@click.option("--learner", help="Learner name (see `microbench learners`).")
@click.option("--episodes", type=click.IntRange(1), help="Episodes to learn (default 50).")
@click.option("--seed", type=click.IntRange(0), help="Seed of the world, the learner and the resets.")
@click.option("--epsilon", type=float, help="Exploration rate (default: the learner's own, 0.1 for the paper's learners).")
@click.option("--gamma", type=float, help="Discount factor (default 0.9).")
@click.option("--alpha", type=float, help="Learning rate of Q-learning and Dyna-Q.")
@click.option("--memory", type=click.IntRange(1), help="STM-Q memory size M_max.")
@click.option("--long-push-mm", type=float, help="Long push length (default 1 mm).")
@click.option("--short-push-mm", type=float, help="Short push length (default 0.05 mm, one pixel).")
@click.option("--record", type=click.Path(dir_okay=False), help="Record the session to this MCAP file.")
@click.option("--checkpoint", type=click.Path(dir_okay=False), help="Write checkpoints to this .npz file.")
@click.option("--resume", type=click.Path(exists=True, dir_okay=False), help="Continue a session from its checkpoint.")
@rerun_options
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object as the last line.")
def learn(config_path, backend, learner, episodes, seed, epsilon, gamma, alpha, memory,
          long_push_mm, short_push_mm, record, checkpoint, resume, rerun, rerun_bind, as_json):
    """Learn to bring the part to the goal pixel (the main job; simulated bench by default)."""
    from drivers.errors import BackendError

    from .checkpoint import CheckpointError
    from .learn import learn as run_learn
    config = _load(config_path, backend=backend, learner_name=learner, session_episodes=episodes,
                   seed=seed, learner_epsilon=epsilon, learner_gamma=gamma, learner_alpha=alpha,
                   learner_memory=memory, push_long_push_mm=long_push_mm,
                   push_short_push_mm=short_push_mm)
    if resume is None and checkpoint is None and record is not None:
        checkpoint = str(Path(record).with_suffix(".ckpt.npz"))
    try:
        outcome = run_learn(config, record=record, checkpoint=checkpoint, resume=resume,
                            progress=not as_json, extra_sinks=rerun_sinks(rerun, rerun_bind))
    except (CheckpointError, ConfigError, ValueError, FileExistsError, BackendError) as exc:
        _fail(str(exc))
    out = outcome.to_json()
    steps = out["steps_per_episode"]
    if out["interrupted"]:
        click.echo(f"interrupted after {out['steps']} steps; every axis stopped. Resume with:\n"
                   f"  microbench learn --resume {outcome.checkpoint}", err=True)
    if as_json:
        click.echo(json.dumps(out))
        return
    if steps:
        tail = steps[-10:]
        click.echo(f"{out['learner']} on {out['backend']} ({out['n_states']} states), seed {out['seed']}: "
                   f"{len(steps)} episodes, {out['steps']} pushes, {out['steps_per_s']} pushes/s")
        click.echo(f"  first episode {steps[0]} steps; mean of the last {len(tail)}: "
                   f"{sum(tail) / len(tail):.1f} steps")
    click.echo(f"  final Q sha256 {out['q_sha256']}")
    if out["recording"]:
        click.echo(f"  recording {out['recording']} (see `microbench info {out['recording']}`)")
    if outcome.checkpoint:
        click.echo(f"  checkpoint {outcome.checkpoint}")


@main.command()
@click.argument("paths", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object as the last line.")
def info(paths, as_json):
    """What a recording holds: duration, episodes, steps, topics, learner, configuration."""
    from replay import RecordingError, describe, find_segments
    try:
        files = find_segments(paths[0]) if len(paths) == 1 else list(paths)
        summary = describe(files)
    except RecordingError as exc:
        _fail(str(exc))
    if as_json:
        click.echo(json.dumps(summary, default=str))
        return
    for key, value in summary.items():
        if key == "configuration":
            continue
        click.echo(f"{key}: {value}")


@main.command()
@click.argument("src", type=click.Path(exists=True, dir_okay=False))
@click.option("-o", "--out", "dst", required=True, type=click.Path(dir_okay=False), help="Repaired file.")
def recover(src, dst):
    """Rewrite a truncated recording (a crash) into a valid, indexed one with every complete step."""
    from replay import RecordingError
    from replay import recover as do_recover
    try:
        report = do_recover(src, dst)
    except RecordingError as exc:
        _fail(str(exc))
    click.echo(str(report))


@main.command()
@click.option("--what", type=click.Choice(["sim", "learners", "recording", "replay", "all"]), default="all",
              show_default=True)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object as the last line.")
def bench(what, as_json):
    """Measure throughput: simulated pushes, learner sweeps, recording cost."""
    from .benchmarks import run_benchmarks
    results = run_benchmarks(what, echo=None if as_json else click.echo)
    click.echo(json.dumps(results))


@main.command()
def learners():
    """List the learners and their parameters."""
    from learners import LEARNERS
    for name, cls in LEARNERS.items():
        params = ", ".join(f"{p.name}={p.default!r}" for p in cls.PARAMS)
        doc = (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else ""
        click.echo(f"{name}: {doc}\n    {params}")


@main.group()
def emulate():
    """Emulated devices on pseudo-terminals, for testing drivers without hardware."""


@emulate.command("pi")
@click.option("--axes", type=click.IntRange(1, 16), default=3, show_default=True)
@click.option("--daisy-chain", is_flag=True, help="N single-axis C-863 controllers on one line.")
@click.option("--time-scale", type=click.FloatRange(0, 1e6, min_open=True), default=1.0, show_default=True,
              callback=lambda _ctx, _param, v: _not_nan(v),
              help="Virtual seconds per wall second (positive).")
def emulate_pi(axes, daisy_chain, time_scale):
    """Emulate PI GCS controllers; prints the device path of each, serves until Ctrl-C."""
    from drivers.pi.emulator import run_emulator
    run_emulator(axes=axes, daisy_chain=daisy_chain, time_scale=time_scale)


def _not_nan(value: float) -> float:
    """Click's FloatRange lets nan through; a clock cannot run at nan times wall time."""
    if value != value:
        raise click.BadParameter("nan is not a positive number")
    return value


@main.command()
@click.argument("name", type=click.Choice(["epsilon", "push-length", "memory", "compare", "value-map", "efficiency", "all"]))
@click.option("--runs", type=click.IntRange(1), default=20, show_default=True, help="Learnings per setting.")
@click.option("--episodes", type=click.IntRange(1), default=50, show_default=True)
@click.option("--out", type=click.Path(file_okay=False), default="out", show_default=True,
              help="Folder for the CSV, the plots and report.md.")
@click.option("--workers", type=click.IntRange(1), default=None, help="Local worker processes (default: the cores).")
@click.option("--dask", "dask_address", help="Run on an existing Dask cluster, e.g. tcp://127.0.0.1:8786.")
@click.option("--world", type=click.Choice(["sim", "model"]), default="sim", show_default=True,
              help="Learn on the simulator, or on its dense empirical model (built once into OUT, "
                   "then pushes cost microseconds; not for efficiency).")
@click.option("--model-samples", type=click.IntRange(1), default=16, show_default=True,
              help="Tries of every action from every state for --world model.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object as the last line.")
def experiment(name, runs, episodes, out, workers, dask_address, world, model_samples, as_json):
    """The paper's experiments: CSV data, a PNG plot and a section of OUT/report.md each."""
    from .experiments import EXPERIMENTS, make_executor, run_experiment
    names = [*EXPERIMENTS, "efficiency"] if name == "all" else [name]
    summaries = []
    with make_executor(workers=workers, dask=dask_address) as executor:
        for each in names:
            summary = run_experiment(each, runs=runs, episodes=episodes, out=out,
                                     executor=executor, progress=not as_json, world=world,
                                     model_samples=model_samples)
            summaries.append(summary)
            if not as_json:
                where = f" ({summary['world']})" if "world" in summary else ""
                click.echo(f"{each}{where}: {summary['runs']} runs in {summary['wall_s']} s on "
                           f"{summary['executor']}; {summary['csv']}, {summary['plot']}")
    if as_json:
        click.echo(json.dumps({"experiments": [{k: v for k, v in s.items() if k != "results"}
                                               for s in summaries],
                               "wall_s": round(sum(s["wall_s"] for s in summaries), 1)}))
    else:
        click.echo(f"report: {Path(out) / 'report.md'}")


@main.command("config")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), help="TOML file to check.")
def config_cmd(config_path):
    """Print the configuration (the defaults, or a file's, validated) as commented TOML."""
    click.echo(config_docs(_load(config_path)), nl=False)


main.add_command(view)
main.add_command(calibrate)
main.add_command(camera)
main.add_command(devices)
main.add_command(replay)


if __name__ == "__main__":
    main()
