"""A trained target as one ONNX graph: the raw observation in, the env's action out.

    multipolar export runs/cartpole-multipolar-k4-i8-s1-1234abcd -o policy.onnx

    from multipolar_cli.deploy.onnx_export import OnnxPolicy
    action = OnnxPolicy("policy.onnx").act(obs)          # or plain onnxruntime: input "obs", output "action"

The graph is the whole deterministic path of `Target.act`: each source's own observation
normalisation, MLP and output rule (same-shaped sources stacked into one batched matmul, as in
`SourceBank`), the target's own normalisation, the policy's actor as its torch modules compute it
(F_aux and the aggregation, or A2T's attention; traced, not re-typed) and the output rule (argmax,
clip to the bounds, SAC's tanh rescale). Running it needs onnxruntime and numpy only.
Normalisation runs in float64, as the NumPy bank and SB3's VecNormalize compute it.
"""

from __future__ import annotations

import io
import json
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.sac.policies import SACPolicy
from torch import nn

from multipolar_cli import __version__
from multipolar_cli.deploy.target import Target, load_target, policy_forward
from multipolar_cli.errors import UserError
from multipolar_cli.fileio import atomic_write, check_output_dir
from multipolar_cli.zoo.sources import SourceActor
from multipolar_cli.zoo.refs import CodeSourceRefused

OPSET = 17
INPUT, OUTPUT = "obs", "action"
FORMAT = "multipolar.onnx-target"
INSTALL_HINT = 'pip install "multipolar[onnx]"'


def _require(module: str) -> Any:
    try:
        return __import__(module)
    except ImportError:
        raise UserError(f"ONNX export and inference need the onnx and onnxruntime packages: {INSTALL_HINT}") from None


# ----------------------------------------------------------------------------------------------
# the graph as torch modules


class SourceGroup(nn.Module):
    """G same-shaped sources: (N, obs_dim) raw observations -> (N, G, D) actions.

    The torch counterpart of `zoo.sources._StackedMLP`: weights stacked to (G, in, out), each source
    normalising with its own statistics (float64, divided by sqrt(var + eps), clipped; sources
    without statistics pass the observation through), then its output rule.
    """

    def __init__(self, sources: Sequence[SourceActor]):
        super().__init__()
        s0 = sources[0]
        self.n_layers, self.relu, self.output = len(s0.weights), s0.activation == "relu", s0.output
        self.action_dim = s0.action_dim
        for l in range(self.n_layers):
            self.register_buffer(f"w{l}", th.from_numpy(np.stack([s.weights[l].T for s in sources]).astype(np.float32)))
            self.register_buffer(f"b{l}", th.from_numpy(np.stack([s.biases[l] for s in sources]).astype(np.float32)[:, None]))
        self.normalized = any(s.obs_mean is not None for s in sources)
        if self.normalized:
            g, obs_dim = len(sources), s0.obs_dim
            mean, std, clip = np.zeros((g, 1, obs_dim)), np.ones((g, 1, obs_dim)), np.full((g, 1, 1), np.inf)
            for i, s in enumerate(sources):
                if s.obs_mean is not None:
                    mean[i, 0], std[i, 0], clip[i] = s.obs_mean, np.sqrt(s.obs_var + s.obs_epsilon), s.obs_clip
            self.register_buffer("mean", th.from_numpy(mean))
            self.register_buffer("std", th.from_numpy(std))
            self.register_buffer("clip", th.from_numpy(clip))
        if self.output != "argmax":
            self.register_buffer("low", th.from_numpy(np.stack([s.action_low for s in sources]).astype(np.float32)[:, None]))
            self.register_buffer("high", th.from_numpy(np.stack([s.action_high for s in sources]).astype(np.float32)[:, None]))

    def forward(self, obs: th.Tensor) -> th.Tensor:
        if self.normalized:  # (G, N, obs_dim): each source its own normalised copy
            h = th.clamp((obs.double()[None] - self.mean) / self.std, -self.clip, self.clip).float()
        else:
            h = obs[None]
        for l in range(self.n_layers):
            h = th.matmul(h, getattr(self, f"w{l}")) + getattr(self, f"b{l}")
            if l < self.n_layers - 1:
                h = th.relu(h) if self.relu else th.tanh(h)
        if self.output == "argmax":  # one-hot over the D discrete actions
            h = nn.functional.one_hot(h.argmax(dim=-1), self.action_dim).float()
        elif self.output == "clip":
            h = th.clamp(h, self.low, self.high)
        else:  # SAC: tanh squashing, then SB3's unscale_action to the bounds
            h = self.low + 0.5 * (th.tanh(h) + 1.0) * (self.high - self.low)
        return h.transpose(0, 1)


