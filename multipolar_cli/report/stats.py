"""The paper's metric, its confidence intervals and rliable's aggregates, per group of runs and budget.

Per run: the mean of the training-episode returns over the episodes that finished within the first
N env steps (all parallel envs, time order). Across runs: the mean with a 95 % bootstrap CI,
10,000 resamples, pivotal ("basic") method: [2m - q(0.975), 2m - q(0.025)]. On request, the
interquartile mean and the probability of improvement over a baseline with stratified bootstrap CIs
over target instances (`stratified`), and each method's difference to a baseline on the same
(target, seed) cells (`paired`). Runs are pooled by `runs.group_key` everywhere.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from multipolar_cli.errors import UserError
from multipolar_cli.report.runs import (
    DEFAULT_DESIGN,
    Group,
    Run,
    env_label,
    env_order,
    group_key,
    group_label,
    grouped,
    label,
)
from multipolar_cli.report.stratified import iqm_ci, poi_ci

STATS = ("mean", "iqm")  # what `summarize` computes per group and budget (the probability of improvement: `poi`)


def run_score(timesteps: np.ndarray, returns: np.ndarray, at: int) -> float:
    """Mean return of the episodes finished within the first `at` steps (NaN if none did)."""
    mask = timesteps <= at
    return float(returns[mask].mean()) if mask.any() else math.nan


def score_at(run: Run, n: int) -> float:
    """`run_score` at budget n, NaN for a run that did not train that far."""
    return run_score(run.timesteps, run.returns, n) if run.trained_steps is None or run.trained_steps >= n else math.nan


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


def default_budgets(runs: Iterable[Run]) -> dict[tuple[str, str], list[int]]:
    """Per (env, physics), half and all of each training budget its runs have: every method of an env
    is scored at the same step counts (n/a where a run did not train that far), and runs at the
    paper's budgets (e.g. Hopper's 2M) are not cut at CartPole's."""
    budgets: dict[tuple[str, str], set[int]] = {}
    for run in runs:
        b = run.budget or run.trained_steps or (int(run.timesteps.max()) if run.timesteps.size else 1)
        budgets.setdefault((run.env, run.physics), set()).update({max(b // 2, 1), max(b, 1)})
    return {env: sorted(b) for env, b in budgets.items()}


def _budgets(runs: list[Run], at: Sequence[int] | None) -> Callable[[Group], list[int]]:
    per_env = default_budgets(runs) if at is None else None
    return lambda g: per_env[(g.env, g.physics)] if per_env is not None else list(at)


def _scored(rows: list[dict[str, Any]], samples: list[list[float]], mean_key: str, count_key: str, cis: CIFunction,
            n_resamples: int, confidence: float, seed: int) -> list[dict[str, Any]]:
    """Fill each row's (mean_key, lo, hi) from its sample: all CIs in one call, which may run them
    side by side (rows with count 0 have no sample and stay NaN)."""
    scored = iter(cis(samples, n_resamples, confidence, seed) if samples else [])
    for row in rows:
        if row[count_key]:
            row[mean_key], row["lo"], row["hi"] = next(scored)
    return rows


@dataclass(frozen=True)
class Baseline:
    """What a comparison is against: `mlp`, or `multipolar:4` (a method at one K)."""

    method: str
    k: int | None = None

    @classmethod
    def parse(cls, text: str, option: str) -> Baseline:
        method, sep, k = text.strip().partition(":")
        if not method or (sep and not k.isdigit()):
            raise UserError(f"{option} {text!r}: expected a method, or METHOD:K (e.g. mlp, multipolar:4)")
        return cls(method, int(k) if sep else None)

    def covers(self, g: Group) -> bool:
        return g.method == self.method and (self.k is None or g.k == self.k)

    def __str__(self) -> str:
        return self.method if self.k is None else f"{self.method}:{self.k}"


def baseline_runs(runs: Iterable[Run], baseline: Baseline, option: str) -> Callable[[Group], list[Run]]:
    """The baseline's runs each group is compared with: those of the same env and physics, of the
    group's design, or of the default design where the baseline has none of that design."""
    found: dict[tuple[str, str, str], dict[int, list[Run]]] = {}
    for r in runs:
        g = group_key(r)
        if baseline.covers(g):
            found.setdefault((g.env, g.physics, g.design), {}).setdefault(g.k, []).append(r)
    if not found:
        raise UserError(f"{option} {baseline}: no {baseline} runs to compare with")
    for (env, physics, _), by_k in found.items():
        if len(by_k) > 1:
            raise UserError(f"{option} {baseline}: {env_label(env, physics)} has {baseline} runs with K="
                            f"{', '.join(map(str, sorted(by_k)))}; name one, e.g. {option} {baseline}:{max(by_k)}")

    def of(g: Group) -> list[Run]:
        by_k = found.get((g.env, g.physics, g.design)) or found.get((g.env, g.physics, DEFAULT_DESIGN)) or {}
        return next(iter(by_k.values()), [])

    return of


def _scored_runs(runs: Iterable[Run], n: int) -> list[tuple[Run, float]]:
    """The runs that have a score at budget n, with it, in their order."""
    return [(r, s) for r in runs if not math.isnan(s := score_at(r, n))]


def _by(scored: Iterable[tuple[Run, float]], cell: Callable[[Run], Any]) -> dict[Any, list[float]]:
    """The scores by `cell(run)`, cells in order of first appearance."""
    out: dict[Any, list[float]] = {}
    for r, s in scored:
        out.setdefault(cell(r), []).append(s)
    return out


def _target(r: Run) -> int:
    return r.target


def summarize(runs: Iterable[Run], at: Sequence[int] | None = None, n_resamples: int = 10_000,
              confidence: float = 0.95, seed: int = 0, cis: CIFunction = bootstrap_cis,
              stats: Sequence[str] = ("mean",), poi: str | None = None) -> list[dict[str, Any]]:
    """One row per group (`runs.group_key`: env, physics, method, K, design) and budget.

    Every row: the group's keys, `at` and `n_runs` (the runs that trained at least that many steps
    and finished an episode by then). Then per statistic in `stats`:
    - "mean": mean, lo, hi: the paper's, over runs, pivotal bootstrap CI (computed by `cis`);
    - "iqm": iqm, iqm_lo, iqm_hi, n_targets: interquartile mean, stratified bootstrap CI over targets;
    and with `poi` (a baseline, `Baseline.parse`): poi_baseline, poi, poi_lo, poi_hi, poi_targets, the
    probability that a run of the group scores above a run of the baseline on the same target
    (averaged over the targets both ran on; n/a for the baseline's own rows).
    Budgets `at`, or by default half and all of each env's budget (`default_budgets`).
    """
    runs = list(runs)
    if not stats and poi is None or set(stats) - set(STATS):
        raise UserError(f"statistics: {', '.join(stats) or 'none'} (choose from {', '.join(STATS)})")
    budgets = _budgets(runs, at)
    base = Baseline.parse(poi, "--poi") if poi is not None else None
    base_of = baseline_runs(runs, base, "--poi") if base is not None else None
    rows, samples = [], []
    for g, members in grouped(runs):
        for n in budgets(g):
            scored = _scored_runs(members, n)
            by_target = _by(scored, _target)
            scores = [s for _, s in scored]
            row: dict[str, Any] = {"env": g.env, "physics": g.physics, "method": g.method, "K": g.k,
                                   "design": g.design, "at": int(n)}
            if "mean" in stats:
                row.update(mean=math.nan, lo=math.nan, hi=math.nan)
                if scores:
                    samples.append(scores)
            row["n_runs"] = len(scores)
            if "iqm" in stats:
                row["iqm"], row["iqm_lo"], row["iqm_hi"] = iqm_ci(list(by_target.values()), n_resamples,
                                                                   confidence, seed)
                row["n_targets"] = len(by_target)
            if base is not None:
                row.update(poi_baseline=str(base), poi=math.nan, poi_lo=math.nan, poi_hi=math.nan, poi_targets=0)
                if not base.covers(g):
                    theirs = _by(_scored_runs(base_of(g), n), _target)
                    shared = sorted(set(by_target) & set(theirs))
                    row["poi"], row["poi_lo"], row["poi_hi"] = poi_ci(
                        [by_target[t] for t in shared], [theirs[t] for t in shared], n_resamples, confidence, seed)
                    row["poi_targets"] = len(shared)
            rows.append(row)
    if "mean" in stats:
        _scored(rows, samples, "mean", "n_runs", cis, n_resamples, confidence, seed)
    return rows


def paired(runs: Iterable[Run], baseline: str, at: Sequence[int] | None = None, n_resamples: int = 10_000,
           confidence: float = 0.95, seed: int = 0, cis: CIFunction = bootstrap_cis) -> list[dict[str, Any]]:
    """Each group against `baseline` (`Baseline.parse`) on the same (target, seed) cells.

    Per cell, d = the mean score of the group's runs there (one per source set) - the mean score of
    the baseline's runs there (one, for `mlp`). Per group and budget: the mean of d with its pivotal
    bootstrap CI over cells, the cells where d > 0 (`wins`) and the cells compared (`n_pairs`).
    Pairing removes the targets' own difficulty from the spread.
    """
    runs = list(runs)
    base = Baseline.parse(baseline, "--paired")
    base_of = baseline_runs(runs, base, "--paired")
    groups = [(g, members) for g, members in grouped(runs) if not base.covers(g)]
    if not groups:
        raise UserError(f"--paired {base}: no runs of another method to compare with it")
    budgets = _budgets(runs, at)

    def cell(r: Run) -> tuple[int, int]:
        return r.target, r.seed

    rows, samples = [], []
    for g, members in groups:
        for n in budgets(g):
            ours, theirs = _by(_scored_runs(members, n), cell), _by(_scored_runs(base_of(g), n), cell)
            diffs = [float(np.mean(ours[c]) - np.mean(theirs[c])) for c in ours if c in theirs]
            if diffs:
                samples.append(diffs)
            rows.append({"env": g.env, "physics": g.physics, "method": g.method, "K": g.k, "design": g.design,
                         "baseline": str(base), "at": int(n), "mean_diff": math.nan, "lo": math.nan, "hi": math.nan,
                         "wins": sum(d > 0 for d in diffs), "n_pairs": len(diffs)})
    return _scored(rows, samples, "mean_diff", "n_pairs", cis, n_resamples, confidence, seed)


def uneven_groups(runs: Iterable[Run]) -> list[str]:
    """What makes a table's rows not like for like, one line each (an interrupted or changed sweep):

    - in one env, methods that did not run on the same targets: their means average other instances;
    - a group whose targets were not all run with the same seeds: its mean weights some targets more.
    (Not the number of runs per (target, seed): RPL's source sets may share their first source, and
    so their run, which is then counted once.)
    """
    cells: dict[Group, dict[int, set[int]]] = {}  # group -> target -> seeds
    for r in runs:
        cells.setdefault(group_key(r), {}).setdefault(r.target, set()).add(r.seed)
    out = []
    envs: dict[tuple[str, str], list[Group]] = {}
    for g in sorted(cells, key=lambda g: (env_order(g.env, g.physics), g)):
        envs.setdefault((g.env, g.physics), []).append(g)
    for (env, physics), groups in envs.items():
        every = set().union(*(cells[g] for g in groups))
        lacking = [f"{label(g.method, g.k, g.design)} lacks target(s) {_ids(every - set(cells[g]))}"
                   for g in groups if set(cells[g]) != every]
        if lacking:
            out.append(f"{env_label(env, physics)}: not every method ran on every target ({'; '.join(lacking[:3])}"
                       f"{'; ...' if len(lacking) > 3 else ''}): their rows average over different instances "
                       f"(--targets chooses common ones, --paired pairs runs)")
    for g, targets in cells.items():
        seeds = set().union(*targets.values())
        short = sorted(t for t, s in targets.items() if s != seeds)
        if short:
            out.append(f"{group_label(g)}: not every target ran with every seed ({_ids(seeds)}): target(s) "
                       f"{_ids(set(short))} lack some, so its mean weights the others more")
    return out


def _ids(ids: set[int]) -> str:
    ids = sorted(ids)
    return ", ".join(map(str, ids[:6])) + (f" and {len(ids) - 6} more" if len(ids) > 6 else "")


def mixed_groups(runs: Iterable[Run]) -> list[str]:
    """Groups whose runs differ in hyperparameters, budget, instances file or numerics generation."""
    configs: dict[Group, set[str]] = {}
    for r in runs:
        configs.setdefault(group_key(r), set()).add(r.config or "?")
    return [group_label(g) for g, c in sorted(configs.items()) if len(c) > 1]
