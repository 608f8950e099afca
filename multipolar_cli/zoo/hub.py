"""Zoo entries on the Hugging Face Hub: push them to a model repo with a model card, pull them back.

Only huggingface_hub's public API does the talking (`HfApi`, `snapshot_download`, `ModelCard`). A pull
fetches the file types we load (`*.safetensors`) and nothing else, so a pickle in the repo is neither
downloaded nor loaded, and every file then goes through the full zoo check (`store.import_entries`:
header, metadata, content hash, shapes) before one byte lands in the zoo. Files go up and come down
unchanged: what you pull is bit-identical to what was pushed.

Settings are huggingface_hub's own, read when it is imported: `HF_ENDPOINT` (another Hub), `HF_HUB_OFFLINE=1`
(serve pulls from the local cache, `HF_HUB_CACHE`), and the token from `HF_TOKEN` or `hf auth login`'s
token file. A token is never printed. Every Hub, HTTP or network failure becomes one `UserError` line.
"""

from __future__ import annotations

import glob
import importlib
import logging
import os
import re
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path, PurePosixPath

from multipolar_cli.errors import UserError
from multipolar_cli.zoo.store import SourceMeta, ZooEntry, import_entries, load_source

ZOO_PATTERNS = ("*.safetensors",)  # the only files a pull fetches: what `load_source` reads
CARD_FILE = "README.md"
# bounds on what a repo can make us download (checked on the file sizes the Hub lists before any download, and
# enforced on the bytes received);
# a zoo entry is a small MLP (the shipped ones are 24 KB)
MAX_FILE_BYTES = 64 * 2**20
MAX_FILES = 4096
MAX_TOTAL_BYTES = 256 * 2**20  # a pull holds all its files in memory for the check
REVISION_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._/-]{0,199}$")


def parse_repo(text: str) -> tuple[str, str | None]:
    """`ORG/NAME` or `ORG/NAME@REV` (a branch, tag or commit sha) -> (repo_id, revision or None)."""
    from huggingface_hub.errors import HFValidationError
    from huggingface_hub.utils import validate_repo_id

    repo_id, at, revision = text.strip().partition("@")
    expected = "expected ORG/NAME or ORG/NAME@REVISION, e.g. my-org/cartpole-sources@main"
    if repo_id.startswith("hf:"):
        raise UserError(f"{text!r}: a repo id here has no hf: prefix ({expected})")
    if repo_id.count("/") != 1:
        raise UserError(f"{text!r} is not a Hub repo id ({expected})")
    try:
        validate_repo_id(repo_id)
    except HFValidationError:
        raise UserError(f"{text!r} is not a Hub repo id: names take letters, digits, '-', '_' and '.', "
                        f"at most 96 characters ({expected})") from None
    if at and not is_revision(revision):
        raise UserError(f"{text!r}: {revision!r} is not a revision (a branch, tag or commit sha)")
    return repo_id, (revision if at else None)


def is_revision(revision: str) -> bool:
    """A branch, tag or commit sha as git allows them. huggingface_hub files a revision's commit under
    `refs/<revision>` in its cache: `..` or a leading `/` would write outside it."""
    return bool(REVISION_RE.match(revision)) and ".." not in revision and not revision.endswith(("/", ".lock")) \
        and "//" not in revision


def _check_revision(repo_id: str, revision: str | None) -> None:
    if revision is not None and not (isinstance(revision, str) and is_revision(revision)):
        raise UserError(f"hub: {repo_id}: {str(revision)[:100]!r} is not a revision (a branch, tag or commit sha)")


def matching_files(folder: Path, patterns: Sequence[str]) -> list[Path]:
    """The files under `folder` whose repo path matches `patterns` (huggingface_hub's own matching)."""
    from huggingface_hub.utils import filter_repo_objects

    if not folder.is_dir():
        return []
    rel = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())
    return [folder / r for r in filter_repo_objects(rel, allow_patterns=list(patterns))]


def list_files(repo_id: str, revision: str | None) -> tuple[list[str], str]:
    """The repo's file paths at `revision` (default main) and the commit sha, without downloading any file.

    huggingface_hub's snapshot call with no file wanted does it: it resolves the revision, lists the
    commit's files, and keeps both in the local Hub cache, which is where the answer is read from, online
    or (HF_HUB_OFFLINE=1) offline. Offline, a revision is known once a file of it was fetched online."""
    from huggingface_hub import snapshot_download

    _check_repo_id(repo_id)
    _check_revision(repo_id, revision)
    with _hub_errors(repo_id, revision):
        commit = Path(snapshot_download(repo_id, revision=revision, allow_patterns=[])).name
    return sorted(f.path for f in _cached_tree(repo_id, commit)), commit


