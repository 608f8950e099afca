"""The open zoo end to end: one --sources list holding a zoo entry, a Hub entry, an SB3 model (a local
zip and an RL Zoo-style Hub repo) and an installed Python controller, trained to a report, then
evaluated again offline from the pinned Hub commits."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from stable_baselines3 import PPO

from tests.hub_server import HubServer
from tests.test_refs import env_with, plugin_path  # noqa: F401 (the installed example plugin)


def cli(env: dict, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "multipolar_cli", *args], env=env, capture_output=True, text=True,
                          timeout=900)


@pytest.fixture
def hub(tmp_path):
    with HubServer(tmp_path / "hub-server") as server:
        yield server


def test_one_sources_list_of_every_kind_trains_to_a_report(tiny_zoo, tmp_path, hub, plugin_path):  # noqa: F811
    env = {**os.environ, **env_with(plugin_path), "COLUMNS": "200", "HF_ENDPOINT": hub.url,
           "HF_HOME": str(tmp_path / "hf-home"), "HF_TOKEN": hub.token, "PYTHONWARNINGS": "ignore"}
    env.pop("HF_HUB_OFFLINE", None)
    zoo = str(tiny_zoo["zoo"])
    # a zoo entry on the Hub
    pushed = cli(env, "zoo", "push", "cartpole-i1-s1", "--repo", "test-org/cartpole-sources", "--zoo", zoo)
    assert pushed.returncode == 0, pushed.stderr
    # an SB3 model, as a local zip and as an RL Zoo repo on the Hub (model zip only, stock CartPole)
    model = PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(128)
    model.save(tmp_path / "ppo-CartPole-v1")
    hub.store.create("sb3/ppo-CartPole-v1", private=False)
    hub.add_file("sb3/ppo-CartPole-v1", "ppo-CartPole-v1.zip", (tmp_path / "ppo-CartPole-v1.zip").read_bytes())
    runs = tmp_path / "runs"
    sources = ",".join(["cartpole-i0-s1", "hf:test-org/cartpole-sources/cartpole-i1-s1",
                        f"sb3:{tmp_path / 'ppo-CartPole-v1.zip'}", "hf:sb3/ppo-CartPole-v1", "plugin:cartpole-pd"])
    proc = cli(env, "transfer", "--instances", str(tiny_zoo["cartpole"]), "--target", "5", "--sources", sources,
               "--method", "multipolar,rpl", "--timesteps", "256", "--set", "n_envs=2", "--set", "n_steps=64",
               "--set", "batch_size=64", "--zoo", zoo, "--runs", str(runs))
    # the same SB3 model twice, under one id: both references named
    assert proc.returncode == 2 and "two sources are named sb3-ppo-cartpole-v1 (sb3:" in proc.stderr, proc.stderr
    assert "hf:sb3/ppo-CartPole-v1): each source needs its own name" in proc.stderr
    sources = sources.replace(f"sb3:{tmp_path / 'ppo-CartPole-v1.zip'},", "")
    proc = cli(env, "transfer", "--instances", str(tiny_zoo["cartpole"]), "--target", "5", "--sources", sources,
               "--method", "multipolar", "--timesteps", "256", "--set", "n_envs=2", "--set", "n_steps=64",
               "--set", "batch_size=64", "--zoo", zoo, "--runs", str(runs))
    assert proc.returncode == 0, proc.stderr
    run = next(runs.glob("cartpole-multipolar-k4-i5-*"))
    records = json.loads((run / "config.json").read_text())["sources"]
    assert [r["kind"] for r in records] == ["zoo", "hf", "hf", "py"]
    commit = hub.head("test-org/cartpole-sources")
    assert records[1]["pinned"] == f"hf:test-org/cartpole-sources/cartpole-i1-s1@{commit}"
    assert records[2]["id"] == "sb3-ppo-cartpole-v1" and records[2]["provenance"]["repo"] == "sb3/ppo-CartPole-v1"
    report = cli(env, "report", str(runs), "--format", "json", "--resamples", "100")
    assert report.returncode == 0, report.stderr
    assert json.loads(report.stdout)[0]["K"] == 4
    # later, with no Hub reachable: the run rebuilds its sources from the cache at the pinned commits
    hub.stop()
    offline = cli({**env, "HF_HUB_OFFLINE": "1"}, "evaluate", str(run), "--episodes", "1", "--trust-code")
    assert offline.returncode == 0, offline.stderr
