"""`multipolar zoo ...`: inspect, import and evaluate source policies."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Table

from multipolar_cli.cli.common import (
    ZooOpt,
    _fmt,
    _warn,
    err,
    out,
    parse_names,
    zoo_app,
)


@zoo_app.command("list")
def zoo_list(
    env: Annotated[Optional[str], typer.Option("--env", help="Only this environment family.")] = None,
    zoo: ZooOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print a JSON list.")] = False,
) -> None:
    """List the zoo's source policies.

    Example: multipolar zoo list --env cartpole --json
    """
    from multipolar_cli.envs import get_family
    from multipolar_cli.errors import UserError
    from multipolar_cli.zoo.store import Zoo, summary

    if env is not None:
        get_family(env)
    z = Zoo(zoo)
    if not z.root.is_dir():  # a mistyped --zoo or MULTIPOLAR_ZOO is not an empty zoo
        raise UserError(f"zoo folder {z.root} does not exist" + (" (MULTIPOLAR_ZOO)" if zoo is None else ""))
    problems: list[str] = []
    rows = [summary(m) for m in z.list(env, problems)]
    for p in problems:  # one bad file should not hide the rest of the zoo
        _warn(f"skipped {p}")
    if as_json:
        print(json.dumps(rows, indent=2))
        return
    t = Table(title=f"zoo {z.root} ({len(rows)} sources)")
    # the id is <env>[-<physics>]-i<instance>-s<seed>; --json has every field
    for c in ("id", "algo", "physics", "timesteps", "final return"):
        t.add_column(c, no_wrap=True, justify="left" if c in ("id", "algo", "physics") else "right")
    for r in rows:
        t.add_row(r["id"], r["algorithm"], r["physics"], f"{r['timesteps']:,}", _fmt(r["final_return"]))
    out.print(t)


@zoo_app.command("show")
def zoo_show(
    entry_id: Annotated[str, typer.Argument(help="Zoo id, e.g. cartpole-i0-s1.")],
    zoo: ZooOpt = None,
) -> None:
    """Show one source's metadata (after a full integrity check).

    Example: multipolar zoo show cartpole-i0-s1
    """
    from multipolar_cli.zoo.store import Zoo, describe

    entry = Zoo(zoo).load(entry_id)
    print(describe(entry.meta))


@zoo_app.command("import")
def zoo_import(
    files: Annotated[list[Path], typer.Argument(help="Zoo entry files (.safetensors) to add.")],
    zoo: ZooOpt = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace existing entries.")] = False,
) -> None:
    """Add source files from elsewhere after a full integrity check (never executes their content).

    Example: multipolar zoo import ~/Downloads/hopper-i3-s1.safetensors --zoo myzoo
    """
    from multipolar_cli.fileio import check_output_dir
    from multipolar_cli.zoo.store import Zoo, import_entries

    root = Zoo(zoo).root
    check_output_dir(root, "--zoo")
    for dest in import_entries(files, root, overwrite):
        err.print(f"imported {dest}")


@zoo_app.command("evaluate")
def zoo_evaluate(
    entry_ids: Annotated[str, typer.Argument(help="Source reference(s): a or a,b,c (zoo ids, files, hf:, sb3:, "
                                                  "py:, plugin:, as transfer --sources).")],
    zoo: ZooOpt = None,
    episodes: Annotated[int, typer.Option("--episodes", min=1, max=10_000, help="Episodes per policy.")] = 10,
    seed: Annotated[int, typer.Option("--seed", min=0, max=2**31 - 1000, help="Seed of the first episode.")] = 0,
    instances_file: Annotated[Optional[Path], typer.Option("--instances", help="Evaluate on this file's --target "
                                                           "instead of the source's own instance.")] = None,
    target: Annotated[Optional[int], typer.Option("--target", help="Instance id in --instances.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Deterministic returns of sources in their own instance (or a target's), beside a random policy.

    A Python controller, which has no instance of its own, is evaluated on the stock env.

    Example: multipolar zoo evaluate cartpole-i0-s1,cartpole-i1-s1 --episodes 10
    """
    from multipolar_cli.deploy.evaluate import compare
    from multipolar_cli.envs import DEFAULT_PHYSICS, get_family, instances
    from multipolar_cli.envs.check import check_instance
    from multipolar_cli.errors import UserError
    from multipolar_cli.zoo.refs import resolve_all
    from multipolar_cli.zoo.store import Zoo, check_fits

    if episodes < 1:
        raise UserError("--episodes must be at least 1")
    if (instances_file is None) != (target is None):
        raise UserError("--instances and --target go together")
    inst_set = instances.read(instances_file) if instances_file is not None else None
    inst = inst_set.get(target) if inst_set is not None else None
    entries = resolve_all(parse_names(entry_ids, "sources"), Zoo(zoo),
                          get_family(inst_set.family) if inst_set is not None else None)
    for e in entries:
        if inst_set is not None and inst_set.family != e.meta.family:
            raise UserError(f"source {e.meta.id} is from env {e.meta.family}, the instances are {inst_set.family}")
    where = []  # (entry, params, physics, where it is evaluated)
    for e in entries:
        if inst is not None:
            where.append((e, inst.params, inst.physics, f"instance {inst.id}"))
        elif e.meta.instance is not None:
            where.append((e, e.meta.instance.params, e.meta.instance.physics, "own instance"))
        else:  # a controller belongs to no instance: the stock env, where the family has one
            stock = get_family(e.meta.family).default_params()
            if stock is None:
                raise UserError(f"source {e.meta.id} has no instance of its own, and {e.meta.family} no stock one: "
                                f"evaluate it with --instances FILE --target N")
            where.append((e, stock, DEFAULT_PHYSICS, "stock env"))
    for e, params, physics, on in where:  # every source checked against its env before any episode runs
        family = get_family(e.meta.family)
        check_instance(family, params, physics, f"instance {inst.id} of {instances_file}" if inst is not None
                       else f"the own instance of source {e.meta.id}" if on == "own instance" else
                       f"the stock {family.name} env")
        check_fits(family, params, [e], physics)
    rows = []
    for e, params, physics, on in where:
        family = get_family(e.meta.family)
        res = compare(family, params, e.actor, episodes, seed, physics)
        rows.append({"id": e.meta.id, "env": family.name, "evaluated_on": on,
                     **{f"{k}_{m}": v[m] for k, v in res.items() for m in ("mean", "std")}, "episodes": episodes})
    if as_json:
        print(json.dumps(rows, indent=2))
        return
    t = Table(title=f"returns over {episodes} episodes (seeds {seed}..{seed + episodes - 1}): "
                    "the source acting deterministically, and uniformly random actions")
    for c in ("id", "on", "source", "random policy"):
        t.add_column(c, no_wrap=c == "id")
    for r in rows:
        t.add_row(r["id"], r["evaluated_on"], f"{r['source_mean']:.1f} ± {r['source_std']:.1f}",
                  f"{r['random_mean']:.1f} ± {r['random_std']:.1f}")
    out.print(t)



