"""MultipolarPolicy inside SB3's PPO: discrete logits and Gaussian means follow Eq. 2-3."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from multipolar_cli.training.policies import MultipolarPolicy
from multipolar_cli.zoo.sources import SourceActions, SourceBank
from tests.test_sources_zoo import random_actor


def cartpole_env(bank, n_envs=2, normalize=False):
    venv = SourceActions(make_vec_env("CartPole-v1", n_envs=n_envs, seed=0, vec_env_cls=DummyVecEnv), bank)
    return VecNormalize(venv, norm_obs_keys=["obs"]) if normalize else venv


def pendulum_env(bank, n_envs=2):
    return SourceActions(make_vec_env("Pendulum-v1", n_envs=n_envs, seed=0, vec_env_cls=DummyVecEnv), bank)


def obs_tensor(model, obs):
    return model.policy.obs_to_tensor(obs)[0]


@pytest.mark.parametrize("method", ["multipolar", "multipolar-fixed-agg", "multipolar-no-aux-state"])
def test_discrete_policy_logits_are_eq3(rng, method):
    bank = SourceBank([random_actor(rng) for _ in range(3)])
    env = cartpole_env(bank, normalize=True)
    model = PPO(MultipolarPolicy, env, n_steps=16, batch_size=32, n_epochs=2, seed=0,
                policy_kwargs=dict(net_arch=[32, 32], method=method))
    model.learn(64)
    head = model.policy.action_net
    obs = env.reset()
    with th.no_grad():
        t = obs_tensor(model, obs)
        dist = model.policy.get_distribution(t)
        a = t["sources"]
        if method == "multipolar-no-aux-state":
            aux = head.aux_bias.expand(a.shape[0], -1)
        else:
            aux = head.aux(model.policy.mlp_extractor.policy_net(t["obs"])[0])
        logits = (head.theta_agg * a).mean(1) + aux
    np.testing.assert_allclose(dist.distribution.probs.numpy(), th.softmax(logits, -1).numpy(), atol=1e-6)
    # the sources saw raw observations: A_t equals the bank on the unnormalised obs
    np.testing.assert_array_equal(obs["sources"], bank(env.get_original_obs()["obs"]))
    if method == "multipolar-fixed-agg":
        assert th.equal(head.theta_agg, th.ones(3, 2))
    else:
        assert not th.equal(head.theta_agg, th.ones(3, 2))  # learned


def test_untrained_target_follows_the_mean_of_its_sources(rng):
    bank = SourceBank([random_actor(rng) for _ in range(4)])
    env = cartpole_env(bank, n_envs=64)
    model = PPO(MultipolarPolicy, env, seed=0, policy_kwargs=dict(net_arch=[64, 64]))
    obs = env.reset()
    with th.no_grad():
        dist = model.policy.get_distribution(obs_tensor(model, obs))
    expected = th.softmax(th.tensor(obs["sources"].mean(1)), -1).numpy()
    # F_aux starts at ~0 (gain 0.01): probabilities within ~1 % of softmax(mean of one-hot source actions)
    np.testing.assert_allclose(dist.distribution.probs.numpy(), expected, atol=0.02)


def test_continuous_ppo_mean_is_eq3_and_log_std_state_independent(rng):
    actors = [random_actor(rng, obs_dim=3, d=1, output="clip") for _ in range(2)]
    for a in actors:  # Pendulum's torque bounds
        a.action_low, a.action_high = np.full(1, -2, np.float32), np.full(1, 2, np.float32)
    bank = SourceBank(actors)
    env = pendulum_env(bank)
    model = PPO(MultipolarPolicy, env, n_steps=32, batch_size=64, n_epochs=2, seed=0,
                policy_kwargs=dict(net_arch=[16, 16]))
    model.learn(128)
    obs = env.reset()
    assert np.all(np.abs(obs["sources"]) <= 2.0)  # clipped to the action bounds before aggregation
    with th.no_grad():
        t = obs_tensor(model, obs)
        dist = model.policy.get_distribution(t)
        head = model.policy.action_net
        mean = (head.theta_agg * t["sources"]).mean(1) + head.aux(model.policy.mlp_extractor.policy_net(t["obs"])[0])
    np.testing.assert_allclose(dist.distribution.mean.numpy(), mean.numpy(), atol=1e-6)
    std = dist.distribution.stddev.numpy()
    assert np.allclose(std, std[0])  # one log-std vector for all states
    assert model.policy.log_std.shape == (1,)


def test_policy_rejects_plain_observations():
    with pytest.raises(ValueError, match="SourceActions"):
        PPO(MultipolarPolicy, "CartPole-v1")


def test_critic_does_not_see_source_actions(rng):
    bank = SourceBank([random_actor(rng) for _ in range(2)])
    env = cartpole_env(bank)
    model = PPO(MultipolarPolicy, env, seed=0, policy_kwargs=dict(net_arch=[8]))
    obs = env.reset()
    t = obs_tensor(model, obs)
    flipped = {"obs": t["obs"], "sources": th.tensor([[1.0, 0.0], [1.0, 0.0]]).expand_as(t["sources"])}
    with th.no_grad():
        assert th.equal(model.policy.predict_values(t), model.policy.predict_values(flipped))
        assert not th.equal(model.policy.get_distribution(t).distribution.logits,
                            model.policy.get_distribution(flipped).distribution.logits)


def small_transfer(rng, family_name, overrides, k=2):
    """(cfg, train): a 128-step MULTIPOLAR run over k random sources; train() -> (model, weights),
    the same seed each call, built by `build_model` as `jobs` looks it up at that moment."""
    from multipolar_cli.envs import get_family
    from multipolar_cli.training import jobs as training
    from multipolar_cli.training.config import resolve

    family = get_family(family_name)
    cfg = resolve(family, overrides, 128)
    params = {p.name: (p.low + p.high) / 2 for p in family.params}
    output = "argmax" if family_name == "cartpole" else "clip"
    bank = SourceBank([random_actor(rng, obs_dim=family.make(params).observation_space.shape[0], d=2, output=output)
                       for _ in range(k)])

    def train():
        model = training.build_model(cfg, training.make_venv(family, params, cfg, seed=0, bank=bank), 0, "multipolar")
        model.learn(128)
        return model, th.cat([p.detach().flatten() for p in model.policy.parameters()])

    return cfg, train


@pytest.mark.parametrize("family_name,overrides", [
    ("cartpole", {"n_envs": 2, "n_steps": 32, "batch_size": 32}),  # PPO
    ("cartpole", {"n_envs": 2, "n_steps": 32, "batch_size": 32, "k": 16}),  # PPO, A_t in (D, K) memory
    ("lunarlander", {"learning_starts": 32, "batch_size": 32}),  # SAC
    ("lunarlander", {"learning_starts": 32, "batch_size": 32, "normalize_obs": True}),  # SAC under VecNormalize
])
def test_foreach_adam_trains_bitwise_like_sb3_default(rng, monkeypatch, family_name, overrides):
    # our optimizer setting is a speed-up only: same seed, same weights as with SB3's default Adam
    from multipolar_cli.training import jobs as training

    overrides = dict(overrides)
    cfg, train = small_transfer(rng, family_name, overrides, overrides.pop("k", 2))

    def trained() -> tuple[th.Tensor, list]:
        model, weights = train()
        optimizers = [model.policy.optimizer] if cfg.algorithm == "ppo" else [model.actor.optimizer,
                                                                             model.critic.optimizer]
        return weights, optimizers

    ours, opts = trained()
    assert all(o.param_groups[0]["foreach"] for o in opts)
    sb3_default = {"ppo": {"eps": 1e-5}, "sac": {}}[cfg.algorithm]
    monkeypatch.setattr(training, "optimizer_kwargs", lambda algorithm: dict(sb3_default))
    reference, ref_opts = trained()
    assert not any(o.param_groups[0]["foreach"] for o in ref_opts)
    assert [o.param_groups[0]["eps"] for o in opts] == [o.param_groups[0]["eps"] for o in ref_opts]
    assert th.equal(ours, reference)


@pytest.mark.parametrize("family_name,overrides", [
    ("cartpole", {"n_envs": 2, "n_steps": 32, "batch_size": 16}),  # PPO
    ("lunarlander", {"learning_starts": 32, "batch_size": 32}),  # SAC
    ("lunarlander", {"learning_starts": 32, "batch_size": 32, "normalize_obs": True}),  # SAC under VecNormalize
    ("lunarlander", {"learning_starts": 32, "batch_size": 32, "n_envs": 2, "buffer_size": 64}),  # wrapping around
    ("cartpole", {"n_envs": 2, "n_steps": 32, "batch_size": 16, "k": 16}),  # A_t in (D, K) memory
    ("lunarlander", {"learning_starts": 32, "batch_size": 32, "n_envs": 2, "buffer_size": 64, "k": 16}),
])
def test_sources_buffers_train_bitwise_like_sb3s(rng, monkeypatch, family_name, overrides):
    # the buffers that skip a copy per minibatch (and keep A_t in (D, K) memory from K = 16 on) are a
    # speed-up only: same seed, same weights
    from stable_baselines3.common.buffers import DictReplayBuffer, DictRolloutBuffer

    from multipolar_cli.training import jobs as training

    overrides = dict(overrides)
    cfg, train = small_transfer(rng, family_name, overrides, overrides.pop("k", 2))

    def trained():
        model, weights = train()
        # (under VecNormalize the buffer normalises the sampled "obs" itself)
        assert (model.get_vec_normalize_env() is not None) == overrides.get("normalize_obs", False)
        return weights, type(model.rollout_buffer if cfg.algorithm == "ppo" else model.replay_buffer)

    from multipolar_cli.training.buffers import SourcesReplayBuffer, SourcesRolloutBuffer

    ours, ours_cls = trained()
    assert ours_cls in (SourcesRolloutBuffer, SourcesReplayBuffer)
    monkeypatch.setattr(training, "SourcesRolloutBuffer", DictRolloutBuffer)
    monkeypatch.setattr(training, "replay_buffer_class", lambda space: DictReplayBuffer)
    reference, ref_cls = trained()
    assert ref_cls in (DictRolloutBuffer, DictReplayBuffer)
    assert th.equal(ours, reference)


def test_ppo_budgets_round_up_to_whole_rollouts_and_the_progress_says_so():
    from multipolar_cli.training.jobs import steps_trained

    assert steps_trained({"algorithm": "ppo", "timesteps": 1000, "n_steps": 256, "n_envs": 16}) == 4096
    assert steps_trained({"algorithm": "ppo", "timesteps": 8192, "n_steps": 256, "n_envs": 16}) == 8192
    assert steps_trained({"algorithm": "sac", "timesteps": 1000, "n_envs": 1}) == 1000


def test_an_interrupted_run_leaves_nothing_behind(tmp_path):
    from multipolar_cli.training import jobs as training
    from multipolar_cli.training.config import resolve
    from multipolar_cli.envs import get_family
    from multipolar_cli.envs.instances import read
    from multipolar_cli.zoo.store import Zoo, shipped_zoo

    family = get_family("cartpole")
    target = read(shipped_zoo() / "instances" / "cartpole.json").get(8)
    cfg = resolve(family, {"n_envs": 2, "batch_size": 64}, 2048)
    job = training.make_transfer_job(family, target, "mlp", 1, cfg, [], Zoo(), tmp_path)

    def interrupt(steps, mean_return):
        if steps > 0:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        training.run_transfer(job, interrupt)
    assert list(tmp_path.iterdir()) == []


def test_the_joint_replay_buffer_shows_each_key_as_sb3s_does():
    from gymnasium import spaces

    from multipolar_cli.training.buffers import SourcesReplayBuffer

    space = spaces.Dict({"obs": spaces.Box(-np.inf, np.inf, (3,), np.float32),
                         "sources": spaces.Box(-1, 1, (2, 2), np.float32)})
    buf = SourcesReplayBuffer(4, space, spaces.Box(-1, 1, (2,), np.float32), device="cpu", n_envs=2)
    obs = {"obs": np.arange(6, dtype=np.float32).reshape(2, 3), "sources": np.full((2, 2, 2), 0.5, np.float32)}
    nxt = {"obs": np.full((2, 3), np.nan, np.float32), "sources": -obs["sources"]}
    buf.add(obs, nxt, np.zeros((2, 2), np.float32), np.zeros(2), np.zeros(2), [{}, {}])
    assert buf.observations["obs"].shape == (2, 2, 3) and buf.observations["sources"].shape == (2, 2, 2, 2)
    assert np.array_equal(buf.observations["obs"][0], obs["obs"]) and np.all(buf.next_observations["sources"][0] == -0.5)
    assert np.isnan(buf.next_observations["obs"][0]).all()  # what the NaN diagnosis reads (jobs._finite_observations)


@pytest.mark.parametrize("k,d", [(5, 2), (16, 2), (16, 1), (20, 3)])
def test_the_joint_replay_buffer_gives_sb3s_samples_a_t_in_d_k_memory_from_k_16(k, d):
    from gymnasium import spaces
    from stable_baselines3.common.buffers import DictReplayBuffer

    from multipolar_cli.training.buffers import SourcesReplayBuffer
    from multipolar_cli.training.heads import SUM_K_INNERMOST

    space = spaces.Dict({"obs": spaces.Box(-np.inf, np.inf, (3,), np.float32),
                         "sources": spaces.Box(-1, 1, (k, d), np.float32)})
    act = spaces.Box(-1, 1, (2,), np.float32)
    rng = np.random.default_rng(0)
    ours, theirs = (cls(5, space, act, device="cpu", n_envs=2) for cls in (SourcesReplayBuffer, DictReplayBuffer))
    for _ in range(7):  # past the buffer's end: it wraps
        obs, nxt = ({"obs": rng.normal(size=(2, 3)).astype(np.float32),
                     "sources": rng.uniform(-1, 1, (2, k, d)).astype(np.float32)} for _ in range(2))
        step = (rng.normal(size=(2, 2)).astype(np.float32), rng.normal(size=2), np.zeros(2), [{}, {}])
        for buf in (ours, theirs):
            buf.add(obs, nxt, *step)
    for key in ("obs", "sources"):
        assert np.array_equal(ours.observations[key], theirs.observations[key])
        assert np.array_equal(ours.next_observations[key], theirs.next_observations[key])
    for seed in range(3):
        np.random.seed(seed)
        mine = ours.sample(4)
        np.random.seed(seed)
        ref = theirs.sample(4)
        for a, b in ((mine.observations, ref.observations), (mine.next_observations, ref.next_observations)):
            assert th.equal(a["obs"], b["obs"]) and th.equal(a["sources"], b["sources"])
            dk = k >= SUM_K_INNERMOST
            assert a["sources"].shape == (4, k, d) and (a["sources"].transpose(1, 2) if dk else a["sources"]).is_contiguous()
        assert th.equal(mine.actions, ref.actions) and th.equal(mine.rewards, ref.rewards)


@pytest.mark.parametrize("k,d,n_envs,batch", [(5, 2, 3, 4), (16, 2, 3, 4), (16, 1, 1, 3), (20, 3, 2, 5)])
def test_the_rollout_buffer_gives_a_t_in_d_k_memory_with_sb3s_values(k, d, n_envs, batch):
    """From K = 16 on, Eq. 2's training form sums over K innermost: PPO's minibatches bring A_t so, at
    no copy. With a short last minibatch, one env, D = 1, and the epochs' second pass over the buffer."""
    from multipolar_cli.training.heads import SUM_K_INNERMOST

    from gymnasium import spaces
    from stable_baselines3.common.buffers import DictRolloutBuffer

    from multipolar_cli.training.buffers import SourcesRolloutBuffer

    space = spaces.Dict({"obs": spaces.Box(-np.inf, np.inf, (3,), np.float32),
                         "sources": spaces.Box(-1, 1, (k, d), np.float32)})
    act = spaces.Box(-1, 1, (2,), np.float32)
    rng = np.random.default_rng(0)
    ours, theirs = (cls(4, space, act, device="cpu", n_envs=n_envs) for cls in (SourcesRolloutBuffer, DictRolloutBuffer))
    for _ in range(4):
        obs = {"obs": rng.normal(size=(n_envs, 3)).astype(np.float32),
               "sources": rng.uniform(-1, 1, (n_envs, k, d)).astype(np.float32)}
        step = (rng.normal(size=(n_envs, 2)).astype(np.float32), rng.normal(size=n_envs), np.zeros(n_envs),
                th.as_tensor(rng.normal(size=(n_envs, 1))), th.as_tensor(rng.normal(size=n_envs)))
        for buf in (ours, theirs):
            buf.add(obs, *step)
    for buf in (ours, theirs):
        buf.compute_returns_and_advantage(th.zeros(n_envs, 1), np.zeros(n_envs))
    for epoch in range(2):
        np.random.seed(epoch)
        mine = list(ours.get(batch))
        np.random.seed(epoch)
        sizes = []
        for a, b in zip(mine, theirs.get(batch), strict=True):
            a_t = a.observations["sources"]
            sizes.append(len(a_t))
            assert a_t.shape[1:] == (k, d) and (a_t.transpose(1, 2) if k >= SUM_K_INNERMOST else a_t).is_contiguous()
            for key in ("obs", "sources"):
                assert th.equal(a.observations[key], b.observations[key])
            assert th.equal(a.advantages, b.advantages) and th.equal(a.actions, b.actions)
        assert sum(sizes) == 4 * n_envs


