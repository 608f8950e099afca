"""Seeded fuzzing of the validation layer: hyperparameters, instance files and zoo headers.

Whatever the input, either it is refused with a one-line UserError (exit code 2 through the CLI,
nothing written), or what was accepted really works: a config trains a few steps, an instance
builds an env that steps, a zoo entry acts.
"""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
from safetensors import safe_open
from safetensors.numpy import save_file

from multipolar_cli.envs import get_family
from multipolar_cli.envs.instances import read, sample, write
from multipolar_cli.errors import UserError
from multipolar_cli.training.config import parse_set, resolve
from multipolar_cli.training.jobs import _learn, build_model, make_venv
from multipolar_cli.zoo.sources import SourceBank
from multipolar_cli.zoo.store import META_KEY, content_hash, load_source
from tests.conftest import run_cli

SPELLINGS = ["0", "-1", "1", "2", "3", "16", "64", "0.5", "1e-3", "1E-4", "2.5e-4", ".inf", "-.inf", ".nan", "nan",
             "1.0e+20", "1e9", "1180591620717411303424", "true", "false", "null", "x", "lin_1e-3", "lin_x", "lin_-1",
             "[64, 64]", "[1000000000]", "[]", "[0]", "[-3]", "[16, x]", "{a: 1}", "tanh", "relu", "sigmoid", "auto",
             "-0.0", "1e-12", "0.999", "1.5", "2**3"]
PPO_KEYS = ["timesteps", "n_envs", "n_steps", "batch_size", "n_epochs", "gamma", "gae_lambda", "learning_rate",
            "clip_range", "clip_range_vf", "value_loss", "ent_coef", "vf_coef", "max_grad_norm", "net_arch",
            "activation", "normalize_obs", "normalize_reward", "bogus_key"]
SAC_KEYS = ["learning_rate", "buffer_size", "learning_starts", "batch_size", "tau", "gamma", "train_freq",
            "gradient_steps", "ent_coef", "net_arch", "activation", "timesteps", "n_envs"]


def small(family_name: str) -> dict:
    """A budget where every accepted value trains in well under a second."""
    if family_name == "cartpole":
        return {"timesteps": 64, "n_envs": 2, "n_steps": 16, "batch_size": 16, "n_epochs": 1}
    return {"timesteps": 40, "learning_starts": 10, "batch_size": 16, "buffer_size": 1000}


@pytest.mark.parametrize("family_name,keys,seed", [("cartpole", PPO_KEYS, 0), ("lunarlander", SAC_KEYS, 1)])
def test_random_set_values_are_refused_in_one_line_or_train(family_name, keys, seed):
    family = get_family(family_name)
    params = {p.name: (p.low + p.high) / 2 for p in family.params}
    rng = np.random.default_rng(seed)
    outcomes = {"refused": 0, "trained": 0}
    for _ in range(100 if family_name == "cartpole" else 40):
        chosen = rng.choice(keys, size=rng.integers(1, 3), replace=False)
        sets = [f"{k}={rng.choice(SPELLINGS)}" for k in chosen]
        try:
            overrides = {**small(family_name), **parse_set(sets)}
            # the fuzzed keys decide, except budgets that would take more than a moment to honour
            for k in ("timesteps", "n_steps", "n_envs", "batch_size", "buffer_size", "learning_starts"):
                v = overrides.get(k)
                if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 64:
                    overrides[k] = small(family_name).get(k, 16)
            cfg = resolve(family, overrides)
        except UserError as e:
            assert "\n" not in str(e) and str(e), sets
            outcomes["refused"] += 1
            continue
        venv = make_venv(family, params, cfg, seed=0)
        try:
            model = build_model(cfg, venv, seed=0)
            try:
                _learn(model, cfg.timesteps, lambda steps, ret: None)
            except UserError as e:  # a run may diverge inside the bounds: a clean stop, not a crash
                assert str(e).startswith("diverged"), str(e)
        finally:
            venv.close()
        outcomes["trained"] += 1
    assert outcomes["refused"] > 5 and outcomes["trained"] >= 3, outcomes


