"""The throughput benchmark: its lockstep (both models train the steps asked, taking turns as told) and its
rows repeated in fresh processes."""

from __future__ import annotations

import importlib.util
import itertools
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def throughput():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        spec = importlib.util.spec_from_file_location("throughput", ROOT / "benchmarks" / "throughput.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)  # not as __main__: nothing is pinned
        yield module
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))


@pytest.mark.parametrize("env", ["cartpole", "lunarlander"])
def test_lockstep_trains_both_models_in_turns(throughput, env):
    (plain, chunk, warm), (multipolar, _, _) = throughput.make_model(env, 0), throughput.make_model(env, 4)
    chunk = chunk if env == "cartpole" else 20
    for m in (plain, multipolar):
        m.learn(warm, reset_num_timesteps=False)
    every = 3
    lock = throughput.Lockstep((plain, multipolar), every)
    turns = []
    point = lock.point
    lock.point = lambda key: (turns.append(key), point(key))  # (the hooks look `point` up at each call)
    for first, second in ((plain, multipolar), (multipolar, plain)):
        start = {id(m): m.num_timesteps for m in (plain, multipolar)}
        turns.clear()
        cpu = lock.run(first, chunk)
        for m in (plain, multipolar):
            assert m.num_timesteps - start[id(m)] == chunk
            assert cpu[id(m)] > 0
        # the same switch points in both models (env steps, optimizer steps), taken in turns of `every`
        assert turns.count(id(first)) == turns.count(id(second)) > 2 * every
        assert turns[:every] == [id(first)] * every and turns[every:2 * every] == [id(second)] * every
        runs = [len(list(g)) for _, g in itertools.groupby(turns)]
        assert all(r == every for r in runs[:-2]), runs
    # SAC steps every optimizer: actor, critic and the entropy coefficient's
    assert len(throughput.optimizers(plain)) == (1 if env == "cartpole" else 3)


@pytest.mark.parametrize("env", ["cartpole", "acrobot"])  # joint first layer; per-source statistics
def test_shared_weights_bank_acts_with_its_first_sources_weights(throughput, env):
    import dataclasses

    from multipolar_cli.zoo.sources import SourceBank

    spec = importlib.util.spec_from_file_location("bank_memory", ROOT / "benchmarks" / "bank_memory.py")
    bank_memory = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bank_memory)
    model, _, _ = throughput.make_model(env, 5)
    bank = model.env.bank
    rng = np.random.default_rng(0)
    # (throughput's random sources have zero biases: give them some, which the shared bank must replace)
    bank.__dict__.update(SourceBank([dataclasses.replace(s, biases=[rng.normal(size=b.shape).astype(np.float32)
                                                                    for b in s.biases])
                                     for s in bank.sources]).__dict__)
    first = bank.sources[0]
    obs = rng.normal(size=(9, first.obs_dim)).astype(np.float32)
    before = bank(obs)
    assert bank_memory.share_weights(model) > 0
    shared = bank(obs)
    # each source keeps its own observation statistics (Acrobot's), with the first source's layers
    copies = SourceBank([dataclasses.replace(s, weights=first.weights, biases=first.biases)
                         for s in bank.sources])(obs)
    np.testing.assert_allclose(shared, copies, atol=1e-6)
    assert not np.allclose(before, shared)  # the other four sources' own weights are gone


def test_the_repeated_rows_ci_covers_the_offsets_between_processes(throughput):
    rng = np.random.default_rng(0)
    # three processes whose pairs agree within each but sit 2 points apart: a pooled pair bootstrap is
    # narrow around the middle one; resampling the processes too covers each process's own median
    runs = [list(c + rng.normal(0, 0.003, size=40)) for c in (0.88, 0.90, 0.92)]
    med, lo, hi = throughput.hierarchical_median(runs)
    _, plo, phi = throughput.bootstrap_median([x for r in runs for x in r])
    assert lo < 0.885 and hi > 0.915 and lo <= med <= hi
    assert phi - plo < (hi - lo) / 2
    # one process: its pairs' own CI
    one = throughput.hierarchical_median(runs[:1])
    assert one[1] == pytest.approx(throughput.bootstrap_median(runs[0])[1], abs=0.002)


def test_repeats_pool_fresh_processes_into_one_row(throughput, tmp_path):
    out = tmp_path / "out.json"
    assert throughput.main(["--envs", "cartpole", "--k", "1", "--pairs", "3", "--repeats", "2", "--no-acting",
                            "--json", str(out), "--cpu", "-1"]) == 0
    (row,) = json.loads(out.read_text())["training"]
    assert row["repeats"] == 2 and row["pairs"] == 6 and len(row["ratios"]) == 6 and len(row["runs"]) == 2
    assert row["ratio"] == pytest.approx(float(np.median(row["ratios"])))
    assert row["ci_low"] <= row["ratio"] <= row["ci_high"]


@pytest.mark.skipif(platform.machine() != "x86_64" or " avx2" not in Path("/proc/cpuinfo").read_text(),
                    reason="OpenBLAS's AVX2 kernels")
def test_the_table_says_which_blas_kernels_ran_and_who_chose_them(throughput):
    # the bank's speed depends on them, and a host may choose them in advance (this one's env may set
    # OPENBLAS_CORETYPE): in a fresh process told to take the AVX2 ones, the header must say so
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import json, throughput as t; h = t.host_kernels(); "
            "print(json.dumps([h, t.describe_host(h)]))")
    env = {**os.environ, "OPENBLAS_CORETYPE": "Haswell", "OPENBLAS_L2_SIZE": "256"}
    out = subprocess.run([sys.executable, "-c", code, str(ROOT / "benchmarks")], env=env, capture_output=True,
                         text=True, check=True, cwd=ROOT)
    host, line = json.loads(out.stdout)
    if host["numpy_blas"] is None or not host["numpy_blas"].startswith("openblas"):
        pytest.skip("NumPy does not run OpenBLAS here")
    assert host["numpy_blas_kernels"] == "Haswell"
    assert host["blas_env"] == {"OPENBLAS_CORETYPE": "Haswell", "OPENBLAS_L2_SIZE": "256"}
    assert "Haswell kernels (set by OPENBLAS_CORETYPE=Haswell, OPENBLAS_L2_SIZE=256)" in line