def test_the_joint_replay_buffer_only_where_one_dtype_holds_every_key_exactly():
    from gymnasium import spaces
    from stable_baselines3.common.buffers import DictReplayBuffer

    from multipolar_cli.training.buffers import SourcesReplayBuffer, replay_buffer_class

    sources = spaces.Box(-1, 1, (2, 2), np.float32)
    for dtype, expected in ((np.float32, SourcesReplayBuffer), (np.float64, DictReplayBuffer),
                            (np.int64, DictReplayBuffer)):  # int64 in float64 rounds past 2**53
        space = spaces.Dict({"obs": spaces.Box(-10, 10, (3,), dtype), "sources": sources})
        assert replay_buffer_class(space) is expected


def test_a_failed_attempt_is_kept_until_a_later_one_fails_or_finishes(tmp_path):
    import dataclasses

    from multipolar_cli.training import jobs as training
    from multipolar_cli.training.config import resolve
    from multipolar_cli.envs import get_family
    from multipolar_cli.envs.instances import read
    from multipolar_cli.errors import UserError
    from multipolar_cli.zoo.store import Zoo, shipped_zoo

    family = get_family("cartpole")
    target = read(shipped_zoo() / "instances" / "cartpole.json").get(8)
    cfg = resolve(family, {"n_envs": 2, "n_steps": 32, "batch_size": 64}, 64)
    job = training.make_transfer_job(family, target, "mlp", 1, cfg, [], Zoo(), tmp_path)
    failing = dataclasses.replace(job, config={**job.config, "gamma": 1.5})  # refused when the run starts
    other = dataclasses.replace(failing, name=job.name + "-other")

    def attempts(name):
        return sorted(p.name for p in tmp_path.glob(f"{name}.partial-*"))

    seen = []
    for j in (failing, other, failing):
        with pytest.raises(UserError):
            training.run_transfer(j, lambda steps, mean_return: None)
        seen.append(attempts(j.name))
    assert len(seen[0]) == len(seen[2]) == 1 and seen[0] != seen[2]  # the newest failure, not every one
    assert len(attempts(other.name)) == 1  # another run's failure stays
    training.run_transfer(job, lambda steps, mean_return: None)
    assert (tmp_path / job.name / "status.json").is_file() and attempts(job.name) == []
    assert len(attempts(other.name)) == 1


