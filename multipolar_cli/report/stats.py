"""The paper's metric and its confidence intervals, as small functions over run folders.

Per run: the mean of the training-episode returns over the episodes that finished within the first
N env steps (all parallel envs, time order). Across runs: the mean with a 95 % bootstrap CI,
10,000 resamples, pivotal ("basic") method: [2m - q(0.975), 2m - q(0.025)].
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import warnings
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from safetensors import SafetensorError, safe_open

from multipolar_cli.errors import UserError

METHOD_ORDER = ["mlp", "rpl", "a2t", "a2t-logits", "multipolar", "multipolar-fixed-agg", "multipolar-no-aux-state"]


@dataclass
class Run:
    name: str
    env: str
    method: str
    k: int
    seed: int
    target: int
    timesteps: np.ndarray  # episode end, in env steps
    returns: np.ndarray
    trained_steps: int | None = None  # how far the run trained; a budget beyond it is not scored
    budget: int | None = None  # the --timesteps it was given
    config: str | None = None  # digest of its hyperparameters and instances file


def run_score(timesteps: np.ndarray, returns: np.ndarray, at: int) -> float:
    """Mean return of the episodes finished within the first `at` steps (NaN if none did)."""
    mask = timesteps <= at
    return float(returns[mask].mean()) if mask.any() else math.nan


def bootstrap_ci(values: Sequence[float], n_resamples: int = 10_000, confidence: float = 0.95,
                 seed: int = 0) -> tuple[float, float, float]:
    """(mean, lo, hi): mean with its pivotal bootstrap confidence interval (scipy, method="basic")."""
    return bootstrap_cis([values], n_resamples, confidence, seed)[0]


# Many CIs at once: a list of samples -> one (mean, lo, hi) each; `summarize` accepts any such function
# (e.g. `multipolar_cli.report.ci_worker.CIWorker`, the same computation in another process).
CIFunction = Callable[[Sequence[Sequence[float]], int, float, int], list[tuple[float, float, float]]]


def bootstrap_cis(samples: Sequence[Sequence[float]], n_resamples: int = 10_000, confidence: float = 0.95,
                  seed: int = 0, threads: int | None = None) -> list[tuple[float, float, float]]:
    """`bootstrap_ci` of each sample, each with its own generator seeded `seed` (so the same numbers
    whatever the order or the threads), up to `threads` at a time (default: one per core, at most 8,
    as each holds ~16 MB of resamples)."""
    from scipy import stats  # ~1 s to import: only when a CI is computed

    def one(values: Sequence[float]) -> tuple[float, float, float]:
        x = np.asarray(values, dtype=np.float64)
        m = float(x.mean())
        if x.size < 2:
            return m, math.nan, math.nan
        if np.ptp(x) == 0:
            return m, m, m
        # batches of ~1e6 resampled values stay in cache: 5-8x faster than one 1e8 block
        res = stats.bootstrap((x,), np.mean, n_resamples=n_resamples, confidence_level=confidence,
                              method="basic", vectorized=True, batch=max(1, 1_000_000 // x.size),
                              rng=np.random.default_rng(seed))
        return m, float(res.confidence_interval.low), float(res.confidence_interval.high)

    # catch_warnings swaps process-wide state, so it is entered once here, never inside the threads
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        threads = min(threads if threads is not None else os.cpu_count() or 1, 8, len(samples))
        if threads < 2:
            return [one(s) for s in samples]
        # numpy releases the GIL while drawing, gathering and averaging resamples: threads use the cores
        with ThreadPoolExecutor(threads) as pool:
            return list(pool.map(one, samples))


def load_runs(root: str | Path, unreadable: list[str] | None = None,
              duplicates: list[str] | None = None) -> list[Run]:
    """Every finished run under `root` (a run folder appears only once complete: `.partial-*` until then).

    Reads each run's episodes.safetensors (one small file); falls back to config.json + episodes.csv.
    Folders that look like runs but cannot be read are listed in `unreadable`. A run found twice
    (the same name: the same everything that determines it, e.g. a copied folder) counts once; the
    extra copies are listed in `duplicates`.
    """
    root = Path(root)
    if not root.is_dir():
        raise UserError(f"runs folder {root} does not exist")
    runs = []
    for dirpath, dirnames, filenames in os.walk(root):  # os.walk: pathlib costs ~40 % more at 10k runs
        dirnames[:] = sorted(d for d in dirnames if ".partial" not in d)  # incomplete or failed runs
        if "config.json" not in filenames:
            continue
        try:
            if "episodes.safetensors" in filenames:
                runs.append(_read_binary(os.path.join(dirpath, "episodes.safetensors")))
            else:
                runs.append(_read_text(Path(dirpath)))
        except (OSError, ValueError, KeyError, TypeError, IndexError, SafetensorError) as e:
            if unreadable is not None:
                unreadable.append(f"{dirpath}: {type(e).__name__}: {e}")
    if not runs:
        raise UserError(f"no finished runs under {root}")
    unique: dict[str, Run] = {}
    for run in runs:
        if run.name in unique:
            if duplicates is not None:
                duplicates.append(run.name)
        else:
            unique[run.name] = run
    return list(unique.values())


def _read_binary(path: str) -> Run:
    with safe_open(path, framework="np") as f:
        meta = json.loads(f.metadata()["multipolar"])
        t, r = f.get_tensor("timestep"), f.get_tensor("return")
    return Run(name=meta["name"], env=meta["env"], method=meta["method"], k=int(meta["k"]), seed=int(meta["seed"]),
               target=int(meta["target"]), timesteps=t, returns=r, trained_steps=meta.get("trained_steps"),
               budget=meta.get("budget") or _budget_from_config(path),
               config=meta.get("config"))


def _budget_from_config(episodes_path: str) -> int | None:
    """Runs written before episodes.safetensors recorded the budget: their config.json has it."""
    try:
        with open(os.path.join(os.path.dirname(episodes_path), "config.json")) as f:
            return json.load(f).get("timesteps")
    except (OSError, ValueError):
        return None


def _read_text(run_dir: Path) -> Run:
    from multipolar_cli.training.jobs import config_digest

    cfg = json.loads((run_dir / "config.json").read_text())
    t, r = read_episodes(run_dir / "episodes.csv")
    try:
        trained = json.loads((run_dir / "status.json").read_text()).get("timesteps")
    except (OSError, ValueError):
        trained = None
    return Run(name=cfg["name"], env=cfg["env"], method=cfg["method"], k=int(cfg["k"]), seed=int(cfg["seed"]),
               target=int(cfg["target"]["id"]), timesteps=t, returns=r, trained_steps=trained,
               budget=cfg.get("timesteps", trained), config=config_digest(cfg))


def read_episodes(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(timesteps, returns) from an episodes.csv."""
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader)
        ti, ri = header.index("timestep"), header.index("return")
        cols = list(zip(*reader)) or [()] * len(header)
    return np.asarray(cols[ti], dtype=np.float64), np.asarray(cols[ri], dtype=np.float64)


