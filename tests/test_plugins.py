"""Environment families as plugins: the example package installed for real, every command on it,
`envs check`, and plugins that fail in each way a user's can, next to families that keep working."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from multipolar_cli.envs import BUILTIN, GROUP, PLUGINS_VAR, Registration, Registry, discover
from multipolar_cli.errors import UserError
from tests.conftest import run_cli
from tests.test_cli import assert_user_error

pytestmark = pytest.mark.xdist_group("test_plugins")  # on one xdist worker: the plugin packages it pip-installs, once

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "multipolar-pendulum"


def pip_install(source: Path, target: Path) -> None:
    """A real install into `target` (not the shared environment), offline: the build backend is the
    test extra's hatchling, and the dependencies are multipolar's own."""
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                           "--no-index", "--disable-pip-version-check", "--target", str(target), str(source)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr


def with_path(*paths: Path) -> dict[str, str]:
    """Environment for run_cli: `paths` first on PYTHONPATH (importlib.metadata finds their entry points)."""
    inherited = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    return {"PYTHONPATH": os.pathsep.join([*map(str, paths), *inherited]), PLUGINS_VAR: ""}


@pytest.fixture(scope="session")
def pendulum(tmp_path_factory) -> dict[str, str]:
    target = tmp_path_factory.mktemp("site-pendulum")
    pip_install(EXAMPLE, target)
    assert (target / "multipolar_pendulum-0.1.0.dist-info" / "entry_points.txt").is_file()
    return with_path(target)


# ----------------------------------------------------------------------------------------------
# the built-ins are registered as plugins are


def test_builtin_entry_points_are_the_builtin_table():
    tomllib = pytest.importorskip("tomllib")
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"][GROUP]
    assert list(declared.items()) == list(BUILTIN.items())
    from importlib.metadata import PackageNotFoundError, distribution

    try:
        installed = [(ep.name, ep.value) for ep in distribution("multipolar").entry_points if ep.group == GROUP]
    except PackageNotFoundError:
        installed = []
    if installed:  # pip-installed (CI: -e .): the registry reads these; a stale install shows here
        assert sorted(installed) == sorted(BUILTIN.items())  # installers may write them sorted
    builtins = [(r.name, r.ref) for r in discover() if r.builtin]
    assert builtins == list(BUILTIN.items())  # from the entry points, or the table where they are absent


def test_a_builtin_lookup_imports_no_plugin_and_no_pybullet(pendulum, tmp_path):
    (tmp_path / "loud_plugin.py").write_text("raise SystemExit('imported')\n")
    code = ("import sys\nfrom multipolar_cli.envs import get_family\nget_family('cartpole').make("
            "{'length': 0.5, 'force': 10, 'gravity': 9.8, 'pole_mass': 0.1, 'cart_mass': 1})\n"
            "print(sorted(m for m in ('pybullet', 'multipolar_pendulum', 'loud_plugin') if m in sys.modules))\n")
    env = {**os.environ, **with_path(tmp_path, *pendulum["PYTHONPATH"].split(os.pathsep)),
           PLUGINS_VAR: "loud_plugin:FAMILY"}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


# ----------------------------------------------------------------------------------------------
# the example package, through every command


def test_envs_lists_the_plugin_after_the_builtins(pendulum):
    listing = json.loads(run_cli("envs", "--json", env=pendulum, check=True).stdout)
    assert [e["env"] for e in listing] == [*BUILTIN, "pendulum"]
    p = listing[-1]
    assert p["env_id"] == "Pendulum-v1" and p["algorithm"] == "sac" and list(p["params"]) == ["m", "l", "g", "max_torque"]
    assert p["plugin"] == {"ref": "multipolar_pendulum:FAMILY", "from": "multipolar-pendulum 0.1.0", "preset_error": None}
    assert all("plugin" not in e for e in listing[:-1])
    proc = run_cli("envs", env=pendulum, check=True)
    assert "pendulum: Pendulum-v1, SAC, plugin from multipolar-pendulum 0.1.0" in proc.stdout
    assert "max_torque" in proc.stdout and proc.stderr == ""


def test_envs_check_finds_every_pendulum_parameter_effective(pendulum):
    proc = run_cli("envs", "check", "pendulum", "--steps", "80", "--json", env=pendulum)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert [(p["name"], p["effective"]) for p in result["params"]] == [
        ("m", True), ("l", True), ("g", True), ("max_torque", True)]
    assert all(p["max_obs_diff"] > 1e-3 for p in result["params"])
    assert result["ok"] and result["deterministic"] and result["isolated"] and result["preset_error"] is None
    table = run_cli("envs", "check", "pendulum", "--steps", "40", env=pendulum, check=True).stdout
    assert table.count("effective") == 4 and "NO EFFECT" not in table


def test_every_command_on_the_plugin_family(pendulum, tmp_path):
    inst, zoo, runs = tmp_path / "p.json", tmp_path / "zoo", tmp_path / "runs"
    tiny = ["--set", "learning_starts=50", "--set", "batch_size=32", "--set", "net_arch=[16,16]",
            "--set", "buffer_size=1000"]
    run_cli("sample-envs", "pendulum", "-n", "4", "--seed", "2", "-o", str(inst), "--range", "m=0.8:1.2",
            env=pendulum, check=True)
    sampled = json.loads(inst.read_text())
    assert sampled["family"] == "pendulum" and sampled["ranges"]["m"] == {"low": 0.8, "high": 1.2}
    assert all(0.8 <= i["params"]["m"] <= 1.2 and 1.5 <= i["params"]["max_torque"] <= 2.5
               for i in sampled["instances"])

    run_cli("train-source", "--instances", str(inst), "--ids", "0,1", "--timesteps", "200", "--zoo", str(zoo),
            *tiny, env=pendulum, check=True)
    listed = json.loads(run_cli("zoo", "list", "--env", "pendulum", "--zoo", str(zoo), "--json", env=pendulum,
                                check=True).stdout)
    assert [r["id"] for r in listed] == ["pendulum-i0-s1", "pendulum-i1-s1"]
    shown = json.loads(run_cli("zoo", "show", "pendulum-i0-s1", "--zoo", str(zoo), env=pendulum, check=True).stdout)
    assert shown["env_id"] == "Pendulum-v1" and shown["algorithm"] == "sac"
    assert shown["action_space"]["low"] == [-1.0] and shown["action_space"]["high"] == [1.0]  # every instance's
    (ev,) = json.loads(run_cli("zoo", "evaluate", "pendulum-i0-s1", "--zoo", str(zoo), "--episodes", "1",
                               "--instances", str(inst), "--target", "3", "--json", env=pendulum, check=True).stdout)
    assert ev["evaluated_on"] == "instance 3" and ev["source_mean"] < 0  # Pendulum's rewards are costs

    proc = run_cli("transfer", "--instances", str(inst), "--target", "3", "--sources", "pendulum-i0-s1,pendulum-i1-s1",
                   "--method", "mlp,multipolar", "--timesteps", "200", "--zoo", str(zoo), "--runs", str(runs), "-j", "2",
                   *tiny, env=pendulum)  # -j 2: worker processes find the plugin too
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(run_cli("report", str(runs), "--at", "200", "--format", "json", env=pendulum,
                              check=True).stdout)
    assert {(r["env"], r["method"], r["K"], r["n_runs"]) for r in rows} == {("pendulum", "mlp", 0, 1),
                                                                           ("pendulum", "multipolar", 2, 1)}
    (run,) = runs.glob("pendulum-multipolar-k2-i3-s1-*")
    (evaluated,) = json.loads(run_cli("evaluate", str(run), "--episodes", "1", "--json", env=pendulum,
                                      check=True).stdout)
    assert evaluated["env"] == "pendulum" and evaluated["episodes"] == 1

    plan = run_cli("sweep", "--instances", str(inst), "--targets", "2,3", "--methods", "mlp,multipolar", "--k", "2",
                   "--source-sets", "1", "--seeds", "1", "--zoo", str(zoo), "--runs", str(runs), "--timesteps", "200",
                   *tiny, "--dry-run", env=pendulum, check=True).stdout.splitlines()
    assert sorted(line.split("\t")[0].rsplit("-", 1)[0] for line in plan) == [
        "pendulum-mlp-k0-i2-s1", "pendulum-mlp-k0-i3-s1", "pendulum-multipolar-k2-i2-s1",
        "pendulum-multipolar-k2-i3-s1"]
    # the plugin uninstalled: its files give one line
    assert_user_error(run_cli("train-source", "--instances", str(inst), "--ids", "0", "--zoo", str(zoo)),
                      "unknown env 'pendulum'")


def test_a_module_named_in_the_environment_variable_is_a_family_too(tmp_path):
    env = {**with_path(EXAMPLE), PLUGINS_VAR: "multipolar_pendulum:FAMILY"}  # the source folder, not installed
    listing = json.loads(run_cli("envs", "--json", env=env, check=True).stdout)
    assert listing[-1]["env"] == "pendulum" and listing[-1]["plugin"]["from"] == PLUGINS_VAR
    run_cli("sample-envs", "pendulum", "-n", "2", "-o", str(tmp_path / "p.json"), env=env, check=True)


# ----------------------------------------------------------------------------------------------
# plugins that fail: one line each, naming the plugin; the other families keep working

BROKEN_PYPROJECT = """\
[build-system]
requires = ["hatchling>=1.21"]
build-backend = "hatchling.build"

