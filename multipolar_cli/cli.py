"""The `multipolar` command line: parses arguments and delegates to the library."""

from __future__ import annotations

import json
import os
import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer
from typer import Abort

try:  # recent typer vendors click; older releases use click itself
    from typer._click.exceptions import ClickException, NoArgsIsHelpError, UsageError
except ImportError:  # pragma: no cover
    from click.exceptions import ClickException, UsageError

    NoArgsIsHelpError = ()
from rich.console import Console
from rich.table import Table

from multipolar_cli import __version__

if TYPE_CHECKING:
    from multipolar_cli.ci_worker import CIWorker

app = typer.Typer(
    name="multipolar",
    help="Transfer RL from a zoo of frozen source policies (MULTIPOLAR, IJCAI 2020).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
zoo_app = typer.Typer(help="Inspect the zoo of source policies.\n\nExample: multipolar zoo list --env cartpole",
                      no_args_is_help=True)
app.add_typer(zoo_app, name="zoo")

# results (tables, JSON) go to stdout; piped into a file they are not cut to rich's default 80 columns
out = Console(width=None if sys.stdout.isatty() or "COLUMNS" in os.environ else 160)
err = Console(stderr=True)  # progress and messages go to stderr

MAX_SEED = 2**32 - 1  # numpy's and SB3's seed range
ZooOpt = Annotated[Optional[Path], typer.Option("--zoo", help="Zoo folder (default: the shipped zoo).")]
SetOpt = Annotated[list[str], typer.Option("--set", help="Override a hyperparameter: key=value (repeatable).")]
ConfigOpt = Annotated[Optional[Path], typer.Option("--config", help="YAML file of hyperparameter overrides.")]
JobsOpt = Annotated[int, typer.Option("-j", "--jobs", min=1, help="Runs in parallel (one process each).")]
ThreadsOpt = Annotated[int, typer.Option("--threads", min=1, help="Torch and BLAS threads per run.")]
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
        values.extend(range(lo, int(m.group(2) or lo) + 1))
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
    from multipolar_cli.config import load_yaml, parse_set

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


@app.command("envs")
def envs_cmd(as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False) -> None:
    """List the environment families and their sampled parameters.

    Example: multipolar envs
    """
    from multipolar_cli.envs import FAMILIES

    if as_json:
        data = [{"env": f.name, "env_id": f.env_id, "algorithm": f.algorithm, "paper_table": f.paper_table,
                 "params": {p.name: {"low": p.low, "high": p.high, "doc": p.doc} for p in f.params}}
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


@app.command("sample-envs")
def sample_envs(
    env: Annotated[str, typer.Argument(help="Environment family, e.g. cartpole (see `multipolar envs`).")],
    n: Annotated[int, typer.Option("-n", help="Number of instances.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="JSON file to write.")],
    seed: Annotated[int, typer.Option("--seed", min=0, max=2**32 - 1, help="Sampling seed: same seed, same file.")] = 0,
    ranges: Annotated[list[str], typer.Option("--range", help="Override a range: name=low:high (repeatable).")] = [],
) -> None:
    """Sample N environment instances from the paper's parameter ranges into a JSON file.

    Example: multipolar sample-envs cartpole -n 16 --seed 0 -o cartpole.json --range length=0.5:1.5
    """
    from multipolar_cli import instances

    inst = instances.sample(env, n, seed, ranges)
    instances.write(inst, output)
    err.print(f"wrote {len(inst.instances)} {env} instances to {output}")


@app.command("train-source")
def train_source(
    instances_file: Annotated[Path, typer.Option("--instances", help="Instances JSON (from sample-envs).")],
    ids: Annotated[str, typer.Option("--ids", help="Instance ids: 0,1,2 or 0-7.")],
    seeds: Annotated[str, typer.Option("--seeds", "--seed", help="Training seeds: 1,2.")] = "1",
    timesteps: Annotated[Optional[int], typer.Option("--timesteps", help="Budget (default: the paper's).")] = None,
    zoo: ZooOpt = None,
    jobs: JobsOpt = 1,
    sets: SetOpt = [],
    config: ConfigOpt = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace existing zoo entries.")] = False,
    threads: ThreadsOpt = 1,
) -> None:
    """Train one source per (instance, seed) with the paper's preset and save each into the zoo.

    Example: multipolar train-source --instances cartpole.json --ids 0-7 --seeds 1 --zoo zoo -j 2
    """
    from multipolar_cli import instances
    from multipolar_cli.config import resolve
    from multipolar_cli.envs import get_family
    from multipolar_cli.errors import UserError
    from multipolar_cli.fileio import check_output_dir
    from multipolar_cli.runner import run_jobs
    from multipolar_cli.training import SourceJob, source_id
    from multipolar_cli.zoo import Zoo

    inst_set = instances.read(instances_file)
    family = get_family(inst_set.family)
    cfg = resolve(family, _overrides(config, sets), timesteps)
    zoo_obj = Zoo(zoo)
    check_output_dir(zoo_obj.root, "--zoo")
    plan = []
    for i in parse_ints(ids, "--ids"):
        inst = inst_set.get(i)
        for s in parse_ints(seeds, "--seeds"):
            entry = source_id(family.name, i, s)
            if zoo_obj.path(entry).exists() and not overwrite:
                raise UserError(f"zoo entry {entry} already exists in {zoo_obj.root} (pass --overwrite to replace it)")
            plan.append(SourceJob(family=family.name, instance=inst.model_dump(), seed=s,
                                  config=cfg.model_dump(mode="json"), zoo=str(zoo_obj.root), entry_id=entry,
                                  overwrite=overwrite, instances_file=instances_file.name))
    outcomes = run_jobs(plan, workers=jobs, threads=threads, console=err)
    t = Table(title=f"sources trained into {zoo_obj.root}")
    for c in ("id", "final return (last 100 episodes)"):
        t.add_column(c)
    for o in outcomes:
        if o.ok:
            t.add_row(o.result["id"], _fmt(o.result["final_return"]))
    out.print(t)
    _finish(outcomes)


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
    from multipolar_cli.zoo import Zoo, summary

    if env is not None:
        get_family(env)
    z = Zoo(zoo)
    if zoo is not None and not z.root.is_dir():
        raise UserError(f"zoo folder {z.root} does not exist")
    problems: list[str] = []
    rows = [summary(m) for m in z.list(env, problems)]
    for p in problems:  # one bad file should not hide the rest of the zoo
        _warn(f"skipped {p}")
    if as_json:
        print(json.dumps(rows, indent=2))
        return
    t = Table(title=f"zoo {z.root} ({len(rows)} sources)")
    # the id is <env>-i<instance>-s<seed>; --json has every field
    for c in ("id", "algo", "timesteps", "final return"):
        t.add_column(c, no_wrap=True, justify="left" if c in ("id", "algo") else "right")
    for r in rows:
        t.add_row(r["id"], r["algorithm"], f"{r['timesteps']:,}", _fmt(r["final_return"]))
    out.print(t)


@zoo_app.command("show")
def zoo_show(
    entry_id: Annotated[str, typer.Argument(help="Zoo id, e.g. cartpole-i0-s1.")],
    zoo: ZooOpt = None,
) -> None:
    """Show one source's metadata (after a full integrity check).

    Example: multipolar zoo show cartpole-i0-s1
    """
    from multipolar_cli.zoo import Zoo, describe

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
    from multipolar_cli.zoo import Zoo, import_entries

    root = Zoo(zoo).root
    check_output_dir(root, "--zoo")
    for dest in import_entries(files, root, overwrite):
        err.print(f"imported {dest}")


@zoo_app.command("evaluate")
def zoo_evaluate(
    entry_ids: Annotated[str, typer.Argument(help="Zoo id(s): a or a,b,c.")],
    zoo: ZooOpt = None,
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="Episodes per policy.")] = 10,
    seed: Annotated[int, typer.Option("--seed", min=0, max=2**31 - 1000, help="Seed of the first episode.")] = 0,
    instances_file: Annotated[Optional[Path], typer.Option("--instances", help="Evaluate on this file's --target "
                                                           "instead of the source's own instance.")] = None,
    target: Annotated[Optional[int], typer.Option("--target", help="Instance id in --instances.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Deterministic returns of sources in their own instance (or a target's), beside a random policy.

    Example: multipolar zoo evaluate cartpole-i0-s1,cartpole-i1-s1 --episodes 10
    """
    from multipolar_cli import instances
    from multipolar_cli.envs import get_family
    from multipolar_cli.errors import UserError
    from multipolar_cli.evaluate import compare
    from multipolar_cli.zoo import Zoo

    if episodes < 1:
        raise UserError("--episodes must be at least 1")
    if (instances_file is None) != (target is None):
        raise UserError("--instances and --target go together")
    z = Zoo(zoo)
    entries = [z.load(i) for i in parse_names(entry_ids, "zoo ids")]
    inst_set = instances.read(instances_file) if instances_file is not None else None
    inst = inst_set.get(target) if inst_set is not None else None
    for e in entries:
        if inst_set is not None and inst_set.family != e.meta.family:
            raise UserError(f"source {e.meta.id} is from env {e.meta.family}, the instances are {inst_set.family}")
    rows = []
    for e in entries:
        family = get_family(e.meta.family)
        params = inst.params if inst is not None else e.meta.instance.params
        res = compare(family, params, e.actor, episodes, seed)
        rows.append({"id": e.meta.id, "env": family.name, "evaluated_on": "own instance" if inst is None
                     else f"instance {inst.id}", **{f"{k}_{m}": v[m] for k, v in res.items() for m in ("mean", "std")},
                     "episodes": episodes})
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


def _targets_setup(methods: str, flag: str, instances_file: Path, config: Optional[Path], sets: list[str],
                   timesteps: Optional[int], zoo: Optional[Path]):
    """What `transfer` and `sweep` both check first: methods, instances, hyperparameters, zoo."""
    from multipolar_cli import instances
    from multipolar_cli.config import resolve
    from multipolar_cli.envs import get_family
    from multipolar_cli.errors import UserError
    from multipolar_cli.heads import ALL_METHODS
    from multipolar_cli.zoo import Zoo

    method_list = list(dict.fromkeys(parse_names(methods, flag)))
    for m in method_list:
        if m not in ALL_METHODS:
            raise UserError(f"unknown method {m!r} (known: {', '.join(ALL_METHODS)})")
    inst_set = instances.read(instances_file)
    family = get_family(inst_set.family)
    cfg = resolve(family, _overrides(config, sets), timesteps)
    return method_list, inst_set, family, cfg, Zoo(zoo)


@app.command("transfer")
def transfer(
    instances_file: Annotated[Path, typer.Option("--instances", help="Instances JSON holding the target.")],
    target: Annotated[str, typer.Option("--target", "--targets", help="Target instance id(s): 8 or 8,9 or 8-15.")],
    method: Annotated[str, typer.Option("--method", "--methods", help="mlp, rpl, multipolar, multipolar-fixed-agg, "
                                        "multipolar-no-aux-state, a2t (comma list: each runs). "
                                        "mlp ignores --sources; rpl uses the first one.")] = "multipolar",
    sources: Annotated[Optional[str], typer.Option("--sources", help="Zoo ids: a,b,c,d (not for mlp).")] = None,
    timesteps: Annotated[Optional[int], typer.Option("--timesteps", help="Budget (default: the paper's).")] = None,
    seed: Annotated[str, typer.Option("--seed", "--seeds", help="Seed(s): 1 or 1,2,3.")] = "1",
    runs: Annotated[Path, typer.Option("--runs", help="Folder for run folders.")] = Path("runs"),
    zoo: ZooOpt = None,
    jobs: JobsOpt = 1,
    sets: SetOpt = [],
    config: ConfigOpt = None,
    allow_own_source: Annotated[bool, typer.Option("--allow-own-source",
                                                   help="Allow a source trained on the target's instance.")] = False,
    overwrite: OverwriteRunsOpt = False,
    threads: ThreadsOpt = 1,
) -> None:
    """Train target agents: every combination of targets x methods x seeds.

    Example: multipolar transfer --instances cartpole.json --target 8 --sources a,b,c,d \\
    --method multipolar --timesteps 50000 --seed 1,2 --runs runs -j 2
    """
    from multipolar_cli.errors import UserError
    from multipolar_cli.fileio import check_output_dir
    from multipolar_cli.runner import run_jobs
    from multipolar_cli.training import check_sources, make_transfer_job

    methods, inst_set, family, cfg, zoo_obj = _targets_setup(method, "--method", instances_file, config, sets,
                                                             timesteps, zoo)
    source_ids = parse_names(sources, "--sources") if sources is not None else []
    if any(m != "mlp" for m in methods) and not source_ids:
        raise UserError("--sources is required for transfer methods (e.g. --sources a,b,c,d)")
    entries = [zoo_obj.load(s) for s in source_ids]
    targets = [inst_set.get(t) for t in parse_ints(target, "--target")]
    seeds = parse_ints(seed, "--seed")
    plan = []
    for t in targets:
        for m in methods:
            check_sources(family, t, entries, m, allow_own=allow_own_source)
            for s in seeds:
                plan.append(make_transfer_job(family, t, m, s, cfg, entries, zoo_obj, runs, str(instances_file),
                                              overwrite))
    check_output_dir(runs, "--runs")
    outcomes = run_jobs(plan, workers=jobs, threads=threads, console=err)
    _print_runs(outcomes, cfg.timesteps)
    _finish(outcomes)


@app.command("sweep")
def sweep(
    instances_file: Annotated[Path, typer.Option("--instances", help="Instances JSON holding the targets.")],
    targets: Annotated[str, typer.Option("--targets", "--target", help="Target instance ids: 8-15.")],
    methods: Annotated[str, typer.Option("--methods", "--method", help="Comma list, e.g. mlp,rpl,a2t,multipolar.")]
    = "mlp,rpl,a2t,multipolar",
    k: Annotated[int, typer.Option("--k", help="Sources per set (K).")] = 4,
    source_sets: Annotated[int, typer.Option("--source-sets", help="Random source sets per target.")] = 3,
    seeds: Annotated[str, typer.Option("--seeds", "--seed", help="Training seeds: 1,2,3.")] = "1,2,3",
    timesteps: Annotated[Optional[int], typer.Option("--timesteps", help="Budget (default: the paper's).")] = None,
    runs: Annotated[Path, typer.Option("--runs", help="Folder for run folders.")] = Path("runs"),
    zoo: ZooOpt = None,
    pool: Annotated[Optional[str], typer.Option("--pool", help="Draw sources only from these zoo ids.")] = None,
    sampling_seed: Annotated[int, typer.Option("--sampling-seed", min=0, max=2**32 - 1,
                                               help="Seed of the source-set draws.")] = 0,
    jobs: JobsOpt = 1,
    sets: SetOpt = [],
    config: ConfigOpt = None,
    overwrite: OverwriteRunsOpt = False,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Print the plan, run nothing.")] = False,
    threads: ThreadsOpt = 1,
) -> None:
    """The paper's protocol: per target, random K-source sets from the zoo x methods x seeds.

    Finished runs are kept, so an interrupted sweep resumes where it stopped.

    Example: multipolar sweep --instances zoo/instances/cartpole.json --targets 8-15 \\
    --methods mlp,rpl,a2t,multipolar --k 4 --source-sets 3 --seeds 1,2,3 --timesteps 100000 -j 2
    """
    from multipolar_cli import sweep as sweep_lib
    from multipolar_cli.errors import UserError
    from multipolar_cli.fileio import check_output_dir
    from multipolar_cli.runner import run_jobs

    if k < 1 or source_sets < 1:
        raise UserError("--k and --source-sets must be at least 1")
    method_list, inst_set, family, cfg, zoo_obj = _targets_setup(methods, "--methods", instances_file, config, sets,
                                                                 timesteps, zoo)
    if pool is not None:
        entries = [zoo_obj.load(i) for i in parse_names(pool, "--pool")]
    else:
        problems: list[str] = []
        entries = zoo_obj.entries(family.name, problems)
        for p in problems:  # a file we cannot read may be of any family: say so, draw from the rest
            _warn(f"skipped {p}")
    plan = sweep_lib.plan(family, [inst_set.get(t) for t in parse_ints(targets, "--targets")], method_list,
                          parse_ints(seeds, "--seeds"), cfg, entries, zoo_obj, runs, k, source_sets,
                          sampling_seed, str(instances_file), overwrite)
    if dry_run:
        for job in plan:
            print(f"{job.name}\t{','.join(job.sources) or '-'}")
        return
    check_output_dir(runs, "--runs")
    outcomes = run_jobs(plan, workers=jobs, threads=threads, console=err)
    _print_runs(outcomes, cfg.timesteps)
    _finish(outcomes)


def _print_runs(outcomes, budget: int) -> None:
    from multipolar_cli.report import read_episodes, run_score

    done = [o.result for o in outcomes if o.ok]
    if not done:
        return
    t = Table(title=f"runs (in {Path(done[0]['path']).parent})")
    t.add_column("run", no_wrap=True)  # the name is the folder to pass to `evaluate`: never cut
    for c in (f"mean return, first {budget:,} steps", "last 100 episodes"):
        t.add_column(c, justify="right")
    for r in done:
        steps, returns = read_episodes(Path(r["path"]) / "episodes.csv")
        t.add_row(r["name"], _fmt(run_score(steps, returns, budget)), _fmt(r["final_return"]))
    out.print(t)


@app.command("evaluate")
def evaluate(
    run_dirs: Annotated[list[Path], typer.Argument(help="Finished run folders.")],
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="Episodes per run.")] = 10,
    seed: Annotated[int, typer.Option("--seed", min=0, max=2**31 - 1000, help="Seed of the first episode.")] = 0,
    zoo: Annotated[Optional[Path], typer.Option("--zoo", help="Zoo holding the sources (default: the "
                                                "one the run was trained with).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Deterministic returns of trained targets in their own instance (policy.safetensors + sources).

    Example: multipolar evaluate runs/quickstart/cartpole-multipolar-k4-i8-s1-* --episodes 10
    """
    from multipolar_cli.errors import UserError
    from multipolar_cli.evaluate import episode_returns
    from multipolar_cli.target import load_target

    if episodes < 1:
        raise UserError("--episodes must be at least 1")
    targets = [(d, load_target(d, zoo)) for d in run_dirs]  # every folder checked before any episode runs
    rows = []
    for d, target in targets:
        r = episode_returns(target.family, target.params, target.act, episodes, seed)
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
    from multipolar_cli.ci_worker import CIWorker
    from multipolar_cli.errors import UserError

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
        from multipolar_cli import report as rep  # numpy and safetensors: after the child has started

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
        from multipolar_cli.plots import plot_learning_curves

        err.print(f"learning curves saved to {plot_learning_curves(loaded, plot)}")
    if fmt == "json":
        sys.stdout.write(rep.to_json(rows))
    elif fmt == "csv":
        sys.stdout.write(rep.to_csv(rows))
    elif fmt == "markdown":
        sys.stdout.write(rep.to_markdown(rows))
    else:
        out.print(rep.to_rich(rows))


def _version(value: bool) -> None:
    if value:
        print(f"multipolar {__version__}")
        raise typer.Exit()


@app.callback()
def _root(version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                                help="Print the version.")] = False) -> None:
    pass


_early_ci: list[CIWorker] = []  # the CI worker of a `report` command, started by main()


def main() -> None:
    from multipolar_cli.errors import UserError

    if sys.argv[1:2] == ["report"]:
        # report's wall time is mostly its CI process importing scipy.stats: start it before typer
        # parses the arguments (~0.3 s, most of it importing pydantic); unused, it is stopped below
        from multipolar_cli.ci_worker import ONE_BLAS_THREAD, CIWorker

        for var, n in ONE_BLAS_THREAD.items():  # nor does this process call BLAS (numpy not yet imported)
            os.environ.setdefault(var, n)
        _early_ci.append(CIWorker())
    try:
        rc = app(standalone_mode=False)
    except UserError as e:
        err.print(f"error: {e}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(2)
    except NoArgsIsHelpError as e:
        e.show()
        sys.exit(0)
    except UsageError as e:
        hint = f" (see `{e.ctx.command_path} --help`)" if e.ctx is not None else ""
        err.print(f"error: {e.format_message()}{hint}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(2)
    except ClickException as e:
        err.print(f"error: {e.format_message()}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(e.exit_code)
    except OSError as e:  # a folder where a file goes, no permission, a full disk: the user's to fix
        where = f": {e.filename}" if e.filename else ""
        err.print(f"error: {e.strerror or e}{where}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(2)
    except (Abort, KeyboardInterrupt):
        err.print("aborted", markup=False)
        sys.exit(130)
    finally:
        while _early_ci:
            _early_ci.pop().close()
    if rc == 130:  # typer turns Ctrl-C into exit code 130
        err.print("interrupted (unfinished runs were removed; finished ones are kept)", markup=False)
    sys.exit(rc if isinstance(rc, int) else 0)