def _method_key(method: str) -> tuple[int, str]:
    return (METHOD_ORDER.index(method) if method in METHOD_ORDER else len(METHOD_ORDER), method)


def default_budgets(runs: Iterable[Run]) -> dict[str, list[int]]:
    """Per env, half and all of each training budget its runs have: every method of an env is scored
    at the same step counts (n/a where a run did not train that far), and runs at the paper's budgets
    (e.g. Hopper's 2M) are not cut at CartPole's."""
    budgets: dict[str, set[int]] = {}
    for run in runs:
        b = run.budget or run.trained_steps or (int(run.timesteps.max()) if run.timesteps.size else 1)
        budgets.setdefault(run.env, set()).update({max(b // 2, 1), max(b, 1)})
    return {env: sorted(b) for env, b in budgets.items()}


def score_at(run: Run, n: int) -> float:
    """`run_score` at budget n, NaN for a run that did not train that far."""
    return run_score(run.timesteps, run.returns, n) if run.trained_steps is None or run.trained_steps >= n else math.nan


def _grouped(runs: Iterable[Run]) -> list[tuple[tuple[str, str, int], list[Run]]]:
    """The runs by (env, method, K), in the table's order."""
    groups: dict[tuple[str, str, int], list[Run]] = {}
    for run in runs:
        groups.setdefault((run.env, run.method, run.k), []).append(run)
    return sorted(groups.items(), key=lambda g: (g[0][0], _method_key(g[0][1]), g[0][2]))


def _scored(rows: list[dict[str, Any]], samples: list[list[float]], mean_key: str, count_key: str, cis: CIFunction,
            n_resamples: int, confidence: float, seed: int) -> list[dict[str, Any]]:
    """Fill each row's (mean_key, lo, hi) from its sample: all CIs in one call, which may run them
    side by side (rows with count 0 have no sample and stay NaN)."""
    scored = iter(cis(samples, n_resamples, confidence, seed) if samples else [])
    for row in rows:
        if row[count_key]:
            row[mean_key], row["lo"], row["hi"] = next(scored)
    return rows


def summarize(runs: Iterable[Run], at: Sequence[int] | None = None, n_resamples: int = 10_000,
              confidence: float = 0.95, seed: int = 0, cis: CIFunction = bootstrap_cis) -> list[dict[str, Any]]:
    """One row per (env, method, K) group and budget: mean, lo, hi, n_runs (the runs that trained at
    least that many steps and finished an episode by then). Budgets `at`, or by default half and all
    of each env's budget (`default_budgets`). `cis` computes the intervals."""
    runs = list(runs)
    per_env = default_budgets(runs) if at is None else None
    rows, samples = [], []
    for (env, method, k), members in _grouped(runs):
        for n in (per_env[env] if per_env is not None else at):
            scores = [s for r in members if not math.isnan(s := score_at(r, n))]
            if scores:
                samples.append(scores)
            rows.append({"env": env, "method": method, "K": k, "at": int(n),
                         "mean": math.nan, "lo": math.nan, "hi": math.nan, "n_runs": len(scores)})
    return _scored(rows, samples, "mean", "n_runs", cis, n_resamples, confidence, seed)


def paired(runs: Iterable[Run], baseline: str, at: Sequence[int] | None = None, n_resamples: int = 10_000,
           confidence: float = 0.95, seed: int = 0, cis: CIFunction = bootstrap_cis) -> list[dict[str, Any]]:
    """Each method against `baseline` on the same (target, seed): per pair d = score - baseline's
    score at each budget; per (env, method, K) group and budget the mean of d with its CI, the pairs
    where d > 0 (`wins`) and `n_pairs`. Pairing removes the targets' own difficulty from the spread."""
    runs = list(runs)
    base: dict[tuple[str, int, int], Run] = {}
    for r in runs:
        if r.method == baseline:
            if (r.env, r.target, r.seed) in base:
                raise UserError(f"--paired {baseline}: several {baseline} runs for {r.env} target {r.target} "
                                f"seed {r.seed}; pairing needs one")
            base[(r.env, r.target, r.seed)] = r
    if not base:
        raise UserError(f"--paired {baseline}: no {baseline} runs to pair with")
    groups = _grouped(r for r in runs if r.method != baseline)
    if not groups:
        raise UserError(f"--paired {baseline}: no runs of another method to compare with it")
    per_env = default_budgets(runs) if at is None else None
    rows, samples = [], []
    for (env, method, k), members in groups:
        for n in (per_env[env] if per_env is not None else at):
            diffs = [d for r in members if (b := base.get((env, r.target, r.seed))) is not None
                     and not math.isnan(d := score_at(r, n) - score_at(b, n))]
            if diffs:
                samples.append(diffs)
            rows.append({"env": env, "method": method, "K": k, "baseline": baseline, "at": int(n),
                         "mean_diff": math.nan, "lo": math.nan, "hi": math.nan,
                         "wins": sum(d > 0 for d in diffs), "n_pairs": len(diffs)})
    return _scored(rows, samples, "mean_diff", "n_pairs", cis, n_resamples, confidence, seed)


def mixed_groups(runs: Iterable[Run]) -> list[str]:
    """(env, method, K) groups whose runs differ in hyperparameters, budget or instances file."""
    configs: dict[tuple[str, str, int], set[str]] = {}
    for r in runs:
        configs.setdefault((r.env, r.method, r.k), set()).add(r.config or "?")
    return [f"{env} {label(method, k)}" for (env, method, k), c in sorted(configs.items()) if len(c) > 1]


def _num(x: float) -> str:
    return "n/a" if math.isnan(x) else f"{x:.1f}"


def cell(row: dict[str, Any]) -> str:
    """The paper's format: mean (lo, hi)."""
    if math.isnan(row["mean"]):
        return "n/a"
    if math.isnan(row["lo"]):
        return f"{_num(row['mean'])} (n={row['n_runs']})"
    return f"{_num(row['mean'])} ({_num(row['lo'])}, {_num(row['hi'])})"


def paired_cell(row: dict[str, Any]) -> str:
    """mean difference (lo, hi), and the pairs it won."""
    if not row["n_pairs"]:
        return "n/a"
    ci = "" if math.isnan(row["lo"]) else f" ({row['lo']:+.1f}, {row['hi']:+.1f})"
    return f"{row['mean_diff']:+.1f}{ci}, {row['wins']}/{row['n_pairs']} won"


def pivot(rows: Sequence[dict[str, Any]]) -> tuple[list[int], list[tuple[tuple[str, str, int], dict[int, dict]]]]:
    budgets = sorted({r["at"] for r in rows})
    table: dict[tuple[str, str, int], dict[int, dict]] = {}
    for r in rows:
        table.setdefault((r["env"], r["method"], r["K"]), {})[r["at"]] = r
    return budgets, list(table.items())


def by_budgets(rows: Sequence[dict[str, Any]]) -> list[list[dict[str, Any]]]:
    """The rows split into one table per set of budgets (envs scored at their own budgets by default)."""
    envs: dict[str, set[int]] = {}
    for r in rows:
        envs.setdefault(r["env"], set()).add(r["at"])
    tables: dict[frozenset[int], list[dict[str, Any]]] = {}
    for r in rows:
        tables.setdefault(frozenset(envs[r["env"]]), []).append(r)
    return list(tables.values())


def label(method: str, k: int) -> str:
    return method if method in ("mlp", "rpl") else f"{method} (K={k})"


def _columns(rows: Sequence[dict[str, Any]]) -> tuple[str, str, Callable[[dict[str, Any]], str]]:
    """(count column, count key, cell) for summary rows or `paired` rows."""
    if rows and "baseline" in rows[0]:
        return "pairs", "n_pairs", paired_cell
    return "runs", "n_runs", cell


def to_markdown(rows: Sequence[dict[str, Any]]) -> str:
    count, key, fmt = _columns(rows)
    blocks = []
    for part in by_budgets(rows):
        budgets, table = pivot(part)
        lines = [f"| env | method | {count} | " + " | ".join(f"{b:,}" for b in budgets) + " |",
                 "|---|---|---|" + "---|" * len(budgets)]
        for (env, method, k), by_at in table:
            n = max(r[key] for r in by_at.values())
            lines.append(f"| {env} | {label(method, k)} | {n} | " + " | ".join(fmt(by_at[b]) for b in budgets) + " |")
        blocks.append("\n".join(lines) + "\n")
    return "\n".join(blocks)


def to_csv(rows: Sequence[dict[str, Any]]) -> str:
    buf = io.StringIO()
    fields = ["env", "method", "K", "at", "mean", "lo", "hi", "n_runs"]
    if rows and "baseline" in rows[0]:
        fields = ["env", "method", "K", "baseline", "at", "mean_diff", "lo", "hi", "wins", "n_pairs"]
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def to_json(rows: Sequence[dict[str, Any]]) -> str:
    clean = [{k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()} for r in rows]
    return json.dumps(clean, indent=2) + "\n"


def to_rich(rows: Sequence[dict[str, Any]], title: str | None = None):
    """One rich table per set of budgets (a Group of them when the envs' budgets differ)."""
    from rich.console import Group
    from rich.table import Table

    count, key, fmt = _columns(rows)
    if title is None:
        title = "mean training return (95% bootstrap CI, pivotal)" if key == "n_runs" else \
            f"difference to {rows[0]['baseline']} on the same target and seed (95% bootstrap CI, pivotal; pairs won)"
    tables = []
    for part in by_budgets(rows):
        budgets, table = pivot(part)
        t = Table(title=title, pad_edge=False)
        for col in ("env", "method", count):
            t.add_column(col)
        for b in budgets:
            t.add_column(f"{b:,} steps", justify="right")
        for (env, method, k), by_at in table:
            n = max(r[key] for r in by_at.values())
            t.add_row(env, label(method, k), str(n), *(fmt(by_at[b]) for b in budgets))
        tables.append(t)
    return tables[0] if len(tables) == 1 else Group(*tables)
