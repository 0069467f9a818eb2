"""Checkpoints: everything a training needs to go on exactly as if it had never stopped.

A checkpoint is one file, ``<run dir>/checkpoints/step_<N>.pt``, written atomically
(:mod:`dcm_torchrl.io`); a run directory keeps the latest ``checkpoint_keep``. It holds plain
tensors, numbers, strings, lists and dicts only, so that it loads with
``torch.load(weights_only=True)``, which runs no code from the file:

- ``format``, ``package``: what the file is (a foreign ``.pt`` file is refused by name);
- ``config``: the resolved :class:`~dcm_torchrl.config.TrainConfig`, as a dict; resuming
  rebuilds the run from it, and loading into a trainer with another config names the keys
  that differ;
- ``trainer``: the step counter, the metric window, the learning curves, the evaluations, the
  divergence record, the wall time so far, where the run logs (variant, env label);
- ``learner``: :meth:`~dcm_torchrl.learners.Learner.training_state` (tables; or network, target
  network, optimiser and replay buffer) and the exploration stream's clock;
- ``env``, ``eval_env``, ``evaluator``: the environments' state tensors and random clocks.

Every random number in the package is counter-based (:mod:`dcm_torchrl.rng`), so a clock is
all a random stream needs; no ``torch.Generator`` state is involved.
"""

from __future__ import annotations

import re
import shutil
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from dcm_torchrl.errors import Refused
from dcm_torchrl.io import save_torch, write_text

#: Bumped whenever the layout of a checkpoint changes; one this version cannot read is refused
#: by its number. 2: the moving target's state is flat cells (format 1 held coordinates, which
#: its ``set_env_state`` still converts), so a package that reads only 1 refuses a 2 by name
#: instead of failing at the first step.
FORMAT = 2
READABLE_FORMATS = (1, 2)
PACKAGE = "dcm_torchrl"
CHECKPOINTS = "checkpoints"
_NAME = re.compile(r"step_(\d+)\.pt")

#: Keys that record how a config was made, not what the run does (``presets_applied``: the
#: presets' values are in the config itself); an older checkpoint has none of them.
RECORDS = ("presets_applied",)
#: Keys a resumed run may change: none of them changes a number the run computes.
RESUMABLE_CHANGES = (
    "total_steps",
    "progress",
    "checkpoint_interval",
    "checkpoint_keep",
    "compile",
    "native",
    "on_divergence",
    "exists",
    "resume",
)


class CheckpointError(Refused, ValueError):
    """A checkpoint that is missing, unreadable, foreign or of another run."""


def checkpoint_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / CHECKPOINTS


def checkpoints(run_dir: str | Path) -> list[Path]:
    """The run directory's checkpoints, oldest first."""
    found = []
    for path in checkpoint_dir(run_dir).glob("step_*.pt"):
        match = _NAME.fullmatch(path.name)
        if match:
            found.append((int(match.group(1)), path))
    return [path for _, path in sorted(found)]


def save(run_dir: str | Path, payload: dict, keep: int) -> Path:
    """Writes ``payload`` as the checkpoint of its step, then deletes all but the ``keep``
    latest. The new file is complete before any old one goes, so a kill at any moment leaves
    at least one whole checkpoint."""
    step = int(payload["trainer"]["step"])
    path = save_torch(checkpoint_dir(run_dir) / f"step_{step:010d}.pt", payload)
    for old in checkpoints(run_dir)[:-keep]:
        old.unlink(missing_ok=True)
    return path