def snapshot(repo_id: str, revision: str | None, patterns: Sequence[str]) -> tuple[Path, str]:
    """A local folder with the repo's files that match `patterns` (fnmatch on repo paths, e.g.
    `("*.safetensors",)`; no other file is requested), and the commit sha they come from.

    Online, the revision is resolved and the files' listed sizes bounded before anything is downloaded;
    with HF_HUB_OFFLINE=1 the folder comes from the local Hub cache. The folder is the cache's snapshot of
    that commit: it may also hold files other tools fetched into the shared cache, so pick files with
    `matching_files(folder, patterns)`.
    """
    return _snapshot_of(repo_id, revision, patterns, f"no files matching {', '.join(patterns)}")


def fetch(repo_id: str, revision: str | None, names: Sequence[str]) -> tuple[Path, str]:
    """`snapshot` of exactly the files `names` (repo paths, not patterns: a repo's `[a].zip` is that file,
    not `a.zip`)."""
    return _snapshot_of(repo_id, revision, [glob.escape(n) for n in names], f"no file named {', '.join(names)}")


def _snapshot_of(repo_id: str, revision: str | None, patterns: Sequence[str], missing: str) -> tuple[Path, str]:
    _check_repo_id(repo_id)
    _check_revision(repo_id, revision)
    folder, commit, files = _snapshot(repo_id, revision, patterns)
    if not files:
        raise UserError(f"hub: {_where(repo_id, revision, commit)} has {missing}")
    return folder, commit


def pull(repo_id: str, revision: str | None, zoo_dir: Path, overwrite: bool = False) -> tuple[list[Path], str]:
    """Import every zoo entry of a Hub repo (at `revision`, default main) into `zoo_dir`: only
    `*.safetensors` files are fetched, each fully checked, and none is written unless all pass.
    Returns the written paths and the commit sha they came from (their provenance)."""
    folder, commit = snapshot(repo_id, revision, ZOO_PATTERNS)
    try:
        return import_entries(matching_files(folder, ZOO_PATTERNS), zoo_dir, overwrite), commit
    except UserError as e:
        raise UserError(f"{_where(repo_id, revision, commit)}: {e}") from None


def push(entries: Sequence[ZooEntry], repo_id: str, private: bool = False,
         problems: list[str] | None = None) -> tuple[str, str]:
    """Upload zoo entries, unchanged, to the model repo `repo_id` (created if missing) in one commit with
    a model card (`README.md`) describing every entry the repo then holds. Returns (repo URL, commit sha).

    The card lists the entries already in the repo too: they are fetched and checked like a pull, and any
    that fails is left out of the card with its reason appended to `problems` (raised when not given)."""
    from huggingface_hub import CommitOperationAdd, HfApi, constants

    _check_repo_id(repo_id)
    if constants.HF_HUB_OFFLINE:
        raise UserError("hub: HF_HUB_OFFLINE=1 is set, and pushing needs the Hub")
    if not entries:
        raise UserError("hub: nothing to push")
    ids = [e.meta.id for e in entries]
    if len(set(ids)) != len(ids):
        raise UserError(f"hub: an entry is given twice ({', '.join(sorted({i for i in ids if ids.count(i) > 1}))})")
    files = {f"{e.meta.id}.safetensors": e.path.read_bytes() for e in entries}  # the bytes as they are
    with _hub_errors(repo_id, None, writing=True):
        api = HfApi()
        url = api.create_repo(repo_id, private=private, exist_ok=True)
        info = api.model_info(repo_id, files_metadata=True)
        if private and not info.private:
            raise UserError(f"hub: {repo_id} already exists and is public; --private does not change that (its "
                            "visibility is a repo setting on the Hub). Nothing was pushed")
        kept = [glob.escape(s.rfilename) for s in info.siblings or [] if s.rfilename not in files
                and s.rfilename.endswith(".safetensors") and "/" not in s.rfilename]  # as fnmatch patterns
        metas = [e.meta for e in entries]
        if kept:  # the card describes the whole repo: read (and check) what is already there
            folder, _, _ = _snapshot(repo_id, info.sha, kept)
            for path in matching_files(folder, kept):
                try:
                    metas.append(load_source(path).meta)
                except UserError as e:
                    if problems is None:
                        raise UserError(f"hub: {repo_id} holds a zoo file that fails the check ({e})") from None
                    problems.append(f"{path.name} left out of the model card: {e}")
        card = model_card(repo_id, metas)
        ops = [CommitOperationAdd(path_in_repo=name, path_or_fileobj=data) for name, data in files.items()]
        ops.append(CommitOperationAdd(path_in_repo=CARD_FILE, path_or_fileobj=str(card).encode()))
        # parent_commit: if someone else pushed since we read the repo, the Hub refuses (412) rather than
        # letting this card overwrite theirs with a list that misses their entries
        commit = api.create_commit(repo_id, ops, commit_message=f"multipolar: add {', '.join(sorted(ids))}",
                                   parent_commit=info.sha)
    return str(url), commit.oid