def test_a_run_whose_failure_cannot_be_written_leaves_no_folder(tmp_path, monkeypatch):
    """The disk fills while a run trains: its status cannot say "failed" either, and a folder whose
    status says "running" with its process gone would wait for `clean`. It is removed at once."""
    import errno

    from multipolar_cli.training import jobs as training
    from multipolar_cli.training.config import resolve
    from multipolar_cli.envs import get_family
    from multipolar_cli.envs.instances import read
    from multipolar_cli.zoo.store import Zoo, shipped_zoo

    family = get_family("cartpole")
    target = read(shipped_zoo() / "instances" / "cartpole.json").get(8)
    cfg = resolve(family, {"n_envs": 2, "n_steps": 32, "batch_size": 64}, 64)
    job = training.make_transfer_job(family, target, "mlp", 1, cfg, [], Zoo(), tmp_path)
    real = training.atomic_write_json

    def full_after_start(path, data):  # the OS's answer on a full disk, to every write after "running"
        if Path(path).name == "config.json" or data.get("status") == "running":
            return real(path, data)
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    earlier = tmp_path / f"{job.name}.partial-0000abcd"  # an earlier attempt's recorded failure stays
    earlier.mkdir()
    real(earlier / "status.json", {"status": "failed", "error": "an earlier reason"})
    monkeypatch.setattr(training, "atomic_write_json", full_after_start)
    monkeypatch.setattr(training, "write_episodes", lambda work, *a: full_after_start(work / "episodes.csv", {}))
    with pytest.raises(OSError, match="No space left"):
        training.run_transfer(job, lambda steps, mean_return: None)
    assert list(tmp_path.iterdir()) == [earlier]


