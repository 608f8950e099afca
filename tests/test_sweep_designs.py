"""The paper's other experiments as sweep designs: several K, source-quality pools, ablations on the same sets."""

from __future__ import annotations

import json

from tests.conftest import run_cli


def plan(tiny_zoo, *args):
    proc = run_cli("sweep", "--instances", str(tiny_zoo["cartpole"]), "--targets", "4,5", "--seeds", "1",
                   "--zoo", str(tiny_zoo["zoo"]), "--dry-run", *args)
    assert proc.returncode == 0, proc.stderr
    return [line.split("\t") for line in proc.stdout.strip().splitlines()]


def test_several_k_and_the_ablations_share_sets(tiny_zoo):
    rows = plan(tiny_zoo, "--methods", "multipolar,multipolar-fixed-agg,multipolar-no-aux-state", "--k", "2,3",
                "--source-sets", "2")
    assert len(rows) == 2 * 2 * 2 * 3  # targets x K x sets x methods
    by_set: dict[str, set[str]] = {}
    for name, sources in rows:
        method = name.split("-k")[0].removeprefix("cartpole-")
        by_set.setdefault(sources, set()).add(method)
    assert all(m == {"multipolar", "multipolar-fixed-agg", "multipolar-no-aux-state"} for m in by_set.values())
    assert {len(s.split(",")) for s in by_set} == {2, 3}


def test_quality_pools_draw_from_their_thresholds(tiny_zoo):
    zoo = json.loads(run_cli("zoo", "list", "--zoo", str(tiny_zoo["zoo"]), "--env", "cartpole", "--json",
                             check=True).stdout)
    returns = sorted(r["final_return"] for r in zoo)
    cut = (returns[1] + returns[2]) / 2  # two low, two high
    high = {r["id"] for r in zoo if r["final_return"] >= cut}
    rows = plan(tiny_zoo, "--methods", "multipolar", "--designs", "1-high,1-high-1-low,1-low", "--high-above",
                str(cut), "--low-below", str(cut), "--source-sets", "1")
    designs = [set(s.split(",")) for _, s in rows]
    assert len(rows) == 6 and len({n for n, _ in rows}) == 6  # each design its own run
    for i, sources in enumerate(designs):
        kind = i % 3  # per target: 1-high, 1-high-1-low, 1-low
        n_high = len(sources & high)
        assert (kind, len(sources), n_high) in {(0, 1, 1), (1, 2, 1), (2, 1, 0)}, (i, sources)


def test_designs_are_recorded_for_report(tiny_zoo, tmp_path):
    zoo = json.loads(run_cli("zoo", "list", "--zoo", str(tiny_zoo["zoo"]), "--env", "cartpole", "--json",
                             check=True).stdout)
    cut = sorted(r["final_return"] for r in zoo)[2]
    runs = tmp_path / "runs"
    run_cli("sweep", "--instances", str(tiny_zoo["cartpole"]), "--targets", "5", "--seeds", "1", "--methods",
            "multipolar", "--designs", "1-high", "--high-above", str(cut), "--low-below", str(cut), "--source-sets",
            "1", "--zoo", str(tiny_zoo["zoo"]), "--runs", str(runs), "--timesteps", "128", "--set", "n_envs=2",
            "--set", "n_steps=64", "--set", "batch_size=64", check=True)
    config = json.loads(next(runs.glob("*/config.json")).read_text())
    assert config["design"]["name"] == "1-high" and config["design"]["high_above"] == cut


def test_bad_designs_are_refused(tiny_zoo):
    for args, fragment in ((["--designs", "4-medium"], "not 'random'"),
                           (["--designs", "1-high"], "--high-above and --low-below"),
                           (["--designs", "9-high", "--high-above", "0", "--low-below", "0"], "pool holds"),
                           (["--k", "0"], "between 1 and 1024")):
        proc = run_cli("sweep", "--instances", str(tiny_zoo["cartpole"]), "--targets", "4", "--methods",
                       "multipolar", "--zoo", str(tiny_zoo["zoo"]), "--dry-run", *args)
        assert proc.returncode == 2 and fragment in proc.stderr, (args, proc.stderr)