def test_random_set_values_through_the_cli_write_nothing(tiny_zoo, tmp_path):
    rng = np.random.default_rng(7)
    for i in range(6):
        runs = tmp_path / f"runs{i}"
        sets = [x for k in rng.choice(PPO_KEYS, size=2, replace=False)
                for x in ("--set", f"{k}={rng.choice(['.nan', '-1', '1e30', 'x', '[0]', '1e9'])}")]
        proc = run_cli("transfer", "--instances", str(tiny_zoo["cartpole"]), "--target", "5", "--method", "mlp",
                       "--timesteps", "64", "--runs", str(runs), *sets)
        assert proc.returncode == 2, (sets, proc.stderr)
        assert proc.stderr.startswith("error: ") and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
        assert not runs.exists()


def _mutate(rng: np.random.Generator, node, depth: int = 0):
    """One random edit somewhere in a JSON tree: a value replaced, a key dropped or added."""
    values = [True, None, "1.0", -1, 0, 1e308, -1e308, float("nan"), float("inf"), [], {}, "x", 2**70, 0.5, -0.5]
    if isinstance(node, dict) and node:
        key = rng.choice(sorted(node))
        r = rng.random()
        if r < 0.15:
            del node[key]
        elif r < 0.25:
            node["extra_" + key] = 1
        elif isinstance(node[key], (dict, list)) and node[key] and r < 0.7:
            _mutate(rng, node[key], depth + 1)
        else:
            node[key] = copy.deepcopy(values[rng.integers(len(values))])
    elif isinstance(node, list) and node:
        i = int(rng.integers(len(node)))
        if isinstance(node[i], (dict, list)) and node[i] and rng.random() < 0.7:
            _mutate(rng, node[i], depth + 1)
        else:
            node[i] = copy.deepcopy(values[rng.integers(len(values))])


def test_random_instance_files_are_refused_or_build_envs_that_step(tmp_path):
    rng = np.random.default_rng(3)
    base = json.loads(write(sample("cartpole", 3, 0), tmp_path / "base.json").read_text())
    accepted = 0
    for i in range(150):
        data = copy.deepcopy(base)
        for _ in range(int(rng.integers(1, 3))):
            _mutate(rng, data)
        path = tmp_path / f"f{i}.json"
        path.write_text(json.dumps(data))
        try:
            inst_set = read(path)
        except UserError as e:
            assert "\n" not in str(e)
            continue
        accepted += 1
        family = get_family(inst_set.family)
        for inst in inst_set.instances:
            env = family.make(inst.params, inst.physics)
            env.reset(seed=0)
            for _ in range(5):
                env.step(env.action_space.sample())
            env.close()
    assert accepted > 3


def test_random_zoo_headers_are_refused_or_load_a_source_that_acts(tiny_zoo, tmp_path):
    src = tiny_zoo["zoo"] / "cartpole-i0-s1.safetensors"
    with safe_open(str(src), framework="np") as f:
        header = json.loads(f.metadata()[META_KEY])
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    rng = np.random.default_rng(11)
    loaded = 0
    for i in range(150):
        meta = copy.deepcopy(header)
        _mutate(rng, meta)
        rehash = rng.random() < 0.7  # an attacker who recomputes the hash must still meet the validator
        if rehash:
            meta["content_hash"] = content_hash(tensors, meta)
        path = tmp_path / f"{meta.get('id') if isinstance(meta.get('id'), str) else 'x'}.safetensors"
        try:
            save_file(tensors, str(path), metadata={META_KEY: json.dumps(meta)})
        except (ValueError, TypeError):  # e.g. the id names an impossible file
            continue
        try:
            entry = load_source(path)
        except UserError as e:
            assert "\n" not in str(e)
            continue
        loaded += 1
        assert rehash or meta == header
        a = SourceBank([entry.actor])(np.zeros((3, entry.actor.obs_dim)))
        assert a.shape == (3, 1, entry.actor.action_dim) and np.all(np.isfinite(a))
        assert entry.meta.final_return is None or math.isfinite(entry.meta.final_return)
        path.unlink()
    assert loaded > 3
