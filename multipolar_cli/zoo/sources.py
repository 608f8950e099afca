"""Frozen deterministic source policies mu_i, and all K of them evaluated in one batched forward.

A source is plain data (layer weights, its own observation statistics, an output rule), so a zoo
file never carries code. The bank stacks the weights of same-shaped sources and computes
A_t = [mu_1(s_t); ...; mu_K(s_t)] for every parallel env with one batched matmul per layer.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

OUTPUTS = ("argmax", "clip", "tanh")


def numpy_has_simd_tanh() -> bool:
    """Whether NumPy's float32 tanh is vectorised on this CPU (its dispatch targets: AVX-512 or AVX2 with
    FMA3 on x86, NEON, VSX, VXE). Measured on an AVX-512 EPYC: 0.2-0.6 ns a value as the host's speed
    varied (2026-12-20/21), 2-2.5x faster than torch's sigmoid form; on an earlier host without it,
    3.6 ns, three times the sigmoid form."""
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as cpu
    except ImportError:  # NumPy 1.x, or a build without the table: keep the sigmoid form for large layers
        try:
            from numpy.core._multiarray_umath import __cpu_features__ as cpu
        except ImportError:
            return False
    x86 = cpu.get("AVX512_SKX") or (cpu.get("AVX2") and cpu.get("FMA3"))
    return bool(x86 or any(cpu.get(f) for f in ("NEON_VFPV4", "ASIMD", "VSX2", "VSX4", "VXE", "VXE2")))


# hidden values per layer and call from which tanh goes through torch's sigmoid: only where NumPy's tanh
# is scalar. One rule per machine, so a run stays bitwise reproducible there (the forms differ by ~3e-7).
SIGMOID_TANH_SIZE = float("inf") if numpy_has_simd_tanh() else 8192


@dataclass
class SourceActor:
    """A deterministic policy as data: obs -normalise-> MLP -> output rule -> action.

    output: "argmax" -> one-hot over D discrete actions (paper section 3);
            "clip"   -> Gaussian-policy mean clipped to the action bounds (PPO);
            "tanh"   -> squashed mean rescaled to the action bounds (SAC).
    """

    weights: list[np.ndarray]  # layer l: (out, in), float32
    biases: list[np.ndarray]  # layer l: (out,), float32
    activation: str  # between hidden layers: "tanh" or "relu"
    output: str
    obs_mean: np.ndarray | None = None  # the source's own running statistics (float64), or None
    obs_var: np.ndarray | None = None
    obs_clip: float = 10.0
    obs_epsilon: float = 1e-8
    action_low: np.ndarray | None = None  # box actions only
    action_high: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.output not in OUTPUTS:
            raise ValueError(f"unknown output rule {self.output!r}")
        if self.activation not in ("tanh", "relu"):
            raise ValueError(f"unknown activation {self.activation!r}")
        for l, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if w.ndim != 2 or b.shape != (w.shape[0],):
                raise ValueError(f"layer {l}: weight {w.shape} and bias {b.shape} do not fit")
            if l and w.shape[1] != self.weights[l - 1].shape[0]:
                raise ValueError(f"layer {l} takes {w.shape[1]} inputs but layer {l - 1} gives {self.weights[l - 1].shape[0]}")
        if (self.obs_mean is None) != (self.obs_var is None):
            raise ValueError("obs_mean and obs_var come together")
        if self.obs_mean is not None:
            if self.obs_mean.shape != (self.obs_dim,) or self.obs_var.shape != (self.obs_dim,):
                raise ValueError(f"observation statistics of shapes {self.obs_mean.shape} and {self.obs_var.shape} "
                                 f"for {self.obs_dim} inputs")
            if np.any(self.obs_var < 0):
                raise ValueError("negative observation variance")
        if not (self.obs_clip > 0 and self.obs_epsilon > 0):
            raise ValueError("obs_clip and obs_epsilon must be positive")
        if self.output != "argmax":
            if self.action_low is None or self.action_high is None:
                raise ValueError("box-action sources need action bounds")
            if self.action_low.shape != (self.action_dim,) or self.action_high.shape != (self.action_dim,):
                raise ValueError("action bounds do not match the output layer")
            if np.any(self.action_low > self.action_high):
                raise ValueError("action bounds with low above high")
        # the bank computes in float32 (a float64 weight of 1e300 would act as inf there); the statistics
        # normalise in float64
        in_float32 = [*self.weights, *self.biases, *(a for a in (self.action_low, self.action_high) if a is not None)]
        stats = [a for a in (self.obs_mean, self.obs_var) if a is not None]
        if not all(isinstance(a, np.ndarray) and np.issubdtype(a.dtype, np.floating) for a in in_float32 + stats):
            raise ValueError("weights, statistics and bounds must be floating-point arrays")
        if not all(np.all(np.isfinite(a)) for a in stats):
            raise ValueError("weights, statistics and bounds must be finite numbers")
        with np.errstate(over="ignore"):
            if not all(np.all(np.isfinite(a.astype(np.float32, copy=False))) for a in in_float32):
                raise ValueError("weights, biases and action bounds must be finite in float32 (the bank computes in it)")
        if self.obs_clip > float(np.finfo(np.float32).max):  # normalised inputs are clipped, then cast to float32
            raise ValueError("obs_clip must be finite in float32 (the bank computes in it)")

    @property
    def obs_dim(self) -> int:
        return int(self.weights[0].shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.weights[-1].shape[0])

    @property
    def hidden(self) -> list[int]:
        return [int(w.shape[0]) for w in self.weights[:-1]]

    def signature(self) -> tuple:
        """Sources with equal signatures are stacked into one batched forward."""
        return (tuple(w.shape for w in self.weights), self.activation, self.output)


def normalize_obs(obs: np.ndarray, mean: np.ndarray, std: np.ndarray, clip: float | np.ndarray) -> np.ndarray:
    """SB3 VecNormalize's arithmetic (float64, divided by std = sqrt(var + eps), clipped), as float32.
    In place on the one fresh array `obs - mean`, clipped straight into float32 (the clip is done in
    float64, then rounded: the same numbers): this runs on every env step (the source bank)."""
    z = obs - mean
    z /= std
    return np.clip(z, -clip, clip, out=np.empty(z.shape, np.float32))


# the most bias values a stack keeps tiled to batch sizes it has seen (8 MiB; CartPole K = 64 at 8 envs,
# with the 9-16 rows of steps that end episodes, holds ~3.6 MiB)
TILED_FLOATS = 2**21


class _StackedMLP:
    """G same-shaped sources, weights stacked to (G, in, out): one batched matmul per layer.

    NumPy rather than torch: at these sizes (a few envs, 64-unit layers) per-call overhead
    dominates, and NumPy's is several times smaller (benchmarks/throughput.py). For the same
    reason every step works in place on contiguous arrays: each extra pass costs ~10 us at K=64.
    """

    def __init__(self, sources: Sequence[SourceActor]):
        s0 = sources[0]
        self.n = len(sources)
        self.weights = [np.ascontiguousarray(np.stack([s.weights[l].T for s in sources]), dtype=np.float32)
                        for l in range(len(s0.weights))]
        self.biases = [np.stack([s.biases[l] for s in sources]).astype(np.float32)[:, None, :]
                       for l in range(len(s0.biases))]
        # without per-source statistics every source reads the same input: layer 1 is one GEMM
        self.w1_joint = np.ascontiguousarray(np.concatenate([s.weights[0].T for s in sources], axis=1),
                                             dtype=np.float32)
        self.b1_joint = np.concatenate([s.biases[0] for s in sources]).astype(np.float32)
        self.relu = s0.activation == "relu"
        self.output = s0.output
        self.action_dim = s0.action_dim
        self.hidden0 = s0.weights[0].shape[0]
        obs_dim = s0.obs_dim
        self.normalized = any(s.obs_mean is not None for s in sources)
        mean = np.zeros((self.n, 1, obs_dim))
        std = np.ones((self.n, 1, obs_dim))
        clip = np.full((self.n, 1, 1), np.inf)
        for g, s in enumerate(sources):
            if s.obs_mean is not None:
                mean[g, 0] = s.obs_mean
                std[g, 0] = np.sqrt(s.obs_var + s.obs_epsilon)
                clip[g] = s.obs_clip
        # one clip for all (as usual): a scalar, which np.clip takes in half the time of a (G, 1, 1) array
        self.mean, self.std, self.clip = mean, std, float(clip.flat[0]) if np.all(clip == clip.flat[0]) else clip
        self.eye = np.eye(self.action_dim, dtype=np.float32)
        self.reset_tiles()
        if s0.output != "argmax":
            self.low = np.stack([s.action_low for s in sources]).astype(np.float32)[:, None, :]
            self.high = np.stack([s.action_high for s in sources]).astype(np.float32)[:, None, :]
            self.half_range = 0.5 * (self.high - self.low)

    def _activate(self, h: np.ndarray) -> np.ndarray:
        """In place.

        Where NumPy's tanh is scalar (`numpy_has_simd_tanh`), large arrays take tanh(x) = 2 sigmoid(2x) - 1:
        torch's sigmoid then costs a third of NumPy's tanh per element, but ~5 us more per call. The two
        agree to ~3e-7; a continuous source's action already varies that much with the batch size
        (BLAS), a one-hot action only at ties."""
        if self.relu:
            return np.maximum(h, 0, out=h)
        if h.size < SIGMOID_TANH_SIZE:
            return np.tanh(h, out=h)
        import torch

        h *= 2
        torch.sigmoid_(torch.from_numpy(h))  # the same memory
        h *= 2
        h -= 1
        return h

    def reset_tiles(self) -> None:
        """Forget the tiled biases and statistics (after `biases`, `b1_joint`, `mean` or `std` are
        replaced; they are read-only, as the tiles are copies of them)."""
        for b in (*self.biases, self.b1_joint, self.mean, self.std):
            b.flags.writeable = False
        # at N = 1 a bias is its own tile; without statistics layer 1 adds its joint bias (N, G*H). The
        # statistics' tiles come last: (G, n, obs_dim) each, float64 (two floats' worth of the budget)
        first = [self.biases[0] if self.normalized else self.b1_joint, *self.biases[1:]]
        self._tiles: dict[int, list[np.ndarray]] = {1: first + ([self.mean, self.std] if self.normalized else [])}

    def _tile(self, n: int) -> list[np.ndarray]:
        """Each layer's biases repeated to a batch of n: (G, n, out), or (n, G*H) for the joint layer 1,
        and the sources' observation statistics (G, n, obs_dim). Adding a broadcast bias runs NumPy's
        inner loop over many short rows (of the obs_dim values of a statistic: 6 for Acrobot); a tile is
        one pass over contiguous memory, the same sums (at K = 64, N = 8: 4-8 us less a layer; Acrobot's
        normalisation at N = 16, 32 us before). Cached per batch size, TILED_FLOATS in all per stack;
        past that, the broadcast ones."""
        held = sum(b.nbytes // 4 for m, tiles in self._tiles.items() if m != 1 for b in tiles)
        if held + n * sum(b.nbytes // 4 for b in self._tiles[1]) > TILED_FLOATS:
            return self._tiles[1]
        tiles = [np.ascontiguousarray(np.broadcast_to(b, (self.n, n, b.shape[2]) if b.ndim == 3 else (n, b.size)))
                 for b in self._tiles[1]]
        self._tiles[n] = tiles
        return tiles

    def _stacked(self, h: np.ndarray) -> np.ndarray:
        """The joint layer's (N, G*H) seen as (G, N, H) (a view); a stacked layer's (G, N, H) as it is."""
        return h.reshape(len(h), self.n, h.shape[1] // self.n).transpose(1, 0, 2) if h.ndim == 2 else h

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """(N, obs_dim) raw observations -> (N, G, D) actions."""
        biases = self._tiles.get(len(obs)) or self._tile(len(obs))
        if self.normalized:  # each source sees the observation normalised with its own statistics
            h = np.matmul(normalize_obs(obs[None], biases[-2], biases[-1], self.clip), self.weights[0])
        else:  # one GEMM for all G sources: (N, G*H), activated while contiguous
            h = obs.astype(np.float32, copy=False) @ self.w1_joint
        h += biases[0]
        for l in range(1, len(self.weights)):
            h = np.matmul(self._stacked(self._activate(h)), self.weights[l])
            h += biases[l]
        h = self._stacked(h)
        if self.output == "argmax":  # one-hot in (N, G, D) order; take() is 7x faster than eye[idx] on this view
            return self.eye.take(h.argmax(-1).T, axis=0)
        if self.output == "clip":
            h = np.clip(h, self.low, self.high, out=h)
        else:  # SAC: tanh squashing, then SB3's unscale_action low + 0.5 (t + 1) (high - low), in place:
            # the factor 0.5 moves exactly from one operand to the other, so these are its numbers
            np.tanh(h, out=h)
            h += 1.0
            h *= self.half_range
            h += self.low
        return np.ascontiguousarray(h.transpose(1, 0, 2))


class SourceBank:
    """mu_1..mu_K as one callable: (N, obs_dim) raw observations -> A_t of shape (N, K, D).

    Sources are `SourceActor`s (MLP data, stacked per architecture into batched forwards) or
    Python controllers (`zoo.controllers.Controller`, called once per step for all N observations).
    """

    def __init__(self, sources: Sequence):
        if not sources:
            raise ValueError("a source bank needs at least one source")
        dims = {(s.obs_dim, s.action_dim, (s.output == "argmax") if isinstance(s, SourceActor) else s.discrete)
                for s in sources}
        if len(dims) != 1:
            raise ValueError("all sources must share observation size and action space")
        self.sources = list(sources)
        self.n_sources = len(sources)
        self.obs_dim, self.action_dim, self.discrete = next(iter(dims))
        groups: dict[tuple, list[int]] = {}
        self._controllers: list[tuple[int, object]] = []
        for k, s in enumerate(sources):
            if isinstance(s, SourceActor):
                groups.setdefault(s.signature(), []).append(k)
            else:
                self._controllers.append((k, s))
        self._groups = [(np.asarray(idx), _StackedMLP([sources[k] for k in idx])) for idx in groups.values()]
        self._single = self._groups[0][1] if len(self._groups) == 1 and not self._controllers else None

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if not (isinstance(obs, np.ndarray) and obs.ndim == 2):
            obs = np.asarray(obs).reshape(-1, self.obs_dim)
        if self._single is not None:
            return self._single(obs)
        out = np.empty((obs.shape[0], self.n_sources, self.action_dim), dtype=np.float32)
        for idx, mlp in self._groups:
            out[:, idx, :] = mlp(obs)
        if self._controllers:
            view = obs.view()
            view.flags.writeable = False  # a controller must not change what the other sources see
            for k, controller in self._controllers:
                out[:, k, :] = controller.actions(view)
        return out


def __getattr__(name: str):
    # SourceActions needs stable-baselines3 (and so torch): imported only when asked for, so that
    # reading the zoo (`multipolar zoo list`, `report`) stays fast
    if name == "SourceActions":
        from multipolar_cli.training.wrappers import SourceActions

        return SourceActions
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
