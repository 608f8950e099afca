"""A Hub-compatible HTTP server for tests: the endpoints the real `huggingface_hub` client calls to create a
model repo, commit files to it, read its info and file tree, and download its files.

Repos live in a folder as real commits: content-addressed blobs (git blob sha1), one JSON file per commit
(parent, message, path -> blob), and branch/tag refs; any revision resolves to a commit sha. Errors come
in the Hub's shape (status, `X-Error-Code`, `X-Error-Message`) so the client raises the errors it raises
against huggingface.co. What it does not do: LFS or Xet transfers (preupload answers `regular`, so file
content arrives base64 in the NDJSON commit, as the Hub does for small files), pull requests, pagination.
The client's agent-harness lookup (`/api/agent-harnesses`, for its user agent) gets an empty registry.

Test helpers: `log` (every request), `tamper`/`add_file` (a new commit made on the server, behind the
client's back), `drop` (close the socket halfway through the response to matching requests).
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import re
import socket
import threading
from collections.abc import Callable
from datetime import datetime, timezone
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, unquote, urlsplit

import yaml

GITATTRIBUTES = b"*.safetensors filter=lfs diff=lfs merge=lfs -text\n*.pkl filter=lfs diff=lfs merge=lfs -text\n"
SHA_RE = re.compile(r"^[0-9a-f]{40}$")


class HubError(Exception):
    def __init__(self, status: int, message: str, code: str | None = None, headers: dict[str, str] | None = None):
        super().__init__(message)
        self.status, self.message, self.code, self.headers = status, message, code, headers or {}


def git_blob_oid(data: bytes) -> str:
    """The oid git (and the Hub, as a regular file's ETag) gives this content."""
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


class Store:
    """Repos on disk: `<root>/<org>/<name>/{repo.json, commits/<sha>.json, blobs/<oid>}`."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.lock = threading.RLock()
        self._n = 0

    def _dir(self, repo_id: str) -> Path:
        return self.root / repo_id

    def exists(self, repo_id: str) -> bool:
        return (self._dir(repo_id) / "repo.json").is_file()

    def repo(self, repo_id: str) -> dict[str, Any]:
        if not self.exists(repo_id):
            raise HubError(404, "Repository not found", "RepoNotFound")
        return json.loads((self._dir(repo_id) / "repo.json").read_text())

    def _save_repo(self, repo_id: str, data: dict[str, Any]) -> None:
        path = self._dir(repo_id) / "repo.json"  # replaced whole: a concurrent reader never sees half of it
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(data, indent=1))
        os.replace(tmp, path)

    def create(self, repo_id: str, private: bool) -> None:
        with self.lock:
            if self.exists(repo_id):
                raise HubError(409, "You already created this model repo")
            d = self._dir(repo_id)
            (d / "commits").mkdir(parents=True)
            (d / "blobs").mkdir()
            now = _now()
            self._save_repo(repo_id, {"private": private, "created": now, "branches": {}, "tags": {}})
            self.commit(repo_id, "main", {".gitattributes": GITATTRIBUTES}, [], "initial commit", create_branch=True)

    def resolve(self, repo_id: str, revision: str) -> str:
        r = self.repo(repo_id)
        sha = r["branches"].get(revision) or r["tags"].get(revision)
        if sha is None and SHA_RE.match(revision) and (self._dir(repo_id) / "commits" / f"{revision}.json").is_file():
            sha = revision
        if sha is None:
            raise HubError(404, f"Invalid rev id: {revision}", "RevisionNotFound")
        return sha

    def commit_data(self, repo_id: str, sha: str) -> dict[str, Any]:
        return json.loads((self._dir(repo_id) / "commits" / f"{sha}.json").read_text())

    def files(self, repo_id: str, sha: str) -> dict[str, str]:
        return self.commit_data(repo_id, sha)["files"]

    def blob(self, repo_id: str, oid: str) -> bytes:
        return (self._dir(repo_id) / "blobs" / oid).read_bytes()

    def commit(self, repo_id: str, branch: str, adds: dict[str, bytes], deletes: list[str], summary: str,
               parent: str | None = None, create_branch: bool = False) -> str:
        with self.lock:
            r = self.repo(repo_id)
            head = r["branches"].get(branch)
            if head is None and not create_branch:
                raise HubError(404, f"Invalid rev id: {branch}", "RevisionNotFound")
            if parent is not None and parent != head:
                raise HubError(412, "A commit has happened since. Please refresh and try again.")
            files = dict(self.files(repo_id, head)) if head else {}
            for path in deletes:
                gone = [p for p in files if p == path or p.startswith(path.rstrip("/") + "/")]
                if not gone:
                    raise HubError(404, f"A file with this name doesn't exist: {path}", "EntryNotFound")
                for p in gone:
                    del files[p]
            for path, data in adds.items():
                _check_path(path)
                oid = git_blob_oid(data)
                blob = self._dir(repo_id) / "blobs" / oid
                if not blob.exists():
                    blob.write_bytes(data)
                files[path] = oid
            self._n += 1
            record = {"parent": head, "summary": summary, "date": _now(), "files": dict(sorted(files.items()))}
            unique = json.dumps({**record, "n": self._n, "repo": repo_id}, sort_keys=True)
            sha = hashlib.sha1(unique.encode()).hexdigest()
            (self._dir(repo_id) / "commits" / f"{sha}.json").write_text(json.dumps(record, indent=1))
            r["branches"][branch] = sha
            self._save_repo(repo_id, r)
            return sha


def _check_path(path: str) -> None:
    if not path or any(part in ("", ".", "..") for part in path.split("/")):  # also refuses a leading "/"
        raise HubError(400, f"Invalid path: {path!r}")


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _front_matter(content: str) -> Any:
    m = re.match(r"^---\s*\n(.*?)\n---\s*(\n|$)", content, re.DOTALL)
    return yaml.safe_load(m.group(1)) if m else None


def _check_model_index(meta: dict[str, Any]) -> None:
    """The part of the Hub's metadata schema our cards use: model-index results need a task type, a dataset
    (type and name) and metrics with a type and a value."""
    index = meta.get("model-index")
    if index is None:
        return
    try:
        for model in index:
            assert isinstance(model["name"], str)
            for result in model["results"]:
                assert isinstance(result["task"]["type"], str)
                assert isinstance(result["dataset"]["type"], str) and isinstance(result["dataset"]["name"], str)
                for metric in result["metrics"]:
                    assert isinstance(metric["type"], str) and "value" in metric
    except (AssertionError, KeyError, TypeError):
        raise HubError(400, '"model-index" does not match the schema') from None


class HubServer:
    """`with HubServer(tmp_path) as hub:` then point the client at `hub.url` (HF_ENDPOINT)."""

    def __init__(self, root: Path, token: str | None = "hf_test_write_token"):
        self.store = Store(root)
        self.token = token  # None: no authentication at all
        self.log: list[dict[str, Any]] = []
        self._drops: list[list[Any]] = []  # [regex, method or None, remaining count or None]
        self._lock = threading.Lock()
        self._httpd = ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
        self._httpd.daemon_threads = True
        self._httpd.hub = self  # type: ignore[attr-defined]
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self._httpd.server_address[1]}"

    def start(self) -> HubServer:
        self._thread = threading.Thread(target=self._httpd.serve_forever, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()

    def __enter__(self) -> HubServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # test helpers ------------------------------------------------------------------------------------------

    def requests(self, method: str | None = None) -> list[str]:
        with self._lock:
            return [e["path"] for e in self.log if method is None or e["method"] == method]

    def clear_log(self) -> None:
        with self._lock:
            self.log.clear()

    def drop(self, pattern: str, method: str | None = None, times: int | None = None) -> None:
        """Close the connection halfway through the response to requests whose path matches `pattern`
        (`times` requests, or all)."""
        with self._lock:
            self._drops.append([re.compile(pattern), method, times])

    def undrop(self) -> None:
        with self._lock:
            self._drops.clear()

    def _take_drop(self, method: str, path: str) -> bool:
        with self._lock:
            for rule in self._drops:
                rx, m, left = rule
                if rx.search(path) and (m is None or m == method) and (left is None or left > 0):
                    if left is not None:
                        rule[2] = left - 1
                    return True
        return False

    def head(self, repo_id: str, branch: str = "main") -> str:
        return self.store.resolve(repo_id, branch)

    def file_bytes(self, repo_id: str, path: str, revision: str = "main") -> bytes:
        return self.store.blob(repo_id, self.store.files(repo_id, self.store.resolve(repo_id, revision))[path])

    def add_file(self, repo_id: str, path: str, data: bytes, branch: str = "main") -> str:
        return self.store.commit(repo_id, branch, {path: data}, [], f"add {path}")

    def tamper(self, repo_id: str, path: str, mutate: Callable[[bytes], bytes], branch: str = "main") -> str:
        """Commit a changed copy of a stored file (as someone editing it on the Hub would)."""
        return self.add_file(repo_id, path, mutate(self.file_bytes(repo_id, path, branch)), branch)

    def tag(self, repo_id: str, tag: str, revision: str = "main") -> None:
        with self.store.lock:
            r = self.store.repo(repo_id)
            r["tags"][tag] = self.store.resolve(repo_id, revision)
            self.store._save_repo(repo_id, r)


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"  # keep-alive, as the client's connection pool expects
    server_version = "hub-test-server"

    @property
    def hub(self) -> HubServer:
        return self.server.hub  # type: ignore[attr-defined]

    def log_message(self, format: str, *args: Any) -> None:  # the request log is `hub.log`, not stderr
        pass

    def do_GET(self) -> None:
        self._handle("GET")

    def do_HEAD(self) -> None:
        self._handle("HEAD")

    def do_POST(self) -> None:
        self._handle("POST")

    # plumbing ------------------------------------------------------------------------------------------

    def _handle(self, method: str) -> None:
        split = urlsplit(self.path)
        segments = [unquote(s) for s in split.path.split("/")[1:]]
        path = "/" + "/".join(segments)
        query = {k: v[-1] for k, v in parse_qs(split.query).items()}
        body = self.rfile.read(int(self.headers.get("Content-Length") or 0)) if method == "POST" else b""
        entry = {"method": method, "path": path, "query": query, "range": self.headers.get("Range"),
                 "auth": self._auth_state(), "status": None, "dropped": False}
        with self.hub._lock:
            self.hub.log.append(entry)
        try:
            status, headers, payload = self._route(method, segments, query, body)
        except Exception as e:  # noqa: BLE001 - a bug here answers 500, as a server would, not a hung client
            if not isinstance(e, HubError):
                e = HubError(500, f"test server error: {type(e).__name__}: {e}")
            status, headers = e.status, {"X-Error-Message": e.message, **e.headers}
            if e.code:
                headers["X-Error-Code"] = e.code
            headers["Content-Type"] = "application/json"
            payload = json.dumps({"error": e.message}).encode()
        entry["status"] = status
        dropped = self.hub._take_drop(method, path)
        entry["dropped"] = dropped
        self._send(method, status, headers, payload, dropped)

    def _send(self, method: str, status: int, headers: dict[str, str], payload: bytes, drop: bool) -> None:
        headers.setdefault("Content-Length", str(len(payload)))
        reason = self.responses.get(status, ("",))[0]
        raw = f"HTTP/1.1 {status} {reason}\r\n".encode("latin-1")
        raw += b"".join(f"{k}: {v}\r\n".encode("latin-1") for k, v in headers.items()) + b"\r\n"
        if method != "HEAD":
            raw += payload
        if drop:  # half the response, then the connection goes away (a proxy dying, a network cut)
            self.wfile.write(raw[: len(raw) // 2])
            self.wfile.flush()
            self.connection.shutdown(socket.SHUT_RDWR)
            self.close_connection = True
            return
        self.wfile.write(raw)
        self.wfile.flush()

    def _auth_state(self) -> str:
        value = self.headers.get("Authorization")
        if value is None:
            return "none"
        return "valid" if self.hub.token is not None and value == f"Bearer {self.hub.token}" else "invalid"

    def _check_auth(self, write: bool, repo_id: str | None = None) -> None:
        if self.hub.token is None:
            return
        state = self._auth_state()
        if state == "invalid":  # the Hub refuses a bad token on any endpoint, public or not
            raise HubError(401, "Invalid credentials in Authorization header")
        if state == "valid":
            return
        if write:
            raise HubError(401, "You must be authenticated to access this resource")
        if repo_id is not None and self.hub.store.exists(repo_id) and self.hub.store.repo(repo_id)["private"]:
            raise HubError(401, "Repository not found", "RepoNotFound")

    def _json(self, data: Any, status: int = 200) -> tuple[int, dict[str, str], bytes]:
        return status, {"Content-Type": "application/json"}, json.dumps(data).encode()

    # routes --------------------------------------------------------------------------------------------

    def _route(self, method: str, seg: list[str], query: dict[str, str], body: bytes):
        if seg[:3] == ["api", "repos", "create"] and method == "POST":
            return self._create(body)
        if seg[:2] == ["api", "agent-harnesses"] and method == "GET":  # the client's user-agent lookup: none here
            return self._json({"standardEnvVars": [], "harnesses": {}})
        if seg[:2] == ["api", "validate-yaml"] and method == "POST":
            return self._validate_yaml(body)
        if len(seg) >= 4 and seg[:2] == ["api", "models"]:
            repo_id, rest = f"{seg[2]}/{seg[3]}", seg[4:]
            if not rest and method == "GET":
                return self._info(repo_id, "main", query)
            if len(rest) == 2 and rest[0] == "revision" and method == "GET":
                return self._info(repo_id, rest[1], query)
            if len(rest) >= 2 and rest[0] == "tree" and method == "GET":
                return self._tree(repo_id, rest[1], "/".join(rest[2:]), query)
            if len(rest) == 2 and rest[0] == "preupload" and method == "POST":
                return self._preupload(repo_id, rest[1], body)
            if len(rest) == 2 and rest[0] == "commit" and method == "POST":
                return self._commit(repo_id, rest[1], body)
        if len(seg) >= 5 and seg[2] == "resolve" and method in ("GET", "HEAD"):
            return self._resolve(method, f"{seg[0]}/{seg[1]}", seg[3], "/".join(seg[4:]))
        raise HubError(404, f"Not found: {method} /{'/'.join(seg)}")

    def _create(self, body: bytes):
        self._check_auth(write=True)
        payload = json.loads(body)
        if payload.get("type", "model") != "model":
            raise HubError(400, "this test server holds model repos only")
        org, name = payload.get("organization") or "user", payload["name"]
        repo_id = f"{org}/{name}"
        private = payload.get("visibility", "private" if payload.get("private") else "public") == "private"
        url = f"{self.hub.url}/{repo_id}"
        try:
            self.hub.store.create(repo_id, private)
        except HubError as e:
            if e.status == 409:
                return self._json({"error": e.message, "url": url}, 409)
            raise
        return self._json({"url": url, "name": repo_id, "id": repo_id})

    def _validate_yaml(self, body: bytes):
        self._check_auth(write=False)
        payload = json.loads(body)
        try:
            meta = _front_matter(payload.get("content", ""))
            if meta is not None and not isinstance(meta, dict):
                raise HubError(400, "metadata must be a YAML mapping")
            _check_model_index(meta or {})
        except yaml.YAMLError as e:
            return self._json({"errors": [{"message": f"invalid YAML: {e}"}]}, 400)
        except HubError as e:
            return self._json({"errors": [{"message": e.message}]}, 400)
        return self._json({"errors": [], "warnings": []})

    def _info(self, repo_id: str, revision: str, query: dict[str, str]):
        self._check_auth(write=False, repo_id=repo_id)
        store = self.hub.store
        r = store.repo(repo_id)
        sha = store.resolve(repo_id, revision)
        commit = store.commit_data(repo_id, sha)
        blobs = query.get("blobs", "").lower() == "true"
        siblings = []
        for path, oid in commit["files"].items():
            s: dict[str, Any] = {"rfilename": path}
            if blobs:
                s.update(size=len(store.blob(repo_id, oid)), blobId=oid)
            siblings.append(s)
        return self._json({"_id": hashlib.sha1(repo_id.encode()).hexdigest()[:24], "id": repo_id,
                           "author": repo_id.split("/")[0], "sha": sha, "lastModified": commit["date"],
                           "createdAt": r["created"], "private": r["private"], "disabled": False, "gated": False,
                           "downloads": 0, "likes": 0, "tags": [], "siblings": siblings})

    def _tree(self, repo_id: str, revision: str, folder: str, query: dict[str, str]):
        self._check_auth(write=False, repo_id=repo_id)
        store = self.hub.store
        sha = store.resolve(repo_id, revision)
        recursive = query.get("recursive", "").lower() == "true"
        prefix = folder.rstrip("/") + "/" if folder else ""
        files = {p: oid for p, oid in store.files(repo_id, sha).items() if p.startswith(prefix)}
        if folder and not files:
            raise HubError(404, f"{folder} does not exist on {revision}", "EntryNotFound")
        out, dirs = [], set()
        for path, oid in files.items():
            rel = path[len(prefix):].split("/")
            for depth in range(1, len(rel)):  # the folders on the way to this file
                d = prefix + "/".join(rel[:depth])
                if (recursive or depth == 1) and d not in dirs:
                    dirs.add(d)
                    out.append({"type": "directory", "oid": hashlib.sha1(d.encode()).hexdigest(), "size": 0,
                                "path": d})
            if recursive or len(rel) == 1:
                out.append({"type": "file", "oid": oid, "size": len(store.blob(repo_id, oid)), "path": path})
        return self._json(out)

    def _preupload(self, repo_id: str, revision: str, body: bytes):
        self._check_auth(write=True, repo_id=repo_id)
        store = self.hub.store
        current = store.files(repo_id, store.resolve(repo_id, revision))
        files = [{"path": f["path"], "uploadMode": "regular", "shouldIgnore": False,
                  **({"oid": current[f["path"]]} if f["path"] in current else {})}
                 for f in json.loads(body)["files"]]
        return self._json({"files": files, "commitOid": store.resolve(repo_id, revision)})

    def _commit(self, repo_id: str, revision: str, body: bytes):
        self._check_auth(write=True, repo_id=repo_id)
        store = self.hub.store
        store.repo(repo_id)
        header: dict[str, Any] = {}
        adds: dict[str, bytes] = {}
        deletes: list[str] = []
        for line in body.splitlines():
            if not line.strip():
                continue
            item = json.loads(line)
            key, value = item["key"], item["value"]
            if key == "header":
                header = value
            elif key == "file":
                if value.get("encoding") != "base64":
                    raise HubError(400, f"unsupported encoding {value.get('encoding')!r}")
                adds[value["path"]] = base64.b64decode(value["content"], validate=True)
            elif key in ("deletedFile", "deletedFolder"):
                deletes.append(value["path"])
            else:  # lfsFile: preupload never asks for LFS here
                raise HubError(400, f"this test server takes regular files only, not {key}")
        if not header.get("summary"):
            raise HubError(400, "commit summary is required")
        sha = store.commit(repo_id, revision, adds, deletes, header["summary"], parent=header.get("parentCommit"))
        return self._json({"success": True, "commitOid": sha, "commitUrl": f"{self.hub.url}/{repo_id}/commit/{sha}",
                           "hookOutput": ""})

    def _resolve(self, method: str, repo_id: str, revision: str, path: str):
        self._check_auth(write=False, repo_id=repo_id)
        store = self.hub.store
        sha = store.resolve(repo_id, revision)
        oid = store.files(repo_id, sha).get(path)
        if oid is None:
            raise HubError(404, "Entry not found", "EntryNotFound", {"X-Repo-Commit": sha})
        data = store.blob(repo_id, oid)
        headers = {"X-Repo-Commit": sha, "ETag": f'"{oid}"', "Accept-Ranges": "bytes",
                   "Content-Type": "application/octet-stream"}
        m = re.fullmatch(r"bytes=(\d+)-(\d*)", self.headers.get("Range") or "")
        if m and method == "GET":
            start = int(m.group(1))
            end = min(int(m.group(2)) if m.group(2) else len(data) - 1, len(data) - 1)
            if start > end:
                raise HubError(416, "Requested range not satisfiable",
                               headers={"Content-Range": f"bytes */{len(data)}"})
            headers["Content-Range"] = f"bytes {start}-{end}/{len(data)}"
            return 206, headers, data[start : end + 1]
        return 200, headers, data