class SourcesModule(nn.Module):
    """mu_1..mu_K as torch ops: (N, obs_dim) raw observations -> A_t of shape (N, K, D), in source order."""

    def __init__(self, sources: Sequence[SourceActor]):
        super().__init__()
        groups: dict[tuple, list[int]] = {}
        for k, s in enumerate(sources):
            groups.setdefault(s.signature(), []).append(k)
        self.groups = nn.ModuleList(SourceGroup([sources[k] for k in idx]) for idx in groups.values())
        stacked = [k for idx in groups.values() for k in idx]  # source index at each stacked position
        self.reorder = stacked != sorted(stacked)
        self.register_buffer("order", th.as_tensor(np.argsort(stacked), dtype=th.int64))

    def forward(self, obs: th.Tensor) -> th.Tensor:
        a = th.cat([g(obs) for g in self.groups], dim=1) if len(self.groups) > 1 else self.groups[0](obs)
        return a.index_select(1, self.order) if self.reorder else a


class TargetGraph(nn.Module):
    """A target's deterministic action as one module: raw observations (N, obs_dim) float32 ->
    actions (N,) int64 (discrete) or (N, D) float32 (box), exactly the path of `Target.act`."""

    def __init__(self, target: Target):
        super().__init__()
        self.policy = target.policy
        self.sources = None if target.bank is None else SourcesModule(source_actors(target))
        self.normalized = target.obs_mean is not None
        if self.normalized:
            self.register_buffer("mean", th.from_numpy(np.asarray(target.obs_mean, dtype=np.float64)))
            self.register_buffer("std", th.from_numpy(np.sqrt(np.asarray(target.obs_var, dtype=np.float64)
                                                              + target.obs_epsilon)))
            self.obs_clip = float(target.obs_clip)
        space = target.policy.action_space
        self.discrete = isinstance(space, spaces.Discrete)
        self.sac = isinstance(target.policy, SACPolicy)
        if not self.discrete:
            self.register_buffer("low", th.as_tensor(space.low, dtype=th.float32))
            self.register_buffer("high", th.as_tensor(space.high, dtype=th.float32))

    def forward(self, obs: th.Tensor) -> th.Tensor:
        x = obs
        if self.normalized:  # the target's own VecNormalize statistics (normalize_obs's arithmetic)
            x = th.clamp((obs.double() - self.mean) / self.std, -self.obs_clip, self.obs_clip).float()
        f = policy_forward(self.policy, x if self.sources is None else {"obs": x, "sources": self.sources(obs)})
        if self.discrete:
            return f.argmax(dim=1)
        if self.sac:  # f is tanh-squashed in [-1, 1]: SB3's unscale_action
            return self.low + 0.5 * (f + 1.0) * (self.high - self.low)
        return th.clamp(f, self.low, self.high)


def source_actors(target: Target) -> list[SourceActor]:
    """The target's sources as MLP data; a source that is code (a Python controller) has no graph."""
    sources = list(getattr(target.bank, "sources", None) or [])
    recorded = target.config.get("sources") or []
    if not sources:
        raise UserError("the target's source bank lists no sources: cannot export it")
    for k, s in enumerate(sources):
        if not isinstance(s, SourceActor):
            name = recorded[k]["id"] if k < len(recorded) else getattr(s, "name", f"#{k}")
            raise UserError(f"source {name} is a Python controller ({type(s).__name__}), not MLP data: "
                            "it cannot go into an ONNX graph")
    return sources


# ----------------------------------------------------------------------------------------------
# export


