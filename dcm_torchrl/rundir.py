"""A run directory: where a training run's files go, and what its ``summary.json`` says.

A run directory holds the TensorBoard events, ``summary.json`` (the learning curves and final
numbers), ``qtable.pt`` (the final tables), the resolved ``config.yaml``, ``checkpoints/``
(:mod:`dcm_torchrl.checkpoint`) and train.py's ``.hydra/`` record, each file written
atomically (:mod:`dcm_torchrl.io`). Independent runs trained in one process (``runs=R``) each get
the directory a single run with their seed would get (``log_runs=separate``), or share one with
mean and spread over runs (``log_runs=aggregate``). The trainer produces the numbers; this module
decides where they go and how they are summarised, so that ``results.py`` and ``compare.py`` read
one format.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from pathlib import Path

import yaml

from dcm_torchrl.config import TrainConfig
from dcm_torchrl.errors import RunDirectoryBusy, RunExists
from dcm_torchrl.io import save_torch, write_json, write_text
from dcm_torchrl.metrics import success_metric
from dcm_torchrl.stats import final_value, mean_std

#: Files and directories a run writes; :func:`prepare_run_dir` moves them aside before a rerun.
RUN_FILES = ("summary.json", "qtable.pt", "config.yaml", ".hydra", "checkpoints", "evaluation.json")
#: Where a rerun keeps the last complete run of its directory until it completes itself.
PREVIOUS = "previous"
MOVING_ASIDE = ".previous.partial"  # the move into PREVIOUS, until it is whole


def _artefacts(run_dir: Path) -> list[Path]:
    old = [run_dir / f for f in RUN_FILES if (run_dir / f).exists()]
    return old + sorted(run_dir.glob("events.out.tfevents.*"))


def _complete(run_dir: Path) -> bool:
    try:
        return bool(json.loads((run_dir / "summary.json").read_text()).get("completed"))
    except (OSError, ValueError):
        return False


def prepare_run_dir(run_dir: Path, exists: str) -> None:
    """Refuses (``exists=error``) a directory that holds a run, or (``overwrite``) keeps its last
    complete run in ``previous/`` until the new run completes (:func:`finish_run_dir`).

    So a kill at any moment leaves a complete run: the old one (in ``previous/``, or still in
    place) or the new one. Which run ``previous/`` keeps: the files in place if they are a
    complete run or ``previous/`` is not one; otherwise (an interrupted rerun, with the
    complete run already in ``previous/``) the interrupted files go. Each move is an atomic
    rename; a move cut short by a kill (``.previous.partial/``) is finished by the next start.
    """
    old, moving, previous = _artefacts(run_dir), run_dir / MOVING_ASIDE, run_dir / PREVIOUS
    if old and exists == "error":
        raise RunExists(
            f"run directory {run_dir} already holds a run ({old[0].name}); "
            "pass exists=overwrite or choose another seed/config"
        )
    if moving.exists() or (old and (_complete(run_dir) or not _complete(previous))):
        moving.mkdir(exist_ok=True)
        for f in old:
            os.replace(f, moving / f.name)
        shutil.rmtree(previous, ignore_errors=True)
        os.replace(moving, previous)
    else:
        for f in old:
            shutil.rmtree(f) if f.is_dir() else f.unlink()


def finish_run_dir(run_dir: Path) -> None:
    """The new run is complete: the previous one it replaces goes."""
    shutil.rmtree(run_dir / PREVIOUS, ignore_errors=True)


#: The lock file a training holds in each run directory it writes.
LOCK_FILE = ".lock"


@contextlib.contextmanager
def locked_run_dir(run_dir: Path):
    """Holds ``run_dir``'s lock (``fcntl.flock``) for the block; another training writing the
    same directory (another process, or the same one) is refused at once with
    ``RuntimeError``, instead of both finishing with a mixed result.

    The kernel releases the lock when the process ends, however it ends, so a killed run never
    leaves a stale lock behind. (Where ``fcntl`` does not exist, on Windows, nothing is locked.)
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "another process"
            raise RunDirectoryBusy(
                f"run directory {run_dir} is being written by another training ({holder}); "
                "wait for it to finish or choose another hydra.run.dir"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()}".encode(), 0)
        yield
    finally:
        os.close(fd)  # closing the descriptor releases the lock


def run_dirs(run_dir: Path, cfg: TrainConfig) -> list[Path]:
    """Where each run of ``cfg`` logs under ``log_runs=separate``.

    In the standard layout (``run_dir`` ends in ``seed_<seed>``) the runs are its siblings
    ``seed_<seed + r>``, exactly where a single run with that seed would go; otherwise they are
    subdirectories ``run_dir/seed_<k>``. One run logs into ``run_dir`` itself.
    """
    if cfg.runs == 1:
        return [run_dir]
    if run_dir.name == f"seed_{cfg.seed}":
        return [run_dir.parent / f"seed_{s}" for s in cfg.run_seeds]
    return [run_dir / f"seed_{s}" for s in cfg.run_seeds]


