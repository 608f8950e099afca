"""Stage 1 of the pipeline, the environments: families (a parameter table + the function that
applies it), their instances, and the registry that finds them.

Every family, built-in or not, is registered the same way: a `module:NAME` reference to an
`EnvFamily`, given by

- an entry point in the group `multipolar.envs` (name = the family's name), which an installed
  package declares in its pyproject.toml; this package registers its own six families so;
- or the environment variable MULTIPOLAR_ENV_PLUGINS=`pkg.mod:NAME[,pkg.mod:NAME...]`, for a module
  that is importable but not installed as a package.

A family module is imported only when its family is asked for, so reading a CartPole zoo never
imports PyBullet. A plugin that fails to import, is not a valid EnvFamily, or takes a name that is
already registered is refused with one line naming it, when its family is used (and as a warning
in `multipolar envs`); the other families keep working. A built-in name always means the built-in
family, so zoos and run folders made with it mean the same thing on every machine.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass

from multipolar_cli.envs.base import DEFAULT_PHYSICS, EnvFamily, Param, Physics, validate_family, with_defaults
from multipolar_cli.errors import UserError

GROUP = "multipolar.envs"
PLUGINS_VAR = "MULTIPOLAR_ENV_PLUGINS"
OWN_DISTRIBUTION = "multipolar"

# The built-in families as pyproject.toml registers them in GROUP. The registry reads them from this
# package's installed entry points; this table stands in where those are absent (a checkout run
# with PYTHONPATH, not pip-installed). tests/test_plugins.py keeps the two equal.
BUILTIN = {
    "cartpole": "multipolar_cli.envs.cartpole:FAMILY",
    "acrobot": "multipolar_cli.envs.acrobot:FAMILY",
    "lunarlander": "multipolar_cli.envs.lunarlander:FAMILY",
    "hopper": "multipolar_cli.envs.bullet:HOPPER",
    "ant": "multipolar_cli.envs.bullet:ANT",
    "pendulum-swingup": "multipolar_cli.envs.bullet:PENDULUM_SWINGUP",
}

_REF = re.compile(r"[A-Za-z_][\w.]*:[A-Za-z_][\w.]*")


def load_ref(ref: str) -> object:
    """`package.module:NAME` (or `module:obj.attr`) -> the object."""
    import importlib

    if not _REF.fullmatch(ref):
        raise ValueError(f"{ref!r} is not a module:NAME reference")
    module, _, attrs = ref.partition(":")
    obj: object = importlib.import_module(module)
    for attr in attrs.split("."):
        obj = getattr(obj, attr)
    return obj


@dataclass(frozen=True)
class Registration:
    """One family's registration: its reference and who made it (for messages)."""

    ref: str  # module:NAME
    origin: str  # "built-in", "<distribution> <version>" for an entry point, or PLUGINS_VAR
    name: str | None = None  # None for a PLUGINS_VAR reference until its object is imported

    @property
    def builtin(self) -> bool:
        return self.origin == "built-in"

    def label(self) -> str:
        if self.builtin:
            return f"env family {self.name!r} (built-in, {self.ref})"
        named = f" {self.name!r}" if self.name else ""
        return f"env plugin{named} ({self.ref}, from {self.origin})"


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0]}" if text else type(e).__name__


def discover() -> list[Registration]:
    """Every registration: the built-ins, then other packages' entry points (by name), then PLUGINS_VAR's."""
    from importlib.metadata import entry_points

    own: list[Registration] = []
    others: list[Registration] = []
    for ep in entry_points(group=GROUP):
        dist = ep.dist
        if dist is not None and re.sub(r"[-_.]+", "-", dist.name).lower() == OWN_DISTRIBUTION:
            own.append(Registration(ep.value, "built-in", ep.name))
        else:
            where = f"{dist.name} {dist.version}" if dist is not None else "an entry point"
            others.append(Registration(ep.value, where, ep.name))
    # in the table's order (the paper's), not the metadata's (installers may write entry points sorted)
    order = {name: i for i, name in enumerate(BUILTIN)}
    builtin = sorted(own, key=lambda r: (order.get(r.name, len(order)), r.name)) or [
        Registration(ref, "built-in", name) for name, ref in BUILTIN.items()]
    from_env = [Registration(ref.strip(), PLUGINS_VAR) for ref in os.environ.get(PLUGINS_VAR, "").split(",")
                if ref.strip()]
    return builtin + sorted(others, key=lambda r: (r.name, r.origin)) + from_env


