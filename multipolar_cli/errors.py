"""The one exception type the CLI turns into a one-line message and exit code 2, and how a message
shows a value it did not make."""

from __future__ import annotations

import os
from typing import Any


class UserError(Exception):
    """Bad input from the user: reported as `error: <message>` with exit code 2, no traceback."""


def described(value: Any) -> str:
    """A foreign value (a file's JSON, a pickle's) in a one-line message: short, and never the repr of a
    deep or huge one (a list of references to one large string has a repr gigabytes long)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, float) or isinstance(value, int) and abs(value) < 10**30:
        return repr(value)
    if isinstance(value, int):
        return "a huge integer"
    if isinstance(value, str):
        return repr(value[:40]) + ("..." if len(value) > 40 else "")
    name = {dict: "object", list: "list"}.get(type(value), type(value).__name__)
    return f"{'an' if name[0] in 'aeiou' else 'a'} {name}"


def not_a_file(path: os.PathLike | str) -> str:
    """Why `path`, which is not a regular file, cannot be read as one: for "X <reason>" messages."""
    if os.path.isdir(path):
        return "is a folder, not a file"
    return "is not a regular file" if os.path.lexists(path) else "does not exist"
