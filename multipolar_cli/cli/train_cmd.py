"""`multipolar train-source`, `transfer` and `sweep`: everything that trains."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Table

from multipolar_cli.cli.common import (
    ConfigOpt,
    JobsOpt,
    OverwriteRunsOpt,
    SetOpt,
    ThreadsOpt,
    ZooOpt,
    _finish,
    _fmt,
    _overrides,
    _warn,
    app,
    err,
    out,
    parse_ints,
    parse_names,
)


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
    from multipolar_cli.envs import get_family, instances
    from multipolar_cli.errors import UserError
    from multipolar_cli.fileio import check_output_dir
    from multipolar_cli.training.config import resolve
    from multipolar_cli.training.jobs import SourceJob, same_training, source_id
    from multipolar_cli.training.runner import run_jobs
    from multipolar_cli.zoo.store import Zoo

    inst_set = instances.read(instances_file)
    family = get_family(inst_set.family)
    cfg = resolve(family, _overrides(config, sets), timesteps)
    zoo_obj = Zoo(zoo)
    check_output_dir(zoo_obj.root, "--zoo")
    plan, kept = [], []
    for i in parse_ints(ids, "--ids"):
        inst = _simulating(family, inst_set.get(i), instances_file)
        for s in parse_ints(seeds, "--seeds"):
            entry = source_id(family.name, i, s, inst.physics)
            if zoo_obj.path(entry).exists() and not overwrite:
                # a rerun (e.g. after a kill) keeps what is already trained with these settings
                if not same_training(zoo_obj, entry, inst, s, cfg):
                    raise UserError(f"zoo entry {entry} already exists in {zoo_obj.root} with other settings "
                                    f"(pass --overwrite to replace it)")
                kept.append(entry)
                continue
            plan.append(SourceJob(family=family.name, instance=inst.model_dump(), seed=s,
                                  config=cfg.model_dump(mode="json"), zoo=str(zoo_obj.root), entry_id=entry,
                                  overwrite=overwrite, instances_file=instances_file.name))
    for entry in kept:
        err.print(f"[dim]kept[/dim] {entry} (already trained with these settings)", highlight=False)
    outcomes = run_jobs(plan, workers=jobs, threads=threads, console=err)
    t = Table(title=f"sources trained into {zoo_obj.root}")
    for c in ("id", "final return (last 100 episodes)"):
        t.add_column(c)
    for o in outcomes:
        if o.ok:
            t.add_row(o.result["id"], _fmt(o.result["final_return"]))
    out.print(t)
    _finish(outcomes)



BackendOpt = Annotated[str, typer.Option("--backend", help="Where runs train: local (a process pool on this "
                                         "machine) or ray (Ray tasks on a cluster; pip install \"multipolar\\[ray]\").")]
AddressOpt = Annotated[Optional[str], typer.Option("--address", help="With --backend ray: the cluster to use "
                                                   "(HEAD:6379, or auto for the one `ray start` began on this "
                                                   "machine); default: start a local Ray instance.")]
CpusPerRunOpt = Annotated[Optional[float], typer.Option("--cpus-per-run", min=0.01, max=1024,
                                                        help="With --backend ray: CPUs reserved per run "
                                                        "(default: --threads).")]
RunJobsOpt = Annotated[Optional[int], typer.Option("-j", "--jobs", min=1, max=256, help="Runs in parallel "
                                                   "(local: processes, default 1; ray: at most this many "
                                                   "tasks at once, default as many as the cluster's CPUs allow).")]


def _run_targets(plan, backend: str, address: Optional[str], cpus_per_run: Optional[float], jobs: Optional[int],
                 threads: int):
    """The plan on the chosen backend: the same Outcome records either way."""
    if backend == "ray":
        from multipolar_cli.training import ray_backend

        return ray_backend.run_jobs(plan, workers=jobs, threads=threads, console=err, address=address,
                                    cpus_per_run=cpus_per_run)
    from multipolar_cli.training.runner import run_jobs

    return run_jobs(plan, workers=jobs or 1, threads=threads, console=err)


def _check_backend(backend: str, address: Optional[str], cpus_per_run: Optional[float]) -> None:
    """Before any work: an unknown backend, Ray's options without it, or Ray asked for but not
    installed, is a one-line error."""
    from multipolar_cli.errors import UserError

    if backend not in ("local", "ray"):
        raise UserError(f"--backend {backend!r}: expected local or ray")
    if backend == "local" and (address is not None or cpus_per_run is not None):
        raise UserError("--address and --cpus-per-run are for --backend ray")
    if backend == "ray":
        from multipolar_cli.training.ray_backend import import_ray

        import_ray()


def _simulating(family, inst, instances_file: Path):
    """`inst`, once a probe found it can be simulated (`envs.check.check_instance`): outside the family's
    ranges, and for a plugin's family everywhere (its env and `apply` are not the tool's code)."""
    from multipolar_cli.envs.check import check_instance

    check_instance(family, inst.params, inst.physics, f"instance {inst.id} of {instances_file}")
    return inst


def _targets_setup(methods: str, flag: str, instances_file: Path, config: Optional[Path], sets: list[str],
                   timesteps: Optional[int], zoo: Optional[Path]):
    """What `transfer` and `sweep` both check first: methods, instances, hyperparameters, zoo."""
    from multipolar_cli.envs import get_family, instances
    from multipolar_cli.errors import UserError
    from multipolar_cli.training.config import resolve
    from multipolar_cli.training.heads import ALL_METHODS
    from multipolar_cli.zoo.store import Zoo

    method_list = list(dict.fromkeys(parse_names(methods, flag)))
    for m in method_list:
        if m not in ALL_METHODS:
            raise UserError(f"unknown method {m!r} (known: {', '.join(ALL_METHODS)})")
    if zoo is not None and not zoo.is_dir():  # a mistyped --zoo is not an empty zoo
        raise UserError(f"--zoo {zoo}: {'not a folder' if zoo.exists() else 'no such folder'}")
    inst_set = instances.read(instances_file)
    family = get_family(inst_set.family)
    cfg = resolve(family, _overrides(config, sets), timesteps)
    return method_list, inst_set, family, cfg, Zoo(zoo)


@app.command("transfer")
def transfer(
    instances_file: Annotated[Path, typer.Option("--instances", help="Instances JSON holding the target.")],
    target: Annotated[str, typer.Option("--target", "--targets", help="Target instance id(s): 8 or 8,9 or 8-15.")],
    method: Annotated[str, typer.Option("--method", "--methods", help="mlp, rpl, multipolar, multipolar-fixed-agg, "
                                        "multipolar-no-aux-state, a2t, a2t-logits (comma list: each runs). "
                                        "mlp ignores --sources; rpl uses the first one.")] = "multipolar",
    sources: Annotated[Optional[str], typer.Option("--sources", help="Source references, comma-separated (not for mlp): a zoo id (cartpole-i0-s1), a .safetensors "
                                        "path, hf:ORG/REPO or hf:ORG/REPO/ID (optionally @REVISION), sb3:MODEL.zip, py:module:NAME, "
                                        "plugin:NAME.")] = None,
    timesteps: Annotated[Optional[int], typer.Option("--timesteps", help="Budget (default: the paper's).")] = None,
    seed: Annotated[str, typer.Option("--seed", "--seeds", help="Seed(s): 1 or 1,2,3.")] = "1",
    runs: Annotated[Path, typer.Option("--runs", help="Folder for run folders.")] = Path("runs"),
    zoo: ZooOpt = None,
    jobs: RunJobsOpt = None,
    sets: SetOpt = [],
    config: ConfigOpt = None,
    mix_physics: Annotated[bool, typer.Option("--mix-physics", help="Allow sources trained under another "
                                              "physics than the target's (e.g. cartpole original).")] = False,
    allow_own_source: Annotated[bool, typer.Option("--allow-own-source",
                                                   help="Allow a source trained on the target's instance.")] = False,
    overwrite: OverwriteRunsOpt = False,
    threads: ThreadsOpt = 1,
    backend: BackendOpt = "local",
    address: AddressOpt = None,
    cpus_per_run: CpusPerRunOpt = None,
) -> None:
    """Train target agents: every combination of targets x methods x seeds.

    Example: multipolar transfer --instances cartpole.json --target 8 --sources a,b,c,d \\
    --method multipolar --timesteps 50000 --seed 1,2 --runs runs -j 2
    """
    from multipolar_cli.errors import UserError
    from multipolar_cli.fileio import check_output_dir
    from multipolar_cli.training.jobs import check_sources, make_transfer_job
    from multipolar_cli.zoo.refs import resolve_all

    _check_backend(backend, address, cpus_per_run)
    methods, inst_set, family, cfg, zoo_obj = _targets_setup(method, "--method", instances_file, config, sets,
                                                             timesteps, zoo)
    source_ids = parse_names(sources, "--sources") if sources is not None else []
    if any(m != "mlp" for m in methods) and not source_ids:
        raise UserError("--sources is required for transfer methods (e.g. --sources a,b,c,d)")
    entries = resolve_all(source_ids, zoo_obj, family)
    if methods == ["rpl"] and len(entries) > 1:
        _warn(f"rpl uses one source, the first: {entries[0].meta.id}; the other {len(entries) - 1} are not used")
    targets = [_simulating(family, inst_set.get(t), instances_file) for t in parse_ints(target, "--target")]
    seeds = parse_ints(seed, "--seed")
    plan = []
    for t in targets:
        for m in methods:
            check_sources(family, t, entries, m, allow_own=allow_own_source, mix_physics=mix_physics)
            for s in seeds:
                plan.append(make_transfer_job(family, t, m, s, cfg, entries, zoo_obj, runs, str(instances_file),
                                              overwrite))
    check_output_dir(runs, "--runs")
    _clean_debris(runs)
    outcomes = _run_targets(plan, backend, address, cpus_per_run, jobs, threads)
    _print_runs(outcomes, cfg.timesteps)
    _finish(outcomes)


def _clean_debris(runs: Path) -> None:
    """Unfinished run folders of processes that were killed: removed before new runs start."""
    from multipolar_cli.fileio import leftovers, remove

    debris = leftovers(runs, failed_too=False)
    folders = sum(p.is_dir() for p in debris)  # (the rest, temp files of interrupted writes, go unsaid)
    if debris:
        remove(debris)
    if folders:
        err.print(f"removed {folders} unfinished run folder(s) left by killed processes", highlight=False)


@app.command("sweep")
def sweep(
    instances_file: Annotated[Path, typer.Option("--instances", help="Instances JSON holding the targets.")],
    targets: Annotated[str, typer.Option("--targets", "--target", help="Target instance ids: 8-15.")],
    methods: Annotated[str, typer.Option("--methods", "--method", help="Comma list, e.g. mlp,rpl,a2t,multipolar.")]
    = "mlp,rpl,a2t,multipolar",
    k: Annotated[str, typer.Option("--k", help="Sources per set (K); several, e.g. 4,8,16, each get sets of "
                                   "their own (paper Table 4).")] = "4",
    source_sets: Annotated[int, typer.Option("--source-sets", min=1, max=1000,
                                             help="Random source sets per target.")] = 3,
    seeds: Annotated[str, typer.Option("--seeds", "--seed", help="Training seeds: 1,2,3.")] = "1,2,3",
    timesteps: Annotated[Optional[int], typer.Option("--timesteps", help="Budget (default: the paper's).")] = None,
    runs: Annotated[Path, typer.Option("--runs", help="Folder for run folders.")] = Path("runs"),
    zoo: ZooOpt = None,
    pool: Annotated[Optional[str], typer.Option("--pool", help="Draw sources only from these references (as "
                                                "transfer --sources takes them); default: the zoo's entries.")] = None,
    sampling_seed: Annotated[int, typer.Option("--sampling-seed", min=0, max=2**32 - 1,
                                               help="Seed of the source-set draws.")] = 0,
    jobs: RunJobsOpt = None,
    sets: SetOpt = [],
    config: ConfigOpt = None,
    overwrite: OverwriteRunsOpt = False,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Print the plan, run nothing.")] = False,
    mix_physics: Annotated[bool, typer.Option("--mix-physics", help="Draw sources trained under any physics, "
                                              "not only the targets'.")] = False,
    designs: Annotated[str, typer.Option("--designs", help="How sets are drawn: random (the paper's protocol), "
                                         "or from pools by source quality (paper Table 3), e.g. "
                                         "4-high,2-high-2-low,4-low; several in one sweep.")] = "random",
    high_above: Annotated[Optional[float], typer.Option("--high-above", help="High pool: final return in their own "
                                                        "instance at least this.")] = None,
    low_below: Annotated[Optional[float], typer.Option("--low-below", help="Low pool: final return at most this.")]
    = None,
    threads: ThreadsOpt = 1,
    backend: BackendOpt = "local",
    address: AddressOpt = None,
    cpus_per_run: CpusPerRunOpt = None,
) -> None:
    """The paper's protocol: per target, random K-source sets from the zoo x methods x seeds.

    Finished runs are kept, so an interrupted sweep resumes where it stopped. With --backend ray each
    run is a Ray task (on the machines of a cluster with --address; no shared filesystem needed).

    Example: multipolar sweep --instances zoo/instances/cartpole.json --targets 8-15 \\
    --methods mlp,rpl,a2t,multipolar --k 4 --source-sets 3 --seeds 1,2,3 --timesteps 100000 -j 2

    Ablations and source quality (a high/low design needs both --high-above and --low-below):
    multipolar sweep --instances zoo/instances/cartpole.json --targets 8-15 --k 4 \\
    --methods mlp,multipolar,multipolar-fixed-agg,multipolar-no-aux-state \\
    --designs random,4-high,2-high-2-low --high-above 400 --low-below 300 --dry-run
    """
    from multipolar_cli.errors import UserError
    from multipolar_cli.fileio import check_output_dir
    from multipolar_cli.training import sweep as sweep_lib
    from multipolar_cli.zoo.refs import resolve_all, zoo_sources

    _check_backend(backend, address, cpus_per_run)
    ks = parse_ints(k, "--k", ranges=False)
    if min(ks) < 1 or max(ks) > 1024:
        raise UserError("--k: sources per set must be between 1 and 1024")
    method_list, inst_set, family, cfg, zoo_obj = _targets_setup(methods, "--methods", instances_file, config, sets,
                                                                 timesteps, zoo)
    if pool is not None:
        entries = resolve_all(parse_names(pool, "--pool"), zoo_obj, family)
    else:
        problems: list[str] = []
        entries = zoo_sources(zoo_obj, zoo_obj.entries(family.name, problems))
        for p in problems:  # a file we cannot read may be of any family: say so, draw from the rest
            _warn(f"skipped {p}")
    plan = sweep_lib.plan(family, [_simulating(family, inst_set.get(t), instances_file)
                                   for t in parse_ints(targets, "--targets")], method_list,
                          parse_ints(seeds, "--seeds"), cfg, entries, zoo_obj, runs, ks, source_sets,
                          sampling_seed, str(instances_file), overwrite, mix_physics,
                          parse_names(designs, "--designs"), high_above, low_below)
    if dry_run:
        for job in plan:
            print(f"{job.name}\t{','.join(job.sources) or '-'}")
        return
    check_output_dir(runs, "--runs")
    _clean_debris(runs)
    outcomes = _run_targets(plan, backend, address, cpus_per_run, jobs, threads)
    _print_runs(outcomes, cfg.timesteps)
    _finish(outcomes)


def _print_runs(outcomes, budget: int) -> None:
    from multipolar_cli.report.runs import read_episodes
    from multipolar_cli.report.stats import run_score

    done = [o.result for o in outcomes if o.ok]
    if not done:
        return
    t = Table(title=f"runs (in {Path(done[0]['path']).parent})")
    t.add_column("run", no_wrap=True)  # the name is the folder to pass to `evaluate`: never cut
    for c in (f"mean return, first {budget:,} steps", "last 100 episodes"):
        t.add_column(c, justify="right")
    for r in done:
        try:
            steps, returns = read_episodes(Path(r["path"]) / "episodes.csv")
            score = run_score(steps, returns, budget)
        except (OSError, ValueError):  # changed since it was checked: the table is not the place to fail
            score = None
        t.add_row(r["name"], _fmt(score), _fmt(r["final_return"]))
    out.print(t)

