"""`multipolar evaluate` and `multipolar export`: trained targets acting in their own instance, or as ONNX."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Table

from multipolar_cli.cli.common import (
    app,
    out,
)


@app.command("evaluate")
def evaluate(
    run_dirs: Annotated[list[Path], typer.Argument(help="Finished run folders.")],
    episodes: Annotated[int, typer.Option("--episodes", min=1, max=10_000, help="Episodes per run.")] = 10,
    seed: Annotated[int, typer.Option("--seed", min=0, max=2**31 - 1000, help="Seed of the first episode.")] = 0,
    zoo: Annotated[Optional[Path], typer.Option("--zoo", help="Zoo holding the sources (default: the "
                                                "one the run was trained with).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
    trust_code: Annotated[bool, typer.Option("--trust-code", help="Import the Python-controller sources (py:, "
                                             "plugin:) the runs name, which runs their modules' code: for runs "
                                             "you made or trust.")] = False,
) -> None:
    """Deterministic returns of trained targets in their own instance (policy.safetensors + sources).

    Example: multipolar evaluate runs/quickstart/cartpole-multipolar-k4-i8-s1-* --episodes 10
    """
    from multipolar_cli.deploy.evaluate import episode_returns
    from multipolar_cli.deploy.target import load_target
    from multipolar_cli.errors import UserError

    if episodes < 1:
        raise UserError("--episodes must be at least 1")
    targets = [(d, load_target(d, zoo, trust_code)) for d in run_dirs]  # every folder checked before any episode runs
    rows = []
    for d, target in targets:
        r = episode_returns(target.family, target.params, target.act, episodes, seed, target.physics)
        rows.append({"run": d.name, "env": target.family.name, "method": target.config["method"],
                     "mean": float(sum(r) / len(r)), "min": min(r), "max": max(r), "episodes": len(r)})
    if as_json:
        print(json.dumps(rows, indent=2))
        return
    t = Table(title=f"deterministic returns over {episodes} episodes (seeds {seed}..{seed + episodes - 1})")
    for c in ("run", "mean", "min", "max"):
        t.add_column(c, no_wrap=c == "run")
    for r in rows:
        t.add_row(r["run"], f"{r['mean']:.1f}", f"{r['min']:.1f}", f"{r['max']:.1f}")
    out.print(t)



@app.command("export")
def export(
    run_dir: Annotated[Path, typer.Argument(help="A finished run folder.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="The ONNX file to write.")],
    zoo: Annotated[Optional[Path], typer.Option("--zoo", help="Zoo holding the sources (default: the "
                                                "one the run was trained with).")] = None,
) -> None:
    """The whole deterministic target as one ONNX graph: raw observation in, the env's action out.

    Sources (each with its own normalisation), the target's normalisation, its head and output rule in one graph.

    Needs the onnx extra: pip install "multipolar\\[onnx]". Metadata: the run, its sources' content hashes.

    Example: multipolar export runs/quickstart/cartpole-multipolar-k4-i8-s1-* -o policy.onnx
    """
    from multipolar_cli.deploy.onnx_export import describe, export as export_run
    from multipolar_cli.errors import UserError

    # replacing an earlier export is fine; any other file may be an input (the run's own policy)
    if output.exists() and not output.is_dir() and output.suffix.lower() != ".onnx":
        raise UserError(f"-o {output} exists and is not an .onnx file: export replaces only an earlier export")
    path = export_run(run_dir, output, zoo)
    print(f"wrote {path}: {describe(path)}")
