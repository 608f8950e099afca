"""Run folders as `multipolar transfer` writes them (its own writers), built without training."""

from __future__ import annotations

import json
from pathlib import Path

from multipolar_cli.training.callbacks import EpisodeLog
from multipolar_cli.training.jobs import write_episodes


def write_run(root: Path, name: str, rows: list[tuple[int, int, float, int]], *, method: str = "multipolar",
              k: int = 4, env: str = "cartpole", seed: int = 1, target: int = 3, trained_steps: int = 100_000,
              budget: int | None = None, physics: str | None = None, design: str | None = None,
              status: str = "done", **config) -> Path:
    """A run folder: config.json, episodes.csv + episodes.safetensors (write_episodes), and status.json
    last, as run_transfer writes it (rows: (timestep, env, return, length))."""
    d = Path(root) / name
    d.mkdir(parents=True)
    cfg = {"name": name, "env": env, "method": method, "k": k, "seed": seed,
           "target": {"id": target, **({"physics": physics} if physics else {})},
           **({"timesteps": budget} if budget is not None else {}),
           **({"design": {"name": design}} if design else {}), **config}
    (d / "config.json").write_text(json.dumps(cfg))
    log = EpisodeLog()
    log.rows = list(rows)
    write_episodes(d, log, cfg, trained_steps=trained_steps)
    (d / "status.json").write_text(json.dumps({"status": status, "timesteps": trained_steps, "episodes": len(rows)}))
    return d
