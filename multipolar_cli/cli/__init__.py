"""The `multipolar` command line: a thin layer that parses arguments and delegates to the library.

One module per stage registers its commands on the shared typer app (`common.app`).
"""

from __future__ import annotations

import logging
import os
import signal
import sys

from typer import Abort

try:  # recent typer vendors click; older releases use click itself
    from typer._click.exceptions import ClickException, NoArgsIsHelpError, UsageError
except ImportError:  # pragma: no cover
    from click.exceptions import ClickException, UsageError

    NoArgsIsHelpError = ()

# in pipeline order: `multipolar --help` lists the commands as they are imported
from multipolar_cli.cli import envs_cmd, zoo_cmd, train_cmd, report_cmd, deploy_cmd, maint_cmd  # noqa: F401, I001
from multipolar_cli.cli.common import _early_ci, _warn, app, err


_signal: list[int] = []  # the terminating signal received, if any

# what an interrupted command leaves, said after "interrupted" by the commands that train
_INTERRUPTED = {
    "transfer": " (unfinished runs were removed; finished ones are kept)",
    "sweep": " (unfinished runs were removed; finished ones are kept: rerun the same command to resume)",
    "train-source": " (sources already trained are kept; rerun the same command to train the rest)",
}


def _on_sigterm(signum: int, frame: object) -> None:
    """SIGTERM is handled like Ctrl-C: unfinished runs removed, finished ones kept."""
    _signal.append(signum)
    raise KeyboardInterrupt


class _LogWarnings(logging.Handler):
    """The package's log (warnings and above) as the CLI's one-line warnings."""

    def emit(self, record: logging.LogRecord) -> None:
        _warn(record.getMessage())


def main() -> None:
    from multipolar_cli.errors import UserError

    signal.signal(signal.SIGTERM, _on_sigterm)
    package_log = logging.getLogger("multipolar_cli")
    package_log.addHandler(_LogWarnings(logging.WARNING))
    package_log.propagate = False

    if sys.argv[1:2] == ["report"]:
        # report's wall time is mostly its CI process importing scipy.stats: start it before typer
        # parses the arguments (~0.3 s, most of it importing pydantic); unused, it is stopped below
        from multipolar_cli.report.ci_worker import ONE_BLAS_THREAD, CIWorker

        for var, n in ONE_BLAS_THREAD.items():  # nor does this process call BLAS (numpy not yet imported)
            os.environ.setdefault(var, n)
        _early_ci.append(CIWorker())
    try:
        rc = app(standalone_mode=False)
    except UserError as e:
        err.print(f"error: {e}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(2)
    except NoArgsIsHelpError as e:
        e.show()
        sys.exit(0)
    except UsageError as e:
        hint = f" (see `{e.ctx.command_path} --help`)" if e.ctx is not None else ""
        err.print(f"error: {e.format_message()}{hint}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(2)
    except ClickException as e:
        err.print(f"error: {e.format_message()}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(e.exit_code)
    except OSError as e:  # a folder where a file goes, no permission, a full disk: the user's to fix
        where = f": {e.filename}" if e.filename else ""
        err.print(f"error: {e.strerror or e}{where}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(2)
    except (Abort, KeyboardInterrupt):
        rc = 130
    finally:
        while _early_ci:
            _early_ci.pop().close()
    if rc == 130:  # Ctrl-C (typer may return it as an exit code) or SIGTERM
        what = "terminated" if _signal else "interrupted"
        err.print(what + _INTERRUPTED.get(sys.argv[1] if len(sys.argv) > 1 else "", ""), markup=False, soft_wrap=True)
        sys.exit(128 + _signal[0] if _signal else 130)
    sys.exit(rc if isinstance(rc, int) else 0)