def load(path: str | Path) -> dict:
    """The checkpoint at ``path``: a checkpoint file, or a run directory (its latest).

    ``CheckpointError`` names the file and what is wrong: nothing there, unreadable (a
    truncated or damaged file), or not a checkpoint of this package (of another format).
    """
    path = Path(path)
    if path.is_dir():
        found = checkpoints(path)
        if not found:
            raise CheckpointError(_missing(path))
        path = found[-1]
    elif not path.exists():
        raise CheckpointError(f"resume={path}: no such run directory or checkpoint file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - any failure to read is "unreadable"
        why = str(error).split(". ")[0].strip()
        older = len(checkpoints(path.parent.parent)) - 1 if path.parent.name == CHECKPOINTS else 0
        hint = f"; delete it to resume from the one before ({older} left)" if older > 0 else ""
        raise CheckpointError(
            f"checkpoint {path} is unreadable (truncated or damaged?): "
            f"{type(error).__name__}: {why}{hint}"
        ) from None
    if not isinstance(payload, Mapping) or payload.get("package") != PACKAGE:
        raise CheckpointError(
            f"{path} is not a {PACKAGE} checkpoint (a run's checkpoints are "
            f"<run dir>/{CHECKPOINTS}/step_<N>.pt; qtable.pt holds only the final tables)"
        )
    if payload.get("format") not in READABLE_FORMATS:
        raise CheckpointError(
            f"checkpoint {path} has format {payload.get('format')}, this version of {PACKAGE} "
            f"reads formats {list(READABLE_FORMATS)}"
        )
    payload["path"] = str(path)
    return payload


#: In each other run directory of a batch (``runs=R``), the name of the one holding its checkpoint.
BATCH_POINTER = "batch.txt"


def point_to_batch(run_dir: Path, owner: Path) -> None:
    """Records in ``run_dir`` that its run's checkpoint is the batch's, in ``owner``."""
    write_text(checkpoint_dir(run_dir) / BATCH_POINTER, f"{owner}\n")


def _missing(run_dir: Path) -> str:
    made_here = run_dir.exists() and {p.name for p in run_dir.iterdir()} <= {"train.log"}
    if made_here and not any(p.stat().st_size for p in run_dir.iterdir()):
        # Made by this very command: Hydra creates the run directory (and its log) first.
        shutil.rmtree(run_dir, ignore_errors=True)
    if not run_dir.exists():
        return f"resume={run_dir}: no such run directory"
    runs = sorted(p.parent.name for p in run_dir.glob(f"*/{CHECKPOINTS}"))
    if runs:
        return (
            f"resume={run_dir}: no checkpoint here; it holds the runs {', '.join(runs)}: "
            f"resume=<one of them> (a batch of runs: its first)"
        )
    pointer = checkpoint_dir(run_dir) / BATCH_POINTER
    if pointer.exists():
        owner = pointer.read_text().strip()
        return (
            f"resume={run_dir}: this run was trained in a batch of runs whose checkpoint is "
            f"in {owner}; resume with: python train.py resume={owner}"
        )
    return (
        f"resume={run_dir}: no checkpoint in {checkpoint_dir(run_dir)} (the run wrote none: "
        "it is from an older version, or it was stopped by SIGKILL before its first checkpoint)"
    )


# ---------------------------------------------------------------------------- identity
def _flat(tree: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(tree, Mapping):
        out = {}
        for key, value in tree.items():
            out.update(_flat(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: tree}


def differences(saved: Mapping, current: Mapping, ignore=RESUMABLE_CHANGES) -> list[str]:
    """``key: saved -> current`` for each config key that differs (dotted names), except the
    top-level keys in ``ignore``."""
    a, b = _flat(saved), _flat(current)
    out = []
    for key in sorted(set(a) | set(b)):
        if key.split(".")[0] in ignore:
            continue
        if a.get(key, "<absent>") != b.get(key, "<absent>"):
            out.append(
                f"{key}: {a.get(key, '<absent>')!r} in the checkpoint, {b.get(key, '<absent>')!r} here"
            )
    return out


def check_compatible(payload: dict, config) -> None:
    """Refuses a checkpoint of another run, naming every key that differs.

    The checkpoint's config is compared as :func:`config_from_checkpoint` reads it: a key that
    a later version added (absent from an older checkpoint) takes its default, which is what
    the older version did, so it is no difference. :data:`RECORDS` are no difference either.
    """
    diff = differences(
        asdict(config_from_checkpoint(payload)), asdict(config), RESUMABLE_CHANGES + RECORDS
    )
    if diff:
        raise CheckpointError(
            f"checkpoint {payload.get('path', '')} is of another run: " + "; ".join(diff)
        )


def config_from_checkpoint(payload: dict, changes: Mapping[str, Any] | None = None):
    """The :class:`~dcm_torchrl.config.TrainConfig` a checkpoint was written by, with
    ``changes`` (keys of :data:`RESUMABLE_CHANGES` only) applied; validated as usual."""
    from dcm_torchrl.algorithms import ALGO_CONFIGS, Q_FUNCTIONS
    from dcm_torchrl.config import ENV_CONFIGS, TrainConfig

    saved = dict(payload["config"])
    refused = sorted(set(changes or {}) - set(RESUMABLE_CHANGES))
    if refused:
        raise CheckpointError(
            f"resume continues a run as it was configured; {', '.join(refused)} would change "
            f"it. With resume only these may be given: {', '.join(RESUMABLE_CHANGES)}"
        )
    parts = {}
    for key, registry in (("env", ENV_CONFIGS), ("algo", ALGO_CONFIGS)):
        name = saved[key]["name"]
        if name not in registry:
            raise CheckpointError(f"checkpoint {payload.get('path')}: unknown {key} {name!r}")
        parts[key] = registry[name](**saved[key])
    q_name = saved["q"]["name"]
    if q_name not in Q_FUNCTIONS:
        raise CheckpointError(
            f"checkpoint {payload.get('path')}: q={q_name} is not registered in this process "
            "(a network of your own: register it as when the run started)"
        )
    parts["q"] = Q_FUNCTIONS[q_name].config(**saved["q"])
    saved.update(parts)
    saved.update(changes or {})
    return TrainConfig(**saved)
