"""Learning curves as in the paper's Figure 3: mean training return over env steps, ± 1 standard error."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
import warnings
from pathlib import Path

import numpy as np

from multipolar_cli.fileio import atomic_write
from multipolar_cli.report.stats import Run, _method_key, label


def binned_returns(run: Run, edges: np.ndarray) -> np.ndarray:
    """Mean return of the episodes that ended in each step bin (NaN for empty bins)."""
    idx = np.searchsorted(edges, run.timesteps, side="left") - 1  # bin i holds (edges[i], edges[i+1]]
    out = np.full(len(edges) - 1, np.nan)
    ok = (idx >= 0) & (idx < len(out))
    sums = np.bincount(idx[ok], weights=run.returns[ok], minlength=len(out))
    counts = np.bincount(idx[ok], minlength=len(out))
    np.divide(sums, counts, out=out, where=counts > 0)
    return out


def learning_curves(runs: Iterable[Run], bins: int = 50, max_steps: int | None = None
                    ) -> tuple[np.ndarray, dict[tuple[str, str, int], tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """Bin centres, and per (env, method, K): mean over runs, standard error, runs per bin."""
    runs = list(runs)
    top = max_steps or max((int(r.timesteps.max()) for r in runs if r.timesteps.size), default=1)
    edges = np.linspace(0, top, bins + 1)
    groups: dict[tuple[str, str, int], list[np.ndarray]] = {}
    for r in runs:
        groups.setdefault((r.env, r.method, r.k), []).append(binned_returns(r, edges))
    curves = {}
    for key, rows in groups.items():
        m = np.vstack(rows)  # runs x bins; NaN where a run had no episode ending in the bin
        n = np.sum(~np.isnan(m), axis=0)
        with warnings.catch_warnings(), np.errstate(invalid="ignore", divide="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)  # bins empty in every run stay NaN
            mean = np.nanmean(m, axis=0)
            se = np.nanstd(m, axis=0, ddof=1) / np.sqrt(n)
        curves[key] = (mean, np.where(n > 1, se, np.nan), n)
    return (edges[:-1] + edges[1:]) / 2, curves


def plot_learning_curves(runs: Sequence[Run], path: str | Path, bins: int = 50) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    centres, curves = learning_curves(runs, bins)
    envs = sorted({k[0] for k in curves})
    fig, axes = plt.subplots(1, len(envs), figsize=(5 * len(envs), 3.6), squeeze=False)
    for ax, env in zip(axes[0], envs):
        for key in sorted((k for k in curves if k[0] == env), key=lambda k: (_method_key(k[1]), k[2])):
            mean, se, n = curves[key]
            line, = ax.plot(centres, mean, label=f"{label(key[1], key[2])} ({int(n.max())} runs)")
            ax.fill_between(centres, mean - se, mean + se, color=line.get_color(), alpha=0.2, linewidth=0)
        ax.set_title(env)
        ax.set_xlabel("env steps")
        ax.set_ylabel("training episode return")
        ax.legend(fontsize=8)
    fig.tight_layout()
    out = Path(path)
    atomic_write(out, lambda p: fig.savefig(p, dpi=120, format=out.suffix.lstrip(".") or "png"))
    plt.close(fig)
    return out
