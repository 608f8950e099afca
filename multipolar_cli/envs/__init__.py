"""Stage 1 of the pipeline, the environments: families (a parameter table + the function that
applies it), their instances, and the registry that finds them.

A family module is imported only when its family is asked for, so reading a CartPole zoo never
imports PyBullet.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator, Mapping

from multipolar_cli.envs.base import DEFAULT_PHYSICS, EnvFamily, Param, Physics
from multipolar_cli.errors import UserError

BUILTIN = {
    "cartpole": "multipolar_cli.envs.cartpole:FAMILY",
    "acrobot": "multipolar_cli.envs.acrobot:FAMILY",
    "lunarlander": "multipolar_cli.envs.lunarlander:FAMILY",
    "hopper": "multipolar_cli.envs.bullet:HOPPER",
    "ant": "multipolar_cli.envs.bullet:ANT",
    "pendulum-swingup": "multipolar_cli.envs.bullet:PENDULUM_SWINGUP",
}


def load_ref(ref: str) -> object:
    """`package.module:NAME` -> the object."""
    module, _, name = ref.partition(":")
    return getattr(importlib.import_module(module), name)


class Registry(Mapping[str, EnvFamily]):
    """name -> EnvFamily, each loaded on first use."""

    def __init__(self, refs: Mapping[str, str]):
        self._refs = dict(refs)
        self._loaded: dict[str, EnvFamily] = {}

    def __getitem__(self, name: str) -> EnvFamily:
        if name not in self._loaded:
            self._loaded[name] = load_ref(self._refs[name])  # KeyError for unknown names, as a dict
        return self._loaded[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._refs)

    def __len__(self) -> int:
        return len(self._refs)


FAMILIES = Registry(BUILTIN)


def get_family(name: str) -> EnvFamily:
    try:
        return FAMILIES[name]
    except KeyError:
        raise UserError(f"unknown env {name!r} (known: {', '.join(FAMILIES)})") from None


__all__ = ["DEFAULT_PHYSICS", "FAMILIES", "EnvFamily", "Param", "Physics", "get_family"]