def test_the_numerics_generation_is_what_a_run_computes():
    from multipolar_cli.training.heads import SUM_K_INNERMOST
    from multipolar_cli.training.jobs import NUMERICS, numerics

    assert numerics("mlp", 0) == numerics("mlp", 0, "sac") == 1
    assert numerics("multipolar", SUM_K_INNERMOST) == numerics("multipolar-fixed-agg", 64) == 3
    # generation 3 changed MULTIPOLAR's heads from K = 16 on only: the others compute generation 2's numbers
    assert {numerics("multipolar", SUM_K_INNERMOST - 1), numerics("rpl", 1), numerics("a2t", 64)} == {2}
    # generation 4 changed MULTIPOLAR's SAC heads from K = 2 on; at K = 1 (rpl) the numbers are the same,
    # and A2T's SAC head is as it was
    assert {numerics(m, k, "sac") for m in ("multipolar", "multipolar-no-aux-state", "multipolar-fixed-agg")
            for k in (2, 4, 64)} == {NUMERICS} == {4}
    assert numerics("rpl", 1, "sac") == numerics("multipolar", 1, "sac") == numerics("a2t", 4, "sac") == 2


def test_a_damaged_finished_run_is_trained_again_not_kept(tmp_path):
    from multipolar_cli.training import jobs as training
    from multipolar_cli.training.config import resolve
    from multipolar_cli.envs import get_family
    from multipolar_cli.envs.instances import read
    from multipolar_cli.report.runs import load_runs
    from multipolar_cli.zoo.store import Zoo, shipped_zoo

    family = get_family("cartpole")
    target = read(shipped_zoo() / "instances" / "cartpole.json").get(8)
    cfg = resolve(family, {"n_envs": 2, "n_steps": 32, "batch_size": 64}, 64)
    job = training.make_transfer_job(family, target, "mlp", 1, cfg, [], Zoo(), tmp_path)
    run = Path(training.run_transfer(job, lambda steps, mean_return: None)["path"])
    whole = {f: (run / f).read_bytes() for f in ("episodes.csv", "policy.safetensors")}
    assert training.run_transfer(job, lambda steps, mean_return: None)["skipped"]  # whole: kept
    for damage in (lambda: (run / "episodes.csv").write_bytes(whole["episodes.csv"][:-5]),  # cut short
                   lambda: (run / "episodes.safetensors").write_bytes(b"\0" * 64)):
        damage()
        assert training.completed_run(run) is None
        assert not training.run_transfer(job, lambda steps, mean_return: None)["skipped"]
        assert {f: (run / f).read_bytes() for f in whole} == whole  # the same seed: the same run again
    (run / "policy.safetensors").unlink()  # as results/table7 keeps its runs: what report counts is kept
    assert training.run_transfer(job, lambda steps, mean_return: None)["skipped"]
    assert [r.name for r in load_runs(tmp_path)] == [job.name] and not list(tmp_path.glob("*.partial-*"))


