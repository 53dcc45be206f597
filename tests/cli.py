"""The CLI in the test process: `nova-uad ARGS` as `app.cli.main` runs it, with its own stdin, stdout and stderr.

For tests of a command's logic: the policy stack is already imported here, so a call costs what the command
does, not a fresh interpreter's PyTorch and LeRobot import (about 9 s on these machines). Tests of the
README's command lines, of signals and of kills still run the real executable in a subprocess.
"""

from __future__ import annotations

import contextlib
import io
import os
import signal
import sys
from dataclasses import dataclass

from app.cli import main


@dataclass(frozen=True)
class Result:
    returncode: int
    stdout: str
    stderr: str


def run_cli(*args: str, stdin: str = "", cwd=None) -> Result:
    """``nova-uad *args`` in-process; what it prints is captured and the signal handlers it installs are undone."""
    out, err = io.StringIO(), io.StringIO()
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT)}
    here = os.getcwd()
    saved_stdin = sys.stdin
    try:
        if cwd is not None:
            os.chdir(cwd)
        sys.stdin = io.StringIO(stdin)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main([str(a) for a in args])
            except SystemExit as exc:  # argparse's usage errors
                code = exc.code if isinstance(exc.code, int) else 2
    finally:
        sys.stdin = saved_stdin
        os.chdir(here)
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    return Result(code, out.getvalue(), err.getvalue())