def model_card(repo_id: str, metas: Sequence[SourceMeta]):
    """The repo's `README.md`: Hub metadata (library, tags, env ids, each entry's final return as a
    `mean_reward` evaluation result) and a table of the entries with how to use them."""
    from huggingface_hub import EvalResult, ModelCard, ModelCardData

    metas = sorted(metas, key=lambda m: m.id)
    env_ids = sorted({m.env_id for m in metas})
    results = [
        EvalResult(task_type="reinforcement-learning", task_name="reinforcement-learning",
                   dataset_type=m.env_id, dataset_name=m.env_id, dataset_config=m.id,
                   dataset_args={"instance": m.instance.id, "physics": m.instance.physics, **m.instance.params},
                   metric_type="mean_reward", metric_name="final return (mean of the last 100 training episodes)",
                   metric_value=m.final_return, verified=False)
        for m in metas if m.final_return is not None
    ]
    data = ModelCardData(library_name="multipolar", model_name=repo_id.split("/")[1], eval_results=results or None,
                         tags=["reinforcement-learning", "deep-reinforcement-learning", "multipolar", *env_ids])
    first = metas[0].id
    rows = "\n".join(
        f"| `{m.id}` | {m.env_id} ({m.family}) | instance {m.instance.id}: "
        f"{', '.join(f'{k}={v:.4g}' for k, v in m.instance.params.items())} | {m.instance.physics} | {m.algorithm} | "
        f"{m.timesteps:,} | {'n/a' if m.final_return is None else f'{m.final_return:.1f}'} | "
        f"`{m.content_hash[:19]}…` |"
        for m in metas
    )
    body = f"""
# {repo_id}: MULTIPOLAR source policies

{len(metas)} frozen source polic{'y' if len(metas) == 1 else 'ies'} for transfer reinforcement learning with the
`multipolar` command line (MULTIPOLAR, Barekatain et al., IJCAI 2020). Each is one `<id>.safetensors` file:
the deterministic actor's layers, its own observation statistics, and metadata (env, instance parameters,
training run, a sha256 content hash over all of it). Loading one parses arrays and JSON only: no pickle,
no code.

| id | env | instance parameters | physics | algorithm | timesteps | final return | content hash |
|---|---|---|---|---|---|---|---|
{rows}

Final return: the mean return of the source's last 100 training episodes in its own instance.

## Use

```bash
multipolar zoo pull {repo_id} --zoo myzoo            # every entry, fully checked, into myzoo/
multipolar zoo pull {repo_id}@<commit> --zoo myzoo   # pinned to a commit
multipolar zoo list --zoo myzoo
```

Or name sources on the Hub directly: `--sources hf:{repo_id}/{first}` (e.g. in `multipolar transfer`).
"""
    return ModelCard(f"---\n{data.to_yaml()}\n---\n{body}")


# internals ---------------------------------------------------------------------------------------------------


def _check_repo_id(repo_id: str) -> None:
    if parse_repo(repo_id)[1] is not None:
        raise UserError(f"{repo_id!r} is not a Hub repo id (ORG/NAME, without @REVISION)")


def _where(repo_id: str, revision: str | None, commit: str | None = None) -> str:
    at = f"@{revision}" if revision else ""
    return f"{repo_id}{at}" + (f" (commit {commit[:12]})" if commit and commit != revision else "")


