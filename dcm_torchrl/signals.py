"""Stopping a run cleanly: on SIGINT, SIGTERM and SIGHUP, and when its update diverges.

Why all three: ``timeout``, SLURM and docker stop a process with SIGTERM, a closed terminal sends
SIGHUP, and Python turns only SIGINT into an exception; the others kill the process before it
writes anything. And why a handler for SIGINT too: Python's own raises ``KeyboardInterrupt``
again on a second Ctrl-C, in the middle of the files the first one is writing.

Inside :func:`stop_on_signals` the first of these signals raises :class:`Interrupted` (a
``KeyboardInterrupt``, so code that already handles Ctrl-C handles the others the same way);
any further one is ignored until the block ends, so the run's files are finished, and after a
SIGTERM or SIGHUP also afterwards (the process is on its way out). Off the main thread (where
Python cannot install handlers) it changes nothing.
"""

from __future__ import annotations

import contextlib
import signal
import threading

#: The signals that stop a run with its results written.
STOP_SIGNALS = tuple(
    getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name)
)


class RunStopped(BaseException):
    """What a run that ended early says: where it stopped, where its files are, the exit status.

    The trainer sets :attr:`step` and :attr:`run_dirs` once the files are written.
    """

    exit_code: int
    step: int | None = None
    run_dirs: tuple = ()
    hint: str = ""  # said after the step

    def cause(self) -> str:
        raise NotImplementedError

    def report(self, total_steps: int) -> str:
        """The one line ``train.py`` prints."""
        where = ", ".join(map(str, self.run_dirs[:2])) + (" ..." * (len(self.run_dirs) > 2))
        return (
            f"{self.cause()} at step {self.step} of {total_steps}{self.hint}; the run so far "
            f"(summary.json, tables, TensorBoard events) is in {where or '-'}"
        )


class Interrupted(RunStopped, KeyboardInterrupt):
    """A run stopped by ``signum``; the exit status a shell expects is ``128 + signum``."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name

    @property
    def exit_code(self) -> int:
        return 128 + self.signum

    def cause(self) -> str:
        return f"interrupted by {self.name}"


@contextlib.contextmanager
def stop_on_signals():
    """Within the block, the first stop signal raises :class:`Interrupted`; later ones are
    ignored (see the module docstring)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []

    def handler(signum, frame):
        if not received:
            received.append(signum)
            raise Interrupted(signum)

    previous = {s: signal.signal(s, handler) for s in STOP_SIGNALS}
    try:
        yield
    finally:
        for s, h in previous.items():
            # After SIGTERM or SIGHUP the process is on its way out: a repeated request must not
            # kill it before it reports (exit status 128 + signum). Ctrl-C gets its handler back,
            # so that an interactive session can interrupt its next run.
            stopping = received and received[0] != signal.SIGINT and s != signal.SIGINT
            signal.signal(s, signal.SIG_IGN if stopping else h)


class Diverged(RunStopped, RuntimeError):
    """Every run's Q function stopped being finite at ``step`` (``on_divergence=stop``); the
    run's files are written. Exit status 3."""

    exit_code = 3
    hint = ": the Q function is not finite (docs/theory.md; on_divergence=continue trains on)"

    def __init__(self, step: int):
        super().__init__(f"the update diverged at step {step}")
        self.step = step

    def cause(self) -> str:
        return "diverged"
