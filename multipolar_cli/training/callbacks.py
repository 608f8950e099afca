"""SB3 callbacks: training-episode log (the paper's metric), progress reports, theta_agg snapshots, and the
stop for a run that diverges."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

ProgressFn = Callable[[int, float | None], None]  # (steps done, recent mean return)


class EpisodeLog(BaseCallback):
    """Every finished training episode of every env, in time order: (timestep, env, return, length).

    `timestep` is the total env-step count once the vectorised step that ended the episode is done,
    so "episodes finished within the first N steps" is `timestep <= N`.
    """

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[tuple[int, int, float, int]] = []

    def _on_step(self) -> bool:
        for i, info in enumerate(self.locals["infos"]):
            ep = info.get("episode")
            if ep is not None:
                self.rows.append((self.num_timesteps, i, float(ep["r"]), int(ep["l"])))
        return True

    def recent_mean(self, n: int = 100) -> float | None:
        if not self.rows:
            return None
        return float(np.mean([r[2] for r in self.rows[-n:]]))

    def csv(self) -> str:
        lines = ["timestep,env,return,length"]
        lines += [f"{t},{e},{r!r},{l}" for t, e, r, l in self.rows]
        return "\n".join(lines) + "\n"

    def arrays(self) -> dict[str, np.ndarray]:
        """The same columns as arrays (what episodes.safetensors holds)."""
        rows = np.asarray(self.rows, dtype=np.float64).reshape(-1, 4)
        return {"timestep": rows[:, 0].astype(np.int64), "env": rows[:, 1].astype(np.int32),
                "return": rows[:, 2].copy(), "length": rows[:, 3].astype(np.int64)}


class Progress(BaseCallback):
    """Calls `report(steps, recent mean return)` at most every `interval` seconds, and at the end."""

    def __init__(self, report: ProgressFn, episodes: EpisodeLog, interval: float = 0.5) -> None:
        super().__init__()
        self.report, self.episodes, self.interval = report, episodes, interval
        self._last = 0.0

    def _on_step(self) -> bool:
        now = time.monotonic()
        if now - self._last >= self.interval:
            self._last = now
            self.report(self.num_timesteps, self.episodes.recent_mean())
        return True

    def _on_training_end(self) -> None:
        self.report(self.num_timesteps, self.episodes.recent_mean())


class Snapshots(BaseCallback):
    """Records `probe()` (e.g. theta_agg) at step 0 and then every `every` env steps."""

    def __init__(self, probe: Callable[[], np.ndarray], every: int) -> None:
        super().__init__()
        self.probe, self.every = probe, max(1, every)
        self.timesteps: list[int] = []
        self.values: list[np.ndarray] = []
        self._next = 0

    def _take(self) -> None:
        self.timesteps.append(self.num_timesteps)
        self.values.append(self.probe())

    def _on_training_start(self) -> None:
        self._take()
        self._next = self.every

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            self._take()
            self._next += self.every
        return True

    def _on_training_end(self) -> None:
        if self.timesteps[-1] != self.num_timesteps:
            self._take()


class Diverged(RuntimeError):
    """Training produced NaN or infinite weights: the run has no policy and no score."""


def nonfinite_parameters(module) -> list[str]:
    import torch as th

    return [name for name, p in module.named_parameters() if not bool(th.isfinite(p).all())]


class FiniteWeights(BaseCallback):
    """Stops a run whose weights turned NaN or infinite (a learning rate too high, say), at the first
    check after it happens: after every PPO update (rollout start), every `every` steps for SAC."""

    def __init__(self, every: int = 1000) -> None:
        super().__init__()
        self.every, self._next = every, every

    def _check(self) -> None:
        bad = nonfinite_parameters(self.model.policy)
        if bad:
            raise Diverged(f"diverged after {self.num_timesteps:,} steps: NaN or infinite weights in "
                           f"{bad[0]}{f' and {len(bad) - 1} more' if len(bad) > 1 else ''}")

    def _on_rollout_start(self) -> None:
        self._check()

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            self._next += self.every
            self._check()
        return True

    def _on_training_end(self) -> None:
        self._check()
