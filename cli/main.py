"""The ``mjca`` command line: thin click commands over the library."""

from __future__ import annotations

import click

import mjca

from ._errors import failure, set_debug
from ._interrupt import exit_if_interrupt
from .recordings import COMMANDS
from .sim import demo_command, simulate_command
from .sweep import sweep_command


class _Group(click.Group):
    """Ctrl-C in any command exits 130 (click's own handling would exit 1), also where it surfaced
    as another exception raised because of it (``is_interrupt``). Any other exception a command
    lets through ends it on one line (``cli._errors``): exit 2 for an ``mjca.InputError``, 1
    for anything else."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except (click.exceptions.Exit, click.ClickException, click.Abort, SystemExit):
            raise  # a command's own ending, an interrupt it reported included
        except BaseException as exc:
            exit_if_interrupt(exc, "interrupted")
            if not isinstance(exc, Exception):
                raise
            raise failure(exc) from None


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"], "show_default": True})
@click.version_option(mjca.__version__, prog_name="mjca")
@click.option("--debug", is_flag=True, help="On an error, print its traceback too (for a bug report).")
@click.pass_context
def main(ctx: click.Context, debug: bool) -> None:
    """Whole-body active collision avoidance for robot arms from depth vision.

    Turn depth frames of a robot working beside people into obstacle clouds, distances,
    repulsive joint forces and joint velocity commands; replay, plot and evaluate them.

    \b
    Start here:
      mjca demo                      # the paper's two experiments, simulated and scored
      mjca simulate exp1             # one simulated session -> exp1.mcap
      mjca info session.mcap         # what a recording holds and what mjca takes from it
      mjca filter session.mcap       # a recording through the pipeline -> session.mjca.mcap
      mjca replay session.mjca.mcap --plot
      mjca evaluate session.mjca.mcap --json
      mjca sweep exp1 exp2 --set rho=0.25,0.3   # many runs in parallel -> sweep.csv

    Exit codes: 0 done, 1 failed (an internal error: one line; --debug shows the traceback),
    2 bad input or usage, 130 interrupted (Ctrl-C), 143 terminated (SIGTERM); an interrupted
    or terminated filter or simulate keeps the frames done (metadata complete = false).
    """
    set_debug(ctx, debug)


for _command in (*COMMANDS, simulate_command, demo_command, sweep_command):  # filter, replay, evaluate, info, ...
    main.add_command(_command)


if __name__ == "__main__":  # pragma: no cover
    main()