[project]
name = "broken-plugins"
version = "0.3.0"

[project.entry-points."multipolar.envs"]
ghost = "broken_plugins.missing:FAMILY"
malformed = "broken_plugins.families:MALFORMED"
cartpole = "broken_plugins.families:IMPOSTOR"
misnamed = "broken_plugins.families:INERT"
inert = "broken_plugins.families:INERT"
leaky = "broken_plugins.families:LEAKY"
badpreset = "broken_plugins.families:BAD_PRESET"

[tool.hatch.build.targets.wheel]
packages = ["broken_plugins"]
"""

BROKEN_FAMILIES = '''\
"""Mistakes a plugin author makes, each in a family that is otherwise fine."""
import dataclasses

import gymnasium as gym

from multipolar_cli.envs import EnvFamily, Param
from multipolar_cli.envs import acrobot, cartpole

MALFORMED = dataclasses.replace(cartpole.FAMILY, name="malformed",
                                params=(Param("length", 2.0, 1.0, "low above high"),))
IMPOSTOR = dataclasses.replace(cartpole.FAMILY, params=cartpole.PARAMS[:1])  # takes the built-in's name


def naive_pendulum(env, params):
    """Pendulum-v1's attributes set, its action space left at Box(-2, 2): max_torque only clips."""
    u = env.unwrapped
    u.m, u.l, u.g, u.max_torque = params["m"], params["l"], params["g"], params["max_torque"]
    return env


