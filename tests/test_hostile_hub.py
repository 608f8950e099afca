"""Pulls from a hostile or broken Hub: the test server with per-repo lies (a listing that disagrees with the
tree, missing or understated sizes, bad JSON, hostile file names, failing file requests). Every case is one
error line with exit code 2, and nothing beyond what was checked is downloaded."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests import hub_server as hs
from tests.conftest import run_cli
from tests.test_hub import build_zoo

pytestmark = pytest.mark.xdist_group("test_hub")

ENTRY = "cartpole-i0-s1.safetensors"


class _Hostile(hs._Handler):
    """`self.hub.hostile[repo_id]`: {"info_raw": bytes, "sizes": {name: size or None}, "extra_siblings": [...],
    "file_status": {name: status}}."""

    def _conf(self, repo_id):
        return self.hub.hostile.get(repo_id, {})

    def _info(self, repo_id, revision, query):
        c = self._conf(repo_id)
        if "info_raw" in c:
            return 200, {"Content-Type": "application/json"}, c["info_raw"]
        status, headers, payload = super()._info(repo_id, revision, query)
        data = json.loads(payload)
        data["siblings"] = [s for s in data["siblings"] if s["rfilename"] not in c.get("hide", ())]
        for s in data["siblings"]:
            if s["rfilename"] in c.get("sizes", {}):
                size = c["sizes"][s["rfilename"]]
                s.pop("size", None) if size is None else s.update(size=size)
        data["siblings"].extend(c.get("extra_siblings", []))
        return status, headers, json.dumps(data).encode()

    def _resolve(self, method, repo_id, revision, path):
        status = self._conf(repo_id).get("file_status", {}).get(path)
        if status:
            raise hs.HubError(status, "boom", None, {"X-Repo-Commit": self.hub.store.resolve(repo_id, revision)})
        return super()._resolve(method, repo_id, revision, path)


@pytest.fixture
def hub(tmp_path, monkeypatch):
    server = hs.HubServer(tmp_path / "hub-server", token=None)
    server._httpd.RequestHandlerClass = _Hostile
    server.hostile = {}
    for var in ("HF_HUB_OFFLINE", "HF_HUB_CACHE", "HF_TOKEN", "HUGGING_FACE_HUB_TOKEN", "HF_TOKEN_PATH",
                "HF_HUB_DISABLE_PROGRESS_BARS"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HF_ENDPOINT", server.url)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf-home"))
    with server:
        yield server


@pytest.fixture(scope="module")
def entry_bytes(tmp_path_factory) -> bytes:
    return build_zoo(tmp_path_factory.mktemp("zoo"))["cartpole-i0-s1"].read_bytes()


def make_repo(hub, repo: str, files: dict[str, bytes]) -> None:
    hub.store.create(repo, private=False)
    hub.store.commit(repo, "main", files, [], "add")


def cache_bytes(tmp_path: Path) -> int:
    return sum(p.stat().st_size for p in (tmp_path / "hf-home").rglob("*") if p.is_file() and not p.is_symlink())


def pull_fails(tmp_path: Path, repo: str, match: str) -> str:
    proc = run_cli("zoo", "pull", repo, "--zoo", str(tmp_path / "zoo"))
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert match in lines[0], lines[0]
    assert not list((tmp_path / "zoo").glob("*.safetensors"))
    return lines[0]


def test_a_file_only_in_the_tree_is_not_downloaded(tmp_path, hub, entry_bytes):
    big = 8 * 2**20
    make_repo(hub, "evil/treebig", {ENTRY: entry_bytes, "big.safetensors": b"\0" * big})
    hub.hostile["evil/treebig"] = {"hide": ["big.safetensors"]}
    proc = run_cli("zoo", "pull", "evil/treebig", "--zoo", str(tmp_path / "zoo"))
    assert proc.returncode == 0, proc.stderr
    assert [p.name for p in (tmp_path / "zoo").glob("*.safetensors")] == [ENTRY]
    assert not [p for p in hub.requests() if p.endswith("/big.safetensors")]
    assert cache_bytes(tmp_path) < big


def test_a_file_without_a_listed_size_is_refused_before_any_download(tmp_path, hub, entry_bytes):
    make_repo(hub, "evil/nosize", {ENTRY: entry_bytes, "big.safetensors": b"\0" * 2**20})
    hub.hostile["evil/nosize"] = {"sizes": {"big.safetensors": None}}
    pull_fails(tmp_path, "evil/nosize", "no size listed for big.safetensors")
    assert not [p for p in hub.requests() if p.endswith(".safetensors")]


def test_a_file_larger_than_listed_is_stopped_while_downloading(tmp_path, hub):
    make_repo(hub, "evil/understated", {"big.safetensors": b"\0" * (4 * 2**20)})
    hub.hostile["evil/understated"] = {"sizes": {"big.safetensors": 1000}}
    pull_fails(tmp_path, "evil/understated", "sent more than the 1,000 bytes it lists")
    assert cache_bytes(tmp_path) <= 1000 + 64 * 1024  # the partial file is removed; only metadata is left
    assert not list((tmp_path / "hf-home").rglob("*.incomplete"))


def test_too_many_bytes_in_all_are_refused(tmp_path, hub, entry_bytes):
    make_repo(hub, "evil/total", {ENTRY: entry_bytes})
    hub.hostile["evil/total"] = {"extra_siblings": [{"rfilename": f"m{i}.safetensors", "size": 60 * 2**20}
                                                    for i in range(5)]}
    pull_fails(tmp_path, "evil/total", "bytes in all")
    assert not [p for p in hub.requests() if p.endswith(".safetensors")]


@pytest.mark.parametrize("name", ["../../x.safetensors", "sub/../x.safetensors", "/tmp/x.safetensors",
                                  "..\\..\\x.safetensors"])
def test_hostile_file_names_are_one_line(tmp_path, hub, entry_bytes, name):
    make_repo(hub, "evil/names", {ENTRY: entry_bytes})
    hub.hostile["evil/names"] = {"extra_siblings": [{"rfilename": name, "size": 10}]}
    line = pull_fails(tmp_path, "evil/names", "the Hub's answer for evil/names is not a model repo listing")
    assert "not a plain relative path" in line


@pytest.mark.parametrize("raw", [b"<html>proxy login</html>", b"[1, 2]", b'{"sha": "0", "siblings": "notalist"}',
                                 b'{"id": "evil/bad", "cardData": ' + b"[" * 200_000 + b"]" * 200_000 + b"}"],
                         ids=["html", "list", "siblings-string", "deep"])
def test_malformed_model_info_is_one_line(tmp_path, hub, entry_bytes, raw):
    make_repo(hub, "evil/bad", {ENTRY: entry_bytes})
    hub.hostile["evil/bad"] = {"info_raw": raw}
    pull_fails(tmp_path, "evil/bad", "the Hub's answer for evil/bad is not a model repo listing")


def test_a_failing_file_request_says_the_hub_answered(tmp_path, hub, entry_bytes):
    make_repo(hub, "evil/fail", {ENTRY: entry_bytes})
    hub.hostile["evil/fail"] = {"file_status": {ENTRY: 500}}
    line = pull_fails(tmp_path, "evil/fail", "answered with an error")
    assert "cannot reach" not in line


@pytest.mark.parametrize("revision", ["../../../victim.txt", "/tmp/victim.txt", "main/../../x", "a//b"])
def test_a_revision_that_is_a_path_is_refused_before_any_request(tmp_path, hub, entry_bytes, revision):
    # huggingface_hub files a revision's commit under refs/<revision>: a path there writes outside its cache
    make_repo(hub, "evil/zoo", {ENTRY: entry_bytes})
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    for args in (["zoo", "evaluate", f"hf:evil/zoo/cartpole-i0-s1@{revision}", "--episodes", "1"],
                 ["zoo", "pull", f"evil/zoo@{revision}", "--zoo", str(tmp_path / "zoo")]):
        proc = run_cli(*args, cwd=tmp_path)
        assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
        assert "is not a revision" in proc.stderr, proc.stderr
    assert victim.read_text() == "precious" and not hub.requests()
    from multipolar_cli.errors import UserError
    from multipolar_cli.zoo import hub as hub_module

    for call in (lambda: hub_module.list_files("evil/zoo", revision),
                 lambda: hub_module.snapshot("evil/zoo", revision, [ENTRY])):  # a run folder's pinned reference
        with pytest.raises(UserError, match="is not a revision"):
            call()
    assert not hub.requests()