@zoo_app.command("push")
def zoo_push(
    entry_ids: Annotated[str, typer.Argument(help="Zoo id(s) to upload: a or a,b,c.")],
    repo: Annotated[str, typer.Option("--repo", help="Hugging Face Hub model repo: ORG/NAME (created if missing).")],
    private: Annotated[bool, typer.Option("--private", help="Create the repo private (an existing repo keeps its "
                                          "visibility; a public one is refused).")] = False,
    zoo: ZooOpt = None,
) -> None:
    """Upload zoo entries to a Hugging Face Hub model repo, byte for byte, with a model card.

    One commit adds the entries' .safetensors files and a README.md model card (library multipolar,
    env ids as tags, each entry's final return as a mean_reward result, a table of all the repo's
    entries). Prints the repo URL and the commit. The token comes from HF_TOKEN or `hf auth login`
    (never printed); HF_ENDPOINT points at another Hub.

    Example: multipolar zoo push cartpole-i0-s1,cartpole-i1-s1 --repo my-org/cartpole-sources
    """
    from multipolar_cli.zoo.hub import parse_repo, push
    from multipolar_cli.zoo.store import Zoo

    repo_id, revision = parse_repo(repo)
    if revision is not None:
        from multipolar_cli.errors import UserError

        raise UserError(f"--repo takes ORG/NAME: a push goes to the main branch, not @{revision}")
    z = Zoo(zoo)
    entries = [z.load(i) for i in parse_names(entry_ids, "zoo ids")]  # the full check before anything goes up
    problems: list[str] = []
    url, commit = push(entries, repo_id, private, problems)
    for p in problems:
        _warn(p)
    err.print(f"pushed {len(entries)} entr{'y' if len(entries) == 1 else 'ies'} to {repo_id}", markup=False,
              highlight=False)
    print(url)
    print(f"commit {commit}")


@zoo_app.command("pull")
def zoo_pull(
    repo: Annotated[str, typer.Argument(help="Hub repo: ORG/NAME or ORG/NAME@REVISION (branch, tag or commit).")],
    zoo: ZooOpt = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace existing entries.")] = False,
) -> None:
    """Add a Hugging Face Hub repo's zoo entries to the zoo, after the full integrity check.

    Only *.safetensors files are downloaded: pickles or anything else in the repo are never fetched
    nor loaded. Every file is checked (header, metadata, content hash, shapes) before any is written.
    With HF_HUB_OFFLINE=1 the files come from the local Hub cache of an earlier pull. Prints each
    imported file and the commit they came from.

    Example: multipolar zoo pull my-org/cartpole-sources --zoo myzoo
    Example: multipolar zoo pull my-org/cartpole-sources@v1 --zoo myzoo --overwrite
    """
    from multipolar_cli.fileio import check_output_dir
    from multipolar_cli.zoo.hub import parse_repo, pull
    from multipolar_cli.zoo.store import Zoo

    repo_id, revision = parse_repo(repo)
    root = Zoo(zoo).root
    check_output_dir(root, "--zoo")
    paths, commit = pull(repo_id, revision, root, overwrite)
    for p in paths:
        print(f"imported {p}")
    print(f"from {repo_id}@{revision or 'main'} commit {commit}")


