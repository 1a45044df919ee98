"""Click pieces for Rerun: the `microbench view` command and the `--rerun` / `--rerun-bind`
options of `microbench learn` (cli.py adds them: `main.add_command(view)`, `@rerun_options` on
`learn`, and `extra_sinks=rerun_sinks(rerun, rerun_bind)` in its call to learn).

Targets are checked when the options are read or the sinks made, before any work: the
target's form and the bind address (click's usage error, exit 2), a viewer to spawn and a
writable .rrd file (`RerunError` / `OutputPathError` from `rerun_sinks`)."""

from __future__ import annotations

import ipaddress
import sys
from pathlib import Path

import click

from .exits import fail
from .outputs import OutputPathError, RerunError, check_new_file, check_output_file
from .wording import counted

__all__ = ["RerunError", "rerun_options", "rerun_sinks", "view"]

RERUN_HELP = ("Show the session in Rerun: spawn (open the viewer), serve or serve:PORT (a gRPC "
              "stream for a remote viewer, default port 9876), or PATH.rrd (write a file, "
              "flushed as it goes).")
BIND_HELP = "Address that --rerun serve binds (default 127.0.0.1, this machine only)."


def _check_target(ctx, param, value):
    if value is None:
        return None
    from .rerun_sink import _parse_target
    try:
        _parse_target(value)
    except ValueError as exc:
        message = str(exc)
        prefix = f"--rerun {value!r}: "  # click names the option itself; the target may hold ': '
        raise click.BadParameter(message[len(prefix):] if message.startswith(prefix) else message,
                                 ctx=ctx, param=param) from None
    return value


def _check_bind(ctx, param, value):
    if value is None:  # not given: 127.0.0.1 where serving (`rerun_sinks`)
        return None
    try:
        ipaddress.ip_address(value)
    except ValueError:
        raise click.BadParameter(f"{value!r} is not an IP address; give one such as 127.0.0.1 "
                                 "(this machine) or 0.0.0.0 (every interface)",
                                 ctx=ctx, param=param) from None
    return value


def rerun_options(fn):
    """The `--rerun TARGET` and `--rerun-bind ADDRESS` options (parameters `rerun`,
    `rerun_bind`)."""
    fn = click.option("--rerun-bind", "rerun_bind", default=None,
                      metavar="ADDRESS", callback=_check_bind, help=BIND_HELP)(fn)
    fn = click.option("--rerun", "rerun", metavar="spawn|serve[:PORT]|PATH.rrd", default=None,
                      callback=_check_target, help=RERUN_HELP)(fn)
    return fn


def rerun_sinks(rerun: str | None, rerun_bind: str | None = None, force: bool = False) -> list:
    """The sinks for `learn(..., extra_sinks=...)`: a RerunSink for `rerun`, or none.
    `rerun_bind` (None: 127.0.0.1) is for serving only. Raises `RerunError` (no viewer to
    spawn, a bind address without serving) or `OutputPathError` (an unwritable .rrd, or one
    that exists and `force` is not given) now."""
    from .rerun_sink import RerunSink, _parse_target, check_target
    if rerun_bind is not None and (not rerun or _parse_target(rerun)[0] != "serve"):
        raise RerunError(f"--rerun-bind {rerun_bind} applies to --rerun serve[:PORT] only "
                         f"(here --rerun is {rerun or 'not given'}); drop it or serve the "
                         "session")
    if not rerun:
        return []
    check_target(rerun)
    if rerun.endswith(".rrd"):
        check_output_file(rerun, "--rerun", (".rrd",))
        if not force:
            check_new_file(rerun, "--rerun", "--force")
    return [RerunSink(rerun, bind=rerun_bind or "127.0.0.1")]


@click.command("view")
@click.argument("paths", nargs=-1, required=True, type=click.Path())
@click.option("--rrd", type=click.Path(dir_okay=False), default=None,
              help="Write this Rerun file instead of opening the viewer.")
@click.option("-f", "--force", is_flag=True, help="Replace an existing --rrd file.")
def view(paths, rrd, force):
    """Show a recording in the Rerun viewer (or write it as a .rrd): the camera with the part,
    goal, barrier and pushers, each push, the learning curve and the learnt value map.

    One PATH is taken with its segment files (run.seg1.mcap, ...) beside it."""
    from replay import RecordingError

    from .rerun_sink import check_target
    from .view import view as run_view
    existed = rrd is not None and Path(rrd).exists()
    try:
        if rrd is not None:
            check_output_file(rrd, "--rrd", (".rrd",))
            if not force:
                check_new_file(rrd, "--rrd", "--force")
        else:
            check_target("spawn")
        summary = run_view(list(paths), rrd, progress=True)
    except (RecordingError, RerunError, OutputPathError, ValueError) as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        if rrd is None:
            raise  # the command line's one line, exit 130
        # the cut file is removed (`view.view`): say what became of the --rrd
        click.echo(f"interrupted: {rrd} " + ("left as it was" if existed else "not written"),
                   err=True)
        sys.exit(130)
    click.echo(f"{counted(summary.frames, 'frame')}, {counted(summary.pushes, 'push', 'pushes')}, "
               f"{counted(summary.steps, 'step')}, {counted(summary.episodes, 'episode')} "
               f"-> {summary.where}")
