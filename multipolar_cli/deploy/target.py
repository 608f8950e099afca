"""A trained target, loaded from its run folder and ready to act on raw observations.

    from multipolar_cli.deploy.target import load_target
    target = load_target("runs/cartpole-multipolar-k4-i8-s1-1234abcd")
    action = target.act(obs)              # deterministic; obs as the env returns it

The policy's weights come from `policy.safetensors` (no pickle); its sources are found again from the
references the run recorded (zoo ids in the run's zoo or `zoo`, files, pinned Hub commits, controllers)
and must match the content hashes recorded at training time. Controllers are code: a run folder that
names one loads only with `load_target(..., trust_code=True)` (`multipolar evaluate --trust-code`).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from safetensors import safe_open
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.sac.policies import Actor, SACPolicy

from multipolar_cli.training.config import ACTIVATIONS, resolve
from multipolar_cli.envs import DEFAULT_PHYSICS, EnvFamily, get_family
from multipolar_cli.envs.check import check_instance
from multipolar_cli.errors import UserError, described
from multipolar_cli.training.heads import ALL_METHODS, PRE_TANH_LIMIT, MultipolarHead
from multipolar_cli.training.policies import MultipolarPolicy, MultipolarSACPolicy
from multipolar_cli.zoo.sources import SourceActions, SourceBank, normalize_obs
from multipolar_cli.zoo.refs import rebuild
from multipolar_cli.zoo.controllers import PREFLIGHT_ROWS, Controller, same_actions
from multipolar_cli.zoo.store import ID_PATTERN, Zoo, tensors_hash


@dataclass
class Target:
    family: EnvFamily
    config: dict[str, Any]
    policy: BasePolicy
    bank: SourceBank | None
    obs_mean: np.ndarray | None
    obs_var: np.ndarray | None
    obs_clip: float = 10.0
    obs_epsilon: float = 1e-8

    @property
    def params(self) -> dict[str, float]:
        return self.config["target"]["params"]

    @property
    def physics(self) -> str:
        return self.config["target"].get("physics", DEFAULT_PHYSICS)

    def __post_init__(self) -> None:
        self._head = multipolar_head(self.policy) if self.bank is not None else None
        if self._head is not None:
            self._sac = isinstance(self.policy, SACPolicy)
            branches = self.policy.actor.latent_pi if self._sac else self.policy.mlp_extractor.policy_net
            self._aux_net = branches.nets[0] if self._head.state_aux else None
            if self._sac:  # the env's action bounds, to rescale A_t into SAC's [-1, 1] as MultipolarActor does
                self._scale = self.policy.actor.source_scale.numpy()
                self._offset = self.policy.actor.source_offset.numpy()

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic action(s) for raw observation(s) of shape (obs_dim,) or (N, obs_dim)."""
        raw = np.asarray(obs, dtype=np.float32)
        single = raw.ndim == 1
        raw = raw.reshape(1, -1) if single else raw
        x = raw
        if self.obs_mean is not None:  # the target's own statistics
            x = normalize_obs(raw, self.obs_mean, np.sqrt(self.obs_var + self.obs_epsilon), self.obs_clip)
        if self._head is not None:
            action = self._act_multipolar(x, self.bank(raw))
        else:
            policy_obs = x if self.bank is None else {"obs": x, "sources": self.bank(raw)}
            action = deterministic_action(self.policy, policy_obs)
        return action[0] if single else action

    def _act_multipolar(self, x: np.ndarray, a: np.ndarray) -> np.ndarray:
        """MULTIPOLAR's deterministic action with Eq. 2 in NumPy: torch runs only F_aux (one MLP and its
        last layer, the ops of a plain MLP's actor), because at batch 1 each torch op costs more than
        all of Eq. 2. Equal to `deterministic_action` up to float32 rounding (the order of the sum)."""
        if self._sac:
            a = a * self._scale + self._offset
        f_agg = a.reshape(len(a), -1) @ self._head.agg_matrix().numpy()  # Eq. 2
        if self._sac:  # pre-squash space, as heads.to_pre_tanh_
            f_agg = np.arctanh(np.clip(f_agg, -PRE_TANH_LIMIT, PRE_TANH_LIMIT))
        with th.no_grad():
            f_aux = self._head.aux(self._aux_net(th.from_numpy(x))) if self._aux_net is not None \
                else self._head.aux_bias
            f = f_agg + f_aux.numpy()  # Eq. 3
        if self._sac:
            return self.policy.unscale_action(np.tanh(f))
        space = self.policy.action_space
        return f.argmax(axis=1) if isinstance(space, spaces.Discrete) else np.clip(f, space.low, space.high)


