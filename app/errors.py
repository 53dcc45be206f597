"""Errors that end a command with one line for the operator (no traceback). Import-light on purpose."""


class UserError(Exception):
    """A failure with a one-line message for the operator (bad input, missing file, unreachable device)."""


class MotionStopped(RuntimeError):
    """A motion was refused or stopped by a safety check or an unreachable target; the message says why."""


class InferenceError(RuntimeError):
    """A chunk that cannot be released (non-finite values, a model failure, a timeout)."""


class PolicyLoadError(UserError, RuntimeError):
    """A checkpoint or tokenizer that cannot be used, with a one-line reason."""


class StopSignal(BaseException):
    """SIGTERM, SIGHUP or SIGTSTP while a command moves the arm: end with a controlled stop, keep the record, ask
    nothing. A BaseException, like KeyboardInterrupt, so that no ``except Exception`` swallows it."""

    def __init__(self, signum: int):
        import signal

        self.signum = signum
        self.name = signal.Signals(signum).name
        super().__init__(f"{self.name} received")


def raise_stop_signal(signum, _frame) -> None:
    """Signal handler for the commands that move the arm (installed by the CLI)."""
    raise StopSignal(signum)


def suspend_if_asked(exc: StopSignal) -> None:
    """After the controlled stop of a SIGTSTP (Ctrl-Z): the arm is at rest and released, so suspend as it asked."""
    import os
    import signal

    if exc.name == "SIGTSTP":
        signal.signal(signal.SIGTSTP, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGTSTP)