def _snapshot(repo_id: str, revision: str | None, patterns: Sequence[str]) -> tuple[Path, str, list[Path]]:
    # (also with a sha the Hub sent, as `push` passes: huggingface_hub files it under refs/<revision>)
    _check_revision(repo_id, revision)
    from huggingface_hub import constants, snapshot_download
    from huggingface_hub.errors import HFValidationError

    _check_repo_id(repo_id)
    if constants.HF_HUB_OFFLINE:  # what huggingface_hub's own offline checks read; the cache was checked online
        with _hub_errors(repo_id, revision):
            folder = Path(snapshot_download(repo_id, revision=revision, allow_patterns=list(patterns)))
        return folder, folder.name, matching_files(folder, patterns)
    with _hub_errors(repo_id, revision):
        sha, wanted = _checked_listing(repo_id, revision, patterns)
        if not wanted:  # nothing to fetch: say so without a download call
            return Path(), sha, []
        # file by file from the checked list: snapshot_download would fetch what a separate tree listing
        # names, which a server need not keep in line with this one. By `revision`, not `sha`, so that the
        # cache records the revision for offline use; the folder check below pins the commit
        try:  # downloads nothing; caches the commit's tree listing, which tells an offline pull what it lacks
            snapshot_download(repo_id, revision=sha, allow_patterns=[])
        except HFValidationError:
            raise
        except _LISTING_ERRORS as e:
            raise _not_a_listing(repo_id, revision, e) from None
        folder = None
        for name, size in wanted.items():
            path = Path(_download(repo_id, revision, sha, name, size))
            here = path.parents[len(PurePosixPath(name).parts) - 1]
            if folder is not None and here != folder:
                raise UserError(f"hub: {repo_id} moved to another commit during the pull; pull again")
            folder = here
            if path.stat().st_size != size:  # e.g. a cached copy: checked before anyone reads it
                raise UserError(f"hub: {_where(repo_id, revision, sha)}: {name} has {path.stat().st_size:,} bytes, "
                                f"not the {size:,} the Hub lists; pull again")
    commit = folder.name  # the cache keeps each commit's files in snapshots/<sha>
    if commit != sha:
        raise UserError(f"hub: {repo_id} moved to another commit during the pull; pull again")
    return folder, commit, matching_files(folder, patterns)


_LISTING_ERRORS = (ValueError, TypeError, KeyError, AttributeError, RecursionError)  # HTML, wrong shape, too deep


def _not_a_listing(repo_id: str, revision: str | None, e: BaseException) -> UserError:
    text = (str(e).splitlines() or [""])[0][:200]
    return UserError(f"hub: the Hub's answer for {_where(repo_id, revision)} is not a model repo listing: "
                     f"{text or type(e).__name__}")


def _checked_listing(repo_id: str, revision: str | None, patterns: Sequence[str]) -> tuple[str, dict[str, int]]:
    """The commit sha and {name: listed size} of the files matching `patterns`, bounded and checked, from the
    Hub's model_info; any answer that is not a sane listing is one UserError naming the repo."""
    from huggingface_hub import HfApi
    from huggingface_hub.errors import HFValidationError
    from huggingface_hub.utils import filter_repo_objects

    bad = f"hub: the Hub's answer for {_where(repo_id, revision)} is not a model repo listing"
    try:
        info = HfApi().model_info(repo_id, revision=revision, files_metadata=True)
        sha = info.sha
        by_name = {s.rfilename: s.size for s in info.siblings or []}
    except HFValidationError:  # (a ValueError: a bad repo id or revision, which _hub_errors words)
        raise
    except _LISTING_ERRORS as e:
        raise _not_a_listing(repo_id, revision, e) from None
    if not (isinstance(sha, str) and re.fullmatch(r"[0-9a-f]{40}", sha)):
        raise UserError(f"{bad}: its commit sha is {str(sha)[:60]!r}")
    names = [n for n in by_name if isinstance(n, str)]
    if len(names) != len(by_name):
        raise UserError(f"{bad}: a file name is not a string")
    wanted = list(filter_repo_objects(sorted(names), allow_patterns=list(patterns)))
    where = _where(repo_id, revision, sha)
    if len(wanted) > MAX_FILES:
        raise UserError(f"hub: {where} has {len(wanted)} files matching {', '.join(patterns)}, more than the "
                        f"{MAX_FILES} a pull takes")
    for name in wanted:
        parts = name.split("/")
        if name.startswith("/") or "\\" in name or any(p in ("", ".", "..") for p in parts) or \
                any(ord(c) < 32 for c in name):
            raise UserError(f"{bad}: file name {name[:200]!r} is not a plain relative path")
        size = by_name[name]
        if not isinstance(size, int) or isinstance(size, bool) or size < 0:  # unlisted: nothing would bound it
            raise UserError(f"{bad}: no size listed for {name}; nothing was downloaded")
        if size > MAX_FILE_BYTES:
            raise UserError(f"hub: {where}: {name} has {size:,} bytes, more than the {MAX_FILE_BYTES:,} a zoo file "
                            "may have; nothing was downloaded")
    total = sum(by_name[n] for n in wanted)
    if total > MAX_TOTAL_BYTES:  # the check reads every file into memory at once
        raise UserError(f"hub: {where}: its files matching {', '.join(patterns)} have {total:,} bytes in all, more "
                        f"than the {MAX_TOTAL_BYTES:,} a pull takes; nothing was downloaded")
    return sha, {n: by_name[n] for n in wanted}