def deterministic_action(policy: BasePolicy, obs: np.ndarray | dict[str, np.ndarray]) -> np.ndarray:
    """What `policy.predict(obs, deterministic=True)` returns, minus its per-call checks and the
    distribution object it builds: the argmax of the logits, the clipped Gaussian mean, or SAC's
    squashed mean. At batch 1 that bookkeeping is most of an action's cost (benchmarks/throughput.py)."""
    with th.no_grad():
        t = {k: th.from_numpy(v) for k, v in obs.items()} if isinstance(obs, dict) else th.from_numpy(obs)
        f = policy_forward(policy, t).numpy()
    if isinstance(policy, SACPolicy):
        return policy.unscale_action(f)
    space = policy.action_space
    if isinstance(space, spaces.Discrete):
        return f.argmax(axis=1)
    return np.clip(f, space.low, space.high)


def multipolar_head(policy: BasePolicy) -> MultipolarHead | None:
    """The MULTIPOLAR head (Eqs. 2-3) of a PPO or SAC target policy, or None (A2T, plain MLP)."""
    if isinstance(policy, MultipolarPolicy) and type(policy.action_net) is MultipolarHead:
        return policy.action_net
    if isinstance(policy, MultipolarSACPolicy) and type(policy.actor.mu) is MultipolarHead:
        return policy.actor.mu
    return None


def policy_forward(policy: BasePolicy, obs: th.Tensor | dict[str, th.Tensor]) -> th.Tensor:
    """The torch part of `deterministic_action` (also what the ONNX export traces): the logits, the
    Gaussian mean, or SAC's squashed mean in [-1, 1], before the output rule."""
    if isinstance(policy, SACPolicy):
        actor = policy.actor
        if type(actor) is Actor and not actor.use_sde:  # tanh(mean): no log-std layer, no distribution
            return th.tanh(actor.mu(actor.latent_pi(actor.extract_features(obs, actor.features_extractor))))
        return actor(obs, deterministic=True)
    return policy.action_net(policy.mlp_extractor.forward_actor(policy.extract_features(obs)))


def upgrade_policy_v1(run_dir: str | Path) -> Path:
    """Re-hash a run's format-1 policy.safetensors (multipolar 0.1, not hashed) as format 2, in place and
    atomically, after checking its numbers are finite; on the user's word."""
    import numpy as np
    from safetensors.numpy import save_file

    from multipolar_cli.fileio import atomic_write

    path = Path(run_dir) / "policy.safetensors"
    try:
        with safe_open(str(path), framework="np") as f:
            meta = json.loads((f.metadata() or {})["multipolar"])
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:  # noqa: BLE001
        raise UserError(f"{path} is not a readable target policy ({type(e).__name__})") from None
    if not isinstance(meta, dict) or meta.get("format") != "multipolar.target" or meta.get("format_version") != 1:
        raise UserError(f"{path} is not a format-1 target policy")
    if not all(np.all(np.isfinite(t)) for t in tensors.values()):
        raise UserError(f"{path} holds NaN or infinite values")
    body = {**meta, "format_version": 2}
    body.pop("content_hash", None)
    header = {"multipolar": json.dumps({**body, "content_hash": tensors_hash(tensors, body)})}
    atomic_write(path, lambda p: save_file(tensors, str(p), metadata=header))
    return path


def load_target(run_dir: str | Path, zoo: str | Path | None = None, trust_code: bool = False) -> Target:
    """The trained target in `run_dir`, its sources rebuilt and checked against their recorded hashes.
    Sources that are Python code (py:, plugin:) are imported only with `trust_code` (see `rebuild`)."""
    run_dir = Path(run_dir)
    path = run_dir / "policy.safetensors"
    if not run_dir.is_dir():
        raise UserError(f"run folder {run_dir} does not exist")
    if not path.is_file():
        raise UserError(f"{run_dir} holds no policy.safetensors (not a finished run folder)")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = json.loads((f.metadata() or {})["multipolar"])
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same user-facing problem
        raise UserError(f"{path} is not a readable target policy ({str(e).splitlines()[0] if str(e) else e})") from None
    if not isinstance(meta, dict) or meta.get("format") != "multipolar.target":
        raise UserError(f"{path} is not a multipolar target policy")
    if meta.get("format_version") != 2:
        raise UserError(f"{path} is a target policy of format {meta.get('format_version')!r:.40} (multipolar 0.1), "
                        f"whose content is not hashed: `multipolar upgrade` re-hashes runs you trust")
    _check_meta(meta, path, zoo)  # before hashing: json.dumps recurses on nesting too
    # what save_target_policy writes (weights float32, statistics float64); bfloat16 or float8 has no NumPy form
    odd = next((k for k, t in tensors.items() if t.dtype not in (th.float32, th.float64)), None)
    if odd is not None:
        raise UserError(f"{path}: {odd} is a {str(tensors[odd].dtype).removeprefix('torch.')} tensor, not float32 "
                        f"or float64")
    if tensors_hash(tensors, meta) != meta.get("content_hash"):
        raise UserError(f"{path}: content hash mismatch, the file was changed or is corrupt")
    bad = [k for k, t in tensors.items() if not bool(th.isfinite(t).all())]
    if bad:
        raise UserError(f"{path}: {bad[0]} holds NaN or infinite values")
    try:
        return _build(meta, tensors, zoo, trust_code, f"{path}: the target instance")
    except (KeyError, TypeError, ValueError, AttributeError, RuntimeError) as e:  # a tampered or foreign file
        # torch's load_state_dict says what in its second line ("Missing key(s) ...", "size mismatch ...")
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()][:2]
        raise UserError(f"{path} does not describe a loadable target ({type(e).__name__}: "
                        f"{' '.join(lines)[:300]})") from None


