"""Why a command was refused before it trained: one base class, so that ``train.py`` prints
one line (``error: ...``, exit status 2) instead of a traceback for each of them.

Each error also derives from the built-in a caller would catch (``ValueError`` for a bad value,
``FileExistsError`` for a directory that holds a run, ...), so code that handles those still does.
"""

from __future__ import annotations


class Refused(Exception):
    """A command refused before it changed anything: the message says what and what to do."""


class ConfigError(Refused, ValueError):
    """A config value or key that is not allowed."""


class RunExists(Refused, FileExistsError):
    """``exists=error`` and the run directory already holds a run."""


class RunDirectoryBusy(Refused, RuntimeError):
    """Another training holds the run directory's lock."""
