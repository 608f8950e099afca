"""SourceActions: the VecEnv wrapper that adds all K sources' actions A_t to every observation."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from multipolar_cli.zoo.sources import SourceBank


class SourceActions(VecEnvWrapper):
    """Adds A_t to each observation: {"obs": s_t, "sources": A_t (K, D)}.

    Sits directly on the raw envs, so the sources see raw observations (each then applies its own
    normalisation); a VecNormalize above it normalises only the "obs" key for the target. The
    source actions are computed once per env step and travel with the observation into the
    rollout / replay buffer, so PPO epochs and SAC updates never evaluate a source again.
    """

    def __init__(self, venv: VecEnv, bank: SourceBank):
        super().__init__(venv, observation_space=self.spaces(venv.observation_space, venv.action_space, bank))
        self.bank = bank

    @staticmethod
    def spaces(obs_space: spaces.Space, act: spaces.Space, bank: SourceBank) -> spaces.Dict:
        """The augmented observation space {"obs": s_t, "sources": A_t} for this env and bank."""
        if not isinstance(obs_space, spaces.Box) or obs_space.shape != (bank.obs_dim,):
            raise ValueError(f"sources take {bank.obs_dim} observations, the env gives {obs_space}")
        if bank.discrete:
            low, high = 0.0, 1.0
        else:
            low = np.broadcast_to(act.low.astype(np.float32), (bank.n_sources, bank.action_dim))
            high = np.broadcast_to(act.high.astype(np.float32), (bank.n_sources, bank.action_dim))
        sources_space = spaces.Box(low, high, (bank.n_sources, bank.action_dim), np.float32)
        return spaces.Dict({"obs": obs_space, "sources": sources_space})

    def reset(self):
        obs = self.venv.reset()
        return {"obs": obs, "sources": self.bank(obs)}

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        done_idx = [i for i in np.flatnonzero(dones) if "terminal_observation" in infos[i]] if dones.any() else ()
        if not done_idx:
            return {"obs": obs, "sources": self.bank(obs)}, rewards, dones, infos
        # SAC's replay and PPO's bootstrap need A at the true last states too: one forward for all rows
        last = np.stack([infos[i]["terminal_observation"] for i in done_idx])
        a = self.bank(np.concatenate([obs, last]))
        n = len(obs)
        for j, i in enumerate(done_idx):
            infos[i]["terminal_observation"] = {"obs": last[j], "sources": a[n + j]}
        return {"obs": obs, "sources": a[:n]}, rewards, dones, infos
