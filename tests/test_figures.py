"""The paper's figures: learning curves (3), the source pool's final returns (4), θ_agg over training (5)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from multipolar_cli.errors import UserError
from multipolar_cli.report.figures import (
    DPI,
    plot_learning_curves,
    plot_source_returns,
    plot_theta,
    read_theta,
    source_returns,
)
from multipolar_cli.report.runs import Run
from multipolar_cli.zoo.store import Zoo
from tests.conftest import run_cli
from tests.report_helpers import write_run

PNG = b"\x89PNG\r\n\x1a\n"


def _size(path) -> tuple[int, int]:
    with Image.open(path) as im:
        return im.size


def test_learning_curves_have_a_panel_per_env_and_physics(tmp_path, rng):
    t = np.linspace(100, 10_000, 50)
    runs = [Run(f"{env}{physics}{m}{i}", env, m, k, i, i, t, rng.normal(size=50), physics=physics, design=design)
            for env, physics in (("cartpole", "correct"), ("cartpole", "original"), ("acrobot", "correct"))
            for m, k, design in (("mlp", 0, "random"), ("multipolar", 4, "random"), ("multipolar", 4, "4-high"))
            for i in range(3)]
    out = plot_learning_curves(runs, tmp_path / "curves.png")
    assert out.read_bytes()[:8] == PNG
    assert _size(out) == (3 * 5 * DPI, int(3.6 * DPI))  # three panels side by side
    assert [p.name for p in tmp_path.iterdir()] == ["curves.png"]  # written atomically: no temp file left


def test_source_histograms_from_the_shipped_zoo(tmp_path):
    metas = Zoo().list()
    pools = source_returns(metas)
    assert ("cartpole", "correct") in pools and ("cartpole", "original") in pools  # another physics, another panel
    assert next(iter(pools)) == ("cartpole", "correct")  # the paper's order
    assert len(pools[("cartpole", "correct")]) == len(Zoo().list("cartpole")) - len(pools[("cartpole", "original")])
    out = plot_source_returns(metas, tmp_path / "sources.png")
    cols = min(3, len(pools))
    assert _size(out) == (int(cols * 4.2 * DPI), int(-(-len(pools) // cols) * 3.2 * DPI))
    with pytest.raises(UserError, match="no sources"):
        plot_source_returns([], tmp_path / "none.png")


def _theta_run(tmp_path, k=4, d=3, snapshots=11):
    run = tmp_path / "hopper-multipolar-k4-i4-s1-abcdef12"
    run.mkdir()
    steps = [int(s) for s in np.linspace(0, 200_000, snapshots)]
    theta = [np.full((k, d), 1.0) + np.outer(np.linspace(-1, 1, k), np.ones(d)) * i / snapshots
             for i in range(snapshots)]
    (run / "theta_agg.json").write_text(json.dumps({"timesteps": steps, "theta_agg": [v.tolist() for v in theta]}))
    (run / "config.json").write_text(json.dumps({"sources": [{"id": f"hopper-i{i}-s1"} for i in range(k)]}))
    return run


def test_theta_heatmaps_read_the_runs_snapshots(tmp_path):
    run = _theta_run(tmp_path)
    steps, theta, ids = read_theta(run)
    assert theta.shape == (11, 4, 3) and steps[-1] == 200_000 and ids == [f"hopper-i{i}-s1" for i in range(4)]
    mean = plot_theta(run, tmp_path / "theta.png")
    each = plot_theta(run, tmp_path / "theta-each.png", actions="each")
    assert mean.read_bytes()[:8] == PNG and each.read_bytes()[:8] == PNG
    assert _size(each)[1] > 2.5 * _size(mean)[1]  # one heatmap per action dimension
    (run / "config.json").write_text(json.dumps({"sources": [{"id": "only-one"}]}))
    assert read_theta(run)[2] == ["source 1", "source 2", "source 3", "source 4"]  # ids that do not fit: numbered


@pytest.mark.parametrize("content, message", [
    (None, "no theta_agg.json"),
    ('{"timesteps": [0, 1]', "unreadable"),
    ('{"timesteps": [0, 1], "theta_agg": [[[1.0]]]}', "one per timestep"),
    ('{"timesteps": [0, 1], "theta_agg": [[[1.0, 2.0]], [[1.0]]]}', "unreadable"),
    ('{"timesteps": [1, 0], "theta_agg": [[[1.0]], [[1.0]]]}', "not increasing"),
    ('{"timesteps": [0], "theta_agg": [[]]}', "one per timestep"),
    ('{"timesteps": [], "theta_agg": []}', "one per timestep"),
])
def test_theta_files_that_are_not_snapshots_are_refused(tmp_path, content, message):
    run = tmp_path / "run"
    run.mkdir()
    if content is not None:
        (run / "theta_agg.json").write_text(content)
    with pytest.raises(UserError, match=message):
        plot_theta(run, tmp_path / "t.png")
    assert not (tmp_path / "t.png").exists()


def test_figure_commands(tmp_path):
    run = _theta_run(tmp_path)
    runs = tmp_path / "runs"
    for i in range(2):
        write_run(runs, f"r{i}", [(t, 0, float(t), 10) for t in range(100, 1001, 100)], target=i, trained_steps=1000)
    (runs / "broken").mkdir()
    (runs / "broken" / "config.json").write_text("{}")
    proc = run_cli("figure", "curves", str(runs), "-o", str(tmp_path / "c.png"))
    assert proc.returncode == 0 and "warning: skipped 1 run folder(s): no status.json" in proc.stderr
    run_cli("figure", "sources", "--env", "cartpole", "-o", str(tmp_path / "s.png"), check=True)
    run_cli("figure", "theta", str(run), "-o", str(tmp_path / "t.png"), "--actions", "each", check=True)
    for name in ("c.png", "s.png", "t.png"):
        assert (tmp_path / name).read_bytes()[:8] == PNG
    for args, message in ((["theta", str(runs / "r0"), "-o", str(tmp_path / "x.png")], "no theta_agg.json"),
                          (["theta", str(run), "-o", str(tmp_path / "x.jpg")], "use a .png"),
                          (["sources", "--env", "pong", "-o", str(tmp_path / "x.png")], "unknown env"),
                          (["sources", "--zoo", str(tmp_path / "empty"), "-o", str(tmp_path / "x.png")], "no sources")):
        proc = run_cli("figure", *args)
        assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr, args
    assert not (tmp_path / "x.png").exists()
    proc = run_cli("report", str(runs), "--plot", str(tmp_path / "p.png"), "--format", "csv")  # still there
    assert proc.returncode == 0 and (tmp_path / "p.png").read_bytes()[:8] == PNG
