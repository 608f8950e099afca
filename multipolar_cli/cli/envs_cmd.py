"""`multipolar envs` and `multipolar sample-envs`: environment families and instances."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from multipolar_cli.cli.common import (
    MAX_SEED,
    _warn,
    app,
    err,
    out,
)

envs_app = typer.Typer()  # its help is the callback's docstring
app.add_typer(envs_app, name="envs")


@envs_app.callback(invoke_without_command=True)
def envs_cmd(ctx: typer.Context,
             as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False) -> None:
    """List the environment families (built-in and plugins) and their sampled parameters.

    `multipolar envs check FAMILY` tests that each parameter of one changes its dynamics.

    Example: multipolar envs
    """
    if ctx.invoked_subcommand is not None:
        return
    from multipolar_cli.envs import FAMILIES

    families = FAMILIES.usable()
    # a plugin's preset is checked here too (the built-ins' are tested), as `envs check` and training
    # would refuse it; only with plugins does listing import torch for it
    preset_errors = {}
    if any(not FAMILIES.registration(f.name).builtin for f in families):
        from multipolar_cli.envs.check import _preset_error

        preset_errors = {f.name: e for f in families if not FAMILIES.registration(f.name).builtin
                         and (e := _preset_error(f)) is not None}
    if as_json:
        data = []
        for f in families:
            entry = {"env": f.name, "env_id": f.env_id, "algorithm": f.algorithm, "paper_table": f.paper_table,
                     "params": {p.name: {"low": p.low, "high": p.high, "default": p.default, "doc": p.doc}
                                for p in f.params},
                     "physics": {"correct": "the default", **{v.name: v.doc for v in f.physics_variants}}}
            reg = FAMILIES.registration(f.name)
            if not reg.builtin:
                entry["plugin"] = {"ref": reg.ref, "from": reg.origin, "preset_error": preset_errors.get(f.name)}
            data.append(entry)
        print(json.dumps(data, indent=2))
    else:
        from rich.text import Text

        for f in families:  # one table per family: three columns fit a terminal
            reg = FAMILIES.registration(f.name)
            where = f"paper {f.paper_table}" if f.paper_table else ""
            if not reg.builtin:
                where = ", ".join(x for x in (where, f"plugin from {reg.origin}",
                                              "INVALID PRESET" if f.name in preset_errors else "") if x)
            t = Table(title=Text(", ".join(x for x in (f"{f.name}: {f.env_id}", f.algorithm.upper(), where) if x)),
                      title_justify="left")
            t.add_column("parameter", no_wrap=True)
            t.add_column("range", no_wrap=True)
            t.add_column("meaning")
            for p in f.params:  # Text: the docs' units, e.g. [m], are not rich markup
                t.add_row(p.name, Text(f"[{p.low:g}, {p.high:g}]"), Text(p.doc))
            out.print(t)
            for v in f.physics_variants:
                out.print(Text(f"  --physics {v.name}: {v.doc}"))
    for problem in [*FAMILIES.problems(), *preset_errors.values()]:
        _warn(problem)


@envs_app.command("check")
def envs_check(
    env: Annotated[str, typer.Argument(help="Environment family, e.g. cartpole (see `multipolar envs`).")],
    steps: Annotated[int, typer.Option("--steps", min=1, max=100_000, help="Env steps per rollout.")] = 100,
    seed: Annotated[int, typer.Option("--seed", min=0, max=MAX_SEED, help="Seed of the actions and resets.")] = 0,
    physics: Annotated[str, typer.Option("--physics", help="Check the family under this physics (see "
                                         "`multipolar envs`).")] = "correct",
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Check that each parameter of a family changes the dynamics (exit code 1 if one does not).

    Rolls the env out at the ranges' midpoints and with each parameter at 90 % of its range, with the
    same actions and seed, and compares the observations; also that no parameter changes the spaces
    (at 10 % or 90 % of its range), that the same parameters replay exactly (alone and with another
    instance stepped in between) and that the preset is valid.

    Example: multipolar envs check cartpole --steps 100
    """
    from rich.text import Text

    from multipolar_cli.envs import get_family
    from multipolar_cli.envs.check import check_family

    result = check_family(get_family(env), steps=steps, seed=seed, physics=physics)
    if as_json:
        print(json.dumps(result.to_json(), indent=2))
    else:
        t = Table(title=Text(f"{result.family}: {result.env_id}, {steps} steps, seed {seed}"
                             + ("" if physics == "correct" else f", {physics} physics")), title_justify="left")
        for c in ("parameter", "midpoint", "changed to", "effect", "max |obs difference|"):
            t.add_column(c, no_wrap=True)
        for p in result.params:
            effect = "CHANGES SPACES" if p.changes_spaces else "effective" if p.effective else "NO EFFECT"
            t.add_row(p.name, f"{p.base:g}", f"{p.changed:g}", effect,
                      "" if p.changes_spaces else f"{p.max_obs_diff:.3g}")
        out.print(t)
        for p in result.params:
            if p.changes_spaces:
                out.print(Text(f"{p.name} changes the {p.changes_spaces}: a source of one instance cannot act "
                               f"in another"))
        out.print(Text("same parameters, same trajectory: "
                       + ("yes" if result.deterministic else f"NO (differ by up to {result.replay_max_obs_diff:.3g})")))
        out.print(Text("instances isolated (another stepped in between): "
                       + ("yes" if result.isolated else "not known (not deterministic)" if not result.deterministic
                          else f"NO (differ by up to {result.isolation_max_obs_diff:.3g})")))
        out.print(Text("preset: " + ("valid" if result.preset_error is None else f"INVALID: {result.preset_error}")))
    if not result.ok:
        problems = [f"no effect: {', '.join(result.no_effect)}" if result.no_effect else "",
                    f"changes the spaces: {', '.join(result.changing_spaces)}" if result.changing_spaces else "",
                    "" if result.deterministic else "not deterministic",
                    "" if result.isolated or not result.deterministic else "instances share state",
                    "" if result.preset_error is None else "invalid preset"]
        err.print(Text(f"{result.family}: check failed ({'; '.join(x for x in problems if x)})"))
        raise typer.Exit(1)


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