def metadata(target: Target, obs_dim: int) -> dict[str, str]:
    """What the graph's metadata_props say: the run, its sources' hashes, the tool, the I/O."""
    cfg = target.config
    space = target.policy.action_space
    if isinstance(space, spaces.Discrete):
        out = f"{OUTPUT}: int64 (batch,), the discrete action index in 0..{space.n - 1}"
    else:
        out = (f"{OUTPUT}: float32 (batch, {space.shape[0]}), the continuous action within the env's bounds "
               f"low={np.asarray(space.low).tolist()} high={np.asarray(space.high).tolist()}")
    return {
        "multipolar.format": FORMAT,
        "multipolar.format_version": "1",
        "multipolar.version": __version__,
        "multipolar.run": str(cfg.get("name", "")),
        "multipolar.env": str(cfg.get("env", target.family.name)),
        "multipolar.env_id": str(cfg.get("env_id", target.family.env_id)),
        "multipolar.method": str(cfg.get("method", "")),
        "multipolar.seed": str(cfg.get("seed", "")),
        "multipolar.target": json.dumps(cfg.get("target", {}), sort_keys=True),
        "multipolar.sources": json.dumps([{k: s[k] for k in ("id", "content_hash", "ref") if k in s}
                                          for s in cfg.get("sources") or []]),
        "multipolar.input": f"{INPUT}: float32 (batch, {obs_dim}), the raw observation as the env returns it "
                            "(the graph normalises it)",
        "multipolar.output": out,
        "torch_version": th.__version__,
    }


def _atanh(g: Any, x: Any) -> Any:  # ONNX has Atanh since opset 9; the TorchScript exporter lacks the mapping
    return g.op("Atanh", x)


def to_onnx(target: Target) -> Any:
    """The target as a checked `onnx.ModelProto` (dynamic batch dimension, opset 17, metadata)."""
    onnx = _require("onnx")
    graph = TargetGraph(target).eval()
    obs_dim = _obs_dim(target)
    buf = io.BytesIO()
    th.onnx.register_custom_op_symbolic("aten::atanh", _atanh, OPSET)  # SAC heads (to_pre_tanh_)
    # The TorchScript exporter (deprecated in torch 2.9, still shipped) exports these graphs in ~1 s;
    # torch.export's needs onnxscript, takes ~12 s, and fails on SAC's deterministic path (SB3 builds a
    # torch Normal, whose argument checks are data-dependent). Those checks are switched off while tracing.
    validate = th.distributions.Distribution._validate_args
    th.distributions.Distribution.set_default_validate_args(False)
    try:
        with warnings.catch_warnings(record=True) as caught, th.no_grad():
            warnings.simplefilter("always", th.jit.TracerWarning)
            warnings.filterwarnings("ignore", "You are using the legacy TorchScript-based ONNX export")
            warnings.filterwarnings("ignore", "The feature will be removed")  # the exporter's own internals
            th.onnx.export(graph, (th.zeros(2, obs_dim),), buf, dynamo=False, opset_version=OPSET,
                           input_names=[INPUT], output_names=[OUTPUT],
                           dynamic_axes={INPUT: {0: "batch"}, OUTPUT: {0: "batch"}})
    finally:
        th.distributions.Distribution.set_default_validate_args(validate)
    traced = [w for w in caught if issubclass(w.category, th.jit.TracerWarning)]
    if traced:  # Python control flow on tensor values: frozen into the graph at the example's values
        raise RuntimeError(f"the target's forward pass does not trace into a fixed graph ({traced[0].filename}:"
                           f"{traced[0].lineno}: {str(traced[0].message).splitlines()[0]})")
    model = onnx.load_from_string(buf.getvalue())
    model.producer_name, model.producer_version = "multipolar", __version__
    model.doc_string = (f"multipolar target {target.config.get('name', '')}: raw observation -> deterministic "
                        "action (sources, normalisation, transfer head and output rule in one graph)")
    for k, v in metadata(target, obs_dim).items():
        model.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(model, full_check=True)
    return model


def _obs_dim(target: Target) -> int:
    space = target.policy.observation_space
    return int((space["obs"] if isinstance(space, spaces.Dict) else space).shape[0])


