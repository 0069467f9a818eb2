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

    The trainer sets :attr:`step`, :attr:`total_steps`, :attr:`run_dirs`, :attr:`resumable` (whether a checkpoint of
    this step was written) and :attr:`failed_writes` once the files are written.
    """

    exit_code: int
    step: int | None = None
    total_steps: int | None = None
    run_dirs: tuple = ()
    resumable: bool = False
    failed_writes: tuple = ()  # "file: error" of each file that could not be written
    hint: str = ""  # said after the step

    def cause(self) -> str:
        raise NotImplementedError

    def report(self, total_steps: int | None = None) -> str:
        """The one line ``train.py`` prints."""
        total_steps = self.total_steps if total_steps is None else total_steps
        where = ", ".join(map(str, self.run_dirs[:2])) + (" ..." * (len(self.run_dirs) > 2))
        line = f"{self.cause()} at step {self.step} of {total_steps}{self.hint}"
        if self.resumable and self.run_dirs:
            line += f"; resume with: python train.py resume={self.run_dirs[0]}"
        else:
            line += (
                f"; the run so far (summary.json, tables, TensorBoard events) is in {where or '-'}"
            )
        if self.failed_writes:
            line += f"; could not write {'; '.join(self.failed_writes)}"
        return line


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
        return "interrupted"

    @property
    def hint(self) -> str:
        return f" ({self.name})"


class SignalLatch:
    """The first stop signal of a block, and whether it may interrupt the code now.

    While :attr:`deferring` is True (the trainer sets it around each training step, with its
    logging, evaluation and checkpoint), a signal is only recorded, and :meth:`check` raises it
    at the end of that step: so a checkpoint always holds the state between two steps, never
    one half-way through an update. Outside, it raises at once.
    """

    def __init__(self):
        self.received: int | None = None
        self.deferring = False
        self._raised = False

    def handler(self, signum, frame) -> None:
        if self.received is not None:
            return  # a repeated request: already stopping
        self.received = signum
        if not self.deferring:
            self._raise()

    def check(self) -> None:
        """Raises :class:`Interrupted` if a signal came while deferring."""
        if self.received is not None and not self._raised:
            self._raise()

    def _raise(self) -> None:
        self._raised = True
        raise Interrupted(self.received)


@contextlib.contextmanager
def stop_on_signals():
    """Within the block, the first stop signal raises :class:`Interrupted` (at once, or at the
    end of a deferred section: :class:`SignalLatch`); later ones are ignored (see the module
    docstring). Yields the latch."""
    latch = SignalLatch()
    if threading.current_thread() is not threading.main_thread():
        yield latch
        return
    previous = {s: signal.signal(s, latch.handler) for s in STOP_SIGNALS}
    try:
        yield latch
    finally:
        received = latch.received
        for s, h in previous.items():
            # After SIGTERM or SIGHUP the process is on its way out: a repeated request must not
            # kill it before it reports (exit status 128 + signum). Ctrl-C gets its handler back,
            # so that an interactive session can interrupt its next run.
            stopping = received is not None and received != signal.SIGINT and s != signal.SIGINT
            signal.signal(s, signal.SIG_IGN if stopping else h)


class WritesFailed(RunStopped, OSError):
    """The run trained to the end but some of its files could not be written (a full disk);
    every other file was. Exit status 4."""

    exit_code = 4

    def cause(self) -> str:
        return "finished"


class Diverged(RunStopped, RuntimeError):
    """Every run's Q function stopped being finite at ``step`` (``on_divergence=stop``); the
    run's files are written. Exit status 3."""

    exit_code = 3
    hint = (
        ": the Q function is not finite (docs/theory.md; on_divergence=continue trains on); "
        "the last checkpoint before it is kept"
    )

    def __init__(self, step: int):
        super().__init__(f"the update diverged at step {step}")
        self.step = step

    def cause(self) -> str:
        return "diverged"
