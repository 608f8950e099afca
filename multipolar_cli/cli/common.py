"""The typer app, its consoles, shared options and argument parsers: what every command module uses."""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer
from rich.console import Console
from typer.core import TyperGroup

from multipolar_cli import __version__

if TYPE_CHECKING:
    from multipolar_cli.report.ci_worker import CIWorker


class _PipelineOrder(TyperGroup):
    """`multipolar --help` lists the commands as they are registered, in pipeline order, but typer puts
    groups after commands: `envs` (stage 1, a group for `envs check`) goes back first."""

    def list_commands(self, ctx):
        return sorted(super().list_commands(ctx), key=lambda name: name != "envs")


app = typer.Typer(
    name="multipolar",
    cls=_PipelineOrder,
    help="Transfer RL from a zoo of frozen source policies (MULTIPOLAR, IJCAI 2020).\n\n"
         "Example: multipolar transfer --instances zoo/instances/cartpole.json --target 8 "
         "--sources cartpole-i2-s1,cartpole-i3-s1 --method mlp,multipolar --timesteps 30000 --runs runs/first",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
zoo_app = typer.Typer(help="The zoo of source policies: inspect, import (files, SB3 models), share on the Hugging Face Hub.\n\nExample: multipolar zoo list --env cartpole",
                      no_args_is_help=True)
app.add_typer(zoo_app, name="zoo")

# results (tables, JSON) go to stdout; piped into a file they are not cut to rich's default 80 columns
out = Console(width=None if sys.stdout.isatty() or "COLUMNS" in os.environ else 160)
err = Console(stderr=True)  # progress and messages go to stderr

MAX_SEED = 2**32 - 1  # numpy's and SB3's seed range
MAX_LIST = 100_000  # ids, seeds or budgets in one list: more is a typo, not a study
ZooOpt = Annotated[Optional[Path], typer.Option("--zoo", help="Zoo folder (default: the shipped zoo).")]
SetOpt = Annotated[list[str], typer.Option("--set", help="Override a hyperparameter: key=value (repeatable).")]
ConfigOpt = Annotated[Optional[Path], typer.Option("--config", help="YAML file of hyperparameter overrides.")]
JobsOpt = Annotated[int, typer.Option("-j", "--jobs", min=1, max=256, help="Runs in parallel (one process each).")]
ThreadsOpt = Annotated[int, typer.Option("--threads", min=1, max=256, help="Torch and BLAS threads per run.")]
OverwriteRunsOpt = Annotated[bool, typer.Option("--overwrite", help="Retrain runs whose folder is already complete.")]


def parse_ints(text: str, what: str, ranges: bool = True) -> list[int]:
    """`0,1,2` or `8-15` or a mix: distinct non-negative integers, in the order given."""
    from multipolar_cli.errors import UserError

    example = "0,1,2 or 0-7" if ranges else "50000,100000"
    parts = [p.strip() for p in text.split(",")]
    if not text.strip() or any(not p for p in parts):
        raise UserError(f"{what}: empty or malformed list {text!r} (expected e.g. {example})")
    values: list[int] = []
    for p in parts:
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", p)
        if m is None or (m.group(2) is not None and (not ranges or int(m.group(2)) < int(m.group(1)))):
            raise UserError(f"{what}: {p!r} is not a non-negative integer" + (" or a range like 0-7" if ranges else
                                                                             f" (expected e.g. {example})"))
        lo = int(m.group(1))
        hi = int(m.group(2) or lo)
        if hi - lo + 1 + len(values) > MAX_LIST:
            raise UserError(f"{what}: {text!r} names more than {MAX_LIST:,} values")
        values.extend(range(lo, hi + 1))
    if max(values) > MAX_SEED:
        raise UserError(f"{what}: {max(values)} is too large (at most {MAX_SEED})")
    return list(dict.fromkeys(values))  # a repeated id or seed would train the same run twice


def parse_names(text: str, what: str) -> list[str]:
    from multipolar_cli.errors import UserError

    parts = [p.strip() for p in text.split(",")]
    if not text.strip() or any(not p for p in parts):
        raise UserError(f"{what}: empty or malformed list {text!r} (expected e.g. a,b,c)")
    return parts


def _overrides(config: Optional[Path], sets: list[str]) -> dict:
    from multipolar_cli.training.config import load_yaml, parse_set

    return {**(load_yaml(config) if config else {}), **parse_set(sets)}


def _warn(text: str) -> None:
    """One line on stderr, as written (no rich markup, no wrapping)."""
    err.print(f"warning: {text}", markup=False, highlight=False, soft_wrap=True)


def _fmt(x: float | None) -> str:
    return "n/a" if x is None or x != x else f"{x:.1f}"


def _finish(outcomes) -> None:
    failed = [o for o in outcomes if not o.ok]
    if failed:
        err.print(f"[red]{len(failed)} of {len(outcomes)} runs failed[/red] (see above)")
        raise typer.Exit(1)



def _version(value: bool) -> None:
    if value:
        print(f"multipolar {__version__}")
        raise typer.Exit()


@app.callback()
def _root(version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                                help="Print the version.")] = False) -> None:
    pass


_early_ci: list[CIWorker] = []  # the CI worker of a `report` command, started by main()