def export_target(target: Target, path: str | Path) -> Path:
    """Write `target` as one ONNX graph to `path` (atomically)."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"-o {path} is a folder, not a file name")
    check_output_dir(path.parent, "-o")
    if target.bank is not None:
        source_actors(target)  # refuse code sources before any work
    model = to_onnx(target)
    data = model.SerializeToString()
    return atomic_write(path, lambda p: p.write_bytes(data))


def export(run_dir: str | Path, path: str | Path, zoo: str | Path | None = None) -> Path:
    """Load the trained target in `run_dir` (its sources from `zoo`, checked against their recorded
    hashes) and write it as one ONNX graph to `path`."""
    _require("onnx")  # before loading the target
    try:
        target = load_target(run_dir, zoo)
    except CodeSourceRefused as e:  # refused before importing it: code has no graph anyway
        raise UserError(f"source {e.source_id} is a Python controller ({e.ref}), not MLP data: "
                        "it cannot go into an ONNX graph") from None
    return export_target(target, path)


def describe(path: str | Path) -> str:
    """One line about an exported graph: its size, run and I/O (from its metadata)."""
    onnx = _require("onnx")
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    size = Path(path).stat().st_size
    return (f"{size / 1024:.0f} KiB, run {meta.get('multipolar.run', '?')}; input {meta.get('multipolar.input', '?')}; "
            f"output {meta.get('multipolar.output', '?')}")


# ----------------------------------------------------------------------------------------------
# running it


class OnnxPolicy:
    """An exported target in onnxruntime: `OnnxPolicy("policy.onnx").act(obs)`, obs as the env returns it.

    `threads` is onnxruntime's intra-op thread count (1: one core, as the tool's own runs use).
    """

    def __init__(self, path: str | Path, threads: int = 1):
        ort = _require("onnxruntime")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # noqa: BLE001 - a missing, truncated or foreign file: the user's to fix
            raise UserError(f"{path} is not a loadable ONNX graph ({str(e).splitlines()[0] if str(e) else e})") from None
        self.metadata: dict[str, str] = dict(self.session.get_modelmeta().custom_metadata_map)
        inp = self.session.get_inputs()[0]
        self.input_name, self.output_name = inp.name, self.session.get_outputs()[0].name
        self.obs_dim = inp.shape[1] if isinstance(inp.shape[1], int) else None

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic action(s) for raw observation(s) of shape (obs_dim,) or (N, obs_dim)."""
        x = np.asarray(obs, dtype=np.float32)
        single = x.ndim == 1
        x = x.reshape(1, -1) if single else x
        if x.ndim != 2 or (self.obs_dim is not None and x.shape[1] != self.obs_dim):
            raise ValueError(f"observations of shape {np.shape(obs)}; the graph takes (N, {self.obs_dim})")
        action = self.session.run([self.output_name], {self.input_name: x})[0]
        return action[0] if single else action


def probe_observations(target: Target, n: int = 1000, seed: int = 0) -> np.ndarray:
    """n observations to compare an export with its target: half from the target acting in its own
    instance (episodes seeded seed, seed+1, ...), half uniform within mean ± 3 std of those, clipped to
    the observation space. Deterministic for a given seed."""
    env = target.family.make(target.params, target.physics)
    rolled: list[np.ndarray] = []
    try:
        episode = 0
        while len(rolled) < n - n // 2:
            obs, _ = env.reset(seed=seed + episode)
            episode += 1
            done = False
            while not done and len(rolled) < n - n // 2:
                rolled.append(np.asarray(obs, dtype=np.float32))
                obs, _, terminated, truncated, _ = env.step(target.act(obs))
                done = terminated or truncated
        low, high = env.observation_space.low, env.observation_space.high
    finally:
        env.close()
    real = np.stack(rolled)
    centre, spread = real.mean(0), 3 * real.std(0) + 1e-3
    rng = np.random.default_rng(seed)
    rand = rng.uniform(np.maximum(centre - spread, low), np.minimum(centre + spread, high), size=(n // 2, real.shape[1]))
    return np.concatenate([real, rand.astype(np.float32)])
