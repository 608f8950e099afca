"""The paper's figures: learning curves (Figure 3), the source pool's final returns (Figure 4) and
θ_agg over training (Figure 5). Each is saved atomically as PNG, PDF or SVG (by the file name)."""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from multipolar_cli.errors import UserError
from multipolar_cli.fileio import atomic_write, load_json
from multipolar_cli.report.runs import (
    Group,
    Run,
    env_label,
    env_order,
    group_key,
    group_order,
    label,
)

if TYPE_CHECKING:
    from multipolar_cli.zoo.store import SourceMeta

FORMATS = (".png", ".pdf", ".svg")
DPI = 150


def check_image_path(path: str | Path, option: str) -> Path:
    path = Path(path)
    if path.suffix.lower() not in FORMATS:
        raise UserError(f"{option} {path}: use a .png, .pdf or .svg file name")
    return path


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only, never a window
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | Path) -> Path:
    out = Path(path)
    try:
        atomic_write(out, lambda p: fig.savefig(p, dpi=DPI, format=out.suffix.lower().lstrip(".") or "png"))
    finally:
        _pyplot().close(fig)
    return out


def _steps_axis(ax, top: float) -> None:
    """Env steps on the x axis as 50K, 1.5M (the paper's style), not 0.5 with a 1e5 offset."""
    from matplotlib.ticker import FuncFormatter

    scale, unit = (1e6, "M") if top >= 1e6 else (1e3, "K") if top >= 1e3 else (1, "")
    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: "0" if x == 0 else f"{x / scale:g}{unit}"))
    ax.set_xlabel("env steps")


def _grid(n: int, width: float, height: float, cols: int = 3):
    plt = _pyplot()
    cols = min(cols, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, height * rows), squeeze=False)
    for ax in axes.flat[n:]:  # the grid's unused corner
        ax.set_visible(False)
    return fig, list(axes.flat[:n])


