"""Errors that end a command with one line for the operator (no traceback). Import-light on purpose."""


class UserError(Exception):
    """A failure with a one-line message for the operator (bad input, missing file, unreachable device)."""


class MotionStopped(RuntimeError):
    """A motion was refused or stopped by a safety check or an unreachable target; the message says why."""


class PolicyLoadError(UserError, RuntimeError):
    """A checkpoint or tokenizer that cannot be used, with a one-line reason."""