def _sac_pendulum(bank):
    from stable_baselines3 import SAC

    from multipolar_cli.training.policies import MultipolarSACPolicy

    return SAC(MultipolarSACPolicy, pendulum_env(bank), learning_starts=20, batch_size=16, seed=0,
               policy_kwargs=dict(net_arch=[16, 16]))


def test_distributions_skip_torchs_checks_and_give_the_same_values(rng):
    from stable_baselines3.common.distributions import make_proba_distribution
    from torch.distributions import Distribution

    for model in (PPO(MultipolarPolicy, cartpole_env(SourceBank([random_actor(rng) for _ in range(3)])), n_steps=16,
                      seed=0),
                  PPO(MultipolarPolicy, pendulum_env(SourceBank([random_actor(rng, 3, 1, output="clip")])),
                      n_steps=16, seed=0)):
        model.learn(32)
        p = model.policy
        t = obs_tensor(model, model.env.reset())
        with th.no_grad():
            dist = p.get_distribution(t).distribution
            assert dist._validate_args is False
            f = p.action_net(p.mlp_extractor.forward_actor(p.extract_features(t)))  # F(s_t), Eq. 3
            checked = make_proba_distribution(model.action_space)  # SB3's own, with torch's checks
            checked = (checked.proba_distribution(f) if p.action_dist.__class__.__name__.startswith("Categorical")
                       else checked.proba_distribution(f, p.log_std)).distribution
            assert checked._validate_args is not False
            a = dist.sample()
            assert th.equal(dist.log_prob(a), checked.log_prob(a)) and th.equal(dist.entropy(), checked.entropy())
    sac = _sac_pendulum(SourceBank([random_actor(rng, 3, 1, output="tanh")]))
    sac.learn(40)
    sac.actor.action_log_prob(obs_tensor(sac, sac.env.reset()))
    assert sac.actor.action_dist.distribution._validate_args is False
    assert Distribution._validate_args is True  # torch's default for everyone else is untouched