MAX_META_DEPTH = 16  # a run's metadata nests a few levels (sources > record > provenance)


def _depth(value: Any) -> int:
    """How deeply lists and dicts nest in `value`, walked without recursion."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, (list, dict)):
            deepest = max(deepest, d)
            if d <= MAX_META_DEPTH:  # deeper is refused anyway: stop walking
                stack.extend((x, d + 1) for x in (v.values() if isinstance(v, dict) else v))
    return deepest


def _finite(v: Any) -> bool:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:  # an int beyond float's range
        return False


def _check_meta(meta: dict[str, Any], path: Path, zoo: str | Path | None) -> None:
    """The structure of every field `_build` and `Target` read: the hash is not keyed, so an edited
    and re-hashed file reaches here with any JSON in them."""
    def bad(field: str, expected: str, v: Any) -> UserError:
        return UserError(f"{path}: malformed metadata, {field} is {described(v)}, not {expected}")

    def text(field: str, v: Any) -> None:
        if not isinstance(v, str):
            raise bad(field, "a string", v)
        if not v.isprintable():  # these strings end up in one-line messages
            raise UserError(f"{path}: malformed metadata, {field} holds control characters")

    if _depth(meta) > MAX_META_DEPTH:
        raise UserError(f"{path}: malformed metadata, nested more than {MAX_META_DEPTH} levels deep")
    for field in ("env", "method"):
        text(field, meta.get(field))
    for field in ("name", "env_id"):  # `export` prints them and writes them into the graph's metadata
        if field in meta:
            text(field, meta[field])
    if meta["method"] not in ALL_METHODS:
        raise UserError(f"{path}: malformed metadata, unknown method {meta['method'][:64]!r}")
    if not isinstance(meta.get("hyperparameters"), dict):  # its values are checked by `resolve`
        raise bad("hyperparameters", "an object", meta.get("hyperparameters"))
    target = meta.get("target")
    if not isinstance(target, dict):
        raise bad("target", "an object", target)
    if not isinstance(target.get("params"), dict):
        raise bad("target.params", "an object", target.get("params"))
    for k, v in target["params"].items():
        if not _finite(v):
            raise bad(f"target.params.{k[:64]}", "a finite number", v)
    text("target.physics", target.get("physics", DEFAULT_PHYSICS))
    norm = meta.get("obs_norm")
    if norm is not None and not isinstance(norm, dict):
        raise bad("obs_norm", "an object or null", norm)
    for k in ("clip", "epsilon"):
        if norm is not None and k in norm and not (_finite(norm[k]) and norm[k] > 0):
            raise UserError(f"{path}: malformed metadata, obs_norm.{k} is not a positive finite number")
    sources = meta.get("sources", [] if meta["method"] == "mlp" else None)
    if not isinstance(sources, list):
        raise bad("sources", "a list", sources)
    for i, r in enumerate(sources):
        if not isinstance(r, dict):
            raise bad(f"sources[{i}]", "an object", r)
        required = ("id", "content_hash") + (("pinned",) if r.get("kind", "zoo") != "zoo" else ())
        for k in ("id", "content_hash", "ref", "pinned", "kind"):
            if k in required or k in r:
                text(f"sources[{i}].{k}", r.get(k))
        if not re.match(ID_PATTERN, r["id"]):  # as every zoo entry and controller id
            raise UserError(f"{path}: malformed metadata, sources[{i}].id {r['id'][:64]!r} is not a valid id")
    if (meta["method"] != "mlp" and zoo is None) or "zoo" in meta:
        text("zoo", meta.get("zoo"))


def _check_controllers_act_as_recorded(sources: list, meta: dict[str, Any], label: str) -> None:
    """A controller's hash covers its own module file, not the modules it imports: the run also recorded
    the observations it was tried on and its actions there (`training.jobs.make_transfer_job`),
    replayed here. Runs of earlier versions recorded none."""
    for src, rec in zip(sources, meta["sources"]):
        tried = rec.get("tried_on")
        if tried is None or not isinstance(src.actor, Controller):
            continue
        malformed = UserError(f"{label}: malformed metadata, source {src.id}'s tried_on is not the observations "
                              f"and actions of a run")
        if not (isinstance(tried, dict) and tried.get("dtype") in ("float32", "float64")):
            raise malformed
        try:
            obs = np.asarray(tried["observations"], dtype=tried["dtype"])
            recorded = np.asarray(tried["actions"], dtype=np.float64)
        except (KeyError, TypeError, ValueError, OverflowError):
            raise malformed from None
        if not (obs.ndim == 2 and 1 <= len(obs) <= PREFLIGHT_ROWS and obs.shape[1] == src.actor.obs_dim
                and np.all(np.isfinite(obs))):
            raise malformed
        obs.flags.writeable = False
        if not same_actions(src.actor, src.actor.actions(obs), recorded):
            raise UserError(f"{label}: source {src.id} ({rec.get('ref', src.ref)}) acts differently than when this run "
                            f"was trained, on the {len(obs)} observations it recorded: its code, or a module it "
                            f"imports, changed")


def _build(meta: dict[str, Any], tensors: dict[str, th.Tensor], zoo: str | Path | None, trust_code: bool,
           label: str) -> Target:
    family = get_family(meta["env"])
    cfg = resolve(family, meta["hyperparameters"])
    method = meta["method"]
    bank = None
    env = family.make(meta["target"]["params"])  # (checks the parameters)
    obs_space, act_space = env.observation_space, env.action_space
    env.close()
    # an edited file's instance may be one no simulator survives: refused here, not by Box2D mid-episode
    check_instance(family, meta["target"]["params"], meta["target"].get("physics", DEFAULT_PHYSICS), label)
    mean, var = tensors.get("obs_norm.mean"), tensors.get("obs_norm.var")
    if (mean is None) != (var is None) or mean is not None and not (
            mean.shape == var.shape == obs_space.shape and bool((var >= 0).all())):
        raise ValueError("obs_norm.mean and obs_norm.var are not the observation's statistics")
    # a tampered net_arch within training's bounds ([4096] * 16) took 99 s to build before load_state_dict
    # refused it: the file must hold at least the weights of one MLP of that shape
    sizes = [int(np.prod(obs_space.shape)), *cfg.net_arch]
    implied = sum(a * b for a, b in zip(sizes, sizes[1:]))
    held = sum(t.numel() for k, t in tensors.items() if k.startswith("policy."))  # (what load_state_dict reads)
    if implied > held:
        raise ValueError(f"its net_arch {list(cfg.net_arch)[:8]} needs {implied:,} weights, the file holds {held:,}")
    if method != "mlp":
        sources = rebuild(meta["sources"], Zoo(zoo if zoo is not None else meta["zoo"]), family, trust_code)
        _check_controllers_act_as_recorded(sources, meta, label)
        bank = SourceBank([src.actor for src in sources])
        obs_space = SourceActions.spaces(obs_space, act_space, bank)
    kwargs: dict[str, Any] = {"net_arch": list(cfg.net_arch), "activation_fn": ACTIVATIONS[cfg.activation]}
    if method != "mlp":
        kwargs["method"] = method
    if cfg.algorithm == "ppo":
        cls = MultipolarPolicy if method != "mlp" else ActorCriticPolicy
    else:
        cls = MultipolarSACPolicy if method != "mlp" else SACPolicy
    policy = cls(obs_space, act_space, lambda _: 0.0, **kwargs)
    state = {k.removeprefix("policy."): v for k, v in tensors.items() if k.startswith("policy.")}
    policy.load_state_dict(state)
    policy.set_training_mode(False)
    norm = meta.get("obs_norm") or {}
    return Target(family=family, config=meta, policy=policy, bank=bank,
                  obs_mean=None if mean is None else mean.numpy(),
                  obs_var=None if var is None else var.numpy(),
                  obs_clip=norm.get("clip", 10.0), obs_epsilon=norm.get("epsilon", 1e-8))
