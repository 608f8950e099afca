"""The Hub side of the zoo: the real huggingface_hub client over real HTTP against a local Hub-compatible
server (`tests/hub_server.py`). CLI tests run `multipolar` in a subprocess with HF_ENDPOINT pointing at
it; in-process tests patch huggingface_hub's constants, which it reads once at import."""

from __future__ import annotations

import pickle
import re
import socket
from pathlib import Path
from urllib.parse import unquote

import numpy as np
import pytest

from multipolar_cli.envs import get_family
from multipolar_cli.errors import UserError
from multipolar_cli.zoo import hub as zoo_hub
from multipolar_cli.zoo.sources import SourceActor
from multipolar_cli.zoo.store import Zoo, env_spaces, load_source, save_source
from tests.conftest import run_cli
from tests.hub_server import HubServer

pytestmark = pytest.mark.xdist_group("test_hub")  # on one xdist worker: the module's Hub server, made once

REPO = "test-org/cartpole-sources"


def build_zoo(root: Path, seed: int = 0) -> dict[str, Path]:
    """Three small entries with random weights: two CartPole (one with observation statistics), one
    Acrobot whose training never finished an episode (no final return)."""
    rng = np.random.default_rng(seed)
    paths = {}
    for family_name, instance, hidden, norm, final in (("cartpole", 0, (8,), False, 187.25),
                                                       ("cartpole", 1, (8, 8), True, 500.0),
                                                       ("acrobot", 0, (8,), False, None)):
        family = get_family(family_name)
        params = {p.name: p.low + (p.high - p.low) * float(rng.uniform()) for p in family.params}
        obs, act = env_spaces(family, params)
        sizes = [obs.shape[0], *hidden, act.n]
        kw = {"obs_mean": rng.normal(size=sizes[0]), "obs_var": rng.uniform(0.5, 2, size=sizes[0])} if norm else {}
        layers = range(len(sizes) - 1)
        actor = SourceActor([rng.normal(size=(sizes[i + 1], sizes[i])).astype(np.float32) for i in layers],
                            [rng.normal(size=sizes[i + 1]).astype(np.float32) for i in layers], "tanh", "argmax", **kw)
        entry_id = f"{family_name}-i{instance}-s{seed + 1}"
        meta = {"id": entry_id, "family": family_name, "env_id": family.env_id,
                "instance": {"id": instance, "params": params, "key": f"k{instance}"}, "algorithm": "ppo",
                "hyperparameters": {"n_steps": 32}, "seed": seed + 1, "timesteps": 2048, "final_return": final,
                "n_train_episodes": 0 if final is None else 40, "observation_space": obs.model_dump(),
                "action_space": act.model_dump()}
        paths[entry_id] = save_source(root, actor, meta)
    return paths


@pytest.fixture(scope="module")
def zoo_files(tmp_path_factory) -> dict[str, Path]:
    return build_zoo(tmp_path_factory.mktemp("zoo"))


@pytest.fixture
def hub(tmp_path):
    with HubServer(tmp_path / "hub-server") as server:
        yield server


@pytest.fixture
def cli_env(monkeypatch, tmp_path, hub) -> Path:
    """The environment `run_cli` passes on: our Hub, a fresh HF_HOME (cache, no token file), our token."""
    for var in ("HF_HUB_OFFLINE", "HF_HUB_CACHE", "HUGGING_FACE_HUB_TOKEN", "HF_TOKEN_PATH",
                "HF_HUB_DISABLE_PROGRESS_BARS"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HF_ENDPOINT", hub.url)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf-home"))
    monkeypatch.setenv("HF_TOKEN", hub.token)
    return tmp_path / "hf-home" / "hub"


@pytest.fixture
def inproc(monkeypatch, tmp_path, hub) -> Path:
    """huggingface_hub in this process pointed at our Hub (its constants are read at import)."""
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "ENDPOINT", hub.url)
    monkeypatch.setattr(constants, "HUGGINGFACE_CO_URL_TEMPLATE", hub.url + "/{repo_id}/resolve/{revision}/{filename}")
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hf-cache"))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", False)
    monkeypatch.setattr(constants, "HF_TOKEN_PATH", str(tmp_path / "no-token-file"))
    monkeypatch.setattr(constants, "AGENT_HARNESSES_PATH", str(tmp_path / "agent-harnesses.json"), raising=False)
    monkeypatch.delenv("HUGGING_FACE_HUB_TOKEN", raising=False)
    monkeypatch.setenv("HF_TOKEN", hub.token)
    return tmp_path / "hf-cache"


