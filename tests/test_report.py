"""The paper's metric and the pivotal bootstrap CI on synthetic data."""

from __future__ import annotations

import json
import os
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from multipolar_cli.errors import UserError
from multipolar_cli.report.runs import Group, Run, load_runs
from multipolar_cli.report.stats import bootstrap_ci, paired, run_score, summarize
from multipolar_cli.report.tables import to_csv, to_json, to_markdown
from tests.report_helpers import write_run


def test_run_score_includes_the_episode_ending_exactly_at_the_cutoff():
    t = np.array([100, 200, 300, 400])
    r = np.array([1.0, 2.0, 3.0, 10.0])
    assert run_score(t, r, 300) == pytest.approx(2.0)  # (1 + 2 + 3) / 3: the 300 episode counts
    assert run_score(t, r, 299) == pytest.approx(1.5)
    assert math.isnan(run_score(t, r, 99))


def test_bootstrap_is_scipys_pivotal_interval(rng):
    x = rng.normal(50, 10, size=30)
    m, lo, hi = bootstrap_ci(x, n_resamples=10_000, seed=3)
    ref = stats.bootstrap((x,), np.mean, n_resamples=10_000, method="basic", confidence_level=0.95,
                          batch=1_000_000 // x.size, rng=np.random.default_rng(3))
    assert m == pytest.approx(x.mean())
    assert (lo, hi) == pytest.approx((ref.confidence_interval.low, ref.confidence_interval.high))
    # pivotal: [2m - q(0.975), 2m - q(0.025)] of the bootstrap distribution of the mean
    q_lo, q_hi = np.percentile(ref.bootstrap_distribution, [2.5, 97.5])
    assert lo == pytest.approx(2 * m - q_hi, rel=1e-3)
    assert hi == pytest.approx(2 * m - q_lo, rel=1e-3)
    # not the percentile interval (differs for skewed data)
    y = rng.exponential(10, size=25)
    _, plo, phi = bootstrap_ci(y, seed=1)
    pct = stats.bootstrap((y,), np.mean, n_resamples=10_000, method="percentile", rng=np.random.default_rng(1))
    assert plo != pytest.approx(pct.confidence_interval.low, rel=1e-4)


def test_bootstrap_is_reproducible_and_covers_the_mean(rng):
    x = rng.normal(size=40)
    assert bootstrap_ci(x, seed=5) == bootstrap_ci(x, seed=5)
    m, lo, hi = bootstrap_ci(x)
    assert lo < m < hi


def test_degenerate_groups():
    m, lo, hi = bootstrap_ci([3.0])
    assert m == 3.0 and math.isnan(lo) and math.isnan(hi)
    assert bootstrap_ci([2.0, 2.0, 2.0]) == (2.0, 2.0, 2.0)


def synthetic_runs(rng, n=12):
    runs = []
    for i in range(n):
        for method, k, shift in (("mlp", 0, 0.0), ("multipolar", 4, 20.0)):
            t = np.sort(rng.integers(1, 100_000, size=200))
            r = rng.normal(100 + shift + t / 1000, 5)
            runs.append(Run(f"{method}-{i}", "cartpole", method, k, i, i, t.astype(float), r))
    return runs


def test_default_budgets_are_half_and_all_of_each_envs_budget(rng):
    runs = synthetic_runs(rng, n=3)
    for r in runs:
        r.budget = 100_000
    hopper = [Run(f"h{i}", "hopper", m, k, i, i, np.array([5.0e5, 2.0e6]), np.array([1.0, 2.0 + i]),
                  trained_steps=2_015_232, budget=2_000_000) for i in range(3) for m, k in (("mlp", 0), ("rpl", 1))]
    rows = summarize(runs + hopper, n_resamples=1000)
    ats = {(r["env"], r["at"]) for r in rows}
    assert ats == {("cartpole", 50_000), ("cartpole", 100_000), ("hopper", 1_000_000), ("hopper", 2_000_000)}
    assert all(r["n_runs"] == 3 for r in rows)
    md = to_markdown(rows)  # one table per env budget, no empty columns
    assert md.count("| env | method | runs |") == 2 and "|  |" not in md
    assert "| 1,000,000 | 2,000,000 |" in md and "| 50,000 | 100,000 |" in md


def test_summarize_groups_by_env_method_k(rng):
    runs = synthetic_runs(rng)
    rows = summarize(runs, [50_000, 100_000])
    assert [(r["method"], r["K"], r["at"]) for r in rows] == [
        ("mlp", 0, 50_000), ("mlp", 0, 100_000), ("multipolar", 4, 50_000), ("multipolar", 4, 100_000)]
    mlp50 = [run_score(r.timesteps, r.returns, 50_000) for r in runs if r.method == "mlp"]
    assert rows[0]["mean"] == pytest.approx(np.mean(mlp50))
    assert rows[0]["n_runs"] == 12
    assert rows[2]["mean"] > rows[0]["mean"]
    data = json.loads(to_json(rows))
    assert list(data[0]) == ["env", "physics", "method", "K", "design", "at", "mean", "lo", "hi", "n_runs"]
    assert (data[0]["physics"], data[0]["design"]) == ("correct", "random")
    assert to_csv(rows).splitlines()[0] == "env,physics,method,K,design,at,mean,lo,hi,n_runs"
    md = to_markdown(rows)
    assert "multipolar (K=4)" in md and "| 50,000 | 100,000 |" in md


def _write_run(root, name, rows, method="multipolar", k=4):
    return write_run(root, name, rows, method=method, k=k, target=3)


def test_binary_and_csv_episode_logs_agree(tmp_path):
    rows = [(8, 0, 10.5, 10), (16, 3, 12.25, 12), (24, 1, -3.0, 20)]
    d = _write_run(tmp_path / "a", "run-a", rows)
    (binary,) = load_runs(tmp_path / "a")
    (d / "episodes.safetensors").unlink()  # a run folder from another tool: CSV only
    (text,) = load_runs(tmp_path / "a")
    for run in (binary, text):
        assert (run.name, run.env, run.method, run.k, run.seed, run.target) == ("run-a", "cartpole", "multipolar", 4, 1, 3)
        np.testing.assert_array_equal(run.timesteps, [8, 16, 24])
        np.testing.assert_array_equal(run.returns, [10.5, 12.25, -3.0])


def test_unreadable_runs_are_reported_not_hidden(tmp_path):
    _write_run(tmp_path, "good", [(8, 0, 1.0, 8)])
    bad = _write_run(tmp_path, "bad", [(8, 0, 1.0, 8)])
    (bad / "episodes.safetensors").write_bytes(b"junk")
    skipped = []
    runs = load_runs(tmp_path, skipped)
    assert [r.name for r in runs] == ["good"]
    assert len(skipped) == 1 and skipped[0].path.endswith("bad") and skipped[0].reason == "unreadable run files"


def test_load_runs_errors(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        load_runs(tmp_path / "nope")
    (tmp_path / "afile").write_text("")
    with pytest.raises(UserError, match="afile is not a folder"):
        load_runs(tmp_path / "afile")
    (tmp_path / "afile").unlink()
    (tmp_path / "x.partial").mkdir()
    (tmp_path / "x.partial" / "config.json").write_text("{}")
    with pytest.raises(UserError, match="no finished runs"):
        load_runs(tmp_path)


def test_learning_curves_bin_means_and_standard_errors():
    from multipolar_cli.report.figures import binned_returns, learning_curves

    a = Run("a", "cartpole", "mlp", 0, 1, 1, np.array([10.0, 20.0, 60.0]), np.array([1.0, 3.0, 10.0]))
    b = Run("b", "cartpole", "mlp", 0, 2, 1, np.array([30.0, 90.0]), np.array([5.0, 20.0]))
    edges = np.array([0.0, 50.0, 100.0])
    np.testing.assert_allclose(binned_returns(a, edges), [2.0, 10.0])
    np.testing.assert_allclose(binned_returns(b, edges), [5.0, 20.0])
    centres, curves = learning_curves([a, b], bins=2, max_steps=100)
    np.testing.assert_allclose(centres, [25.0, 75.0])
    mean, se, n = curves[Group("cartpole", "correct", "mlp", 0, "random")]
    np.testing.assert_allclose(mean, [3.5, 15.0])
    np.testing.assert_allclose(se, [np.std([2, 5], ddof=1) / np.sqrt(2), np.std([10, 20], ddof=1) / np.sqrt(2)])
    np.testing.assert_array_equal(n, [2, 2])


def test_plot_is_written(tmp_path, rng):
    from multipolar_cli.report.figures import plot_learning_curves

    out = plot_learning_curves(synthetic_runs(rng, n=3), tmp_path / "curves.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_budgets_beyond_a_run_are_not_scored_and_mixed_configs_are_flagged(tmp_path):
    from multipolar_cli.report.stats import mixed_groups

    for name, steps in (("short", 50_000), ("long", 100_000)):
        write_run(tmp_path, name, [(t, 0, float(t) / 1000, 10) for t in range(10_000, steps + 1, 10_000)],
                  method="mlp", k=0, target=1, trained_steps=steps, hyperparameters={"timesteps": steps})
    runs = load_runs(tmp_path)
    rows = {r["at"]: r for r in summarize(runs, [50_000, 100_000])}
    assert rows[50_000]["n_runs"] == 2
    assert rows[100_000]["n_runs"] == 1  # the 50K run does not count at 100K
    assert rows[100_000]["mean"] == pytest.approx(np.mean(np.arange(10, 101, 10)))
    assert mixed_groups(runs) == ["cartpole mlp"]


def test_runs_of_another_numerics_generation_are_flagged_and_old_digests_kept(tmp_path):
    import hashlib
    import json

    from multipolar_cli.report.stats import mixed_groups
    from multipolar_cli.training.jobs import NUMERICS, config_digest

    hp = {"timesteps": 50_000}
    old = {"hyperparameters": hp, "target": {"instances_file": "i.json"}}
    blob = json.dumps({"hyperparameters": hp, "instances": "i.json"}, sort_keys=True)  # the digest before numerics
    assert config_digest(old) == hashlib.sha256(blob.encode()).hexdigest()[:12]
    assert config_digest({**old, "numerics": NUMERICS}) != config_digest(old)
    rows = [(t, 0, 1.0, 10) for t in range(10_000, 50_001, 10_000)]
    write_run(tmp_path, "old", rows, seed=1, hyperparameters=hp)
    write_run(tmp_path, "new", rows, seed=2, hyperparameters=hp, numerics=NUMERICS)
    assert mixed_groups(load_runs(tmp_path)) == ["cartpole multipolar (K=4)"]


def test_cis_side_by_side_match_one_at_a_time(rng):
    from multipolar_cli.report.stats import bootstrap_cis

    samples = [rng.normal(50, 10, size=n).tolist() for n in (30, 7, 1, 200)] + [[4.0, 4.0]]
    one_by_one = [bootstrap_ci(s, 2_000, 0.9, 7) for s in samples]
    np.testing.assert_array_equal(bootstrap_cis(samples, 2_000, 0.9, 7, threads=1), one_by_one)
    np.testing.assert_array_equal(bootstrap_cis(samples, 2_000, 0.9, 7, threads=3), one_by_one)


def test_the_ci_worker_process_computes_the_same_cis(rng, monkeypatch):
    from multipolar_cli.report import stats as report
    from multipolar_cli.report.ci_worker import CIWorker

    samples = [rng.normal(50, 10, size=n).tolist() for n in (40, 3, 1)]
    expected = report.bootstrap_cis(samples, 1_000, 0.95, 2)

    def not_here(*args):
        raise AssertionError("computed in the parent, not in the worker")

    monkeypatch.setattr(report, "bootstrap_cis", not_here)
    with CIWorker() as worker:
        np.testing.assert_array_equal(worker(samples, 1_000, 0.95, 2), expected)  # bit for bit
    with CIWorker() as unused:  # a worker never called is stopped on exit
        proc = unused._proc
    assert proc.returncode is not None


def test_report_process_imports_neither_scipy_nor_torch(tmp_path):
    import subprocess
    import sys

    _write_run(tmp_path, "a", [(8, 0, 1.0, 8), (16, 0, 3.0, 8)])
    _write_run(tmp_path, "b", [(8, 0, 2.0, 8)])
    code = ("import atexit, sys; from multipolar_cli.cli import main\n"
            "atexit.register(lambda: print([m for m in ('scipy', 'torch', 'stable_baselines3', 'gymnasium') "
            "if m in sys.modules], file=sys.stderr))\n"
            f"sys.argv = ['multipolar', 'report', {str(tmp_path)!r}, '--at', '10', '--format', 'json']; main()")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == "[]"
    (row,) = json.loads(proc.stdout)
    assert row["n_runs"] == 2 and row["mean"] == pytest.approx(1.5) and row["lo"] == pytest.approx(1.0)


def test_default_budgets_cover_every_budget_of_an_env_and_old_runs(tmp_path):
    """Methods of one env trained for different budgets are each scored at half and all of theirs;
    a run folder from before episodes.safetensors recorded its budget takes it from config.json."""
    from multipolar_cli.training.callbacks import EpisodeLog
    from multipolar_cli.training.jobs import write_episodes

    for name, method, steps in (("a", "mlp", 30_000), ("b", "multipolar", 100_000), ("old", "rpl", 60_000)):
        rows = [(t, 0, 1.0, 10) for t in range(1_000, steps + 1, 1_000)]
        # PPO trains whole rollouts: past the budget
        d = write_run(tmp_path, name, rows, method=method, k=1, target=1, budget=steps, trained_steps=steps + 96)
        if name == "old":  # its episodes.safetensors does not record the budget
            log = EpisodeLog()
            log.rows = rows
            cfg = json.loads((d / "config.json").read_text())
            write_episodes(d, log, {**cfg, "timesteps": None}, trained_steps=steps + 96)
    rows = summarize(load_runs(tmp_path), n_resamples=1000)
    scored = {(r["method"], r["at"]): r["n_runs"] for r in rows}
    assert sorted({at for _, at in scored}) == [15_000, 30_000, 50_000, 60_000, 100_000]
    assert scored[("mlp", 15_000)] == scored[("mlp", 30_000)] == 1 and scored[("mlp", 50_000)] == 0
    assert scored[("multipolar", 100_000)] == 1 and scored[("rpl", 60_000)] == 1


def test_paired_differences_match_the_same_target_and_seed(rng):
    runs, expected = [], []
    for target in range(6):
        for seed in (1, 2):
            t = np.array([10.0, 20.0, 30.0])
            base = rng.normal(100 * target, 5, size=3)  # targets differ far more than the methods
            runs.append(Run("m", "cartpole", "mlp", 0, seed, target, t, base))
            shift = 3.0 if (target, seed) != (0, 1) else -1.0
            runs.append(Run("p", "cartpole", "multipolar", 4, seed, target, t, base + shift))
            expected.append(shift)
    runs.append(Run("lonely", "cartpole", "multipolar", 4, 9, 0, np.array([10.0]), np.array([1e6])))  # no partner
    (row,) = paired(runs, "mlp", [30], n_resamples=1000)
    assert row["n_pairs"] == 12 and row["wins"] == 11
    assert row["mean_diff"] == pytest.approx(np.mean(expected))
    assert row["lo"] <= row["mean_diff"] <= row["hi"] and row["hi"] - row["lo"] < 5  # the targets' spread cancels
    unpaired = {r["method"]: r for r in summarize(runs[:-1], [30], n_resamples=1000)}
    lo, hi = unpaired["multipolar"]["lo"], unpaired["multipolar"]["hi"]
    assert hi - lo > 100  # the same data unpaired: the spread of the targets dominates
    assert "11/12 won" in to_markdown([row]) and "| pairs |" in to_markdown([row])
    assert to_csv([row]).splitlines()[0] == "env,physics,method,K,design,baseline,at,mean_diff,lo,hi,wins,n_pairs"
    with pytest.raises(UserError, match="no rpl runs"):
        paired(runs, "rpl", [30])
    with pytest.raises(UserError, match="no runs of another method"):
        paired([r for r in runs if r.method == "mlp"], "mlp", [30])


# ----------------------------------------------------------------------------------------------
# trust: a run counts only when its status says it finished and its files agree with it


def _episodes(n=10, step=100):
    return [(t, 0, float(t) / 10, 10) for t in range(step, step * n + 1, step)]


def _damage(root):
    """Good runs and damaged ones, each damaged in one way: {name: the reason it is skipped for}."""
    for i in range(3):
        for method, k in (("mlp", 0), ("multipolar", 4)):
            write_run(root, f"good-{method}-{i}", _episodes(), method=method, k=k, target=i, trained_steps=1000)
    write_run(root, "good-empty", [], target=7, trained_steps=1000)  # no episode ever ended: zero episodes
    csv_only_empty = write_run(root, "good-empty-csv", [], target=8, trained_steps=1000)
    (csv_only_empty / "episodes.safetensors").unlink()
    (csv_only_empty / "episodes.csv").write_text("")  # not even a header
    bad: dict[str, str] = {}

    def run(name, reason):
        bad[name] = reason
        return write_run(root, name, _episodes(), target=5, trained_steps=1000)

    d = run("csv-cut-on-a-row", "episode count disagrees with status.json")  # the file scored: CSV only
    (d / "episodes.safetensors").unlink()
    (d / "episodes.csv").write_text("".join((d / "episodes.csv").read_text().splitlines(True)[:-3]))
    d = run("csv-copy-cut-on-a-row", "episodes.csv is not the file written")  # beside a whole safetensors
    (d / "episodes.csv").write_text("".join((d / "episodes.csv").read_text().splitlines(True)[:-1]))
    d = run("csv-cut-mid-row", "episodes.csv damaged")
    (d / "episodes.safetensors").unlink()
    (d / "episodes.csv").write_text((d / "episodes.csv").read_text()[:-4])
    d = run("csv-empty", "episode count disagrees with status.json")
    (d / "episodes.safetensors").unlink()
    (d / "episodes.csv").write_text("")
    for name, status in (("failed", "failed"), ("running", "running")):
        d = run(name, f"status {status}")
        (d / "status.json").write_text(json.dumps({"status": status, "error": "boom"}))
    (run("no-status", "no status.json") / "status.json").unlink()
    (run("status-junk", "status.json is not valid JSON") / "status.json").write_text('{"status": "do')
    (run("status-list", "status.json has no status") / "status.json").write_text("[1, 2]")
    (run("no-config", "no config.json") / "config.json").unlink()
    d = run("no-episodes", "no episodes file")
    (d / "episodes.csv").unlink()
    (d / "episodes.safetensors").unlink()
    (run("junk-episodes", "unreadable run files") / "episodes.safetensors").write_bytes(b"\x00" * 40)
    d = run("count-flipped", "episode count disagrees with status.json")
    (d / "status.json").write_text(json.dumps({"status": "done", "timesteps": 1000, "episodes": 11}))
    d = run("steps-flipped", "trained steps disagree with status.json")
    (d / "status.json").write_text(json.dumps({"status": "done", "timesteps": 900, "episodes": 10}))
    d = run("no-counts", "status.json lacks the episode count or the trained steps")
    (d / "status.json").write_text(json.dumps({"status": "done"}))
    d = run("steps-past-int64", "status.json lacks the episode count or the trained steps")  # JSON ints have no bound
    (d / "status.json").write_text('{"status": "done", "timesteps": 1' + "0" * 400 + ', "episodes": 10}')
    d = run("status-fifo", "status.json is not a regular file")  # reading it would block for good
    (d / "status.json").unlink()
    os.mkfifo(d / "status.json")
    d = run("config-dev-zero", "config.json is not a regular file")  # reading it would never end
    (d / "config.json").unlink()
    (d / "config.json").symlink_to("/dev/zero")
    d = run("status-huge", "status.json has 2,147,483,648 bytes, more than the 1,048,576 a run's may have")
    with open(d / "status.json", "r+b") as f:  # sparse: no disk, but a read would take 2 GB
        f.truncate(2**31)
    d = write_run(root, "late.partial-1a2b3c4d", _episodes(), target=5, trained_steps=1000)
    (d / "status.json").write_text(json.dumps({"status": "failed", "error": "boom"}))
    bad["late.partial-1a2b3c4d"] = "unfinished (status failed)"
    d = write_run(root, "fifo.partial-1a2b3c4e", _episodes(), target=5, trained_steps=1000)
    (d / "status.json").unlink()
    os.mkfifo(d / "status.json")
    bad["fifo.partial-1a2b3c4e"] = "unfinished"
    return bad


def test_only_runs_whose_files_agree_with_their_status_count(tmp_path):
    bad = _damage(tmp_path)
    skipped = []
    runs = load_runs(tmp_path, skipped)
    assert sorted(r.name for r in runs) == sorted(
        [f"good-{m}-{i}" for i in range(3) for m in ("mlp", "multipolar")] + ["good-empty", "good-empty-csv"])
    assert {Path(s.path).name: s.reason for s in skipped} == bad
    assert len(skipped) == len(bad)  # each once
    empty = [r for r in runs if r.name.startswith("good-empty")]
    assert all(r.timesteps.size == 0 and r.trained_steps == 1000 for r in empty)
    rows = {(r["method"], r["at"]): r for r in summarize(runs, [1000], n_resamples=500)}
    assert rows[("multipolar", 1000)]["n_runs"] == 3  # the zero-episode runs are n/a, not zeros
    assert rows[("mlp", 1000)]["n_runs"] == 3


def test_cut_episode_files_are_never_scored_as_whole(tmp_path):
    rng = np.random.default_rng(5)
    whole = write_run(tmp_path / "src", "r", _episodes(40), trained_steps=4000)
    text = (whole / "episodes.csv").read_bytes()
    for i, cut in enumerate(sorted(rng.choice(len(text), size=30, replace=False))):
        root = tmp_path / f"cut{i}"
        d = write_run(root, "r", _episodes(40), trained_steps=4000)
        (d / "episodes.safetensors").unlink()
        (d / "episodes.csv").write_bytes(text[:cut])
        skipped = []
        with pytest.raises(UserError, match="no finished runs"):
            load_runs(root, skipped)
        assert len(skipped) == 1 and skipped[0].reason in ("episode count disagrees with status.json",
                                                           "episodes.csv damaged"), (cut, skipped)
        data = (whole / "episodes.safetensors").read_bytes()
        (d / "episodes.csv").write_bytes(text)
        (d / "episodes.safetensors").write_bytes(data[:cut % len(data)])  # the binary file cut instead
        skipped = []
        with pytest.raises(UserError, match="no finished runs"):
            load_runs(root, skipped)
        assert len(skipped) == 1
    (run,) = load_runs(tmp_path / "src")  # and the whole files count
    assert run.timesteps.size == 40


def test_report_warns_once_per_reason_and_never_crashes(tmp_path):
    from tests.conftest import run_cli

    bad = _damage(tmp_path)
    proc = run_cli("report", str(tmp_path), "--at", "500,1000", "--format", "json")
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    rows = json.loads(proc.stdout)
    assert {(r["method"], r["at"]): r["n_runs"] for r in rows} == {
        ("mlp", 500): 3, ("mlp", 1000): 3, ("multipolar", 500): 3, ("multipolar", 1000): 3}
    warnings = [line for line in proc.stderr.splitlines() if line.startswith("warning: skipped")]
    reasons = sorted(set(bad.values()))
    assert len(warnings) == len(reasons)
    for reason in reasons:
        (line,) = [w for w in warnings if f": {reason}, e.g. " in w]
        n = sum(v == reason for v in bad.values())
        assert line.startswith(f"warning: skipped {n} run folder(s): {reason}, e.g. {tmp_path}")
    # nothing left that counts: one line, exit 2, still no traceback
    only_bad = tmp_path / "only-bad"
    write_run(only_bad, "x", _episodes(), trained_steps=1000, status="failed")
    proc = run_cli("report", str(only_bad))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "no finished runs" in proc.stderr and "status failed" in proc.stderr


def test_targets_option_counts_only_runs_on_those_targets(tmp_path):
    from tests.conftest import run_cli

    for target, ret in ((8, 10.0), (9, 20.0), (12, 40.0)):
        for method in ("mlp", "multipolar"):
            write_run(tmp_path, f"{method}-{target}", [(8, 0, ret + (method == "mlp"), 8)], method=method,
                      k=0 if method == "mlp" else 4, target=target, trained_steps=8)
    proc = run_cli("report", str(tmp_path), "--at", "8", "--format", "json", "--targets", "8-9", check=True)
    rows = json.loads(proc.stdout)
    assert {r["n_runs"] for r in rows} == {2} and {r["mean"] for r in rows} == {15.0, 16.0}
    proc = run_cli("report", str(tmp_path), "--at", "8", "--format", "json", "--targets", "12,8", "--paired", "mlp",
                   check=True)
    (row,) = json.loads(proc.stdout)
    assert row["n_pairs"] == 2 and row["mean_diff"] == pytest.approx(-1.0) and row["wins"] == 0
    bad = run_cli("report", str(tmp_path), "--targets", "30")
    assert bad.returncode == 2 and bad.stderr.strip().startswith("error: --targets: no finished run")
    assert len(bad.stderr.strip().splitlines()) == 1


def test_figure_curves_draws_only_the_targets_asked_for(tmp_path):
    from tests.conftest import run_cli

    for target in (8, 9):
        write_run(tmp_path, f"mlp-{target}", [(8, 0, 10.0, 8)], method="mlp", k=0, target=target, trained_steps=8)
    out = tmp_path / "curves.png"
    proc = run_cli("figure", "curves", str(tmp_path), "-o", str(out), "--targets", "9", check=True)
    assert out.stat().st_size > 0 and "learning curves saved" in proc.stderr
    bad = run_cli("figure", "curves", str(tmp_path), "-o", str(tmp_path / "none.png"), "--targets", "12")
    assert bad.returncode == 2 and bad.stderr.strip().startswith("error: --targets: no finished run")
    assert not (tmp_path / "none.png").exists()


def test_resamples_are_bounded(tmp_path):
    from tests.conftest import run_cli

    write_run(tmp_path, "r", _episodes(), trained_steps=1000)
    proc = run_cli("report", str(tmp_path), "--resamples", str(10**9))
    assert proc.returncode == 2 and proc.stderr.strip() == \
        "error: --resamples must be between 100 and 1,000,000, got 1,000,000,000", proc.stderr


def test_methods_or_seeds_missing_on_some_targets_are_warned(tmp_path):
    """What an interrupted sweep leaves: the rows would compare means over different instances."""
    from tests.conftest import run_cli

    for name, method, k, target, seed in (("a", "mlp", 0, 8, 1), ("b", "mlp", 0, 9, 1), ("c", "multipolar", 4, 8, 1),
                                          ("d", "mlp", 0, 8, 2)):
        write_run(tmp_path, name, _episodes(), method=method, k=k, target=target, seed=seed, trained_steps=1000)
    proc = run_cli("report", str(tmp_path), "--at", "1000")
    assert proc.returncode == 0, proc.stderr
    warned = [l for l in proc.stderr.splitlines() if l.startswith("warning: ")]
    assert warned == [
        "warning: cartpole: not every method ran on every target (multipolar (K=4) lacks target(s) 9): their rows "
        "average over different instances (--targets chooses common ones, --paired pairs runs)",
        "warning: cartpole mlp: not every target ran with every seed (1, 2): target(s) 9 lack some, so its mean "
        "weights the others more"], proc.stderr
    proc = run_cli("report", str(tmp_path), "--at", "1000", "--targets", "8")
    assert proc.returncode == 0 and "warning" not in proc.stderr, proc.stderr