#: libyaml's emitter where PyYAML was built with it (the wheels are), else PyYAML's own.
_DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)


def _plain(node):
    """``node`` with tuples as lists, as OmegaConf would write them."""
    if isinstance(node, dict):
        return {key: _plain(value) for key, value in node.items()}
    if isinstance(node, (list, tuple)):
        return [_plain(value) for value in node]
    return node


def config_yaml(config: dict) -> str:
    """The resolved config as ``config.yaml`` (and TensorBoard's TEXT tab) hold it: the text
    ``OmegaConf.to_yaml`` writes (tested), emitted by PyYAML directly, since a thousand runs
    in one process write a thousand of them (OmegaConf's wrapping costs 3.5 ms a config,
    libyaml 0.25 ms)."""
    return yaml.dump(
        _plain(config),
        Dumper=_DUMPER,
        default_flow_style=False,
        sort_keys=False,
        allow_unicode=True,
    )


def write_config(run_dir: Path, config_text: str) -> None:
    """``config.yaml``: the :func:`config_yaml` text of the run's config."""
    write_text(run_dir / "config.yaml", config_text)


def write_results(run_dir: Path, table_state: dict, summary: dict) -> list[str]:
    """The run's final files: its tables, then its summary (the summary marks a run as done).

    Each is written on its own: one that cannot be written (a full disk) is named in the list
    returned, ``"<file>: <why>"``, and does not stop the other.
    """
    failed = []
    for name, write in (("qtable.pt", save_torch), ("summary.json", write_json)):
        data = table_state if name == "qtable.pt" else summary
        try:
            write(run_dir / name, data)
        except OSError as error:
            failed.append(f"{run_dir / name}: {error.strerror or error}")
    return failed


def run_summary(
    *,
    env_label: str,
    algo: str,
    variant: str,
    robots: int,
    seed: int,
    num_envs: int,
    runs_in_process: int,
    steps: int,
    total_steps: int,
    interrupted: bool,
    diverged_at: int | None,
    wall_time_s: float,
    success_name: str,
    history: dict[str, list[float]],
    eval_history: dict[str, list[float]],
    config: dict,
) -> dict:
    """The ``summary.json`` of one run: identity, progress, final numbers, curves, config."""
    success_key = success_metric(success_name)
    return {
        "env": env_label,
        "algo": algo,
        "variant": variant,
        "label": f"{algo}[{variant}]" if variant else algo,
        "robots": robots,
        "seed": seed,
        "num_envs": num_envs,
        "runs_in_process": runs_in_process,
        "steps": steps,
        "total_steps": total_steps,
        "completed": steps >= total_steps,
        "interrupted": interrupted,
        "diverged_at": diverged_at,
        "wall_time_s": wall_time_s,
        "success_metric": success_key,
        "final": {
            success_key: final_value(history.get(success_key, [])),
            **{f"eval/{k}": v[-1] for k, v in eval_history.items() if k != "step"},
        },
        "history": history,
        "eval_history": eval_history,
        "config": config,
    }


def aggregate_summary(summaries: list[dict], seed: int, run_seeds: list[int], config: dict) -> dict:
    """One summary for all runs: curves are means over runs, ``<key>_std`` their spread."""
    summary = dict(summaries[0])
    summary["seed"] = seed
    summary["run_seeds"] = run_seeds
    summary["config"] = config
    summary["history"] = _combine([s["history"] for s in summaries])
    summary["eval_history"] = _combine([s["eval_history"] for s in summaries])
    finals = [s["final"] for s in summaries]
    shared = [k for k in finals[0] if all(k in f for f in finals)]
    summary["final"] = {k: mean_std([f[k] for f in finals])[0] for k in shared}
    summary["final_per_run"] = finals
    return summary


def _combine(histories: list[dict[str, list[float]]]) -> dict[str, list[float]]:
    out = {"step": histories[0].get("step", [])}
    # Keys logged at every window of every run (``episode_return`` is absent from a window in
    # which no episode ended, so its points would not line up).
    keys = [
        k
        for k in histories[0]
        if k != "step" and all(len(h.get(k, ())) == len(out["step"]) for h in histories)
    ]
    for key in keys:
        points = list(zip(*(h[key] for h in histories), strict=True))
        stats = [mean_std(p) for p in points]
        out[key] = [m for m, _ in stats]
        out[f"{key}_std"] = [s for _, s in stats]
    return out
