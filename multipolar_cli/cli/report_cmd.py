"""`multipolar report` and `multipolar figure`: the paper's metric, CIs, rliable's aggregates, tables and figures."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer

from multipolar_cli.cli.common import (
    ZooOpt,
    _early_ci,
    _warn,
    app,
    err,
    out,
    parse_ints,
    parse_names,
)

if TYPE_CHECKING:
    from multipolar_cli.report.runs import Run

FORMATS = ("table", "markdown", "csv", "json", "paper")
MAX_RESAMPLES = 1_000_000  # 100 x the default; a run's bootstrap costs O(resamples x runs)

figure_app = typer.Typer(help="The paper's figures as PNG (or PDF, SVG).\n\n"
                              "Example: multipolar figure curves runs/cartpole -o curves.png", no_args_is_help=True)
app.add_typer(figure_app, name="figure")


TargetsOpt = Annotated[Optional[str], typer.Option("--targets", help="Only runs on these target instances, e.g. "
                                                 "8-19 (the targets a sweep still running has finished).")]


def _load(runs: Path, targets: str | None = None, coverage: bool = True) -> list[Run]:
    """The runs that count (on `targets` only, if given), with a warning per reason for every folder that
    does not (and, with `coverage`, where the rows would not be like for like: `uneven_groups`)."""
    from multipolar_cli.errors import UserError
    from multipolar_cli.report.runs import Skipped, load_runs
    from multipolar_cli.report.stats import mixed_groups, uneven_groups

    wanted = set(parse_ints(targets, "--targets")) if targets is not None else None  # refused before reading
    skipped: list[Skipped] = []
    duplicates: list[str] = []
    loaded = load_runs(runs, skipped, duplicates)
    if duplicates:
        _warn(f"{len(duplicates)} run(s) found in more than one folder, counted once, e.g. {duplicates[0]}")
    by_reason: dict[str, list[Skipped]] = {}
    for s in skipped:
        by_reason.setdefault(s.reason, []).append(s)
    for reason, folders in by_reason.items():  # one line per reason, with an example
        e = folders[0]
        _warn(f"skipped {len(folders)} run folder(s): {reason}, e.g. {e.path}" + (f" ({e.detail})" if e.detail else ""))
    if wanted is not None:
        loaded = [r for r in loaded if r.target in wanted]
        if not loaded:
            raise UserError(f"--targets: no finished run in {runs} is on target {targets}")
    for group in mixed_groups(loaded):  # of the runs that are reported
        _warn(f"{group} pools runs with different hyperparameters, budgets, instance files or numerics "
              f"(runs of multipolar versions whose numbers differ)")
    for line in uneven_groups(loaded) if coverage else ():
        _warn(line)
    return loaded


@app.command("report")
def report(
    runs: Annotated[Path, typer.Argument(help="Folder holding run folders (searched recursively).")],
    at: Annotated[Optional[str], typer.Option("--at", help="Budgets in env steps: 50000,100000 (default: half "
                                              "and all of each env's training budget).")] = None,
    fmt: Annotated[str, typer.Option("--format", help="table, markdown, csv, json, or paper (markdown in the "
                                     "paper's Table 7 layout: methods as rows, env x budget as columns).")] = "table",
    stats: Annotated[str, typer.Option("--stats", help="Statistics, comma-separated: mean (the paper's: the mean "
                                       "over runs, pivotal bootstrap CI) and/or iqm (interquartile mean: the mean "
                                       "of the middle 50% of runs, stratified bootstrap CI over target "
                                       "instances).")] = "mean",
    poi: Annotated[Optional[str], typer.Option("--poi", metavar="BASELINE", help="Also the probability of "
                                               "improvement over BASELINE (METHOD or METHOD:K): the chance that a "
                                               "run beats a BASELINE run on the same target, averaged over "
                                               "targets; 0.5 is a draw. Stratified bootstrap CI.")] = None,
    paired: Annotated[Optional[str], typer.Option("--paired", metavar="BASELINE", help="Instead: each method's "
                                                  "difference to BASELINE (METHOD or METHOD:K) per (target, seed) "
                                                  "cell: the mean of its runs there (one per source set) minus "
                                                  "the baseline's; the mean over cells with its pivotal CI, and "
                                                  "the cells won (difference > 0). E.g. --paired mlp.")] = None,
    resamples: Annotated[int, typer.Option("--resamples", help="Bootstrap resamples.")] = 10_000,
    confidence: Annotated[float, typer.Option("--confidence", help="Confidence level.")] = 0.95,
    seed: Annotated[int, typer.Option("--seed", min=0, max=2**32 - 1, help="Bootstrap seed (same seed, same "
                                      "CIs).")] = 0,
    plot: Annotated[Optional[Path], typer.Option("--plot", help="Also save learning curves (mean ± 1 s.e., "
                                                 "the paper's Figure 3) to this image file.")] = None,
    targets: TargetsOpt = None,
) -> None:
    """Mean training return per env x method x K with 95% pivotal bootstrap CIs (the paper's Table 7).

    Runs are grouped by env, physics, method, K and source-set design; a run counts only when its
    status.json says done and its episode file agrees with it (others are skipped with a warning).

    Example: multipolar report runs --at 50000,100000 --format markdown --plot curves.png

    rliable's aggregates: multipolar report runs --stats mean,iqm --poi mlp

    Paired: multipolar report runs --paired mlp (mean difference, its CI, and the cells won)
    """
    from multipolar_cli.errors import UserError
    from multipolar_cli.report.ci_worker import CIWorker

    budgets = parse_ints(at, "--at", ranges=False) if at is not None else None  # a range: thousands of CIs
    if budgets is not None and any(b <= 0 for b in budgets):
        raise UserError("--at: budgets must be positive step counts")
    if fmt not in FORMATS:
        raise UserError(f"unknown --format {fmt!r} ({', '.join(FORMATS)})")
    chosen = parse_names(stats, "--stats")
    if unknown := [s for s in chosen if s not in ("mean", "iqm")]:
        raise UserError(f"--stats: unknown statistic {unknown[0]!r} (mean, iqm)")
    if paired is not None and (chosen != ["mean"] or poi is not None):
        raise UserError("--paired compares mean differences: use it without --stats and --poi")
    if targets is not None:
        parse_ints(targets, "--targets")  # refused before the CI worker starts
    if not 100 <= resamples <= MAX_RESAMPLES:  # each resample holds an index per run: bounded memory and time
        raise UserError(f"--resamples must be between 100 and {MAX_RESAMPLES:,}, got {resamples:,}")
    if not 0 < confidence < 1:
        raise UserError("--confidence must be between 0 and 1")
    if plot is not None:
        from multipolar_cli.report.figures import check_image_path

        check_image_path(plot, "--plot")
    # the CIs' process imports scipy.stats (~1 s) while this one reads the runs; main() may have started it
    with _early_ci.pop() if _early_ci else CIWorker() as cis:
        from multipolar_cli.report import (
            stats as rep,  # numpy and safetensors: after the child has started
        )

        loaded = _load(runs, targets, coverage=False)
        if paired is not None:
            rows = rep.paired(loaded, paired, budgets, resamples, confidence, seed, cis=cis)
        else:
            rows = rep.summarize(loaded, budgets, resamples, confidence, seed, cis=cis, stats=chosen, poi=poi)
    for line in rep.uneven_groups(loaded) if paired is None else ():  # (after the rows: an error comes alone;
        _warn(line)  # pairs are by target and seed already)
    from multipolar_cli.report import tables
    from multipolar_cli.report.runs import group_label

    empty = [f"{group_label(tables.row_group(r))} at {r['at']:,}" for r in rows if not r.get("n_runs", r.get("n_pairs"))]
    if empty:  # n/a cells: say why, once
        _warn(f"n/a where no run trained that far or finished an episode by then: {', '.join(empty[:4])}"
              + (f" and {len(empty) - 4} more" if len(empty) > 4 else ""))
    if plot is not None:
        from multipolar_cli.report.figures import plot_learning_curves

        err.print(f"learning curves saved to {plot_learning_curves(loaded, plot)}")
    if fmt == "json":
        sys.stdout.write(tables.to_json(rows))
    elif fmt == "csv":
        sys.stdout.write(tables.to_csv(rows))
    elif fmt == "markdown":
        sys.stdout.write(tables.to_markdown(rows, confidence))
    elif fmt == "paper":
        sys.stdout.write(tables.to_paper(rows, confidence))
    else:
        out.print(tables.to_rich(rows, confidence=confidence))


OutOpt = Annotated[Path, typer.Option("-o", "--output", help="Image file to write: .png, .pdf or .svg.")]


@figure_app.command("curves")
def figure_curves(
    runs: Annotated[Path, typer.Argument(help="Folder holding run folders (searched recursively).")],
    output: OutOpt,
    bins: Annotated[int, typer.Option("--bins", min=2, max=1000, help="Step bins along the x axis.")] = 50,
    targets: TargetsOpt = None,
) -> None:
    """Learning curves (the paper's Figure 3): mean training return over env steps, ± 1 standard error,
    one panel per env, one line per method, K and design.

    Example: multipolar figure curves runs/cartpole -o curves.png
    """
    from multipolar_cli.report.figures import check_image_path, plot_learning_curves

    check_image_path(output, "--output")
    err.print(f"learning curves saved to {plot_learning_curves(_load(runs, targets), output, bins)}")


@figure_app.command("sources")
def figure_sources(
    output: OutOpt,
    zoo: ZooOpt = None,
    env: Annotated[Optional[str], typer.Option("--env", help="Only this env's sources (default: every env).")] = None,
    bins: Annotated[int, typer.Option("--bins", min=2, max=1000, help="Histogram bins.")] = 20,
) -> None:
    """The source pool's final returns (the paper's Figure 4): a histogram per env of each source's
    mean return over its last 100 training episodes, in its own instance.

    Example: multipolar figure sources --env cartpole -o sources.png
    """
    from multipolar_cli.envs import FAMILIES
    from multipolar_cli.errors import UserError
    from multipolar_cli.report.figures import check_image_path, plot_source_returns
    from multipolar_cli.zoo.store import Zoo

    check_image_path(output, "--output")
    if env is not None and env not in set(FAMILIES):  # an error, not an empty figure (and no env imported)
        raise UserError(f"unknown env {env!r} (known: {', '.join(FAMILIES)})")
    zoo_obj = Zoo(zoo)
    problems: list[str] = []
    metas = zoo_obj.list(env, problems)
    for p in problems:
        _warn(f"skipped {p}")
    if not metas:
        raise UserError(f"no {env + ' ' if env else ''}sources in the zoo at {zoo_obj.root}")
    err.print(f"final returns of {len(metas)} sources saved to {plot_source_returns(metas, output, bins)}")


@figure_app.command("theta")
def figure_theta(
    run: Annotated[Path, typer.Argument(help="One run folder (of a method with θ_agg: multipolar, rpl, ...).")],
    output: OutOpt,
    actions: Annotated[str, typer.Option("--actions", help="mean: averaged over the action dimensions (as the "
                                         "paper for Hopper); each: one heatmap per dimension.")] = "mean",
) -> None:
    """θ_agg during training (the paper's Figure 5): a heatmap with the run's sources as rows and its
    snapshot steps as columns, from the run's theta_agg.json.

    Example: multipolar figure theta runs/cartpole/cartpole-multipolar-k4-i8-s1-1a2b3c4d -o theta.png
    """
    from multipolar_cli.report.figures import check_image_path, plot_theta

    check_image_path(output, "--output")
    err.print(f"θ_agg heatmap saved to {plot_theta(run, output, actions)}")
