"""Hostile run folders (deep JSON, metadata of the wrong type, huge CSV fields, bad timesteps): `report`
and `figure` skip each with a one-line reason, report the other runs, and never print a traceback."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from safetensors import safe_open
from safetensors.numpy import save_file

from tests.conftest import run_cli
from tests.report_helpers import write_run

DEEP = "[" * 100_000


def _set_meta(d: Path, **changes) -> None:
    """Rewrite the `multipolar` metadata of d/episodes.safetensors (`changes` as JSON text per key)."""
    p = d / "episodes.safetensors"
    with safe_open(str(p), "np") as f:
        text, tensors = f.metadata()["multipolar"], {k: f.get_tensor(k) for k in f.keys()}
    for key, value in changes.items():
        meta = json.loads(text)
        meta[key] = None
        text = json.dumps(meta).replace(f'"{key}": null', f'"{key}": {value}')  # raw, for Infinity and NaN
    save_file(tensors, str(p), metadata={"multipolar": text})


def _set_timesteps(d: Path, timesteps: list[int]) -> None:
    p = d / "episodes.safetensors"
    with safe_open(str(p), "np") as f:
        meta, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}
    tensors["timestep"] = np.asarray(timesteps, dtype=tensors["timestep"].dtype)
    save_file(tensors, str(p), metadata=meta)


def _set_tensor(d: Path, key: str, values: np.ndarray) -> None:
    p = d / "episodes.safetensors"
    with safe_open(str(p), "np") as f:
        meta, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}
    tensors[key] = values
    save_file(tensors, str(p), metadata=meta)


def _meta_text(d: Path, text: str) -> None:
    p = d / "episodes.safetensors"
    with safe_open(str(p), "np") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    save_file(tensors, str(p), metadata={"multipolar": text})


def _csv_only(d: Path, rows: list[str]) -> None:
    (d / "episodes.safetensors").unlink()
    (d / "episodes.csv").write_text("timestep,env,return,length\n" + "".join(f"{r}\n" for r in rows))


def _status(d: Path, **changes) -> None:
    (d / "status.json").write_text(json.dumps({"status": "done", "timesteps": 1000, "episodes": 1, **changes}))


def _config(d: Path, **changes) -> None:
    cfg = json.loads((d / "config.json").read_text())
    cfg.update(changes)
    (d / "config.json").write_text(json.dumps(cfg))


# (damage done to a finished run folder, the skip reason)
DAMAGE = {
    "status-deep": (lambda d: (d / "status.json").write_text(DEEP), "status.json is not valid JSON"),
    "status-deep-error": (lambda d: (d / "status.json").write_text(
        '{"status": "failed", "error": ' + "[" * 900 + "]" * 900 + "}"), "status failed"),
    "config-deep-csv-only": (lambda d: (_csv_only(d, ["100,0,1.0,10"]), (d / "config.json").write_text(DEEP)),
                             "unreadable run files"),
    "config-deep-old-meta": (lambda d: (_set_meta(d, budget="null"), (d / "config.json").write_text(DEEP)),
                             "unreadable run files"),
    "meta-deep": (lambda d: _meta_text(d, DEEP), "unreadable run files"),
    "meta-not-object": (lambda d: _meta_text(d, "[1]"), "unreadable run files"),
    "k-infinity": (lambda d: _set_meta(d, k="Infinity"), "invalid run metadata"),
    "seed-infinity": (lambda d: _set_meta(d, seed="-Infinity"), "invalid run metadata"),
    "target-nan": (lambda d: _set_meta(d, target="NaN"), "invalid run metadata"),
    "k-float": (lambda d: _set_meta(d, k="4.5"), "invalid run metadata"),
    "k-negative": (lambda d: _set_meta(d, k="-1"), "invalid run metadata"),
    "k-huge": (lambda d: _set_meta(d, k="-" + "9" * 4000), "invalid run metadata"),
    "name-list": (lambda d: _set_meta(d, name="[1]"), "invalid run metadata"),
    "env-list": (lambda d: _set_meta(d, env='["a"]'), "invalid run metadata"),
    "method-escape": (lambda d: _set_meta(d, method=json.dumps("mlp\x1b]0;owned\x07")), "invalid run metadata"),
    "method-empty": (lambda d: _set_meta(d, method='""'), "invalid run metadata"),
    "name-missing": (lambda d: _meta_text(d, json.dumps({"env": "cartpole"})), "invalid run metadata"),
    "physics-object": (lambda d: _set_meta(d, physics='{"a": 1}'), "invalid run metadata"),
    "budget-text": (lambda d: _set_meta(d, budget='"x"'), "invalid run metadata"),
    "budget-text-in-config": (lambda d: (_set_meta(d, budget="null"), _config(d, timesteps="x")),
                              "invalid run metadata"),
    "csv-bytes-text": (lambda d: _set_meta(d, csv_bytes='"x"'), "invalid run metadata"),
    "csv-only-name-list": (lambda d: (_csv_only(d, ["100,0,1.0,10"]), _config(d, name=[1])), "invalid run metadata"),
    "csv-only-target-list": (lambda d: (_csv_only(d, ["100,0,1.0,10"]), _config(d, target=[5])),
                             "invalid run metadata"),
    "timestep-tensor-negative": (lambda d: _set_timesteps(d, [-100]), "episode timesteps negative, NaN or out of order"),
    "csv-huge-field": (lambda d: _csv_only(d, ["100,0," + "1" * 200_000 + ",10"]), "episodes.csv damaged"),
    "csv-timestep-nan": (lambda d: _csv_only(d, ["nan,0,1.0,10"]), "episode timesteps negative, NaN or out of order"),
    "csv-timestep-negative": (lambda d: _csv_only(d, ["-100,0,1.0,10"]),
                              "episode timesteps negative, NaN or out of order"),
    "csv-timestep-last-nan": (lambda d: (_csv_only(d, ["50,0,1.0,10", "nan,0,2.0,10"]), _status(d, episodes=2)),
                              "episode timesteps negative, NaN or out of order"),
    "csv-timesteps-out-of-order": (lambda d: (_csv_only(d, ["500,0,1.0,10", "50,0,2.0,10"]), _status(d, episodes=2)),
                                   "episode timesteps negative, NaN or out of order"),
    # finite, but a mean over two of them overflows (numpy's RuntimeWarning amid the table, inf in a CI)
    "csv-return-huge": (lambda d: _csv_only(d, ["100,0,1e308,10"]), "episode returns beyond ±1e15"),
    "csv-return-huge-negative": (lambda d: _csv_only(d, ["100,0,-1.7e308,10"]), "episode returns beyond ±1e15"),
    "csv-returns-huge-sum-overflows": (lambda d: (_csv_only(d, ["50,0,1e308,10", "100,0,1e308,10"]),
                                                  _status(d, episodes=2)), "episode returns beyond ±1e15"),
    "return-tensor-int64-min": (lambda d: _set_tensor(d, "return", np.asarray([-2**63], np.int64)),
                                "episode returns beyond ±1e15"),
}


def _runs(root: Path, damage: str) -> Path:
    """Two good runs per method and one run damaged by DAMAGE[damage]; the damaged folder."""
    for i in range(2):
        for method, k in (("mlp", 0), ("multipolar", 4)):
            write_run(root, f"good-{method}-{i}", [(t, 0, t / 10, 10) for t in range(100, 1001, 100)], method=method,
                      k=k, target=i, trained_steps=1000, budget=1000)
    d = write_run(root, f"bad-{damage}", [(100, 0, 1.0, 10)], target=5, trained_steps=1000, budget=1000)
    DAMAGE[damage][0](d)
    return d


def _skip_line(stderr: str, bad: Path, reason: str) -> None:
    assert "Traceback" not in stderr and "Warning" not in stderr, stderr[-2000:]
    (line,) = [s for s in stderr.splitlines() if s.startswith("warning: skipped")]
    assert line.startswith(f"warning: skipped 1 run folder(s): {reason}, e.g. {bad}"), line
    assert len(line) < 400, line  # no value dumped whole


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_report_skips_a_hostile_run_folder_and_reports_the_rest(tmp_path, damage):
    bad = _runs(tmp_path, damage)
    proc = run_cli("report", str(tmp_path), "--format", "json", "--resamples", "100")
    assert proc.returncode == 0, proc.stderr[-2000:]
    _skip_line(proc.stderr, bad, DAMAGE[damage][1])
    rows = json.loads(proc.stdout)
    assert {(r["method"], r["at"]): r["n_runs"] for r in rows} == {
        ("mlp", 500): 2, ("mlp", 1000): 2, ("multipolar", 500): 2, ("multipolar", 1000): 2}


@pytest.mark.parametrize("damage", ["meta-deep", "k-infinity", "name-list", "budget-text", "csv-huge-field",
                                    "csv-timestep-negative"])
def test_figure_curves_skips_a_hostile_run_folder(tmp_path, damage):
    bad = _runs(tmp_path / "runs", damage)
    out = tmp_path / "curves.png"
    proc = run_cli("figure", "curves", str(tmp_path / "runs"), "-o", str(out))
    assert proc.returncode == 0, proc.stderr[-2000:]
    _skip_line(proc.stderr, bad, DAMAGE[damage][1])
    assert out.stat().st_size > 0


def test_only_hostile_run_folders_is_one_error_line(tmp_path):
    d = write_run(tmp_path, "x", [(100, 0, 1.0, 10)], trained_steps=1000)
    _set_meta(d, k="Infinity")
    proc = run_cli("report", str(tmp_path))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().startswith("error: no finished runs") and "invalid run metadata" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_unfinished_run_with_deep_status_is_skipped(tmp_path):
    _runs(tmp_path, "k-float")
    d = write_run(tmp_path, "late.partial-1a2b3c4d", [(100, 0, 1.0, 10)], trained_steps=1000)
    (d / "status.json").write_text(DEEP)
    proc = run_cli("report", str(tmp_path), "--format", "csv", "--resamples", "100")
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert f"warning: skipped 1 run folder(s): unfinished, e.g. {d}" in proc.stderr


@pytest.mark.parametrize("file, text", [
    ("theta_agg.json", DEEP),
    ("theta_agg.json", '{"timesteps": [0], "theta_agg": ' + "[" * 990 + "]" * 990 + "}"),
    ("config.json", DEEP),  # only names the sources: the heatmap is still drawn, with numbered sources
])
def test_figure_theta_with_deep_json(tmp_path, file, text):
    run = tmp_path / "run"
    run.mkdir()
    (run / "theta_agg.json").write_text(json.dumps({"timesteps": [0, 100], "theta_agg": [[[1.0]], [[2.0]]]}))
    (run / "config.json").write_text(json.dumps({"sources": [{"id": "s1"}]}))
    (run / file).write_text(text)
    out = tmp_path / "t.png"
    proc = run_cli("figure", "theta", str(run), "-o", str(out))
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
    if file == "config.json":
        assert proc.returncode == 0 and out.stat().st_size > 0
    else:
        assert proc.returncode == 2 and not out.exists()
        assert proc.stderr.strip().startswith(f"error: {run / file}: ") and len(proc.stderr.strip().splitlines()) == 1


def test_integer_returns_in_a_run_file_count_as_their_values(tmp_path):
    """A tampered file's uint64 5 is 5, not 2**64 - 5 through a negation."""
    d = write_run(tmp_path, "ints", [(100, 0, 1.0, 10)], target=5, trained_steps=1000, budget=1000)
    _set_tensor(d, "return", np.asarray([5], np.uint64))
    proc = run_cli("report", str(tmp_path), "--format", "json", "--resamples", "100")
    assert proc.returncode == 0 and "skipped" not in proc.stderr, proc.stderr[-2000:]
    assert {r["mean"] for r in json.loads(proc.stdout)} == {5.0}
