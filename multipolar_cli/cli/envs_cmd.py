"""`multipolar envs` and `multipolar sample-envs`: environment families and instances."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from multipolar_cli.cli.common import (
    app,
    err,
    out,
)


@app.command("envs")
def envs_cmd(as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False) -> None:
    """List the environment families and their sampled parameters.

    Example: multipolar envs
    """
    from multipolar_cli.envs import FAMILIES

    if as_json:
        data = [{"env": f.name, "env_id": f.env_id, "algorithm": f.algorithm, "paper_table": f.paper_table,
                 "params": {p.name: {"low": p.low, "high": p.high, "default": p.default, "doc": p.doc}
                            for p in f.params},
                 "physics": {"correct": "the default", **{v.name: v.doc for v in f.physics_variants}}}
                for f in FAMILIES.values()]
        print(json.dumps(data, indent=2))
        return
    from rich.text import Text

    for f in FAMILIES.values():  # one table per family: three columns fit a terminal
        t = Table(title=f"{f.name}: {f.env_id}, {f.algorithm.upper()}, paper {f.paper_table}", title_justify="left")
        t.add_column("parameter", no_wrap=True)
        t.add_column("range", no_wrap=True)
        t.add_column("meaning")
        for p in f.params:  # Text: the docs' units, e.g. [m], are not rich markup
            t.add_row(p.name, Text(f"[{p.low:g}, {p.high:g}]"), Text(p.doc))
        out.print(t)
        for v in f.physics_variants:
            out.print(Text(f"  --physics {v.name}: {v.doc}"))


@app.command("sample-envs")
def sample_envs(
    env: Annotated[str, typer.Argument(help="Environment family, e.g. cartpole (see `multipolar envs`).")],
    n: Annotated[int, typer.Option("-n", help="Number of instances (at most 100,000).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="JSON file to write.")],
    seed: Annotated[int, typer.Option("--seed", min=0, max=2**32 - 1, help="Sampling seed: same seed, same file.")] = 0,
    ranges: Annotated[list[str], typer.Option("--range", help="Override a range: name=low:high (repeatable).")] = [],
    physics: Annotated[str, typer.Option("--physics", help="How the parameters reach the simulator: correct "
                                         "(default) or a family's variant, e.g. cartpole's original (the "
                                         "authors' code; see `multipolar envs`).")] = "correct",
) -> None:
    """Sample N environment instances from the paper's parameter ranges into a JSON file.

    Example: multipolar sample-envs cartpole -n 16 --seed 0 -o cartpole.json --range length=0.5:1.5
    """
    from multipolar_cli.envs import instances

    inst = instances.sample(env, n, seed, ranges, physics)
    instances.write(inst, output)
    note = "" if physics == "correct" else f" ({physics} physics)"
    err.print(f"wrote {len(inst.instances)} {env} instances{note} to {output}")

