"""Registry of environment families (one module each: parameter table + apply function)."""

from __future__ import annotations

from multipolar_cli.envs import acrobot, bullet, cartpole, lunarlander
from multipolar_cli.envs.base import EnvFamily, Param
from multipolar_cli.errors import UserError

FAMILIES: dict[str, EnvFamily] = {f.name: f for f in (cartpole.FAMILY, acrobot.FAMILY, lunarlander.FAMILY,
                                                    bullet.HOPPER, bullet.ANT, bullet.PENDULUM_SWINGUP)}


def get_family(name: str) -> EnvFamily:
    try:
        return FAMILIES[name]
    except KeyError:
        raise UserError(f"unknown env {name!r} (known: {', '.join(FAMILIES)})") from None


__all__ = ["FAMILIES", "EnvFamily", "Param", "get_family"]