class PoisonAt(BaseCallback):
    """Turns θ_agg into NaN in the middle of a rollout, as a diverging update would."""

    def __init__(self, step: int):
        super().__init__()
        self.step = step

    def _on_step(self) -> bool:
        if self.num_timesteps == self.step:
            from multipolar_cli.training.jobs import transfer_head

            with th.no_grad():
                transfer_head(self.model).theta_agg.fill_(float("nan"))
        return True


@pytest.mark.parametrize("case", ["ppo-discrete", "ppo-continuous", "sac"])
def test_nan_weights_mid_rollout_stop_the_run_as_diverged(rng, case):
    from multipolar_cli.errors import UserError
    from multipolar_cli.training.jobs import _learn

    if case == "ppo-discrete":
        model = PPO(MultipolarPolicy, cartpole_env(SourceBank([random_actor(rng) for _ in range(2)])), n_steps=16,
                    seed=0)
    elif case == "ppo-continuous":
        model = PPO(MultipolarPolicy, pendulum_env(SourceBank([random_actor(rng, 3, 1, output="clip")])),
                    n_steps=16, seed=0)
    else:
        model = _sac_pendulum(SourceBank([random_actor(rng, 3, 1, output="tanh")]))
    with pytest.raises(UserError, match="^diverged after [0-9,]+ steps: NaN or infinite weights in "):
        _learn(model, 3000, lambda steps, ret: None, extra=[PoisonAt(24)])
    assert model.num_timesteps < 2100  # stopped at the next check, not at the end of the budget


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_obs_to_tensor_gives_sb3s_tensors_and_checks(rng, algo):
    """Our lean obs_to_tensor for {"obs", "sources"}: SB3's generic one's tensors, copies, vectorised
    flag and shape errors."""
    from stable_baselines3.common.policies import BasePolicy

    if algo == "ppo":
        bank = SourceBank([random_actor(rng, norm=False) for _ in range(3)])
        policy = PPO(MultipolarPolicy, cartpole_env(bank), n_steps=8, batch_size=8, seed=0).policy
    else:
        bank = SourceBank([random_actor(rng, obs_dim=3, d=1, output="tanh", norm=False) for _ in range(3)])
        policy = _sac_pendulum(bank).policy
    n_obs = policy.observation_space["obs"].shape[0]
    for batch in ((5,), ()):
        obs = rng.normal(size=(*batch, n_obs)).astype(np.float32)
        o = {"obs": obs, "sources": bank(obs.reshape(-1, n_obs)).reshape(*batch, 3, -1)}
        ours, ours_vec = policy.obs_to_tensor(o)
        theirs, their_vec = BasePolicy.obs_to_tensor(policy, o)
        assert ours_vec == their_vec == bool(batch)
        for key in o:
            assert th.equal(ours[key], theirs[key]) and ours[key].dtype == theirs[key].dtype
            assert not np.shares_memory(ours[key].numpy(), o[key])  # a copy, as SB3's
    with pytest.raises(ValueError, match="Unexpected observation shape"):
        policy.obs_to_tensor({"obs": np.zeros((2, n_obs + 1), np.float32), "sources": o["sources"]})


