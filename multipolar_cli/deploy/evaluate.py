"""Deterministic evaluation of a source in an instance, beside a uniformly random policy."""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np

from multipolar_cli.envs import DEFAULT_PHYSICS, EnvFamily
from multipolar_cli.zoo.controllers import Controller
from multipolar_cli.zoo.sources import SourceActor, SourceBank


def episode_returns(family: EnvFamily, params: Mapping[str, float], act: Callable[[np.ndarray], np.ndarray],
                    episodes: int, seed: int, physics: str = DEFAULT_PHYSICS) -> list[float]:
    env = family.make(params, physics)
    returns = []
    try:
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed + ep)
            total, done = 0.0, False
            while not done:
                obs, reward, terminated, truncated, _ = env.step(act(obs))
                total += float(reward)
                done = terminated or truncated
            returns.append(total)
    finally:
        env.close()
    return returns


def source_policy(actor: SourceActor | Controller) -> Callable[[np.ndarray], np.ndarray]:
    bank = SourceBank([actor])
    if bank.discrete:
        return lambda obs: int(bank(obs[None])[0, 0].argmax())
    return lambda obs: bank(obs[None])[0, 0]


def random_policy(family: EnvFamily, params: Mapping[str, float], seed: int) -> Callable[[np.ndarray], np.ndarray]:
    env = family.make(params)
    space = env.action_space
    env.close()
    space.seed(seed)
    return lambda obs: space.sample()


def compare(family: EnvFamily, params: Mapping[str, float], actor: SourceActor | Controller, episodes: int = 10,
            seed: int = 0, physics: str = DEFAULT_PHYSICS) -> dict[str, dict[str, float]]:
    """Mean and std of the source's deterministic returns and of a random policy's, same episode seeds."""
    out = {}
    for name, policy in (("source", source_policy(actor)), ("random", random_policy(family, params, seed))):
        r = episode_returns(family, params, policy, episodes, seed, physics)
        out[name] = {"mean": float(np.mean(r)), "std": float(np.std(r)), "episodes": len(r)}
    return out
