"""The operator console: prompts, the end-of-episode key, a live status line and the label question.

Lines are read on a thread of their own, so an episode can watch for END_KEY while it runs.
"""

from __future__ import annotations

import queue
import sys
import threading
import time

from app.errors import UserError

END_KEY = "e"
PIPED_PROGRESS_PERIOD_S = 5.0  # without a terminal: one progress line this often instead of a live status line


class Operator:
    """Prompts on the terminal; lines come from a reader thread so the episode can watch for END_KEY."""

    def __init__(self, interactive: bool, stream_in=None, stream_out=None):
        self.interactive = interactive
        self.out = stream_out or sys.stdout
        self._lines: queue.Queue = queue.Queue()
        self._peeked: str | None = None
        self._last_progress = -PIPED_PROGRESS_PERIOD_S
        if interactive:
            source = stream_in or sys.stdin
            threading.Thread(target=self._read, args=(source,), daemon=True, name="operator-input").start()

    def _read(self, source) -> None:
        for line in source:
            self._lines.put(line.rstrip("\n"))
        self._lines.put(None)  # end of input

    def say(self, text: str) -> None:
        print(text, file=self.out, flush=True)

    def ask(self, prompt: str) -> str:
        self.out.write(prompt)
        self.out.flush()
        if self._peeked is not None:
            line, self._peeked = self._peeked, None
        else:
            line = self._lines.get()
        if line is None:
            raise UserError("input ended (stdin closed) while waiting for the operator")
        return line.strip()

    def end_requested(self) -> bool:
        """True (and consumed) if the next typed line is END_KEY; other lines are kept for the prompts."""
        if not self.interactive:
            return False
        if self._peeked is None:
            try:
                self._peeked = self._lines.get_nowait()
            except queue.Empty:
                return False
        if self._peeked is not None and self._peeked.strip().lower() == END_KEY:
            self._peeked = None
            return True
        return False

    def status(self, text: str) -> None:
        """A live status line on a terminal; piped (systemd, CI, tee), one line every few seconds."""
        if self.out.isatty():
            self.out.write("\r" + text.ljust(100)[:100])
            self.out.flush()
            return
        now = time.monotonic()
        if text and now - self._last_progress >= PIPED_PROGRESS_PERIOD_S:
            self._last_progress = now
            self.say(text)

    def label(self) -> tuple[str | None, str]:
        if not self.interactive:
            return None, ""
        choices = {"s": "success", "f": "failure", "d": "discard"}
        while True:
            answer = self.ask("label this episode: [s]uccess, [f]ailure or [d]iscard? ").lower()
            if answer in choices or answer in choices.values():
                label = choices.get(answer, answer)
                break
            self.say(f"  please answer s, f or d (got {answer!r})")
        note = self.ask("note (optional, Enter to skip): ")
        return label, note
