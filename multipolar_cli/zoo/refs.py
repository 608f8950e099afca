"""Source references: where a source comes from, as one string the CLI takes in `--sources`.

    cartpole-i0-s1                 an entry of the zoo (`--zoo`, default the shipped one)
    path/to/entry.safetensors      a zoo file anywhere (fully checked, as `zoo import` does)
    hf:ORG/REPO[/ID][@REV]         zoo entries on the Hugging Face Hub (all of the repo, or one), or an
                                   SB3 / RL Zoo model repo (e.g. hf:sb3/ppo-CartPole-v1)
    sb3:path/to/model.zip          a Stable-Baselines3 model (`vecnormalize.pkl` / `vec_normalize.pkl`
                                   beside it is read as its observation statistics)
    py:package.module:NAME         a Python controller (`zoo.controllers.Controller`)
    plugin:NAME                    a controller registered under the entry-point group `multipolar.sources`

Every reference resolves to `Source`s: the policy (MLP data or a controller), metadata enough to
check it against a target, and `pinned`, a reference that resolves to exactly the same source again
(a Hub revision becomes its commit sha). A run records, per source, the reference as given, the pinned
one, the content hash and where it came from (`record`), so it can be rebuilt and checked later.
Loading data never runs code from it; only `py:` and `plugin:` import code, because the user asks.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.metadata as md
import inspect
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from multipolar_cli.envs.base import DEFAULT_PHYSICS
from multipolar_cli.errors import UserError, not_a_file
from multipolar_cli.zoo.controllers import ENTRY_POINTS, Controller
from multipolar_cli.zoo.store import (ID_PATTERN, V1_FIELDS, SourceMeta, SpaceSpec, Zoo, ZooEntry, actor_tensors,
                                      complete_meta, content_hash, load_source)

# the entry's id (a zoo id, or an SB3 zip's stem, which may have capitals) and the revision are optional
HF_REF = re.compile(r"hf:(?P<repo>[A-Za-z0-9][\w.-]*/[\w.-]+)(?:/(?P<id>[A-Za-z0-9][\w.-]*))?(?:@(?P<rev>[\w./-]+))?")
PY_REF = re.compile(r"py:(?P<module>[A-Za-z_][\w.]*):(?P<name>[A-Za-z_]\w*)")
VECNORMALIZE_NAMES = ("vecnormalize.pkl", "vec_normalize.pkl")  # RL Zoo's and huggingface_sb3's names


@dataclass(frozen=True)
class ControllerMeta:
    """The fields of `SourceMeta` that checks read, for a controller (which has no zoo file)."""

    id: str
    family: str
    observation_space: SpaceSpec
    action_space: SpaceSpec
    content_hash: str
    instance: None = None  # not tied to an instance: the own-instance and physics checks do not apply
    algorithm: str = "controller"
    final_return: float | None = None


@dataclass(frozen=True)
class Source:
    ref: str  # as given
    pinned: str  # resolves to exactly this source again
    kind: str  # zoo | file | hf | sb3 | py
    meta: SourceMeta | ControllerMeta
    actor: Any  # SourceActor (MLP data) or Controller (code)
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def id(self) -> str:
        return self.meta.id

    def record(self) -> dict[str, Any]:
        """What a run keeps about this source (JSON)."""
        return {"id": self.meta.id, "content_hash": self.meta.content_hash, "ref": self.ref, "pinned": self.pinned,
                "kind": self.kind, "provenance": self.provenance}


def _entry(ref: str, pinned: str, kind: str, e: ZooEntry, **provenance: Any) -> Source:
    return Source(ref=ref, pinned=pinned, kind=kind, meta=e.meta, actor=e.actor, provenance=provenance)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def resolve(ref: str, zoo: Zoo | None = None, family: Any = None) -> list[Source]:
    """The source(s) a reference names. `family` (the target's EnvFamily) is needed for SB3 models,
    which do not say which env they act in: they are taken as trained on its stock instance."""
    ref = ref.strip()
    zoo = zoo or Zoo()
    if ref.startswith("hf:"):
        return _resolve_hf(ref, zoo, family)
    if ref.startswith("sb3:"):
        return [_resolve_sb3(ref, Path(ref[4:]).expanduser(), family)]
    if ref.startswith("py:") or ref.startswith("plugin:"):
        return [_resolve_controller(ref)]
    if ref.endswith(".zip"):
        return [_resolve_sb3(ref, Path(ref).expanduser(), family)]
    if "/" in ref or ref.endswith(".safetensors"):
        path = Path(ref).expanduser().absolute()
        e = load_source(path, expected_id=None)
        return [_entry(ref, str(path), "file", e, path=str(path))]
    if ":" in ref:
        raise UserError(f"source reference {ref!r}: unknown kind {ref.split(':', 1)[0]!r} "
                        f"(zoo id, file path, hf:, sb3:, py:, plugin:)")
    return [_entry(ref, ref, "zoo", zoo.load(ref), zoo=str(zoo.root))]


def zoo_sources(zoo: Zoo, entries: list[ZooEntry]) -> list[Source]:
    """Entries already loaded from `zoo`, as sources referenced by their ids."""
    return [_entry(e.meta.id, e.meta.id, "zoo", e, zoo=str(zoo.root)) for e in entries]


def resolve_all(refs: list[str], zoo: Zoo | None = None, family: Any = None) -> list[Source]:
    out = [s for r in refs for s in resolve(r, zoo, family)]
    ids = [s.id for s in out]
    dup = next((i for i in ids if ids.count(i) > 1), None)
    if dup is not None:
        refs_of = [s.ref for s in out if s.id == dup]
        raise UserError(f"two sources are named {dup} ({', '.join(dict.fromkeys(refs_of))}): each source needs "
                        f"its own name" if len(set(refs_of)) > 1 else f"the sources name {dup} more than once")
    return out


CODE_REFS = ("py:", "plugin:")  # references that import code


class CodeSourceRefused(UserError):
    """A recorded source is code, and the caller did not say it trusts the record."""

    def __init__(self, source_id: str, ref: str):
        self.source_id, self.ref = source_id, ref if len(ref) <= 200 else ref[:200] + "..."
        super().__init__(f"source {source_id} of this run is Python code ({self.ref}): loading it imports that module, "
                         f"which runs its code; pass --trust-code (trust_code=True in Python) if you made this run "
                         f"or trust who did")


def _recorded_ref(r: dict[str, Any]) -> str:
    return r["id"] if r.get("kind", "zoo") == "zoo" else r["pinned"]  # runs of multipolar 0.1: zoo ids only


def rebuild(records: list[dict[str, Any]], zoo: Zoo, family: Any, trust_code: bool = False) -> list[Source]:
    """The sources a run recorded (`Source.record()`), resolved again from their pinned references;
    each must still have the content hash the run was trained with. Zoo ids resolve in `zoo` (the
    run's own zoo, or the one a user points at).

    A record is data, and its hash has no key: anyone can write one that names any importable module.
    So code sources (py:, plugin:) are imported only with `trust_code`, checked for all records before
    any is resolved."""
    if not trust_code:
        for r in records:
            ref = _recorded_ref(r)
            if ref.strip().startswith(CODE_REFS):
                given = r.get("ref", ref)
                raise CodeSourceRefused(r["id"], ref if given == ref else f"{given}, imported as {ref}")
    out = []
    for r in records:
        ref = _recorded_ref(r)
        try:
            found = resolve(ref, zoo, family)
        except UserError as e:
            given = r.get("ref", ref)  # e.g. plugin:NAME, which the user knows, not its pinned py: path
            raise UserError(f"source {r['id']} ({given}) of this run cannot be loaded again: {e}") from None
        if len(found) != 1 or found[0].meta.content_hash != r["content_hash"]:
            # a controller's hash covers its module's source file, package version and declared spaces
            why = "its module's source file, package version or declared spaces changed" \
                if len(found) == 1 and found[0].kind == "py" else "its content hash changed"
            raise UserError(f"source {r['id']} ({ref}) is not the one this run was trained with ({why})")
        out.append(found[0])
    return out


# ----------------------------------------------------------------------------------------------
# the Hugging Face Hub


def _resolve_hf(ref: str, zoo: Zoo, family: Any) -> list[Source]:
    m = HF_REF.fullmatch(ref)
    if m is None:
        raise UserError(f"source reference {ref!r}: expected hf:ORG/REPO[/ID][@REVISION]")
    from multipolar_cli.zoo import hub

    repo, entry_id, rev = m.group("repo"), m.group("id"), m.group("rev")
    files, commit = hub.list_files(repo, rev)
    zoo_files = sorted(f for f in files if f.endswith(".safetensors") and "/" not in f)
    if zoo_files:  # a multipolar zoo repo: only its .safetensors files are fetched
        wanted = [f"{entry_id}.safetensors"] if entry_id else zoo_files
        if entry_id and wanted[0] not in zoo_files:
            raise UserError(f"{ref}: no entry {entry_id} in {repo} (it holds {', '.join(f[:-12] for f in zoo_files)})")
        folder, commit = hub.fetch(repo, commit, wanted)
        out = []
        for f in wanted:
            e = load_source(folder / f)
            out.append(_entry(ref, f"hf:{repo}/{e.meta.id}@{commit}", "hf", e, repo=repo, commit=commit, file=f))
        return out
    zips = sorted(f for f in files if f.endswith(".zip") and "/" not in f)
    if not zips:
        raise UserError(f"{ref}: {repo} holds neither multipolar zoo entries (.safetensors) nor an SB3 model (.zip)")
    if entry_id is not None:
        zips = [z for z in zips if Path(z).stem == entry_id]
        if not zips:
            raise UserError(f"{ref}: no SB3 model {entry_id}.zip in {repo}")
    if len(zips) > 1:
        raise UserError(f"{ref}: {repo} holds several SB3 models ({', '.join(zips)}): name one, hf:{repo}/NAME")
    # an SB3 repo: the model zip (read without unpickling) and, if present, its VecNormalize
    # statistics (read by an allow-list unpickler); nothing else
    norm = [n for n in VECNORMALIZE_NAMES if n in files][:1]
    folder, commit = hub.fetch(repo, commit, [zips[0], *norm])
    src = _resolve_sb3(ref, folder / zips[0], family, vecnormalize=folder / norm[0] if norm else None)
    return [Source(ref=ref, pinned=f"hf:{repo}/{Path(zips[0]).stem}@{commit}", kind="hf", meta=src.meta,
                   actor=src.actor, provenance={**src.provenance, "repo": repo, "commit": commit})]


# ----------------------------------------------------------------------------------------------
# Stable-Baselines3 models


def _resolve_sb3(ref: str, path: Path, family: Any, vecnormalize: Path | None = None) -> Source:
    from multipolar_cli.zoo.sb3 import default_entry_id, find_vecnormalize, load_sb3

    if family is None:
        raise UserError(f"source reference {ref!r}: an SB3 model needs the target's env to be known")
    path = path.absolute()
    if not path.is_file():
        raise UserError(f"source reference {ref!r}: {path} {not_a_file(path)}")
    if vecnormalize is None:  # where RL Zoo and huggingface_sb3 put it, as `zoo import-sb3` looks
        vecnormalize, _ = find_vecnormalize(path)
    params = family.default_params()
    if params is None:
        raise UserError(f"source reference {ref!r}: {family.name} has no stock instance to take an SB3 model from; "
                        f"import it with `multipolar zoo import-sb3 --instance FILE --id N`")
    actor, meta = load_sb3(path, family, params, DEFAULT_PHYSICS, vecnormalize)
    validated = _validated(actor, {**meta, "id": meta.get("id") or default_entry_id(path)})
    # read on the fly, it is identified by what it computes (weights, normalisation, spaces), not by
    # the metadata this version derives around it (creation time, tool version): a run trained with it
    # still rebuilds it after an upgrade
    validated = validated.model_copy(update={"content_hash": content_hash(actor_tensors(actor), validated, V1_FIELDS)})
    return Source(ref=ref, pinned=f"sb3:{path}", kind="sb3", meta=validated, actor=actor,
                  provenance=dict(validated.provenance))


def _validated(actor: Any, meta: dict[str, Any]) -> SourceMeta:
    try:
        return complete_meta(actor, meta)
    except ValueError as e:
        raise UserError(f"SB3 model {meta.get('id')}: {e}") from None


# ----------------------------------------------------------------------------------------------
# Python controllers


def _resolve_controller(ref: str) -> Source:
    if ref.startswith("plugin:"):
        name = ref[7:]
        eps = [ep for ep in md.entry_points(group=ENTRY_POINTS) if ep.name == name]
        if not eps:
            known = sorted(ep.name for ep in md.entry_points(group=ENTRY_POINTS))
            raise UserError(f"source reference {ref!r}: no controller {name!r} is installed under the entry points "
                            f"{ENTRY_POINTS!r} (installed: {', '.join(known) or 'none'})")
        module, _, attr = eps[0].value.partition(":")
    else:
        m = PY_REF.fullmatch(ref)
        if m is None:
            raise UserError(f"source reference {ref!r}: expected py:package.module:NAME")
        module, attr = m.group("module"), m.group("name")
    try:
        mod = importlib.import_module(module)
        obj = getattr(mod, attr)
    except Exception as e:  # noqa: BLE001 - the user's code: any failure is one line naming it
        raise UserError(f"source reference {ref!r}: cannot import {module}:{attr} "
                        f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    if not isinstance(obj, Controller):
        raise UserError(f"source reference {ref!r}: {module}:{attr} is a {type(obj).__name__}, "
                        f"not a multipolar_cli.zoo.controllers.Controller")
    if not re.match(ID_PATTERN, obj.name):
        raise UserError(f"source reference {ref!r}: controller name {obj.name!r} is not a valid id "
                        f"(lower-case letters, digits, '.', '_', '-')")
    provenance = {"import": f"{module}:{attr}", **_code_identity(mod)}
    obs = SpaceSpec(kind="box", shape=list(obj.observation_shape))
    act = SpaceSpec.of(obj.action_space, bounds=True)
    digest = hashlib.sha256(json.dumps({**provenance, "name": obj.name, "observation_space": obs.model_dump(),
                                        "action_space": act.model_dump()}, sort_keys=True).encode()).hexdigest()
    meta = ControllerMeta(id=obj.name, family=obj.family, observation_space=obs, action_space=act,
                          content_hash=f"sha256:{digest}")
    return Source(ref=ref, pinned=f"py:{module}:{attr}", kind="py", meta=meta, actor=obj, provenance=provenance)


def _code_identity(mod: Any) -> dict[str, Any]:
    """The distribution and version that provide a module, and a hash of its source file."""
    out: dict[str, Any] = {}
    top = mod.__name__.split(".")[0]
    dists = md.packages_distributions().get(top, [])
    if dists:
        out["package"] = dists[0]
        try:
            out["version"] = md.version(dists[0])
        except md.PackageNotFoundError:
            pass
    try:
        out["module_sha256"] = _sha256(Path(inspect.getfile(mod)))
    except (TypeError, OSError):
        pass
    return out