def entries(paths) -> list:
    return [load_source(p) for p in paths]


def one_line_error(proc, *needles: str) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def zoo_bytes(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.glob("*.safetensors"))}


# push and pull -----------------------------------------------------------------------------------------------


def test_push_then_pull_round_trips_bit_identical_entries(tmp_path, hub, cli_env, zoo_files):
    zoo = next(iter(zoo_files.values())).parent
    ids = sorted(zoo_files)
    push = run_cli("zoo", "push", ",".join(ids), "--repo", REPO, "--zoo", str(zoo))
    assert push.returncode == 0, push.stderr
    url, commit = push.stdout.split()[0], push.stdout.split()[-1]
    assert url == f"{hub.url}/{REPO}" and commit == hub.head(REPO)
    for i in ids:  # on the Hub, byte for byte what the zoo holds
        assert hub.file_bytes(REPO, f"{i}.safetensors") == zoo_files[i].read_bytes()

    hub.clear_log()
    out = tmp_path / "pulled"
    pull = run_cli("zoo", "pull", REPO, "--zoo", str(out))
    assert pull.returncode == 0, pull.stderr
    assert zoo_bytes(out) == {f"{i}.safetensors": zoo_files[i].read_bytes() for i in ids}
    assert f"commit {commit}" in pull.stdout and pull.stdout.count("imported ") == 3
    fetched = [p for p in hub.requests("GET") if "/resolve/" in p]
    assert sorted(Path(p).name for p in fetched) == [f"{i}.safetensors" for i in ids]  # no README, .gitattributes
    assert [e.meta.id for e in Zoo(out).entries()] == ids


def test_model_card_carries_the_metadata(tmp_path, hub, inproc, zoo_files):
    from huggingface_hub import ModelCard, hf_hub_download

    first, second = entries(list(zoo_files.values())[:2]), entries(list(zoo_files.values())[2:])
    _, c1 = zoo_hub.push(first, REPO)
    _, c2 = zoo_hub.push(second, REPO)  # a later push: the card then lists every entry of the repo
    assert c1 != c2 and hub.head(REPO) == c2
    card = ModelCard.load(hf_hub_download(REPO, "README.md", revision=c2))
    data = card.data
    assert data.library_name == "multipolar"
    assert {"reinforcement-learning", "deep-reinforcement-learning", "multipolar", "CartPole-v1",
            "Acrobot-v1"} <= set(data.tags)
    metas = {e.meta.id: e.meta for e in first + second}
    results = {r.dataset_config: r for r in data.eval_results}
    assert set(results) == {i for i, m in metas.items() if m.final_return is not None}  # acrobot: no return yet
    for i, r in results.items():
        m = metas[i]
        assert (r.task_type, r.dataset_type, r.metric_type) == ("reinforcement-learning", m.env_id, "mean_reward")
        assert r.metric_value == m.final_return
        assert {k: r.dataset_args[k] for k in m.instance.params} == m.instance.params
    for i, m in metas.items():  # the table: one row per entry, with its content hash
        row = next(line for line in card.text.splitlines() if line.startswith(f"| `{i}`"))
        assert m.env_id in row and m.instance.physics in row and m.content_hash[:19] in row
        assert f"{m.timesteps:,}" in row
    assert f"multipolar zoo pull {REPO}" in card.text and f"--sources hf:{REPO}/" in card.text
    # pushing the same entries again changes nothing: no new commit
    assert zoo_hub.push(second, REPO)[1] == c2


def test_tampered_file_is_refused_and_nothing_written(tmp_path, hub, inproc, cli_env, zoo_files):
    zoo_hub.push(entries(zoo_files.values()), REPO)
    # someone edits an entry's final return on the Hub without re-hashing it (same length, valid file)
    name = "cartpole-i1-s1.safetensors"
    hub.tamper(REPO, name, lambda b: re.sub(rb'(final_return\\":)5', rb"\g<1>9", b, count=1))
    assert hub.file_bytes(REPO, name) != zoo_files["cartpole-i1-s1"].read_bytes()
    out = tmp_path / "pulled"
    line = one_line_error(run_cli("zoo", "pull", REPO, "--zoo", str(out)), "cartpole-i1-s1", "content hash mismatch")
    assert REPO in line
    assert not out.exists() or not any(out.iterdir())  # not even the intact entries