def test_sacs_one_pass_mode_switch_sets_the_flags_sb3s_does(rng):
    """`MultipolarSACPolicy.set_training_mode` sets every module's flag as SACPolicy's recursive one
    does (the target critics stay in eval mode), and a module whose class overrides `train` still
    gets its own call."""
    from stable_baselines3.sac.policies import SACPolicy
    from torch import nn

    from multipolar_cli.training.policies import set_mode

    cfg, train = small_transfer(rng, "lunarlander", {"learning_starts": 32, "batch_size": 32})
    ours, _ = train()
    ref, _ = train()

    calls = []

    class Recording(nn.Linear):
        def train(self, mode=True):
            calls.append(mode)
            return super().train(mode)

    ours.policy.actor.mu.extra = Recording(2, 2)
    ref.policy.actor.mu.extra = Recording(2, 2)
    for mode in (False, True, False):
        ours.policy.set_training_mode(mode)
        SACPolicy.set_training_mode(ref.policy, mode)
        flags = {name: m.training for name, m in ours.policy.named_modules()}
        assert flags == {name: m.training for name, m in ref.policy.named_modules()}
        assert flags["actor.latent_pi"] is mode and flags["critic.qf0.0"] is mode and not flags["critic_target"]
    assert calls == [False, False, True, True, False, False]  # ours and SB3's, each switch
    seq = nn.Sequential(nn.Linear(2, 2), nn.Sequential(nn.Tanh()))
    set_mode(seq, False)
    assert not any(m.training for m in seq.modules())
