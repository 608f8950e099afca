"""Pinning a benchmark to one CPU, before NumPy and torch load (stdlib only, so importable first)."""

from __future__ import annotations

import os


def pin_to_one_cpu(argv: list[str]) -> None:
    """Run on one CPU (`--cpu N`; default the last allowed; -1 leaves it to the scheduler): this host's
    two vCPUs run at different speeds. Done before NumPy and torch load: pinned only after they have
    started their threads, the two lockstep threads' times came out 25 % apart by who went first."""
    cpu = argv[argv.index("--cpu") + 1] if "--cpu" in argv[:-1] else \
        next((a.split("=", 1)[1] for a in argv if a.startswith("--cpu=")), None)
    if cpu != "-1":
        os.sched_setaffinity(0, {int(cpu) if cpu is not None else max(os.sched_getaffinity(0))})