def test_pickle_in_the_repo_is_never_fetched(tmp_path, hub, inproc, cli_env, zoo_files):
    zoo_hub.push(entries(zoo_files.values()), REPO)

    class Boom:
        def __reduce__(self):
            return (print, ("unpickled!",))

    hub.add_file(REPO, "model.pkl", pickle.dumps(Boom()))
    hub.add_file(REPO, "policy/weights.pkl", pickle.dumps({"w": 1}))
    hub.clear_log()
    out = tmp_path / "pulled"
    proc = run_cli("zoo", "pull", REPO, "--zoo", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "unpickled!" not in proc.stdout + proc.stderr
    assert len(zoo_bytes(out)) == 3
    assert not [p for p in hub.requests() if p.endswith(".pkl")]
    assert not list(cli_env.rglob("*.pkl"))  # not in the Hub cache either


def test_offline_mode_reads_the_cache_and_fails_cleanly_when_not_cached(tmp_path, monkeypatch, hub, inproc, cli_env,
                                                                          zoo_files):
    _, commit = zoo_hub.push(entries(zoo_files.values()), REPO)
    assert run_cli("zoo", "pull", REPO, "--zoo", str(tmp_path / "online")).returncode == 0
    hub.clear_log()
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    proc = run_cli("zoo", "pull", REPO, "--zoo", str(tmp_path / "offline"))
    assert proc.returncode == 0, proc.stderr
    assert zoo_bytes(tmp_path / "offline") == zoo_bytes(tmp_path / "online") and f"commit {commit}" in proc.stdout
    assert hub.requests() == []  # not one request
    one_line_error(run_cli("zoo", "pull", "test-org/never-pulled", "--zoo", str(tmp_path / "x")),
                   "HF_HUB_OFFLINE=1", "in the local Hub cache")


def test_offline_mode_in_process(tmp_path, monkeypatch, hub, inproc, zoo_files):
    from huggingface_hub import constants

    _, commit = zoo_hub.push(entries(zoo_files.values()), REPO)
    zoo_hub.snapshot(REPO, commit, ("cartpole-*.safetensors",))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    hub.clear_log()
    folder, got = zoo_hub.snapshot(REPO, commit, ("cartpole-*.safetensors",))
    assert got == commit and len(zoo_hub.matching_files(folder, ("*.safetensors",))) == 2
    with pytest.raises(UserError, match="not wholly"):  # acrobot was never fetched
        zoo_hub.snapshot(REPO, commit, zoo_hub.ZOO_PATTERNS)
    with pytest.raises(UserError, match="HF_HUB_OFFLINE=1 is set, and pushing needs the Hub"):
        zoo_hub.push(entries(zoo_files.values()), REPO)
    assert hub.requests() == []


# failures: one line, exit code 2 --------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["missing repo", "missing revision", "bad token", "dropped connection",
                                  "connection refused"])
def test_failures_give_one_line_and_exit_code_2(tmp_path, monkeypatch, hub, inproc, cli_env, zoo_files, case):
    zoo_hub.push(entries(zoo_files.values()), REPO)
    repo, needles = REPO, ()
    if case == "missing repo":
        repo, needles = "test-org/nope", ("repo test-org/nope not found",)
    elif case == "missing revision":
        repo, needles = f"{REPO}@v9", ("no revision 'v9'",)
    elif case == "bad token":
        monkeypatch.setenv("HF_TOKEN", "hf_wrong_secret_token")
        needles = ("401 unauthorized", "HF_TOKEN")
    elif case == "dropped connection":
        hub.drop(r"^/api/models/")
        needles = ("connection to", "dropped")
    else:
        with socket.socket() as s:  # a port nothing listens on
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        monkeypatch.setenv("HF_ENDPOINT", f"http://127.0.0.1:{port}")
        needles = (f"cannot connect to http://127.0.0.1:{port}",)
    out = tmp_path / "pulled"
    proc = run_cli("zoo", "pull", repo, "--zoo", str(out))
    one_line_error(proc, *needles)
    assert "hf_wrong_secret_token" not in proc.stdout + proc.stderr and hub.token not in proc.stdout + proc.stderr
    assert not out.exists() or not any(out.iterdir())