def _download(repo_id: str, revision: str | None, sha: str, name: str, size: int) -> str:
    _check_revision(repo_id, revision)
    """One file into the Hub cache, its download stopped as soon as more than `size` bytes arrive (huggingface_hub
    would take whatever the server sends and compare only at the end)."""
    from huggingface_hub import hf_hub_download
    from huggingface_hub.utils.tqdm import tqdm

    class Capped(tqdm):
        got = 0

        def update(self, n=1):
            self.got += n or 0  # called with each chunk before it is written
            if self.got > size:
                raise UserError(f"hub: {repo_id} (commit {sha[:12]}) sent more than the {size:,} bytes it lists for "
                                f"{name}; the download was stopped")
            return super().update(n)

    # the partial file goes with the error: huggingface_hub (>= 1.23, our floor) writes each download to a
    # name of its own and removes it on failure, leaving a concurrent pull's partial files alone
    return hf_hub_download(repo_id, name, revision=revision, tqdm_class=Capped)


def _cached_tree(repo_id: str, commit: str) -> list:
    from huggingface_hub import constants, get_cached_repo_tree
    from huggingface_hub.errors import CachedRepoTreeNotFoundError

    try:
        return get_cached_repo_tree(repo_id, revision=commit)
    except CachedRepoTreeNotFoundError:
        raise UserError(f"hub: HF_HUB_OFFLINE=1 is set, and the local Hub cache ({constants.HF_HUB_CACHE}) has no "
                        f"file list of {repo_id} at commit {commit[:12]}; pull it once online") from None


def _transport_errors() -> tuple[type[Exception], ...]:
    """The HTTP library's network errors, which huggingface_hub lets through as they are (httpx2 since
    huggingface_hub 2, httpx in 1; whichever are installed)."""
    errors = []
    for name in ("httpx2", "httpx"):
        try:
            errors.append(importlib.import_module(name).TransportError)
        except (ImportError, AttributeError):
            continue
    return tuple(errors)


def _token_hint(writing: bool) -> str:
    from huggingface_hub import get_token

    if get_token() is None:
        return "no Hub token is set: set HF_TOKEN or run `hf auth login`"
    need = "write access to it" if writing else "read access to it"
    return (f"the Hub token (from HF_TOKEN or `hf auth login`) was refused or lacks {need}; "
            "check it with `hf auth whoami`")


