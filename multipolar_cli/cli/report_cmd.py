"""`multipolar report`: the paper's metric, CIs, tables and figures."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from multipolar_cli.cli.common import (
    _early_ci,
    _warn,
    app,
    err,
    out,
    parse_ints,
)


@app.command("report")
def report(
    runs: Annotated[Path, typer.Argument(help="Folder holding run folders (searched recursively).")],
    at: Annotated[Optional[str], typer.Option("--at", help="Budgets in env steps: 50000,100000 (default: half "
                                              "and all of each env's training budget).")] = None,
    fmt: Annotated[str, typer.Option("--format", help="table, markdown, csv or json.")] = "table",
    resamples: Annotated[int, typer.Option("--resamples", help="Bootstrap resamples.")] = 10_000,
    confidence: Annotated[float, typer.Option("--confidence", help="Confidence level.")] = 0.95,
    seed: Annotated[int, typer.Option("--seed", min=0, max=2**32 - 1, help="Bootstrap seed.")] = 0,
    plot: Annotated[Optional[Path], typer.Option("--plot", help="Also save learning curves (mean ± 1 s.e., "
                                                 "the paper's Figure 3) to this image file.")] = None,
    paired: Annotated[Optional[str], typer.Option("--paired", help="Instead: each method's difference to this "
                                                  "method on the same target and seed, e.g. --paired mlp.")] = None,
) -> None:
    """Mean training return per env x method x K with 95% pivotal bootstrap CIs (the paper's Table 7).

    Example: multipolar report runs --at 50000,100000 --format markdown --plot curves.png

    Paired: multipolar report runs --paired mlp (mean difference, its CI, and the pairs won)
    """
    from multipolar_cli.errors import UserError
    from multipolar_cli.report.ci_worker import CIWorker

    budgets = parse_ints(at, "--at", ranges=False) if at is not None else None  # a range: thousands of CIs
    if budgets is not None and any(b <= 0 for b in budgets):
        raise UserError("--at: budgets must be positive step counts")
    if fmt not in ("table", "markdown", "csv", "json"):
        raise UserError(f"unknown --format {fmt!r} (table, markdown, csv, json)")
    if resamples < 100:
        raise UserError("--resamples must be at least 100")
    if not 0 < confidence < 1:
        raise UserError("--confidence must be between 0 and 1")
    unreadable: list[str] = []
    # the CIs' process imports scipy.stats (~1 s) while this one reads the runs; main() may have started it
    with _early_ci.pop() if _early_ci else CIWorker() as cis:
        from multipolar_cli.report import stats as rep  # numpy and safetensors: after the child has started

        duplicates: list[str] = []
        loaded = rep.load_runs(runs, unreadable, duplicates)
        if duplicates:
            _warn(f"{len(duplicates)} run(s) found in more than one folder, counted once, e.g. {duplicates[0]}")
        if unreadable:
            _warn(f"skipped {len(unreadable)} unreadable run folder(s), e.g. {unreadable[0]}")
        for group in rep.mixed_groups(loaded):
            _warn(f"{group} pools runs with different hyperparameters, budgets or instance files")
        if paired is not None:
            rows = rep.paired(loaded, paired, budgets, resamples, confidence, seed, cis=cis)
        else:
            rows = rep.summarize(loaded, budgets, resamples, confidence, seed, cis=cis)
    empty = [f"{r['env']} {r['method']} at {r['at']:,}" for r in rows if not r.get("n_runs", r.get("n_pairs"))]
    if empty:  # n/a cells: say why, once
        _warn(f"n/a where no run trained that far or finished an episode by then: {', '.join(empty[:4])}"
              + (f" and {len(empty) - 4} more" if len(empty) > 4 else ""))
    if plot is not None:
        if plot.suffix.lower() not in (".png", ".pdf", ".svg"):
            raise UserError(f"--plot {plot}: use a .png, .pdf or .svg file name")
        from multipolar_cli.report.figures import plot_learning_curves

        err.print(f"learning curves saved to {plot_learning_curves(loaded, plot)}")
    if fmt == "json":
        sys.stdout.write(rep.to_json(rows))
    elif fmt == "csv":
        sys.stdout.write(rep.to_csv(rows))
    elif fmt == "markdown":
        sys.stdout.write(rep.to_markdown(rows))
    else:
        out.print(rep.to_rich(rows))