def test_push_without_a_token_is_refused_with_a_hint(tmp_path, monkeypatch, hub, cli_env, zoo_files):
    monkeypatch.delenv("HF_TOKEN")
    zoo = next(iter(zoo_files.values())).parent
    one_line_error(run_cli("zoo", "push", "cartpole-i0-s1", "--repo", REPO, "--zoo", str(zoo)),
                   "401", "no Hub token is set")
    assert not hub.store.exists(REPO)


# the library API the source resolver calls ---------------------------------------------------------------------


def test_snapshot_fetches_only_matching_files_at_a_pinned_commit(hub, inproc, zoo_files):
    _, first = zoo_hub.push(entries(list(zoo_files.values())[:1]), REPO)
    zoo_hub.push(entries(list(zoo_files.values())[1:]), REPO)
    hub.clear_log()
    folder, commit = zoo_hub.snapshot(REPO, None, ("cartpole-i1-s1.safetensors",))
    assert commit == hub.head(REPO) and folder.name == commit
    assert [p.name for p in zoo_hub.matching_files(folder, ("*",))] == ["cartpole-i1-s1.safetensors"]
    assert [Path(p).name for p in hub.requests("GET") if "/resolve/" in p] == ["cartpole-i1-s1.safetensors"]
    # an older commit does not have it; it has the first entry, bit-identical
    with pytest.raises(UserError, match="has no files matching cartpole-i1-s1"):
        zoo_hub.snapshot(REPO, first, ("cartpole-i1-s1.safetensors",))
    folder, commit = zoo_hub.snapshot(REPO, first, zoo_hub.ZOO_PATTERNS)
    assert commit == first
    assert zoo_bytes(folder) == {"cartpole-i0-s1.safetensors": zoo_files["cartpole-i0-s1"].read_bytes()}
    hub.tag(REPO, "v1", first)
    assert zoo_hub.snapshot(REPO, "v1", zoo_hub.ZOO_PATTERNS)[1] == first


def test_fetch_takes_file_names_as_names_not_patterns(hub, inproc, zoo_files):
    """A repo's `[a].zip` is that file: as a pattern it would match `a.zip` (or nothing)."""
    zoo_hub.push(entries(list(zoo_files.values())[:1]), REPO)
    hub.add_file(REPO, "[a].zip", b"the bracketed one")
    hub.add_file(REPO, "a.zip", b"the plain one")
    hub.add_file(REPO, "b*.zip", b"a star")
    hub.add_file(REPO, "bb.zip", b"not wanted")
    hub.clear_log()
    folder, _ = zoo_hub.fetch(REPO, None, ["[a].zip", "b*.zip"])
    assert (folder / "[a].zip").read_bytes() == b"the bracketed one"
    assert (folder / "b*.zip").read_bytes() == b"a star"
    fetched = sorted(unquote(Path(p).name) for p in hub.requests("GET") if "/resolve/" in p)
    assert fetched == ["[a].zip", "b*.zip"]
    with pytest.raises(UserError, match=r"has no file named \[c\]\.zip$"):  # as named, not as its escaped pattern
        zoo_hub.fetch(REPO, None, ["[c].zip"])


def test_list_files_online_and_from_the_cache(monkeypatch, hub, inproc, zoo_files):
    from huggingface_hub import constants

    _, commit = zoo_hub.push(entries(zoo_files.values()), REPO)
    hub.add_file(REPO, "extra/model.pkl", b"not fetched")
    files, head = zoo_hub.list_files(REPO, None)
    assert head == hub.head(REPO) != commit
    assert files == sorted([".gitattributes", "README.md", "extra/model.pkl", *(f"{i}.safetensors" for i in zoo_files)])
    assert zoo_hub.list_files(REPO, commit) == ([f for f in files if f != "extra/model.pkl"], commit)
    assert not [p for p in hub.requests() if "/resolve/" in p]  # listing downloads nothing
    zoo_hub.snapshot(REPO, head, zoo_hub.ZOO_PATTERNS)  # as the resolver does: a file list, then the files
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    hub.clear_log()
    assert zoo_hub.list_files(REPO, None) == (files, head) == zoo_hub.list_files(REPO, "main")
    with pytest.raises(UserError, match="HF_HUB_OFFLINE=1 is set"):
        zoo_hub.list_files(REPO, "0" * 40)  # a commit never seen
    with pytest.raises(UserError, match="HF_HUB_OFFLINE=1 is set, and .* is not .* in the local Hub cache"):
        zoo_hub.list_files(REPO, "v2")
    assert hub.requests() == []


