"""Hostile hyperparameter input (`--config FILE`, `--set key=value`): YAML that is small on disk but
would exhaust memory, time or the stack is refused in one line with exit code 2, nothing written."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from multipolar_cli.errors import UserError
from multipolar_cli.training.config import MAX_CONFIG_BYTES, MAX_YAML_DEPTH, load_yaml, parse_set
from tests.conftest import run_cli
from tests.test_cli import assert_user_error

INSTANCES = str(Path(__file__).resolve().parents[1] / "zoo" / "instances" / "cartpole.json")


def billion_laughs(path: Path) -> Path:
    """494 bytes: 10 levels of anchors, each a list of ten aliases of the previous (10^10 leaves)."""
    lines = ["a0: &a0 [1,1,1,1,1,1,1,1,1,1]"]
    lines += [f"a{i}: &a{i} [" + ",".join([f"*a{i - 1}"] * 10) + "]" for i in range(1, 10)]
    path.write_text("\n".join(lines + ["net_arch: *a9"]) + "\n")
    return path


def tiny_transfer(tmp_path: Path, *extra: str) -> list[str]:
    """A tiny CartPole run of the real CLI."""
    return ["transfer", "--instances", INSTANCES, "--target", "8", "--method", "mlp", "--timesteps", "256",
            "--seed", "1", "--runs", str(tmp_path / "runs"), *extra]


def run_bounded(*args: str) -> subprocess.CompletedProcess:
    """run_cli with a timeout of a minute: an input that is no longer bounded must fail the test,
    not fill memory for run_cli's ten."""
    env = {**os.environ, "COLUMNS": "200", "PYTHONWARNINGS": "ignore"}
    return subprocess.run([sys.executable, "-m", "multipolar_cli", *args], env=env, capture_output=True,
                          text=True, timeout=60)


def test_billion_laughs_config_is_refused_fast(tmp_path):
    bomb = billion_laughs(tmp_path / "bomb.yaml")
    assert bomb.stat().st_size == 494
    start = time.monotonic()
    proc = run_bounded(*tiny_transfer(tmp_path, "--config", str(bomb)))
    assert time.monotonic() - start < 30  # interpreter and torch start-up: unbounded took minutes and GBs
    assert_user_error(proc, f"config file {bomb} uses a YAML anchor (&a0, line 1)")
    assert not (tmp_path / "runs").exists()


def test_deeply_nested_config_is_refused_in_one_line(tmp_path):
    deep = tmp_path / "deep.yaml"
    deep.write_text("net_arch: " + "[" * 50_000 + "]" * 50_000 + "\n")  # ~100 KB, within the size cap
    proc = run_bounded(*tiny_transfer(tmp_path, "--config", str(deep)))
    assert_user_error(proc, f"config file {deep} nests deeper than {MAX_YAML_DEPTH} levels")
    assert not (tmp_path / "runs").exists()


def test_set_value_with_alias_is_refused_in_one_line(tmp_path):
    proc = run_bounded(*tiny_transfer(tmp_path, "--set", "net_arch=[&a 16, *a]"))
    assert_user_error(proc, "invalid --set 'net_arch=[&a 16, *a]': value uses a YAML anchor (&a, line 1)")
    assert not (tmp_path / "runs").exists()


def test_alias_free_config_still_trains(tmp_path):
    cfg = tmp_path / "ok.yaml"
    cfg.write_text("# a normal file\nnet_arch: [16, 16]\nlearning_rate: 1e-3\nn_envs: 2\nbatch_size: 64\n")
    proc = run_cli(*tiny_transfer(tmp_path, "--config", str(cfg)))
    assert proc.returncode == 0, proc.stderr
    (run,) = (tmp_path / "runs").glob("cartpole-mlp-*/config.json")
    hp = json.loads(run.read_text())["hyperparameters"]
    assert (hp["net_arch"], hp["learning_rate"], hp["n_envs"], hp["batch_size"]) == ([16, 16], 0.001, 2, 64)


# the loader itself: the project's UserError, naming the file or the --set item


def test_loader_refuses_anchors_and_aliases(tmp_path):
    for text, fragment in [("a: &x 1\nb: *x\n", "uses a YAML anchor (&x, line 1)"),
                           ("net_arch: &x [16]\n", "uses a YAML anchor (&x, line 1)"),
                           ("base: {gamma: 0.9}\nrun:\n  <<: *base\n", "uses a YAML alias (*base, line 3)")]:
        path = tmp_path / "c.yaml"
        path.write_text(text)
        with pytest.raises(UserError, match="anchors and aliases are not supported") as e:
            load_yaml(path)
        assert str(e.value).startswith(f"config file {path} {fragment}") and "\n" not in str(e.value)
    for item in ["net_arch=*a", "net_arch=[&a 16, *a]", "gamma=&g 0.9"]:
        with pytest.raises(UserError, match=r"^invalid --set .*: value uses a YAML (alias|anchor) "):
            parse_set([item])


def test_loader_bounds_nesting(tmp_path):
    path = tmp_path / "c.yaml"
    # the top-level mapping is one level: a list nested MAX_YAML_DEPTH - 1 deep is the most accepted
    ok = MAX_YAML_DEPTH - 1
    path.write_text("x: " + "[" * ok + "]" * ok + "\n")
    value = load_yaml(path)["x"]
    for _ in range(ok - 1):
        (value,) = value
    assert value == []
    for text in ["x: " + "[" * (ok + 1) + "]" * (ok + 1), "x: " + "{a: " * 50_000 + "}" * 50_000,
                 "x: " + "[" * 500_000 + "]" * 500_000]:  # the last one just under the 1 MiB cap
        path.write_text(text + "\n")
        assert path.stat().st_size <= MAX_CONFIG_BYTES
        start = time.monotonic()
        with pytest.raises(UserError, match=f"^config file {path} nests deeper than {MAX_YAML_DEPTH} levels"):
            load_yaml(path)
        assert time.monotonic() - start < 10
    assert parse_set(["net_arch=" + "[" * ok + "]" * ok])
    with pytest.raises(UserError, match=f"value nests deeper than {MAX_YAML_DEPTH} levels"):
        parse_set(["net_arch=" + "[" * 50_000 + "]" * 50_000])


def test_loader_refuses_integers_too_long_to_read(tmp_path):
    # past Python's int(str) digit limit: a ValueError (a traceback) before, a UserError now
    path = tmp_path / "c.yaml"
    path.write_text("timesteps: " + "1" * 5000 + "\n")
    with pytest.raises(UserError, match=f"^config file {path} has an integer with too many digits"):
        load_yaml(path)
    with pytest.raises(UserError, match="^invalid --set .*: value has an integer with too many digits"):
        parse_set(["timesteps=" + "1" * 5000])


def test_loader_still_reads_normal_input_and_keeps_the_size_cap(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("net_arch: [64, 64]\nlearning_rate: 1e-3\ngamma: 0.99\ntimesteps: 1E5\nclip_range: lin_0.2\n")
    assert load_yaml(path) == {"net_arch": [64, 64], "learning_rate": 0.001, "gamma": 0.99, "timesteps": 100000,
                               "clip_range": "lin_0.2"}
    assert parse_set(["net_arch=[32,32]", "gamma=0.95", "learning_rate=1e-3", "n_envs=8"]) == {
        "net_arch": [32, 32], "gamma": 0.95, "learning_rate": 0.001, "n_envs": 8}
    path.write_text("# " + "x" * MAX_CONFIG_BYTES + "\n")
    with pytest.raises(UserError, match="is larger than 1 MB"):
        load_yaml(path)