@zoo_app.command("import-sb3")
def zoo_import_sb3(
    model: Annotated[Path, typer.Argument(help="A Stable-Baselines3 model zip (model.save, RL Zoo's <env>.zip).")],
    env: Annotated[str, typer.Option("--env", help="Environment family it acts in, e.g. cartpole.")],
    instances_file: Annotated[Optional[Path], typer.Option("--instance", help="Instances file of the dynamics it "
                                                           "was trained on (with --id).")] = None,
    instance_id: Annotated[Optional[int], typer.Option("--id", help="Instance id in --instance.")] = None,
    default_instance: Annotated[bool, typer.Option("--default-instance", help="It was trained on the stock env "
                                                   "(e.g. gymnasium's CartPole-v1), as RL Zoo models are.")] = False,
    vecnormalize: Annotated[Optional[Path], typer.Option(
        "--vecnormalize", help="Its VecNormalize statistics (default: vecnormalize.pkl or vec_normalize.pkl beside "
        "the zip or in <zip name>/, where RL Zoo and the Hub put them).")] = None,
    no_vecnormalize: Annotated[bool, typer.Option("--no-vecnormalize", help="Ignore a VecNormalize file beside "
                                                  "the zip.")] = False,
    activation: Annotated[Optional[str], typer.Option("--activation", help="tanh or relu: overrides what is read "
                                                      "from the model (or SB3's default).")] = None,
    zoo_id: Annotated[Optional[str], typer.Option("--zoo-id", help="Zoo id to save it as (default: sb3-<zip name>).")
                      ] = None,
    zoo: ZooOpt = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing entry.")] = False,
) -> None:
    """Turn an SB3 PPO/A2C/SAC/TD3/DQN model with an MLP policy into a zoo source, running no code from it.

    Reads the policy's weights (torch.load with weights_only=True), the plain JSON of its `data`
    (never the cloudpickled fields) and the VecNormalize statistics through an allow-list unpickler.
    The deterministic action path becomes the source: argmax (Discrete), the clipped Gaussian mean
    (PPO/A2C, Box) or the tanh-squashed mean rescaled to the bounds (SAC, TD3).

    Example: multipolar zoo import-sb3 ppo-CartPole-v1.zip --env cartpole --default-instance --zoo myzoo
    """
    import re

    from multipolar_cli.envs import get_family, instances
    from multipolar_cli.envs.check import check_instance
    from multipolar_cli.errors import UserError
    from multipolar_cli.fileio import check_output_dir
    from multipolar_cli.zoo.sb3 import default_entry_id, find_vecnormalize, import_sb3
    from multipolar_cli.zoo.store import ID_PATTERN, Zoo, load_source

    family = get_family(env)
    if default_instance == (instances_file is not None):
        raise UserError("give either --instance FILE --id N (the instance it was trained on) or --default-instance")
    if (instances_file is None) != (instance_id is None):
        raise UserError("--instance and --id go together")
    entry_id = zoo_id if zoo_id is not None else default_entry_id(model)
    if not re.match(ID_PATTERN, entry_id):
        raise UserError(f"--zoo-id {entry_id!r}: lowercase letters, digits, '.', '_' and '-', starting with a "
                        "letter or digit")
    inst = file_name = None  # None: the stock env
    if instances_file is not None:
        inst_set = instances.read(instances_file)
        if inst_set.family != family.name:
            raise UserError(f"instances file {instances_file} is for env {inst_set.family}, not {family.name}")
        inst, file_name = inst_set.get(instance_id), instances_file.name
        check_instance(family, inst.params, inst.physics, f"instance {inst.id} of {instances_file}")
    root = Zoo(zoo).root
    check_output_dir(root, "--zoo")
    vecnormalize, found = find_vecnormalize(model, vecnormalize, no_vecnormalize)
    path = import_sb3(model, family, inst, root, entry_id, overwrite, vecnormalize, activation, file_name)
    meta = load_source(path).meta
    prov = meta.provenance
    if meta.obs_norm.enabled:
        norm = f"normalised with {vecnormalize}" + (" (found beside the model; --no-vecnormalize ignores it)"
                                                     if found else "")
    elif vecnormalize is not None:
        norm = f"not normalised ({vecnormalize} has norm_obs=False)"
    else:
        norm = "not normalised (no VecNormalize file)"
    err.print(f"imported {meta.algorithm.upper()} model {model.name} as {meta.id}: hidden {meta.architecture.hidden}, "
              f"activation {meta.architecture.activation} ({prov['activation_from']}), observations {norm}",
              markup=False, highlight=False, soft_wrap=True)
    err.print(f"wrote {path}", markup=False, highlight=False, soft_wrap=True)
