"""`report.bootstrap_cis` in a child process, started before the runs are read.

`multipolar report` spends about a second importing scipy.stats and about as long reading 10,000 runs;
one Python process cannot overlap the two (both hold the GIL). The child imports scipy while the
parent reads; the parent then sends it the scores and gets the CIs back: the same function on the same
float64 values, so the same numbers. The parent never imports scipy.

Protocol over the child's stdin/stdout (no pickle): one JSON line {"n_resamples", "confidence", "seed",
"sizes"}, then the samples as one float64 array; back, a (samples, 3) float64 array of (mean, lo, hi).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Sequence

# the child takes the parent's sys.path, so it imports the same multipolar_cli, numpy and scipy
_CHILD = ("import json, sys; sys.path[:] = json.loads(sys.argv[1]); "
          "from multipolar_cli.report.ci_worker import serve; serve()")
# The bootstrap calls no BLAS, but numpy's and scipy's OpenBLAS each start a thread per core when
# imported: ~0.25 s of CPU here, which the report process needs on a 2-core machine.
ONE_BLAS_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


class CIWorker:
    """A `report.CIFunction` computed by a child process that starts importing scipy at construction.

    Call it once. If the child cannot start or fails, the CIs are computed in this process instead.
    """

    def __init__(self) -> None:
        self._proc: subprocess.Popen | None = None
        if sys.executable:
            try:  # its stderr is dropped: on any failure the same CIs come from this process
                self._proc = subprocess.Popen([sys.executable, "-c", _CHILD, json.dumps(sys.path)],
                                              stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                              stderr=subprocess.DEVNULL, env={**os.environ, **ONE_BLAS_THREAD})
            except OSError:
                pass

    def __call__(self, samples: Sequence[Sequence[float]], n_resamples: int, confidence: float,
                 seed: int) -> list[tuple[float, float, float]]:
        proc, self._proc = self._proc, None
        if proc is not None:
            cis = _ask(proc, samples, n_resamples, confidence, seed)
            if cis is not None:
                return cis
        from multipolar_cli.report.stats import bootstrap_cis

        return bootstrap_cis(samples, n_resamples, confidence, seed)

    def close(self) -> None:
        """Stop the child if it was never called (e.g. the runs folder held no runs)."""
        if self._proc is not None:
            self._proc.kill()
            self._proc.communicate()
            self._proc = None

    def __enter__(self) -> CIWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _ask(proc: subprocess.Popen, samples: Sequence[Sequence[float]], n_resamples: int, confidence: float,
         seed: int) -> list[tuple[float, float, float]] | None:
    """The child's answer, or None if it failed."""
    import numpy as np

    head = json.dumps({"n_resamples": n_resamples, "confidence": confidence, "seed": seed,
                       "sizes": [len(s) for s in samples]})
    values = [np.asarray(s, dtype="<f8") for s in samples]
    out, _ = proc.communicate(b"".join([head.encode(), b"\n", *(v.tobytes() for v in values)]))
    if proc.returncode != 0 or len(out) != len(samples) * 3 * 8:
        return None
    return [(float(m), float(lo), float(hi)) for m, lo, hi in np.frombuffer(out, dtype="<f8").reshape(-1, 3)]


def serve() -> None:
    """The child: import scipy.stats now, then answer one request from stdin on stdout."""
    import numpy as np
    import scipy.stats  # noqa: F401  (the point of this process: imported while the parent reads)

    from multipolar_cli.report.stats import bootstrap_cis

    stdin = sys.stdin.buffer
    line = stdin.readline()
    if not line:  # the parent closed the pipe: nothing to compute
        return
    req = json.loads(line)
    sizes = req["sizes"]
    values = np.frombuffer(stdin.read(sum(sizes) * 8), dtype="<f8")
    samples = np.split(values, np.cumsum(sizes)[:-1]) if sizes else []
    cis = bootstrap_cis(samples, req["n_resamples"], req["confidence"], req["seed"])
    sys.stdout.buffer.write(np.asarray(cis, dtype="<f8").reshape(-1, 3).tobytes())
    sys.stdout.buffer.flush()
    # the parent waits for this process to end; tearing down scipy's modules would cost it ~0.2 s,
    # and there is nothing left to clean up (multiprocessing's workers end the same way)
    os._exit(0)