def test_pull_returns_the_commit_and_refuses_existing_entries(tmp_path, hub, inproc, zoo_files):
    _, commit = zoo_hub.push(entries(zoo_files.values()), REPO)
    paths, got = zoo_hub.pull(REPO, None, tmp_path / "z")
    assert got == commit and sorted(p.name for p in paths) == sorted(f"{i}.safetensors" for i in zoo_files)
    with pytest.raises(UserError, match="already exists"):
        zoo_hub.pull(REPO, None, tmp_path / "z")
    assert zoo_hub.pull(REPO, commit, tmp_path / "z", overwrite=True)[1] == commit


def test_a_connection_dropped_mid_download_is_resumed_or_refused(tmp_path, monkeypatch, hub, inproc, zoo_files):
    import time

    from huggingface_hub import constants

    zoo_hub.push(entries(zoo_files.values()), REPO)
    hub.drop(r"/resolve/.*cartpole-i1-s1\.safetensors$", method="GET", times=1)  # one cut: the client retries
    zoo_hub.pull(REPO, None, tmp_path / "z")
    assert zoo_bytes(tmp_path / "z") == {p.name: p.read_bytes() for p in zoo_files.values()}
    assert sum(e["dropped"] for e in hub.log) == 1
    # cut every time: after its retries (their 1 s waits skipped here) the client gives up, and we say so
    monkeypatch.setattr(time, "sleep", lambda s: None)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "fresh-cache"))
    hub.drop(r"/resolve/.*acrobot-i0-s1\.safetensors$", method="GET")
    with pytest.raises(UserError, match=r"^hub: the connection to .* was dropped"):
        zoo_hub.pull(REPO, None, tmp_path / "z2", overwrite=True)
    assert not (tmp_path / "z2").exists()


def test_oversized_files_are_refused_before_any_download(monkeypatch, hub, inproc, zoo_files):
    zoo_hub.push(entries(zoo_files.values()), REPO)
    monkeypatch.setattr(zoo_hub, "MAX_FILE_BYTES", 1000)
    hub.clear_log()
    with pytest.raises(UserError, match="more than the 1,000 a zoo file may have"):
        zoo_hub.snapshot(REPO, None, zoo_hub.ZOO_PATTERNS)
    assert not [p for p in hub.requests() if "/resolve/" in p]


def test_private_push_to_an_existing_public_repo_is_refused(hub, inproc, zoo_files):
    zoo_hub.push(entries(list(zoo_files.values())[:1]), REPO)
    head = hub.head(REPO)
    with pytest.raises(UserError, match="already exists and is public"):
        zoo_hub.push(entries(list(zoo_files.values())[1:]), REPO, private=True)
    assert hub.head(REPO) == head
    zoo_hub.push(entries(list(zoo_files.values())[1:]), "test-org/private-sources", private=True)
    assert hub.store.repo("test-org/private-sources")["private"]


@pytest.mark.parametrize("text,expected", [("org/name", ("org/name", None)), ("org/name@main", ("org/name", "main")),
                                           ("a-b/c.d_e@refs/pr/1", ("a-b/c.d_e", "refs/pr/1")),
                                           (" org/name@" + "a" * 40, ("org/name", "a" * 40))])
def test_parse_repo(text, expected):
    assert zoo_hub.parse_repo(text) == expected


@pytest.mark.parametrize("text", ["name", "a/b/c", "org/", "/name", "org/na me", "org/-name", "org/na--me",
                                  "org/name@", "org/name@../x", "org/name@a b", "hf:org/name"])
def test_parse_repo_refuses_malformed_ids(text):
    with pytest.raises(UserError):
        zoo_hub.parse_repo(text)