class Registry(Mapping[str, EnvFamily]):
    """name -> EnvFamily, each imported and validated on first use.

    Registrations are read once, on first use. PLUGINS_VAR references have no name until imported:
    they are imported when a name that is not a built-in one is asked for, or when all are listed.
    """

    def __init__(self, registrations: Callable[[], Sequence[Registration]] | Sequence[Registration] = discover):
        self._source = registrations
        self._regs: dict[str, Registration] | None = None
        self._pending: list[Registration] = []  # PLUGINS_VAR references not imported yet
        self._loaded: dict[str, EnvFamily] = {}
        self._broken: dict[str, str] = {}  # name -> why it cannot be used (a clash, an import error, ...)
        self._warnings: list[str] = []  # registrations ignored: nothing can ask for them by name
        self._unnamed: list[str] = []  # PLUGINS_VAR references that failed before their name was known

    # ------------------------------------------------------------------------------------------
    # registration

    def _index(self) -> dict[str, Registration]:
        if self._regs is None:
            self._regs = {}
            regs = self._source() if callable(self._source) else self._source
            for reg in regs:
                if reg.name is None:
                    self._pending.append(reg)
                else:
                    self._register(reg)
        return self._regs

    def _register(self, reg: Registration, family: EnvFamily | None = None) -> None:
        assert self._regs is not None and reg.name is not None
        taken = self._regs.get(reg.name)
        if taken is not None and taken.ref == reg.ref:  # the same object, e.g. installed and in PLUGINS_VAR
            return
        if taken is not None and taken.builtin:
            self._warnings.append(f"{reg.label()}: ignored, {reg.name!r} is a built-in family's name")
        elif taken is not None:
            self._broken[reg.name] = (f"env family name {reg.name!r} is registered twice, by {taken.label()} "
                                      f"and {reg.label()}: remove one")
            self._loaded.pop(reg.name, None)
        else:
            self._regs[reg.name] = reg
            if family is not None:
                self._loaded[reg.name] = family

    def _resolve_pending(self) -> None:
        """Import the PLUGINS_VAR references, to learn their families' names."""
        self._index()
        while self._pending:
            reg = self._pending.pop(0)
            try:
                family = validate_family(load_ref(reg.ref))
            except Exception as e:  # noqa: BLE001 - any failure of someone else's module is one line
                what = "is not a valid env family" if isinstance(e, ValueError) else "cannot be imported"
                self._unnamed.append(f"{reg.label()} {what}: {e if isinstance(e, ValueError) else _first_line(e)}")
                continue
            self._register(Registration(reg.ref, reg.origin, family.name), family)

    def _load(self, reg: Registration) -> EnvFamily:
        try:
            obj = load_ref(reg.ref)
        except Exception as e:  # noqa: BLE001
            raise UserError(f"{reg.label()} cannot be imported: {_first_line(e)}") from None
        try:
            return validate_family(obj, reg.name)
        except ValueError as e:
            raise UserError(f"{reg.label()} is not a valid env family: {e}") from None

    # ------------------------------------------------------------------------------------------
    # lookup

    def __getitem__(self, name: str) -> EnvFamily:
        regs = self._index()
        if name not in self._loaded and name not in self._broken:
            reg = regs.get(name)
            if reg is None or not reg.builtin:  # a plugin's name: another plugin may claim it too
                self._resolve_pending()
                reg = regs.get(name)
            if reg is None:
                raise KeyError(name)
            if name not in self._loaded and name not in self._broken:
                try:
                    self._loaded[name] = self._load(reg)
                except UserError as e:
                    self._broken[name] = str(e)
        if name in self._broken:
            raise UserError(self._broken[name])
        return self._loaded[name]

    def __contains__(self, name: object) -> bool:  # a built-in name is answered without importing a plugin
        regs = self._index()
        if name not in regs or not regs[name].builtin:
            self._resolve_pending()
        return name in regs

    def __iter__(self) -> Iterator[str]:
        self._resolve_pending()
        return iter(list(self._index()))

    def __len__(self) -> int:
        self._resolve_pending()
        return len(self._index())

    def registration(self, name: str) -> Registration:
        if name not in self:
            raise KeyError(name)
        return self._index()[name]

    def describe(self, name: str) -> str:
        """Who registered `name`, for messages: 'env plugin 'x' (pkg.mod:FAMILY, from pkg 1.0)'."""
        reg = self._index().get(name)
        return reg.label() if reg is not None else f"env family {name!r}"

    def problems(self) -> list[str]:
        """One line per registration that cannot be used (importing every family to find out)."""
        for name in self:
            try:
                self[name]
            except UserError:
                pass
        return [*self._unnamed, *self._warnings, *dict.fromkeys(self._broken.values())]

    def unnamed_problems(self) -> list[str]:
        """The PLUGINS_VAR references that failed to import or validate (so their names are unknown)."""
        self._resolve_pending()
        return list(self._unnamed)

    def usable(self) -> list[EnvFamily]:
        """Every family that loads, in registration order (built-ins first)."""
        out = []
        for name in self:
            try:
                out.append(self[name])
            except UserError:
                pass
        return out


FAMILIES = Registry()


def get_family(name: str) -> EnvFamily:
    try:
        return FAMILIES[name]
    except KeyError:
        # a PLUGINS_VAR plugin that failed to import may be the one meant: say so on the same line
        raise UserError(f"unknown env {name!r} (known: {', '.join(FAMILIES)})"
                        + "".join(f"; {w}" for w in FAMILIES.unnamed_problems())) from None


__all__ = ["DEFAULT_PHYSICS", "FAMILIES", "GROUP", "PLUGINS_VAR", "EnvFamily", "Param", "Physics", "Registry",
           "get_family", "validate_family", "with_defaults"]
