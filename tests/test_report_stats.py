"""rliable's aggregates (IQM, probability of improvement, stratified bootstrap) against rliable itself;
the paired (target, seed) cells; grouping by physics and design; the paper's Table 7 layout."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from multipolar_cli.errors import UserError
from multipolar_cli.report.runs import (
    DEFAULT_PHYSICS,
    PAPER_ENVS,
    Group,
    Run,
    group_key,
    label,
    load_runs,
)
from multipolar_cli.report.stats import (
    bootstrap_ci,
    mixed_groups,
    paired,
    score_at,
    summarize,
)
from multipolar_cli.report.stratified import (
    _resample,
    improvement_probability,
    iqm,
    iqm_ci,
    poi_ci,
)
from multipolar_cli.report.tables import (
    paper_label,
    steps_label,
    to_csv,
    to_json,
    to_markdown,
    to_paper,
)
from tests.conftest import run_cli
from tests.report_helpers import write_run


def test_names_agree_with_the_env_registry():
    from multipolar_cli.envs import BUILTIN
    from multipolar_cli.envs import DEFAULT_PHYSICS as ENVS_DEFAULT

    assert DEFAULT_PHYSICS == ENVS_DEFAULT
    assert list(PAPER_ENVS) == list(BUILTIN)


# ----------------------------------------------------------------------------------------------
# against rliable


def test_iqm_and_probability_of_improvement_are_rliables(rng):
    from rliable import metrics

    for runs, tasks in ((10, 6), (7, 3), (4, 1), (3, 5)):
        x = np.round(rng.normal(10, 3, size=(runs, tasks)))  # rounded: ties, which P(X > Y) counts 1/2
        y = np.round(rng.normal(9, 3, size=(runs + 2, tasks)))
        assert iqm(x.ravel()) == pytest.approx(metrics.aggregate_iqm(x), rel=1e-12)
        assert iqm_ci(list(x.T), 200)[0] == pytest.approx(metrics.aggregate_iqm(x), rel=1e-12)
        ours = poi_ci(list(x.T), list(y.T), 200)[0]
        assert ours == pytest.approx(metrics.probability_of_improvement(x, y), rel=1e-12)
    # the statistic on each stratified resample, vectorised, is rliable's on that resample
    x, y = rng.normal(size=(6, 4)), rng.normal(size=(5, 4))
    g = np.random.default_rng(1)
    xs = np.stack([_resample(col, 50, g) for col in x.T], axis=2)  # (resample, run, task)
    ys = np.stack([_resample(col, 50, g) for col in y.T], axis=2)
    np.testing.assert_allclose(iqm(xs.reshape(50, -1)), [metrics.aggregate_iqm(r) for r in xs], rtol=1e-12)
    ours = np.mean([improvement_probability(xs[:, :, t], ys[:, :, t]) for t in range(4)], axis=0)
    np.testing.assert_allclose(ours, [metrics.probability_of_improvement(a, b) for a, b in zip(xs, ys)], rtol=1e-12)


def test_stratified_bootstrap_cis_match_rliables(rng):
    from rliable import library as rly
    from rliable import metrics

    x, y = rng.normal(10, 3, size=(10, 6)), rng.normal(9, 3, size=(8, 3))
    np.random.seed(0)  # rliable draws from numpy's global generator
    _, ref = rly.get_interval_estimates({"x": x}, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=3000)
    _, lo, hi = iqm_ci(list(x.T), 50_000, seed=2)
    ref_lo, ref_hi = ref["x"][:, 0]
    assert abs(lo - ref_lo) < 0.1 * (ref_hi - ref_lo) and abs(hi - ref_hi) < 0.1 * (ref_hi - ref_lo)
    x3 = x[:, :3]
    _, ref = rly.get_interval_estimates({"xy": (x3, y)}, lambda a, b: np.array([metrics.probability_of_improvement(a, b)]),
                                        reps=1000)
    _, lo, hi = poi_ci(list(x3.T), list(y.T), 50_000, seed=2)
    ref_lo, ref_hi = ref["xy"][:, 0]
    assert abs(lo - ref_lo) < 0.15 * (ref_hi - ref_lo) and abs(hi - ref_hi) < 0.15 * (ref_hi - ref_lo)


def test_the_bootstrap_resamples_within_targets_only(rng):
    # every target's runs agree: a stratified resample is the data again, a pooled one would not be
    strata = [[1.0] * 4, [5.0] * 3, [9.0] * 5, [20.0] * 2]
    m, lo, hi = iqm_ci(strata, 2000)
    assert m == lo == hi == pytest.approx(iqm(np.concatenate(strata)))
    p, lo, hi = poi_ci([[3.0, 3.0], [1.0, 1.0]], [[2.0, 2.0, 2.0], [4.0, 4.0]], 2000)
    assert p == lo == hi == 0.5
    # one run per target: nothing to resample within a target, no CI
    assert math.isnan(iqm_ci([[1.0], [2.0], [3.0]], 2000)[1])
    assert math.isnan(poi_ci([[1.0], [2.0]], [[0.0], [3.0]], 2000)[2])


def test_stratified_cis_are_seeded_and_bounded(rng, monkeypatch):
    import multipolar_cli.report.stratified as st

    strata = [rng.normal(size=n) for n in (3, 7, 2, 12)]  # ragged: targets with different run counts
    a = iqm_ci(strata, 1000, seed=4)
    assert a == iqm_ci(strata, 1000, seed=4) and a != iqm_ci(strata, 1000, seed=5)
    assert a[1] < a[0] < a[2]
    monkeypatch.setattr(st, "BATCH", 100)  # many small batches: the same statistic, memory bounded
    b = iqm_ci(strata, 1000, seed=4)
    assert b[0] == a[0] and b[1] == pytest.approx(a[1], abs=0.1) and b[2] == pytest.approx(a[2], abs=0.1)
    p = poi_ci(strata, [s + 1 for s in strata], 1000, seed=4)
    assert p[0] < 0.5 and p[1] <= p[0] <= p[2]
    assert poi_ci(strata, [s + 1 for s in strata], 1000, seed=4) == p


# ----------------------------------------------------------------------------------------------
# summarize with IQM and the probability of improvement


def _runs(rng, targets=6, seeds=(1, 2), sets=3, shift=20.0):
    """mlp: one run per (target, seed); multipolar: one per source set there; targets of different difficulty."""
    runs = []
    t = np.array([10.0, 20.0, 30.0])
    for target in range(targets):
        for seed in seeds:
            base = rng.normal(100 * target, 5, size=3)
            runs.append(Run(f"m{target}{seed}", "cartpole", "mlp", 0, seed, target, t, base))
            for s in range(sets):
                runs.append(Run(f"p{target}{seed}{s}", "cartpole", "multipolar", 4, seed, target, t,
                                base + shift + rng.normal(0, 5, size=3)))
    return runs


def test_summarize_adds_iqm_and_poi(rng):
    runs = _runs(rng)
    rows = summarize(runs, [30], n_resamples=2000, stats=("mean", "iqm"), poi="mlp")
    mlp, mp = rows
    assert list(mp) == ["env", "physics", "method", "K", "design", "at", "mean", "lo", "hi", "n_runs",
                        "iqm", "iqm_lo", "iqm_hi", "n_targets", "poi_baseline", "poi", "poi_lo", "poi_hi",
                        "poi_targets"]
    scores = {r.name: score_at(r, 30) for r in runs}
    ours = [scores[r.name] for r in runs if r.method == "multipolar"]
    assert mp["iqm"] == pytest.approx(iqm(np.array(ours)))
    assert mp["n_runs"] == 36 and mp["n_targets"] == 6
    expected = np.mean([improvement_probability(
        np.array([scores[r.name] for r in runs if r.method == "multipolar" and r.target == t]),
        np.array([scores[r.name] for r in runs if r.method == "mlp" and r.target == t])) for t in range(6)])
    assert mp["poi"] == pytest.approx(expected) and mp["poi"] > 0.8 and mp["poi_targets"] == 6
    assert mp["poi_lo"] <= mp["poi"] <= mp["poi_hi"]
    assert mlp["poi_baseline"] == "mlp" and math.isnan(mlp["poi"]) and mlp["poi_targets"] == 0
    # only what was asked: no pivotal CIs computed without "mean"
    (only,) = [r for r in summarize(runs, [30], n_resamples=500, stats=("iqm",)) if r["method"] == "mlp"]
    assert "mean" not in only and "iqm" in only
    # every output format carries them
    assert "iqm_lo" in to_csv(rows).splitlines()[0] and json.loads(to_json(rows))[0]["poi"] is None
    md = to_markdown(rows)
    assert "IQM of the training return" in md and "probability of improvement over mlp" in md
    assert "| baseline |" in md and md.count("| env | method | targets |") == 2
    with pytest.raises(UserError, match="statistics"):
        summarize(runs, [30], stats=("median",))
    with pytest.raises(UserError, match="no rpl runs"):
        summarize(runs, [30], poi="rpl")


# ----------------------------------------------------------------------------------------------
# paired: the (target, seed) cell


def test_paired_compares_cell_means_over_source_sets(rng):
    runs = _runs(rng)
    # rpl as the baseline: several runs per cell (one per source set), which pairing used to refuse
    runs += [Run(f"r{r.name}", "cartpole", "rpl", 1, r.seed, r.target, r.timesteps, r.returns - 7.0)
             for r in runs if r.method == "multipolar"]
    (row,) = [r for r in paired(runs, "rpl", [30], n_resamples=1000) if r["method"] == "multipolar"]
    cells = sorted({(r.target, r.seed) for r in runs})
    diffs = []
    for target, seed in cells:
        ours = [score_at(r, 30) for r in runs if (r.method, r.target, r.seed) == ("multipolar", target, seed)]
        theirs = [score_at(r, 30) for r in runs if (r.method, r.target, r.seed) == ("rpl", target, seed)]
        diffs.append(np.mean(ours) - np.mean(theirs))
    assert row["n_pairs"] == len(cells) == 12 and row["wins"] == 12
    assert row["mean_diff"] == pytest.approx(np.mean(diffs)) == pytest.approx(7.0)
    # against mlp (one run per cell), three source sets: 12 cells, not 36 pairs
    (vs_mlp,) = [r for r in paired(runs, "mlp", [30], n_resamples=1000) if r["method"] == "multipolar"]
    assert vs_mlp["n_pairs"] == 12


def test_paired_with_one_run_per_cell_is_the_difference_of_runs(rng):
    runs = [r for r in _runs(rng, sets=1)]
    (row,) = paired(runs, "mlp", [30], n_resamples=2000, seed=3)
    base = {(r.target, r.seed): score_at(r, 30) for r in runs if r.method == "mlp"}
    diffs = [score_at(r, 30) - base[(r.target, r.seed)] for r in runs if r.method == "multipolar"]
    assert (row["mean_diff"], row["lo"], row["hi"]) == bootstrap_ci(diffs, 2000, 0.95, 3)  # same values, same order
    assert row["wins"] == sum(d > 0 for d in diffs) and row["n_pairs"] == len(diffs)


def test_a_baseline_names_its_k_when_it_has_several(rng):
    t = np.array([10.0])
    runs = [Run(f"{k}-{i}", "cartpole", "multipolar", k, 1, i, t, np.array([float(k + i)]))
            for k in (4, 8) for i in range(3)]
    with pytest.raises(UserError, match=r"K=4, 8; name one, e.g. --paired multipolar:8"):
        paired(runs, "multipolar", [10])
    (row,) = paired(runs, "multipolar:4", [10], n_resamples=500)
    assert (row["K"], row["baseline"], row["mean_diff"], row["wins"]) == (8, "multipolar:4", 4.0, 3)
    with pytest.raises(UserError, match="METHOD:K"):
        paired(runs, "multipolar:x", [10])


# ----------------------------------------------------------------------------------------------
# grouping by physics and design


def test_runs_group_by_physics_and_design_everywhere(tmp_path):
    rows = [(t, 0, float(t) / 100, 10) for t in range(1_000, 10_001, 1_000)]
    for i in range(3):
        write_run(tmp_path, f"mlp-{i}", rows, method="mlp", k=0, target=i, trained_steps=10_000)
        write_run(tmp_path, f"mp-{i}", rows, target=i, trained_steps=10_000)
        write_run(tmp_path, f"hi-{i}", [(t, e, r + 5, n) for t, e, r, n in rows], target=i, trained_steps=10_000,
                  design="4-high")
        write_run(tmp_path, f"orig-{i}", rows, target=i, trained_steps=10_000, physics="original")
        write_run(tmp_path, f"orig-mlp-{i}", rows, method="mlp", k=0, target=i, trained_steps=10_000,
                  physics="original")
    runs = load_runs(tmp_path)
    assert {group_key(r) for r in runs} == {
        Group("cartpole", "correct", "mlp", 0, "random"), Group("cartpole", "correct", "multipolar", 4, "random"),
        Group("cartpole", "correct", "multipolar", 4, "4-high"), Group("cartpole", "original", "multipolar", 4, "random"),
        Group("cartpole", "original", "mlp", 0, "random")}
    assert label("multipolar", 4, "4-high") == "multipolar (K=4, 4-high)" and label("mlp", 0) == "mlp"
    md = to_markdown(summarize(runs, [10_000], n_resamples=500))
    assert "| cartpole (original physics) | multipolar (K=4) | 3 |" in md
    assert "| cartpole | multipolar (K=4, 4-high) | 3 | 60.0 (60.0, 60.0) |" in md
    # paired: each physics against its own mlp; the 4-high design against the default design's mlp
    pairs = {(r["physics"], r["design"]): r for r in paired(runs, "mlp", [10_000], n_resamples=500)}
    assert pairs[("correct", "4-high")]["mean_diff"] == pytest.approx(5.0)
    assert pairs[("original", "random")]["mean_diff"] == 0.0 and pairs[("original", "random")]["n_pairs"] == 3
    assert mixed_groups(runs) == []


def test_physics_and_design_of_older_episode_files_come_from_config(tmp_path):
    from safetensors.numpy import save_file

    from multipolar_cli.training.callbacks import EpisodeLog

    d = write_run(tmp_path, "old", [(8, 0, 1.0, 8)], physics="original", design="4-low", trained_steps=8)
    log = EpisodeLog()
    log.rows = [(8, 0, 1.0, 8)]
    meta = {"format": "multipolar.episodes", "format_version": 1, "name": "old", "env": "cartpole",
            "method": "multipolar", "k": 4, "seed": 1, "target": 3, "trained_steps": 8, "budget": None,
            "config": "x"}  # as write_episodes wrote it before format 2
    save_file(log.arrays(), str(d / "episodes.safetensors"), metadata={"multipolar": json.dumps(meta)})
    (run,) = load_runs(tmp_path)
    assert (run.physics, run.design) == ("original", "4-low")
    (d / "episodes.csv").write_text("timestep,env,return,length\n")  # its CSV copy, cut: rows counted
    skipped = []
    with pytest.raises(UserError, match="no finished runs"):
        load_runs(tmp_path, skipped)
    assert skipped[0].reason == "episode count disagrees with status.json"


# ----------------------------------------------------------------------------------------------
# the paper's layout


def test_paper_format_is_table_7s_layout(rng):
    t = np.array([40_000.0, 50_000.0, 90_000.0, 100_000.0, 150_000.0, 200_000.0])
    runs = []
    for env, offset in (("acrobot", -300.0), ("cartpole", 0.0)):
        for method, k, gain in (("multipolar", 4, 30.0), ("a2t", 4, 10.0), ("rpl", 1, 20.0), ("mlp", 0, 0.0)):
            for i in range(5):
                runs.append(Run(f"{env}{method}{i}", env, method, k, 1, i, t,
                                offset + gain + rng.normal(200, 5, size=6), trained_steps=200_000))
    for r in runs:
        r.budget = 200_000 if r.env == "acrobot" else 100_000
    rows = summarize(runs, n_resamples=1000)
    text = to_paper(rows)
    lines = text.splitlines()
    assert lines[0] == "| Methods | CartPole 50K | CartPole 100K | Acrobot 100K | Acrobot 200K |"
    assert [line.split(" | ")[0] for line in lines[2:6]] == ["| MLP", "| RPL", "| A2T (K=4)", "| MULTIPOLAR (K=4)"]
    by = {(r["env"], r["method"], r["at"]): r for r in rows}
    r = by[("cartpole", "mlp", 50_000)]
    assert lines[2].split(" | ")[1] == f"{r['mean']:.0f} ({r['lo']:.0f},{r['hi']:.0f})"
    assert all(cell.startswith("**") for cell in lines[5].strip("| ").split(" | ")[1:])  # MULTIPOLAR best everywhere
    assert "**" not in lines[2]
    assert "pivotal" in lines[-1] and "; n = 5 runs;" in lines[-1]


def test_paper_names():
    assert paper_label("a2t", 4) == "A2T (K=4)" and paper_label("rpl", 1) == "RPL"
    assert paper_label("multipolar-fixed-agg", 4) == "MULTIPOLAR (K=4), θ_agg fixed to 1"
    assert paper_label("multipolar", 4, "4-high") == "MULTIPOLAR (K=4), 4-high"
    assert [steps_label(n) for n in (50_000, 100_000, 250_000, 1_000_000, 1_500_000, 2_000_000, 100_096)] == [
        "50K", "100K", "250K", "1M", "1.5M", "2M", "100,096"]


# ----------------------------------------------------------------------------------------------
# the command


def test_report_stats_in_every_format(tmp_path, rng):
    for target in range(4):
        for seed in (1, 2, 3):
            base = rng.normal(100, 20)
            for method, k, shift in (("mlp", 0, 0.0), ("multipolar", 4, 15.0)):
                rows = [(t, 0, float(base + shift + rng.normal(0, 3)), 10) for t in range(100, 1001, 100)]
                write_run(tmp_path, f"{method}-{target}-{seed}", rows, method=method, k=k, seed=seed,
                          target=target, trained_steps=1000)
    args = ["report", str(tmp_path), "--at", "1000", "--stats", "mean,iqm", "--poi", "mlp", "--resamples", "1000"]
    data = json.loads(run_cli(*args, "--format", "json", check=True).stdout)
    mp = next(r for r in data if r["method"] == "multipolar")
    assert mp["n_targets"] == 4 and mp["poi_targets"] == 4 and mp["iqm_lo"] <= mp["iqm"] <= mp["iqm_hi"]
    assert 0.5 < mp["poi"] <= 1.0
    assert json.loads(run_cli(*args, "--format", "json", check=True).stdout) == data  # same seed, same CIs
    other = json.loads(run_cli(*args, "--format", "json", "--seed", "9", check=True).stdout)
    ends = ("lo", "hi", "iqm_lo", "iqm_hi", "poi_lo", "poi_hi")
    assert [[r[e] for e in ends] for r in other] != [[r[e] for e in ends] for r in data]
    csv_text = run_cli(*args, "--format", "csv", check=True).stdout
    assert csv_text.splitlines()[0].endswith("iqm,iqm_lo,iqm_hi,n_targets,poi_baseline,poi,poi_lo,poi_hi,poi_targets")
    for fmt in ("table", "markdown", "paper"):
        shown = run_cli(*args, "--format", fmt, check=True).stdout
        assert "IQM" in shown and "probability of improvement over mlp" in shown, fmt
        assert fmt != "paper" or shown.startswith("| Methods | CartPole 1K |\n")
    for bad, message in ((["--stats", "median"], "unknown statistic"), (["--paired", "mlp", "--stats", "iqm"], "--paired")):
        proc = run_cli("report", str(tmp_path), *bad)
        assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr, bad
    help_text = run_cli("report", "--help", check=True).stdout
    assert "--stats" in help_text and "--poi" in help_text and "paper" in help_text
