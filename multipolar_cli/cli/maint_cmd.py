"""`multipolar clean` and `multipolar upgrade`: looking after run folders and zoos."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from multipolar_cli.cli.common import app, err


@app.command("clean")
def clean(
    folders: Annotated[list[Path], typer.Argument(help="Runs or zoo folders to clean.")],
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Only list what would be removed.")] = False,
    keep_failed: Annotated[bool, typer.Option("--keep-failed", help="Keep failed runs' folders.")] = False,
) -> None:
    """Remove what interrupted work left: unfinished `.partial-*` run folders of ended processes,
    failed runs kept for inspection, temp files of interrupted writes (older than an hour), and the
    claims on runs (`.<run>.claim`) of processes that ended.

    Example: multipolar clean runs zoo --dry-run
    """
    from multipolar_cli.errors import UserError
    from multipolar_cli.fileio import leftovers, remove, unjudged
    from multipolar_cli.training import claims

    for f in folders:
        if not f.is_dir():
            raise UserError(f"{f} is not a folder")
    found = [p for f in folders for p in leftovers(f, failed_too=not keep_failed)]
    stale = [p for f in folders for p in claims.stale(f)]  # claims on runs of processes that are gone
    for p in found + stale:
        print(p)
    if dry_run:
        err.print(f"would remove {len(found) + len(stale)} leftover(s)", highlight=False)
        return
    kept = remove(found) + [p for p in stale if not claims.remove_stale(p)]
    found += stale
    for p in kept:
        why = "" if os.access(p.parent, os.W_OK) else f" (no permission to change {p.parent})"
        err.print(f"could not remove {p}{why}", highlight=False)
    err.print(f"removed {len(found) - len(kept)} leftover(s)", highlight=False)
    others = [p for f in folders for p in unjudged(f)]
    if others:
        err.print(f"kept {len(others)} unfinished run folder(s) whose process this machine cannot tell has ended "
                  f"(another host's, or without an owner record), e.g. {others[0]}: remove them by hand once "
                  "nothing writes them", highlight=False, soft_wrap=True)
    if kept:
        raise typer.Exit(1)


@app.command("upgrade")
def upgrade(
    paths: Annotated[list[Path], typer.Argument(help="Zoo files or folders, run folders or folders of runs.")],
) -> None:
    """Re-hash files written by multipolar 0.1 (zoo format 1, target policies format 1), whose hashes did
    not cover all they hold, so that this version verifies them in full.

    Only for files you made or trust: what the old hash did not cover is taken as it is.

    Example: multipolar upgrade myzoo runs/old-sweep
    """
    from multipolar_cli.deploy.target import upgrade_policy_v1
    from multipolar_cli.errors import UserError
    from multipolar_cli.zoo.store import needs_upgrade, upgrade_v1

    done = 0
    for root in paths:
        if not root.exists():
            raise UserError(f"{root} does not exist")
        # regular files only: opening a FIFO under a .safetensors name would block for good
        files = [root] if root.is_file() else sorted(f for f in root.rglob("*.safetensors") if f.is_file())
        for f in files:
            kind = needs_upgrade(f)
            if kind == "source":
                upgrade_v1(f)
            elif kind == "target" and ".partial" not in str(f.parent):
                upgrade_policy_v1(f.parent)
            else:
                continue
            done += 1
            err.print(f"upgraded {f}", highlight=False)
    err.print(f"{done} file(s) upgraded", highlight=False)
