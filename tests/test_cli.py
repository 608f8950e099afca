"""The command line end to end, with tiny budgets, and every bad-input case of the contract."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from tests.conftest import run_cli


def files_under(path: Path) -> set[Path]:
    return {p for p in path.rglob("*")} if path.exists() else set()


def assert_user_error(proc, fragment: str):
    assert proc.returncode == 2, proc.stderr
    lines = [l for l in proc.stderr.strip().splitlines() if l.strip()]
    assert len(lines) == 1, proc.stderr  # one line, no traceback
    assert lines[0].startswith("error: ") and fragment in lines[0], lines[0]
    assert "Traceback" not in proc.stderr


def test_sample_envs_same_seed_same_file(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    run_cli("sample-envs", "cartpole", "-n", "4", "--seed", "9", "-o", str(a), check=True)
    run_cli("sample-envs", "cartpole", "-n", "4", "--seed", "9", "-o", str(b), "--range", "length=0.5:1.5", check=True)
    run_cli("sample-envs", "cartpole", "-n", "4", "--seed", "9", "-o", str(b), check=True)
    assert a.read_bytes() == b.read_bytes()


def test_transfer_help_names_every_method():
    from multipolar_cli.training.heads import ALL_METHODS

    text = " ".join(run_cli("transfer", "--help", check=True).stdout.split())
    method_help = re.search(r"--method,--methods\s+<str>(.*?)--sources", text).group(1)  # the option's help
    listed = {w.strip(",()│") for w in method_help.split()}
    assert set(ALL_METHODS) <= listed, set(ALL_METHODS) - listed


def test_envs_table_keeps_units_and_full_parameter_names():
    text = run_cli("envs", check=True).stdout
    assert "`length` [m]" in text and "[kg]" in text  # units are text, not rich markup
    for name in ("side_engine_height", "side_engine_power", "side_engine_away"):
        assert name in text


def test_zoo_list_and_show(tiny_zoo):
    proc = run_cli("zoo", "list", "--zoo", str(tiny_zoo["zoo"]), "--json", check=True)
    rows = json.loads(proc.stdout)
    assert {r["id"] for r in rows} == {*tiny_zoo["sources"], tiny_zoo["acrobot_source"]}
    for r in rows:
        assert {"id", "env", "instance_id", "final_return"} <= set(r)
    only = json.loads(run_cli("zoo", "list", "--env", "acrobot", "--zoo", str(tiny_zoo["zoo"]), "--json",
                              check=True).stdout)
    assert [r["id"] for r in only] == [tiny_zoo["acrobot_source"]]
    shown = json.loads(run_cli("zoo", "show", "cartpole-i2-s1", "--zoo", str(tiny_zoo["zoo"]), check=True).stdout)
    assert shown["instance"]["id"] == 2 and shown["algorithm"] == "ppo"
    assert shown["hyperparameters"]["n_epochs"] == 20 and shown["timesteps"] >= 1024
    assert shown["architecture"] == {"hidden": [64, 64], "activation": "tanh", "output": "argmax"}


def test_shipped_zoo_is_found_from_any_directory(tmp_path):
    rows = json.loads(run_cli("zoo", "list", "--json", cwd=tmp_path, check=True).stdout)
    envs = {r["env"] for r in rows}
    assert {"cartpole", "acrobot"} <= envs
    assert sum(r["env"] == "cartpole" for r in rows) >= 8 and sum(r["env"] == "acrobot" for r in rows) >= 8
    assert len({(r["env"], r["physics"], r["instance_id"]) for r in rows}) == len(rows)  # distinct instances
    # a mistyped MULTIPOLAR_ZOO is not an empty zoo
    assert_user_error(run_cli("zoo", "list", env={"MULTIPOLAR_ZOO": str(tmp_path / "nope")}),
                      f"zoo folder {tmp_path / 'nope'} does not exist (MULTIPOLAR_ZOO)")


def test_transfer_and_report_end_to_end(tiny_zoo, tmp_path):
    runs = tmp_path / "runs"
    srcs = ",".join(tiny_zoo["sources"])
    proc = run_cli("transfer", "--instances", str(tiny_zoo["cartpole"]), "--target", "4,5", "--sources", srcs,
                   "--method", "multipolar", "--timesteps", "600", "--seed", "1,2", "--runs", str(runs),
                   "--zoo", str(tiny_zoo["zoo"]), "-j", "2", "--set", "n_envs=2", "--set", "batch_size=64")
    assert proc.returncode == 0, proc.stderr
    dirs = sorted(p for p in runs.iterdir() if p.is_dir())
    assert len(dirs) == 4 and not any(".partial" in p.name for p in dirs)
    d = dirs[0]
    assert {p.name for p in d.iterdir()} == {"config.json", "status.json", "episodes.csv", "episodes.safetensors",
                                             "theta_agg.json", "policy.safetensors"}
    cfg = json.loads((d / "config.json").read_text())
    assert cfg["method"] == "multipolar" and cfg["k"] == 4 and len(cfg["sources"]) == 4
    # the kernels the bank's matmuls ran (they round by them): the workers' are this process's, same env
    from multipolar_cli.training.jobs import numpy_blas

    assert cfg["versions"]["numpy_blas"] == numpy_blas() != "unknown"
    assert json.loads((d / "status.json").read_text())["status"] == "done"
    lines = (d / "episodes.csv").read_text().splitlines()
    assert lines[0] == "timestep,env,return,length" and len(lines) > 5
    steps = [int(l.split(",")[0]) for l in lines[1:]]
    assert steps == sorted(steps) and steps[-1] <= 600 + 64
    theta = json.loads((d / "theta_agg.json").read_text())
    assert theta["timesteps"][0] == 0 and len(theta["theta_agg"][0]) == 4 and len(theta["theta_agg"][0][0]) == 2

    rpl = run_cli("transfer", "--instances", str(tiny_zoo["cartpole"]), "--target", "4", "--sources",
                  srcs, "--method", "rpl,mlp", "--timesteps", "600", "--seed", "1",
                  "--runs", str(runs), "--zoo", str(tiny_zoo["zoo"]), "--set", "n_envs=2", "--set", "batch_size=64")
    assert rpl.returncode == 0, rpl.stderr

    rep = run_cli("report", str(runs), "--at", "300,600", "--format", "json", check=True)
    rows = json.loads(rep.stdout)
    groups = {(r["method"], r["K"]) for r in rows}
    assert groups == {("mlp", 0), ("rpl", 1), ("multipolar", 4)}
    rpl_cfg = [json.loads(p.read_text()) for p in runs.glob("cartpole-rpl-*/config.json")][0]
    assert [s["id"] for s in rpl_cfg["sources"]] == [tiny_zoo["sources"][0]]  # rpl: the first source
    mp = [r for r in rows if r["method"] == "multipolar" and r["at"] == 600][0]
    assert mp["n_runs"] == 4 and mp["lo"] <= mp["mean"] <= mp["hi"]
    md = run_cli("report", str(runs), "--at", "600", "--format", "markdown", check=True).stdout
    assert "multipolar (K=4)" in md
    table = run_cli("report", str(runs), "--at", "600", check=True).stdout
    assert "mlp" in table and "(" in table
    pairs = json.loads(run_cli("report", str(runs), "--at", "600", "--paired", "mlp", "--format", "json",
                               check=True).stdout)
    # mlp ran on target 4, seed 1 only: one pair per method, no CI from a single difference
    assert {(r["method"], r["n_pairs"]) for r in pairs} == {("rpl", 1), ("multipolar", 1)}
    assert all(r["baseline"] == "mlp" and r["lo"] is None for r in pairs)
    assert_user_error(run_cli("report", str(runs), "--paired", "a2t"), "no a2t runs")


def test_same_seed_same_run(tiny_zoo, tmp_path):
    args = ["transfer", "--instances", str(tiny_zoo["cartpole"]), "--target", "5", "--sources",
            ",".join(tiny_zoo["sources"][:2]), "--method", "multipolar", "--timesteps", "512", "--seed", "3",
            "--zoo", str(tiny_zoo["zoo"]), "--set", "n_envs=2", "--set", "batch_size=64"]
    run_cli(*args, "--runs", str(tmp_path / "a"), check=True)
    run_cli(*args, "--runs", str(tmp_path / "b"), check=True)
    (da,), (db,) = list((tmp_path / "a").iterdir()), list((tmp_path / "b").iterdir())
    assert da.name == db.name
    assert (da / "episodes.csv").read_text() == (db / "episodes.csv").read_text()
    assert (da / "theta_agg.json").read_text() == (db / "theta_agg.json").read_text()


# ---------------------------------------------------------------------------------------------
# bad input: one-line error, exit code 2, nothing written


@pytest.fixture
def transfer_args(tiny_zoo, tmp_path):
    def make(**over):
        a = {"--instances": str(tiny_zoo["cartpole"]), "--target": "4", "--sources": ",".join(tiny_zoo["sources"]),
             "--method": "multipolar", "--timesteps": "256", "--seed": "1", "--runs": str(tmp_path / "runs"),
             "--zoo": str(tiny_zoo["zoo"])}
        a.update(over)
        return ["transfer", *[x for kv in a.items() for x in kv]]
    return make


def test_bad_env_and_n(tmp_path):
    out = tmp_path / "x.json"
    assert_user_error(run_cli("sample-envs", "pong", "-n", "3", "-o", str(out)), "unknown env 'pong'")
    assert_user_error(run_cli("sample-envs", "cartpole", "-n", "0", "-o", str(out)), "positive")
    assert_user_error(run_cli("sample-envs", "cartpole", "-n", "-2", "-o", str(out)), "positive")
    assert_user_error(run_cli("sample-envs", "cartpole", "-n", "3", "-o", str(out), "--range", "length=3:1"),
                      "invalid range")
    assert not out.exists()


def test_bad_timesteps_and_unknown_method(transfer_args, tmp_path):
    assert_user_error(run_cli(*transfer_args(**{"--timesteps": "0"})), "timesteps")
    assert_user_error(run_cli(*transfer_args(**{"--method": "dqn"})), "unknown method 'dqn'")
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("sources,fragment", [
    ("", "empty or malformed"),
    ("a,,b", "empty or malformed"),
    (",", "empty or malformed"),
    ("cartpole-i0-s1,nope-i9-s9", "not found"),
])
def test_bad_sources_lists(transfer_args, tmp_path, sources, fragment):
    assert_user_error(run_cli(*transfer_args(**{"--sources": sources})), fragment)
    assert not (tmp_path / "runs").exists()


def test_sources_from_another_family(transfer_args, tiny_zoo, tmp_path):
    srcs = f"{tiny_zoo['sources'][0]},{tiny_zoo['acrobot_source']}"
    assert_user_error(run_cli(*transfer_args(**{"--sources": srcs})), "is from env acrobot")
    assert not (tmp_path / "runs").exists()


def test_a_zoo_folder_that_is_not_there_is_refused(transfer_args, tmp_path):
    assert_user_error(run_cli(*transfer_args(**{"--zoo": str(tmp_path / "no-zoo"), "--method": "mlp"})),
                      f"--zoo {tmp_path / 'no-zoo'}: no such folder")
    assert not (tmp_path / "runs").exists()


def test_own_instance_source_is_refused(transfer_args, tmp_path):
    assert_user_error(run_cli(*transfer_args(**{"--target": "2"})), "target's own instance")
    assert not (tmp_path / "runs").exists()


def test_transfer_methods_need_sources(transfer_args, tmp_path):
    args = transfer_args(**{"--method": "rpl"})
    i = args.index("--sources")
    assert_user_error(run_cli(*(args[:i] + args[i + 2:])), "--sources is required")
    assert not (tmp_path / "runs").exists()


def _copy_zoo(tiny_zoo, tmp_path) -> Path:
    import shutil

    zoo = tmp_path / "zoo"
    shutil.copytree(tiny_zoo["zoo"], zoo)
    return zoo


def test_corrupt_truncated_and_invalid_entries(transfer_args, tiny_zoo, tmp_path):
    from tests.test_sources_zoo import rewrite

    zoo = _copy_zoo(tiny_zoo, tmp_path)
    p = zoo / "cartpole-i0-s1.safetensors"
    p.write_bytes(p.read_bytes()[:-100])  # truncated
    assert_user_error(run_cli(*transfer_args(**{"--zoo": str(zoo)})), "not a readable safetensors file")
    p.write_bytes(b"garbage" * 50)  # corrupt
    assert_user_error(run_cli(*transfer_args(**{"--zoo": str(zoo)})), "not a readable safetensors file")
    assert_user_error(run_cli("zoo", "show", "cartpole-i0-s1", "--zoo", str(zoo)), "not a readable")
    q = zoo / "cartpole-i1-s1.safetensors"
    rewrite(q, mutate_meta=lambda m: m.update(timesteps=-5))  # metadata fails validation
    srcs = "cartpole-i1-s1,cartpole-i2-s1"
    assert_user_error(run_cli(*transfer_args(**{"--zoo": str(zoo), "--sources": srcs})), "fails validation")
    assert not (tmp_path / "runs").exists()


def test_space_mismatch_is_refused(transfer_args, tiny_zoo, tmp_path):
    import numpy as np

    from tests.test_sources_zoo import rewrite

    zoo = _copy_zoo(tiny_zoo, tmp_path)
    q = zoo / "cartpole-i1-s1.safetensors"

    def widen(t):  # a source built for 5 observations
        t["layers.0.weight"] = np.concatenate([t["layers.0.weight"], t["layers.0.weight"][:, :1]], axis=1)

    rewrite(q, mutate_meta=lambda m: m["observation_space"].update(shape=[5]), mutate_tensors=widen, keep_hash=False)
    assert_user_error(run_cli(*transfer_args(**{"--zoo": str(zoo)})), "observes [5]")

    def three_actions(t):
        t["layers.2.weight"] = np.concatenate([t["layers.2.weight"], t["layers.2.weight"][:1]], axis=0)
        t["layers.2.bias"] = np.concatenate([t["layers.2.bias"], t["layers.2.bias"][:1]])

    q2 = zoo / "cartpole-i2-s1.safetensors"
    rewrite(q2, mutate_meta=lambda m: m["action_space"].update(n=3), mutate_tensors=three_actions, keep_hash=False)
    assert_user_error(run_cli(*transfer_args(**{"--zoo": str(zoo), "--sources": "cartpole-i2-s1"})),
                      "acts in Discrete(3), the env takes Discrete(2)")
    assert not (tmp_path / "runs").exists()


def test_report_on_missing_or_empty_folder(tmp_path):
    assert_user_error(run_cli("report", str(tmp_path / "nope")), "does not exist")
    (tmp_path / "empty").mkdir()
    assert_user_error(run_cli("report", str(tmp_path / "empty")), "no finished runs")
    assert_user_error(run_cli("report", str(tmp_path / "empty"), "--format", "xml"), "unknown --format")


def test_train_source_refuses_to_overwrite(tiny_zoo, tmp_path):
    zoo = _copy_zoo(tiny_zoo, tmp_path)
    before = {p: p.stat().st_mtime_ns for p in zoo.iterdir()}
    proc = run_cli("train-source", "--instances", str(tiny_zoo["cartpole"]), "--ids", "0", "--seeds", "1",
                   "--timesteps", "256", "--zoo", str(zoo))
    assert_user_error(proc, "already exists in")
    assert {p: p.stat().st_mtime_ns for p in zoo.iterdir()} == before
    # the settings it was trained with (a rerun after a kill): kept, nothing retrained
    same = run_cli("train-source", "--instances", str(tiny_zoo["cartpole"]), "--ids", "0", "--seeds", "1",
                   "--timesteps", "1024", "--zoo", str(zoo), check=True)
    assert "kept cartpole-i0-s1" in " ".join(same.stderr.split())
    assert {p: p.stat().st_mtime_ns for p in zoo.iterdir()} == before
    assert_user_error(run_cli("train-source", "--instances", str(tiny_zoo["cartpole"]), "--ids", "99",
                              "--zoo", str(zoo)), "no instance 99")
    assert_user_error(run_cli("train-source", "--instances", str(tiny_zoo["cartpole"]), "--ids", "0",
                              "--seeds", "5", "--zoo", str(zoo), "--set", "gamma=7"), "invalid hyperparameters")


SMALL = {  # a few hundred steps per env, in a couple of seconds each
    "lunarlander": ["--set", "learning_starts=50", "--set", "batch_size=32"],
    "hopper": ["--set", "n_envs=2", "--set", "n_steps=128", "--set", "batch_size=64", "--set", "n_epochs=2"],
    "ant": ["--set", "n_envs=2", "--set", "n_steps=128", "--set", "batch_size=64", "--set", "n_epochs=2"],
    "pendulum-swingup": ["--set", "n_envs=2", "--set", "n_steps=128", "--set", "batch_size=64", "--set", "n_epochs=2"],
}


@pytest.mark.parametrize("env", list(SMALL))
def test_every_command_on_continuous_envs(env, tmp_path):
    inst, zoo, runs = tmp_path / "i.json", tmp_path / "zoo", tmp_path / "runs"
    run_cli("sample-envs", env, "-n", "3", "--seed", "1", "-o", str(inst), check=True)
    steps = "200" if env == "lunarlander" else "256"
    run_cli("train-source", "--instances", str(inst), "--ids", "0,1", "--timesteps", steps, "--zoo", str(zoo),
            *SMALL[env], check=True)
    listed = json.loads(run_cli("zoo", "list", "--env", env, "--zoo", str(zoo), "--json", check=True).stdout)
    assert [r["id"] for r in listed] == [f"{env}-i0-s1", f"{env}-i1-s1"]
    shown = json.loads(run_cli("zoo", "show", f"{env}-i0-s1", "--zoo", str(zoo), check=True).stdout)
    assert shown["architecture"]["output"] == ("tanh" if env == "lunarlander" else "clip")
    assert shown["obs_norm"]["enabled"] == (env != "lunarlander")  # VecNormalize where the paper used it
    proc = run_cli("transfer", "--instances", str(inst), "--target", "2", "--sources", f"{env}-i0-s1,{env}-i1-s1",
                   "--method", "mlp,rpl,multipolar,multipolar-fixed-agg,multipolar-no-aux-state,a2t",
                   "--timesteps", steps, "--zoo", str(zoo), "--runs", str(runs), *SMALL[env])
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(run_cli("report", str(runs), "--at", steps, "--format", "json", check=True).stdout)
    assert {(r["method"], r["K"]) for r in rows} == {
        ("mlp", 0), ("rpl", 1), ("multipolar", 2), ("multipolar-fixed-agg", 2), ("multipolar-no-aux-state", 2),
        ("a2t", 2)}
    assert len(list(runs.glob(f"{env}-multipolar-k2-*/theta_agg.json"))) == 1


def test_sweep_plans_source_sets_and_resumes(tiny_zoo, tmp_path):
    args = ["sweep", "--instances", str(tiny_zoo["cartpole"]), "--targets", "4,5", "--methods", "mlp,rpl,multipolar",
            "--k", "2", "--source-sets", "2", "--seeds", "1", "--zoo", str(tiny_zoo["zoo"]), "--runs",
            str(tmp_path / "runs"), "--timesteps", "256", "--set", "n_envs=2", "--set", "batch_size=64"]
    plan = run_cli(*args, "--dry-run", check=True).stdout.splitlines()
    # per target: one mlp, multipolar on each of 2 source sets, rpl on each set's first source
    # (an rpl run repeated by two sets with the same first source is planned once)
    kinds = [line.split("-")[1] for line in plan]
    assert kinds.count("mlp") == 2 and kinds.count("multipolar") == 4 and 2 <= kinds.count("rpl") <= 4
    assert plan == run_cli(*args, "--dry-run", check=True).stdout.splitlines()  # seeded draws
    for line in plan:
        name, srcs = line.split("\t")
        if "-multipolar-" in name:
            ids = srcs.split(",")
            assert len(ids) == 2 and len(set(ids)) == 2
            assert all(i in tiny_zoo["sources"] for i in ids)  # acrobot's source is not drawn
    assert not (tmp_path / "runs").exists()
    first = run_cli(*args, "-j", "2")
    assert first.returncode == 0, first.stderr
    assert len([p for p in (tmp_path / "runs").iterdir() if p.is_dir()]) == len(plan)
    again = run_cli(*args)
    assert again.stderr.count("already complete") == len(plan)
    assert_user_error(run_cli(*args[:-4], "--k", "9"), "eligible")


def test_zoo_evaluate_against_random(tiny_zoo):
    rows = json.loads(run_cli("zoo", "evaluate", "cartpole-i0-s1", "--zoo", str(tiny_zoo["zoo"]), "--episodes", "3",
                              "--json", check=True).stdout)
    (r,) = rows
    assert r["evaluated_on"] == "own instance" and r["episodes"] == 3
    assert r["random_mean"] > 0 and r["source_mean"] > 0
    on_target = json.loads(run_cli("zoo", "evaluate", "cartpole-i0-s1", "--zoo", str(tiny_zoo["zoo"]), "--episodes",
                                   "2", "--instances", str(tiny_zoo["cartpole"]), "--target", "5", "--json",
                                   check=True).stdout)
    assert on_target[0]["evaluated_on"] == "instance 5"
    assert_user_error(run_cli("zoo", "evaluate", "cartpole-i0-s1", "--zoo", str(tiny_zoo["zoo"]), "--target", "5"),
                      "go together")


def test_zoo_import_checks_before_copying(tiny_zoo, tmp_path):
    good = tiny_zoo["zoo"] / "cartpole-i0-s1.safetensors"
    bad = tmp_path / "cartpole-i9-s9.safetensors"
    bad.write_bytes(good.read_bytes()[:-50])
    dest = tmp_path / "mine"
    assert_user_error(run_cli("zoo", "import", str(good), str(bad), "--zoo", str(dest)), "not a readable")
    assert not dest.exists()  # nothing copied when one file is bad
    run_cli("zoo", "import", str(good), "--zoo", str(dest), check=True)
    assert (dest / "cartpole-i0-s1.safetensors").read_bytes() == good.read_bytes()
    assert_user_error(run_cli("zoo", "import", str(good), "--zoo", str(dest)), "already exists")


def test_repeated_targets_and_seeds_plan_each_run_once(tiny_zoo, tmp_path):
    proc = run_cli("transfer", "--instances", str(tiny_zoo["cartpole"]), "--target", "4,4-5", "--method", "mlp,mlp",
                   "--timesteps", "128", "--seed", "1,1", "--runs", str(tmp_path / "runs"), "--set", "n_envs=2",
                   "--set", "batch_size=64", "-j", "2")
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name.split("-")[3] for p in (tmp_path / "runs").iterdir()) == ["i4", "i5"]


def test_os_errors_are_one_line(tmp_path):
    assert_user_error(run_cli("sample-envs", "cartpole", "-n", "2", "-o", str(tmp_path)), "is a folder")


def test_zoo_import_refuses_the_same_id_twice(tiny_zoo, tmp_path):
    good = tiny_zoo["zoo"] / "cartpole-i0-s1.safetensors"
    copy = tmp_path / "elsewhere" / "cartpole-i0-s1.safetensors"
    copy.parent.mkdir()
    copy.write_bytes(good.read_bytes())
    dest = tmp_path / "mine"
    assert_user_error(run_cli("zoo", "import", str(good), str(copy), "--zoo", str(dest)), "given twice")
    assert not dest.exists()


def test_output_folders_that_are_files_are_refused_before_training(transfer_args, tiny_zoo, tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert_user_error(run_cli(*transfer_args(**{"--runs": str(afile)})), "is a file, not a folder")
    assert_user_error(run_cli("train-source", "--instances", str(tiny_zoo["cartpole"]), "--ids", "5",
                              "--timesteps", "256", "--zoo", str(afile / "zoo")), "is a file, not a folder")
    assert_user_error(run_cli("zoo", "import", str(tiny_zoo["zoo"] / "cartpole-i0-s1.safetensors"),
                              "--zoo", str(afile)), "is a file, not a folder")
    assert afile.read_text() == "x" and sorted(tmp_path.iterdir()) == [afile]
    dangling = tmp_path / "dangling"
    dangling.symlink_to(tmp_path / "nowhere" / "x")
    assert_user_error(run_cli(*transfer_args(**{"--runs": str(dangling / "runs")})), "symbolic link to nowhere")


def test_empty_instances_file_is_refused(transfer_args, tiny_zoo, tmp_path):
    data = json.loads(tiny_zoo["cartpole"].read_text())
    data["instances"] = []
    empty = tmp_path / "empty.json"
    empty.write_text(json.dumps(data))
    assert_user_error(run_cli(*transfer_args(**{"--instances": str(empty), "--method": "mlp"})), "at least 1")
    assert not (tmp_path / "runs").exists()


def test_report_budgets_are_step_counts_not_ranges(tmp_path):
    tmp_path.joinpath("runs").mkdir()
    assert_user_error(run_cli("report", str(tmp_path / "runs"), "--at", "1000-100000"), "'1000-100000'")


def test_zoo_list_skips_and_names_entries_that_fail_the_check(tiny_zoo, tmp_path):
    zoo = tmp_path / "zoo"
    zoo.mkdir()
    src = tiny_zoo["zoo"] / "cartpole-i0-s1.safetensors"
    (zoo / "cartpole-i0-s1.safetensors").write_bytes(src.read_bytes())
    (zoo / "cartpole-i9-s1.safetensors").write_bytes(src.read_bytes())  # renamed: its id says i0
    (zoo / "cartpole-bad.safetensors").write_bytes(b"junk")
    proc = run_cli("zoo", "list", "--zoo", str(zoo), "--json", check=True)
    assert [r["id"] for r in json.loads(proc.stdout)] == ["cartpole-i0-s1"]
    warnings = proc.stderr.strip().splitlines()
    assert len(warnings) == 2 and all(w.startswith("warning: skipped zoo entry") for w in warnings)
    assert "cartpole-bad" in warnings[0] and "does not match its id" in warnings[1]
    plan = run_cli("sweep", "--instances", str(tiny_zoo["cartpole"]), "--targets", "4", "--methods", "multipolar",
                   "--k", "1", "--source-sets", "1", "--zoo", str(zoo), "--dry-run", check=True)
    assert plan.stdout.splitlines()[0].split("\t")[1] == "cartpole-i0-s1" and plan.stderr.count("warning: skipped") == 2


def test_a_run_with_a_relative_zoo_loads_from_anywhere_and_aliases_work(tiny_zoo, tmp_path):
    import shutil

    shutil.copytree(tiny_zoo["zoo"], tmp_path / "myzoo")
    proc = run_cli("transfer", "--instances", str(tiny_zoo["cartpole"]), "--targets", "4", "--methods", "rpl",
                   "--sources", tiny_zoo["sources"][0], "--zoo", "myzoo", "--timesteps", "256", "--seeds", "1",
                   "--runs", "runs", "--set", "n_envs=2", "--set", "batch_size=64", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    (run,) = (tmp_path / "runs").iterdir()
    assert json.loads((run / "config.json").read_text())["zoo"] == str(tmp_path / "myzoo")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    rows = json.loads(run_cli("evaluate", str(run), "--episodes", "1", "--json", cwd=elsewhere, check=True).stdout)
    assert len(rows) == 1


def test_report_counts_a_copied_run_once(tiny_zoo, tmp_path):
    import shutil

    runs = tmp_path / "runs"
    run_cli("transfer", "--instances", str(tiny_zoo["cartpole"]), "--target", "4", "--method", "mlp",
            "--timesteps", "256", "--runs", str(runs / "a"), "--set", "n_envs=2", "--set", "batch_size=64", check=True)
    (run,) = (runs / "a").iterdir()
    shutil.copytree(run, runs / "b" / run.name)
    proc = run_cli("report", str(runs), "--at", "256", "--format", "json", check=True)
    assert json.loads(proc.stdout)[0]["n_runs"] == 1
    assert "1 run(s) found in more than one folder" in proc.stderr