# ----------------------------------------------------------------------------------------------
# Figure 3: learning curves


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
                    ) -> tuple[np.ndarray, dict[Group, tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """Bin centres, and per group (`runs.group_key`): mean over runs, standard error, runs per bin."""
    runs = list(runs)
    top = max_steps or max((int(r.timesteps.max()) for r in runs if r.timesteps.size), default=1)
    edges = np.linspace(0, top, bins + 1)
    groups: dict[Group, list[np.ndarray]] = {}
    for r in runs:
        groups.setdefault(group_key(r), []).append(binned_returns(r, edges))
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
    """The paper's Figure 3: mean training return over env steps, ± 1 standard error; a panel per env
    (binned over that env's own steps)."""
    runs = list(runs)
    envs = sorted({(r.env, r.physics) for r in runs}, key=lambda e: env_order(*e))
    fig, axes = _grid(len(envs), 5.0, 3.6)
    for ax, (env, physics) in zip(axes, envs):
        centres, curves = learning_curves([r for r in runs if (r.env, r.physics) == (env, physics)], bins)
        for key in sorted(curves, key=group_order):
            mean, se, n = curves[key]
            line, = ax.plot(centres, mean, label=f"{label(key.method, key.k, key.design)} ({int(n.max())} runs)")
            ax.fill_between(centres, mean - se, mean + se, color=line.get_color(), alpha=0.2, linewidth=0)
        ax.set_title(env_label(env, physics, paper=True))
        _steps_axis(ax, centres[-1])
        ax.set_ylabel("training episode return")
        ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


# ----------------------------------------------------------------------------------------------
# Figure 4: the source pool's final returns in their own instances


def source_returns(metas: Iterable[SourceMeta]) -> dict[tuple[str, str], list[float | None]]:
    """Per (env, physics): the sources' final training returns (None: no episode ended)."""
    out: dict[tuple[str, str], list[float | None]] = {}
    for m in metas:
        out.setdefault((m.family, m.instance.physics), []).append(m.final_return)
    return dict(sorted(out.items(), key=lambda e: env_order(*e[0])))


def plot_source_returns(metas: Sequence[SourceMeta], path: str | Path, bins: int = 20) -> Path:
    """The paper's Figure 4: a histogram per env of the sources' final returns (the mean of their last
    100 training episodes) in their own instances."""
    pools = source_returns(metas)
    if not pools:
        raise UserError("no sources to plot")
    fig, axes = _grid(len(pools), 4.2, 3.2)
    for ax, ((env, physics), returns) in zip(axes, pools.items()):
        values = np.array([r for r in returns if r is not None], dtype=np.float64)
        if values.size:
            ax.hist(values, bins=bins, color="tab:blue", edgecolor="white")
        missing = len(returns) - values.size
        ax.set_title(f"{env_label(env, physics, paper=True)}: {len(returns)} sources"
                     + (f" ({missing} without a return)" if missing else ""), fontsize=10)
        ax.set_xlabel("final training return (last 100 episodes)")
        ax.set_ylabel("sources")
        ax.yaxis.get_major_locator().set_params(integer=True)
    fig.tight_layout()
    return _save(fig, path)


# ----------------------------------------------------------------------------------------------
# Figure 5: θ_agg over training

MAX_THETA_BYTES = 64 << 20  # 50 snapshots of a K=16 x D=8 θ_agg are ~100 KB


def read_theta(run_dir: str | Path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(steps (T,), θ_agg (T, K, D), source ids) from a run's theta_agg.json and config.json."""
    run_dir = Path(run_dir)
    path = run_dir / "theta_agg.json"
    if not path.is_file():
        raise UserError(f"{run_dir}: no theta_agg.json (only methods with a learnt θ_agg keep one; "
                        f"is this a MULTIPOLAR or RPL run folder?)")
    if path.stat().st_size > MAX_THETA_BYTES:
        raise UserError(f"{path}: larger than {MAX_THETA_BYTES >> 20} MB, not a theta_agg.json this tool wrote")
    try:
        data = load_json(path.read_bytes())
        steps = np.asarray(data["timesteps"], dtype=np.float64)
        theta = np.asarray(data["theta_agg"], dtype=np.float64)
    except (ValueError, KeyError, TypeError) as e:
        raise UserError(f"{path}: unreadable ({type(e).__name__}: {e})") from None
    if theta.ndim != 3 or steps.ndim != 1 or len(steps) != len(theta) or 0 in theta.shape:
        raise UserError(f"{path}: expected snapshots of K x D matrices, one per timestep "
                        f"(got timesteps {steps.shape}, theta_agg {theta.shape})")
    if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(steps)) and np.all(np.diff(steps) > 0)):
        raise UserError(f"{path}: non-finite values or timesteps not increasing")
    ids = [f"source {i + 1}" for i in range(theta.shape[1])]
    try:
        sources = load_json((run_dir / "config.json").read_bytes()).get("sources") or []
        named = [str(s["id"]) for s in sources if isinstance(s["id"], (str, int))]  # no str() of a deep list
        if len(named) == theta.shape[1]:
            ids = named
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        pass  # the heatmap still reads with numbered sources
    return steps, theta, ids


def _edges(steps: np.ndarray) -> np.ndarray:
    """Cell edges around each snapshot step (half-way to its neighbours), for pcolormesh."""
    if len(steps) == 1:
        return np.array([steps[0] - 0.5, steps[0] + 0.5])
    mid = (steps[1:] + steps[:-1]) / 2
    return np.concatenate([[max(0.0, 2 * steps[0] - mid[0])], mid, [2 * steps[-1] - mid[-1]]])


def plot_theta(run_dir: str | Path, path: str | Path, actions: str = "mean") -> Path:
    """The paper's Figure 5: θ_agg over training as a heatmap, sources as rows and snapshot steps as
    columns; averaged over the D action dimensions (`actions="mean"`, as the paper does for Hopper)
    or one panel per dimension (`actions="each"`)."""
    if actions not in ("mean", "each"):
        raise UserError(f"--actions {actions!r}: mean or each")
    steps, theta, ids = read_theta(run_dir)
    k, d = theta.shape[1:]
    panels: list[tuple[str, np.ndarray]] = ([(f"mean over the {d} action dimensions" if d > 1 else "", theta.mean(2))]
                                            if actions == "mean" else
                                            [(f"action dimension {j + 1} of {d}", theta[:, :, j]) for j in range(d)])
    plt = _pyplot()
    height = 0.9 + 0.32 * max(k, 3)
    fig, axes = plt.subplots(len(panels), 1, figsize=(8.0, height * len(panels) + 0.4), squeeze=False)
    vmin, vmax = min(p.min() for _, p in panels), max(p.max() for _, p in panels)
    if math.isclose(vmin, vmax):
        vmin, vmax = vmin - 0.5, vmax + 0.5
    x, y = _edges(steps), np.arange(k + 1) - 0.5
    for ax, (what, values) in zip(axes[:, 0], panels):
        mesh = ax.pcolormesh(x, y, values.T, cmap="viridis", vmin=vmin, vmax=vmax, shading="flat")
        ax.set_yticks(range(k), ids, fontsize=8)
        ax.invert_yaxis()  # source 1 on top, as listed in config.json
        ax.set_ylabel("source")
        _steps_axis(ax, steps[-1])
        if what:
            ax.set_title(what, fontsize=9)
        fig.colorbar(mesh, ax=ax, label="θ_agg", pad=0.02)
    fig.suptitle(f"θ_agg during training: {Path(run_dir).resolve().name}", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)