INERT = EnvFamily(
    name="inert", env_id="Pendulum-v1", apply=naive_pendulum, algorithm="sac",
    params=(Param("m", 0.5, 1.5, "mass"), Param("l", 0.5, 1.5, "length"), Param("g", 8.0, 12.0, "gravity"),
            Param("max_torque", 1.5, 2.5, "torque bound")),
    preset={"algorithm": "sac", "timesteps": 1000, "n_envs": 1, "learning_rate": 1e-3, "buffer_size": 1000,
            "learning_starts": 100, "batch_size": 32, "tau": 0.005, "gamma": 0.99, "train_freq": 1,
            "gradient_steps": 1, "net_arch": [16], "activation": "relu", "normalize_obs": False,
            "normalize_reward": False},
)
INERT_TWIN = dataclasses.replace(INERT, notes="another object with the same name")


def leaky_acrobot(env, params):
    """Acrobot's masses are class attributes: set on the class, every instance in the process gets them."""
    type(env.unwrapped).LINK_MASS_1 = params["mass_1"]
    return env


LEAKY = dataclasses.replace(acrobot.FAMILY, name="leaky", apply=leaky_acrobot, params=acrobot.PARAMS[2:3])
BAD_PRESET = dataclasses.replace(cartpole.FAMILY, name="badpreset", preset={**cartpole.PRESET, "gamma": 1.5})
'''


@pytest.fixture(scope="session")
def broken(tmp_path_factory) -> dict[str, str]:
    src = tmp_path_factory.mktemp("broken-src")
    (src / "pyproject.toml").write_text(BROKEN_PYPROJECT)
    (src / "broken_plugins").mkdir()
    (src / "broken_plugins" / "__init__.py").write_text("")
    (src / "broken_plugins" / "missing.py").write_text("import multipolar_no_such_module  # noqa: F401\n")
    (src / "broken_plugins" / "families.py").write_text(BROKEN_FAMILIES)
    target = tmp_path_factory.mktemp("site-broken")
    pip_install(src, target)
    return with_path(target)


def one_line_warnings(stderr: str) -> list[str]:
    lines = [l for l in stderr.splitlines() if l.strip()]
    assert all(l.startswith("warning: ") for l in lines), stderr
    return lines


def test_broken_plugins_are_named_in_one_line_each_and_the_builtins_keep_working(broken, tmp_path):
    listed = run_cli("envs", "--json", env=broken)
    assert listed.returncode == 0, listed.stderr
    names = [e["env"] for e in json.loads(listed.stdout)]
    assert names == [*BUILTIN, "badpreset", "inert", "leaky"]
    warnings = one_line_warnings(listed.stderr)
    assert len(warnings) == 5, warnings
    origin = "from broken-plugins 0.3.0"
    # listed, as training would refuse it: its preset named in the listing, the JSON and a warning
    (line,) = [w for w in warnings if "'badpreset'" in w]
    assert "has an invalid preset: gamma" in line and origin in line
    plugins = {e["env"]: e["plugin"] for e in json.loads(listed.stdout) if "plugin" in e}
    assert "gamma" in plugins["badpreset"]["preset_error"] and plugins["inert"]["preset_error"] is None
    table = run_cli("envs", env=broken, check=True).stdout  # (a title wraps at the table's width)
    assert table.count("INVALID PRESET") == 1 and table.index("badpreset:") < table.index("INVALID PRESET")
    expected = {
        "ghost": "cannot be imported: ModuleNotFoundError: No module named 'multipolar_no_such_module'",
        "malformed": "is not a valid env family: parameter length: low 2.0 exceeds high 1.0",
        "cartpole": "ignored, 'cartpole' is a built-in family's name",
        "misnamed": "is not a valid env family: the family is named 'inert', but registered as 'misnamed'",
    }
    for name, what in expected.items():
        (line,) = [w for w in warnings if f"env plugin {name!r}" in w]
        assert origin in line and line.endswith(what), line
    assert "Traceback" not in run_cli("envs", env=broken, check=True).stderr

    # using one: the same line as an error, nothing written
    out = tmp_path / "x.json"
    for name in ("ghost", "malformed", "misnamed"):
        proc = run_cli("sample-envs", name, "-n", "2", "-o", str(out), env=broken)
        assert_user_error(proc, f"env plugin {name!r} (broken_plugins.")
        assert expected[name] in proc.stderr and not out.exists()
    # the built-in name means the built-in family
    run_cli("sample-envs", "cartpole", "-n", "2", "-o", str(out), env=broken, check=True)
    assert len(json.loads(out.read_text())["ranges"]) == 5

    # a preset that fails validation: refused before training, naming the plugin
    bad = tmp_path / "bad.json"
    run_cli("sample-envs", "badpreset", "-n", "2", "-o", str(bad), env=broken, check=True)
    assert_user_error(run_cli("train-source", "--instances", str(bad), "--ids", "0", "--zoo", str(tmp_path / "zoo"),
                              env=broken),
                      "env plugin 'badpreset' (broken_plugins.families:BAD_PRESET, from broken-plugins 0.3.0) has "
                      "an invalid preset: gamma")
    assert not (tmp_path / "zoo").exists()


def test_envs_check_reports_a_parameter_without_effect_and_shared_state(broken):
    proc = run_cli("envs", "check", "inert", "--steps", "60", "--json", env=broken)
    assert proc.returncode == 1, proc.stderr
    result = json.loads(proc.stdout)
    effects = {p["name"]: (p["effective"], p["max_obs_diff"]) for p in result["params"]}
    assert effects["max_torque"] == (False, 0.0)
    assert all(effects[n][0] for n in ("m", "l", "g"))
    assert not result["ok"] and result["deterministic"] and result["isolated"]
    table = run_cli("envs", "check", "inert", "--steps", "60", env=broken)
    assert table.returncode == 1 and "NO EFFECT" in table.stdout
    assert table.stderr.strip() == "inert: check failed (no effect: max_torque)"

    leaky = run_cli("envs", "check", "leaky", "--steps", "60", "--json", env=broken)
    assert leaky.returncode == 1, leaky.stderr
    result = json.loads(leaky.stdout)
    assert [p["effective"] for p in result["params"]] == [True]
    assert not result["isolated"] and result["isolation_max_obs_diff"] > 0

    bad = run_cli("envs", "check", "badpreset", "--steps", "20", "--json", env=broken)
    assert bad.returncode == 1 and "invalid preset: gamma" in json.loads(bad.stdout)["preset_error"]


def test_names_claimed_twice_and_variable_plugins_that_fail(broken, tmp_path):
    env = {**broken, PLUGINS_VAR: "multipolar_no_such_pkg.fam:FAMILY, broken_plugins.families:INERT_TWIN,"
                                  "broken_plugins.families:INERT"}  # the last: the installed one again, harmless
    listed = run_cli("envs", "--json", env=env)
    assert listed.returncode == 0, listed.stderr
    assert [e["env"] for e in json.loads(listed.stdout)] == [*BUILTIN, "badpreset", "leaky"]
    warnings = one_line_warnings(listed.stderr)
    assert any(w.endswith(f"env plugin (multipolar_no_such_pkg.fam:FAMILY, from {PLUGINS_VAR}) cannot be imported: "
                          "ModuleNotFoundError: No module named 'multipolar_no_such_pkg'") for w in warnings), warnings
    assert_user_error(run_cli("sample-envs", "inert", "-n", "2", "-o", str(tmp_path / "i.json"), env=env),
                      "env family name 'inert' is registered twice, by env plugin 'inert' "
                      "(broken_plugins.families:INERT, from broken-plugins 0.3.0) and env plugin 'inert' "
                      f"(broken_plugins.families:INERT_TWIN, from {PLUGINS_VAR}): remove one")
    unknown = run_cli("sample-envs", "pendulum", "-n", "2", "-o", str(tmp_path / "p.json"), env=env)
    assert_user_error(unknown, "unknown env 'pendulum' (known: cartpole,")
    assert "multipolar_no_such_pkg" in unknown.stderr  # the plugin that may have been meant
    run_cli("sample-envs", "acrobot", "-n", "2", "-o", str(tmp_path / "a.json"), env=env, check=True)


# ----------------------------------------------------------------------------------------------
# the registry itself, in process

def test_registry_rules():
    regs = [Registration("multipolar_cli.envs.cartpole:FAMILY", "built-in", "cartpole"),
            Registration("multipolar_cli.envs.acrobot:FAMILY", "pkg 1.0", "cartpole"),  # ignored: built-in name
            Registration("multipolar_cli.envs.acrobot:FAMILY", "pkg 1.0", "acrobot"),
            Registration("multipolar_cli.envs.acrobot:FAMILY", PLUGINS_VAR),  # the same object again
            Registration("multipolar_cli.envs.acrobot", PLUGINS_VAR)]  # not a module:NAME reference
    reg = Registry(regs)
    assert "cartpole" in reg and "acrobot" in reg and "ant" not in reg
    assert reg["cartpole"].name == "cartpole" and reg["acrobot"].name == "acrobot"
    assert list(reg) == ["cartpole", "acrobot"] and len(reg) == 2
    problems = reg.problems()
    assert len(problems) == 2
    assert any("ignored, 'cartpole' is a built-in family's name" in p for p in problems)
    assert any("is not a module:NAME reference" in p for p in problems)
    with pytest.raises(KeyError):
        reg["ant"]
    wrong = Registry([Registration("multipolar_cli.envs.bullet:ANT", "pkg 2.0", "hopper")])
    with pytest.raises(UserError, match=r"^env plugin 'hopper' \(multipolar_cli.envs.bullet:ANT, from pkg 2.0\) "
                                        r"is not a valid env family: the family is named 'ant'"):
        wrong["hopper"]
    assert wrong.usable() == []


def test_validation_of_a_table():
    import dataclasses

    from multipolar_cli.envs import Param, validate_family
    from multipolar_cli.envs.cartpole import FAMILY

    def problem(**change) -> str:
        with pytest.raises(ValueError) as e:
            validate_family(dataclasses.replace(FAMILY, **change))
        return str(e.value)

    assert validate_family(FAMILY) is FAMILY
    assert "listed twice" in problem(params=FAMILY.params + FAMILY.params[:1])
    assert "outside the admissible" in problem(params=(Param("length", -1.0, 1.0, "negative"),))
    assert "not an identifier" in problem(params=(Param("pole length", 0.1, 1.0, "a space"),))
    assert "algorithm 'dqn'" in problem(algorithm="dqn")
    assert "preset must be a mapping whose algorithm is 'sac'" in problem(algorithm="sac")
    assert "name 'Cart Pole'" in problem(name="Cart Pole")
    assert "non-empty" in problem(params=())
    assert "not a function" in problem(apply=None)
    assert "not a multipolar_cli.envs.EnvFamily" in str(pytest.raises(ValueError, validate_family, {"name": "x"}).value)