@contextmanager
def _hub_errors(repo_id: str, revision: str | None, writing: bool = False) -> Iterator[None]:
    """Turn what huggingface_hub and its HTTP library raise into one line, with a hint on what to do."""
    from huggingface_hub import constants, get_token
    from huggingface_hub.errors import (
        FileMetadataError,
        GatedRepoError,
        HfHubHTTPError,
        HFValidationError,
        LocalEntryNotFoundError,
        OfflineModeIsEnabled,
        RemoteEntryNotFoundError,
        RepositoryNotFoundError,
        RevisionNotFoundError,
    )

    hub = constants.ENDPOINT
    where = _where(repo_id, revision)
    hf_logger = logging.getLogger("huggingface_hub")
    level = hf_logger.level
    hf_logger.setLevel(logging.ERROR)  # its retry and fallback warnings: we report the outcome in one line
    message: str | None = None
    try:
        with _no_progress_bars():
            yield
    except UserError:
        raise
    except GatedRepoError:
        message = f"hub: {repo_id} is gated: accept its conditions on {hub}/{repo_id}, then {_token_hint(writing)}"
    except RepositoryNotFoundError:
        message = f"hub: repo {repo_id} not found on {hub} (if it is private: {_token_hint(writing)})"
    except RevisionNotFoundError:
        message = f"hub: {repo_id} has no revision {revision or 'main'!r} (a branch, tag or commit sha)"
    except RemoteEntryNotFoundError:
        message = f"hub: {where}: a file listed by the Hub is missing; pull again"
    except OfflineModeIsEnabled:
        message = f"hub: HF_HUB_OFFLINE=1 is set, and {where} needs the Hub"
    except LocalEntryNotFoundError as e:  # the Hub could not be used, and the cache lacks some or all of the files
        cause = e.__cause__
        if isinstance(cause, (HfHubHTTPError, FileMetadataError)):  # it was reached, and answered badly
            status = getattr(getattr(cause, "response", None), "status_code", None)
            said = f"HTTP {status}" if isinstance(cause, HfHubHTTPError) else (str(cause).splitlines() or [""])[0][:200]
            message = f"hub: {hub} answered with an error for a file of {where} ({said}); try again later"
        else:
            why = "HF_HUB_OFFLINE=1 is set" if constants.HF_HUB_OFFLINE else f"cannot reach {hub}"
            message = (f"hub: {why}, and {where} is not (or not wholly) in the local Hub cache "
                       f"({constants.HF_HUB_CACHE}); pull it once online")
    except HfHubHTTPError as e:
        status = e.response.status_code if e.response is not None else None
        if status == 401:
            message = f"hub: {hub} answered 401 unauthorized for {where}: {_token_hint(writing)}"
        elif status == 403:
            message = f"hub: {hub} answered 403 forbidden for {where}: {_token_hint(writing)}"
        elif status == 412:
            message = f"hub: {repo_id} changed while pushing (someone else committed); push again"
        else:
            said = (e.server_message or "").strip().splitlines()
            message = f"hub: {hub} answered HTTP {status} for {where}" + (f": {said[0]}" if said else "")
    except OSError as e:
        if not str(e).startswith("Consistency check failed"):
            raise  # the disk's, reported by the CLI as such
        # huggingface_hub's own message is two lines and suggests an option the CLI does not have
        message = f"hub: {where}: {str(e).splitlines()[0]} Pull again"
    except ValueError as e:
        if not (isinstance(e, HFValidationError) or str(e).startswith("Invalid metadata")):
            raise  # a bug of ours, not the user's to fix
        # the Hub refused the model card's metadata (validate-yaml), or the client refused an argument
        lines = [line.strip(" -") for line in str(e).splitlines() if line.strip(" -")]
        message = f"hub: {where}: {'; '.join(lines) or type(e).__name__}"
    except _transport_errors() as e:
        kind = type(e).__name__
        text = (str(e).splitlines() or [""])[0]
        if "Connect" in kind:
            message = f"hub: cannot connect to {hub} ({text or kind}); with HF_HUB_OFFLINE=1 a pull reads the cache"
        elif "Timeout" in kind:
            message = f"hub: {hub} did not answer in time ({kind}); try again"
        else:
            message = f"hub: the connection to {hub} was dropped ({text or kind}); try again"
    finally:
        hf_logger.setLevel(level)
    if message is not None:
        token = get_token()
        if token and len(token) >= 8:
            message = message.replace(token, "***")  # in case a server or library echoes it back
        raise UserError(message)


@contextmanager
def _no_progress_bars() -> Iterator[None]:
    """huggingface_hub's download bars are noise for kilobyte files; restore whatever was set before."""
    from huggingface_hub.utils import are_progress_bars_disabled, disable_progress_bars, enable_progress_bars

    if os.environ.get("HF_HUB_DISABLE_PROGRESS_BARS") is not None:  # the user's choice, either way
        yield
        return
    was = are_progress_bars_disabled()
    disable_progress_bars()
    try:
        yield
    finally:
        if not was:
            enable_progress_bars()
