"""The batched training loop: B environments in lockstep feeding one set of Q tables.

With ``runs=R`` the same loop trains ``R`` **independent runs** at once: ``R x num_envs``
environments, ``[R, n, S, A]`` tables, run ``r`` seeded ``seed + r``; each run is exactly the
run it would be alone (same draws, same updates, same curves) and logs as its own run
(``log_runs=separate``, the standard layout ``.../seed_<k>/``) or all as one run with the mean
and standard deviation over runs (``log_runs=aggregate``).

One iteration, for all runs, environments and robots at once::

    q      = Q(s)                       # [B, n, A]
    a      ~ Boltzmann(q / T)           # [B, n]
    s', R  = env.step(a)                # lean tensor path, same code as env.step
    Q     <- Q + alpha * mean(delta)    # TabularQUpdate, delta from the loss module
    reset the environments that are done (partial reset, no host sync)

Logging happens every ``log_interval`` steps, off the hot path. A run directory holds the
TensorBoard events, ``summary.json`` (the learning curve and final numbers), ``qtable.pt``, the
resolved ``config.yaml`` and ``checkpoints/`` (:mod:`dcm_torchrl.checkpoint`; every
``checkpoint_interval`` steps, at the end and on a signal); all are written atomically, and
SIGINT, SIGTERM and SIGHUP still write them. ``Trainer.from_checkpoint(run_dir).train()`` (or
``python train.py resume=<run dir>``) continues a run bit for bit (docs/reliability.md).
"""

from __future__ import annotations

import contextlib
import copy
import math
import signal
import time
import warnings
from dataclasses import asdict
from pathlib import Path

import torch

from dcm_torchrl import checkpoint
from dcm_torchrl.algorithms import build_learner, reference_table
from dcm_torchrl.compiled import compile_step
from dcm_torchrl.config import TrainConfig
from dcm_torchrl.envs import make_env
from dcm_torchrl.evaluation import EpisodeImages, GreedyEvaluator
from dcm_torchrl.grid import (
    apply_grid,
    default_point_variants,
    flat_grid,
    grid_dirs,
    point_algo,
)
from dcm_torchrl.heap import keep_freed_memory
from dcm_torchrl.io import write_text
from dcm_torchrl.logging import ScalarWriter, final_metrics, run_hparams
from dcm_torchrl.memory import check_fits
from dcm_torchrl.metrics import TrainingMetrics, success_metric
from dcm_torchrl.native import native_step
from dcm_torchrl.report import end_of_run
from dcm_torchrl.rundir import (
    aggregate_summary,
    config_yaml,
    finish_run_dir,
    locked_run_dir,
    prepare_run_dir,
    run_dirs,
    run_summary,
    write_config,
    write_results,
)
from dcm_torchrl.signals import Diverged, Interrupted, RunStopped, WritesFailed, stop_on_signals
from dcm_torchrl.stats import mean_std_by_key

#: Seed offsets of the action-selection and evaluation generators, so that no two share a stream.
POLICY_SEED_OFFSET = 1_000_003
EVAL_SEED_OFFSET = 2_000_003


def resolve_device(name: str) -> torch.device:
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            f"device={name!r} is not available here (torch.cuda.is_available() is False); use device=cpu"
        )
    return device


class Trainer:
    """Builds env + learner from a :class:`TrainConfig` and runs the loop."""

    def __init__(self, cfg: TrainConfig):
        check_fits(cfg)  # before anything is allocated: a size error names the sizes
        self.cfg = cfg
        self.device = resolve_device(cfg.device)
        if self.device.type == "cpu":  # glibc: a step's freed tensors stay for the next one
            keep_freed_memory()  # (dcm_torchrl.heap; DCM_TORCHRL_KEEP_HEAP=0: glibc's defaults)
        # A grid (grid.*): `runs` seeds of each point, point-major; else one point, cfg's own.
        self.points = cfg.points
        self.point_algos = [point_algo(cfg.algo, p) for p in self.points]
        self.n_runs = R = cfg.total_runs
        self.run_seeds = cfg.run_seeds * len(self.points)
        self.run_algos = [a for a in self.point_algos for _ in range(cfg.runs)]  # [R]
        self.diverged_at: list[int | None] = [None] * R
        self.env = make_env(
            cfg.env,
            n_robots=cfg.robots,
            num_envs=cfg.num_envs * R,
            device=self.device,
            seed=cfg.seed,
            n_runs=R,
        )
        if cfg.grid:
            self.env.set_run_seeds(self.run_seeds)  # each point's runs: seed, seed + 1, ...
        self.learner = build_learner(
            self.point_algos[0],
            self.env,
            seed=[s + POLICY_SEED_OFFSET for s in self.run_seeds],
            q=cfg.q,
        )
        if cfg.grid:
            apply_grid(self.learner, self.run_algos, self.env, set(flat_grid(cfg.grid)))
        self.metrics = TrainingMetrics(
            cfg.num_envs * R,
            cfg.robots,
            self.env.success_name,
            self.device,
            self.env.phase_names,
            n_runs=R,
        )
        self.step_count = 0
        self.histories: list[dict[str, list[float]]] = [{} for _ in range(R)]
        self.eval_histories: list[dict[str, list[float]]] = [{} for _ in range(R)]
        self.env.reset()
        self.evaluator = None
        if cfg.eval_interval > 0:
            eval_env = make_env(
                cfg.env,
                n_robots=cfg.robots,
                num_envs=cfg.eval_envs * R,
                device=self.device,
                seed=cfg.seed + EVAL_SEED_OFFSET,
                n_runs=R,
            )
            if cfg.grid:
                eval_env.set_run_seeds([s + EVAL_SEED_OFFSET for s in self.run_seeds])
            eval_env.reset()
            eval_env.adopt_layout(self.env)
            self.evaluator = GreedyEvaluator(
                eval_env, seeds=[s + EVAL_SEED_OFFSET for s in self.run_seeds]
            )
        # eval_render: a picture of an evaluated episode at every evaluation (checks for Pillow)
        self.episode_images = EpisodeImages(self.evaluator) if cfg.eval_render else None
        self._reference_eval: list[dict[str, float]] | None = None
        self._resumed: dict | None = None  # the trainer part of a loaded checkpoint
        self._wall_before = 0.0  # wall time of the run before it was resumed
        self._joint_step = self.joint_step
        self._window_steps = 0  # steps recorded in the metrics since the last window
        self.learner.policy.generator_for(self.env.num_envs)  # its keys, before any tracing
        # The robots' coordinates in each transition only for a loss that reads them: the
        # moving target keeps cells and would compute them (docs/performance.md, eighth round).
        self._transition_positions = self.learner.reads_positions
        self._first_step_compiles = cfg.compile  # the progress bar says so until it returns
        #: Which step trains: "native" (the C++ step), "compiled" or "eager" (torch).
        self.step_impl = "compiled" if cfg.compile else "eager"
        if cfg.native:
            self._use_native_step()
        if cfg.compile and self.step_impl == "compiled":
            self._joint_step = compile_step(self.joint_step, Trainer.joint_step)

    def _use_native_step(self) -> None:
        """``native=true``: the C++ step (:mod:`dcm_torchrl.native`) where it applies; else a
        warning that says why, and the torch step (compiled with ``compile=true``)."""
        step, reason = native_step(self)
        if step is None:
            fallback = "compiled" if self.cfg.compile else "eager"
            warnings.warn(
                f"native=true: {reason}; the {fallback} torch step trains instead", stacklevel=3
            )
            return
        self._joint_step, self.step_impl, self._first_step_compiles = step, "native", False

    @property
    def history(self) -> dict[str, list[float]]:
        """The learning curves of run 0 (the only run unless ``runs > 1``)."""
        return self.histories[0]

    @property
    def eval_history(self) -> dict[str, list[float]]:
        return self.eval_histories[0]

    # ------------------------------------------------------------------ the loop
    @torch.no_grad()
    def train_step(self):
        """One joint step of every environment, with its update (no autograd, no host sync).

        The host's bookkeeping (step count, exploration schedule) happens here; the tensor work
        is :meth:`joint_step`, compiled into fused kernels when ``compile=true``. Returns the
        step's :class:`~dcm_torchrl.transition.Transition`; None from the native step
        (``native=true``), which keeps none.
        """
        self.learner.set_step(self.step_count)
        t = self._joint_step()
        self.step_count += 1
        self._window_steps += 1
        return t

    def joint_step(self):
        """The tensor work of one training step, with no host state read or changed.

        That contract is what lets ``torch.compile`` trace it as one graph that never
        recompiles: every value that changes from step to step (the random streams' clocks,
        the exploration parameter) is a device tensor.
        """
        observation, _ = self.env.observation()  # [B, n]
        action = self.learner.act(observation)  # [B, n]
        t = self.env.step_tensors(action, with_positions=self._transition_positions)
        stats = self.learner.step(t)  # dq, share [B, n]: the lean path of update
        self.metrics.record(t, stats, self.env.phase_of(t.observation))
        self.env.reset_finished(t.terminated | t.truncated)
        return t

    def train(
        self,
        run_dir: str | Path | None = None,
        variant: str = "",
        env_label: str | None = None,
        record: dict[str, str] | None = None,
        point_variants: list[str] | None = None,
        point_records: list[dict[str, str]] | None = None,
    ) -> dict:
        """Runs the joint steps up to ``total_steps``, logging to ``run_dir`` (nothing is
        written if None, unless the trainer was loaded from a checkpoint: then its run's).

        ``variant`` names what sets this run apart from its algorithm's defaults (Hydra's
        override dirname, e.g. ``"algo.waiting=learn"``); comparisons group runs by it.
        ``env_label`` names the env config (e.g. ``box_pushing_rooms``; default ``env.name``).
        ``record``: files (path relative to ``run_dir`` -> text) that say how the run was
        launched (train.py's ``.hydra/``), written once the directory is this run's. A resumed
        run keeps its variant, label and record.

        A grid (``grid.*``) logs each (point, seed) as the run it would be alone: ``point_variants``
        name each point's variant (train.py: Hydra's override dirname of the point's command
        line; default :func:`~dcm_torchrl.grid.default_point_variants`) and ``point_records``
        its ``.hydra/`` files, written in its first seed's directory.

        Returns the summary of run 0 (``runs=1``, or ``log_runs=separate``) or of the aggregate;
        :attr:`summaries` holds every summary written.
        """
        saved_dirs = None
        if self._resumed is not None:
            variant, env_label = self._resumed["variant"], self._resumed["env_label"]
            run_dir = self._resumed["run_dir"] if run_dir is None else run_dir
            point_variants = self._resumed.get("point_variants")
            saved_dirs = self._resumed.get("run_dirs")
            record = point_records = None
        self.variant, self.env_label = variant, env_label or self.cfg.env.name
        cfg = self.cfg
        run_dir = Path(run_dir) if run_dir is not None else None
        separate = cfg.log_runs == "separate" or self.n_runs == 1
        self.point_variants = [variant]
        if cfg.grid:
            self.point_variants = point_variants or default_point_variants(variant, self.points)
        self.run_variants = [pv for pv in self.point_variants for _ in range(cfg.runs)]
        if run_dir is None:
            dirs = []
        elif saved_dirs:  # a resumed grid: where it started
            dirs = [Path(d) for d in saved_dirs]
        elif cfg.grid:
            dirs = grid_dirs(run_dir, variant, self.point_variants, cfg.run_seeds)
        else:
            dirs = run_dirs(run_dir, cfg) if separate else [run_dir]
        self.summaries, self.dirs = [], dirs  # the summaries are set once the files are written
        self._point_records = point_records
        with contextlib.ExitStack() as held, stop_on_signals() as latch:
            for d in dirs:  # a second training into the same directory is refused
                held.enter_context(locked_run_dir(d))
            stopped_by = self._train(dirs, separate, latch, run_dir, record)
        if stopped_by is not None:
            stopped_by.step, stopped_by.run_dirs = self.step_count, tuple(dirs)
            stopped_by.total_steps = self.cfg.total_steps
            raise stopped_by
        return self.summaries[0]

    def end_of_run(self) -> str | None:
        """The lines that sum up the last :meth:`train` (:func:`dcm_torchrl.report.end_of_run`:
        where, how it ended, the final training and greedy numbers of its summaries), or None
        if it wrote no run (no run directory, or refused before training)."""
        if not getattr(self, "summaries", None) or not getattr(self, "dirs", None):
            return None
        return end_of_run(self.summaries, self.dirs)

    def _start(self, dirs: list[Path], separate: bool, run_dir, record) -> list[ScalarWriter]:
        """The run's directories made ready and its writers opened.

        A new run sets the old one aside (``previous/``), writes its config and records; a
        resumed run writes a new event file whose start drops what the killed process logged
        after its checkpoint (``purge_step``)."""
        resumed = self._resumed is not None
        writers = []
        for r, d in enumerate(dirs):
            if resumed:  # its first event file holds the config and the HPARAMS start
                writers.append(ScalarWriter(d, purge_step=self.step_count + 1))
                continue
            config = self._config_dict(r if separate else None)
            text = config_yaml(config)  # once: config.yaml and the TEXT tab
            prepare_run_dir(d, self.cfg.exists)
            write_config(d, text)
            if r > 0:
                checkpoint.point_to_batch(d, dirs[0])
            writer = ScalarWriter(d)
            writer.add_config(text)
            writer.start_session(run_hparams(config))
            writers.append(writer)
        for name, text in (record or {}).items():
            write_text(Path(run_dir) / name, text)
        for p, point_record in enumerate(self._point_records or []):  # a grid's points
            for name, text in point_record.items():
                write_text(dirs[p * self.cfg.runs] / name, text)
        return writers

    def _train(self, dirs, separate: bool, latch, run_dir, record) -> RunStopped | None:
        """The loop and the final writes; returns how it was stopped early, if it was.

        Each iteration (a step, its logging, evaluation and checkpoint) runs with signals
        deferred (``latch``), so that a signal stops the run between two steps and the state a
        checkpoint holds is one the uninterrupted run also passes through."""
        cfg = self.cfg
        latch.deferring = True  # a signal now stops the run at the first step's end
        # A refusal (exists=error) happens here, before anything is written.
        writers = self._start(dirs, separate, run_dir, record)
        progress = _progress_bar(cfg.total_steps, cfg.progress, self.step_count)
        compiling = self._first_step_compiles and progress is not None
        if compiling:  # torch.compile works in the first call: seconds to minutes
            progress.set_description(COMPILING, refresh=True)
        stopped_by = None
        consistent = True  # whether the state is between two steps (a checkpoint may be taken)
        start = window_start = time.perf_counter()
        window_start_steps = self._window_steps
        try:
            latch.check()
            while self.step_count < cfg.total_steps:
                latch.deferring = True
                consistent = False
                self.train_step()
                if compiling:  # compiled: the bar's clock (its rate, its ETA) starts now
                    compiling = self._first_step_compiles = False
                    progress.set_description_str("", refresh=False)
                    progress.unpause()
                if progress is not None and (
                    self.step_count % 100 == 0 or self.step_count == cfg.total_steps
                ):
                    progress.update(self.step_count - progress.n)  # ends at total_steps exactly
                if self.step_count % cfg.log_interval == 0 or self.step_count == cfg.total_steps:
                    now = time.perf_counter()
                    timed = self._window_steps - window_start_steps  # steps since window_start
                    self._log(writers, timed / max(now - window_start, 1e-9), progress)
                    window_start, window_start_steps = now, 0
                if self.evaluator is not None and (
                    self.step_count % cfg.eval_interval == 0 or self.step_count == cfg.total_steps
                ):
                    self.evaluate(writers)
                    # evaluation time is not training time
                    window_start, window_start_steps = time.perf_counter(), self._window_steps
                consistent = True
                if self._checkpoint_due() and dirs:
                    self._save_checkpoint(dirs[0], start, failed=None)
                latch.deferring = False
                latch.check()
        except Interrupted as stop:  # SIGINT, SIGTERM, SIGHUP: between two steps
            stopped_by = stop
        except KeyboardInterrupt:  # Python's own Ctrl-C (no handler here): maybe mid-step
            stopped_by, consistent = Interrupted(signal.SIGINT), False
        except Diverged as stop:  # on_divergence=stop: every run's Q is NaN or inf
            stopped_by = stop  # no checkpoint of a diverged state: the last good one stays
        except BaseException:
            consistent = False  # an error: write what there is, but no checkpoint of it
            raise
        finally:
            stopped_by = self._finish(
                dirs, separate, writers, progress, start, stopped_by, consistent
            )
        return stopped_by

    def _finish(self, dirs, separate, writers, progress, start, stopped_by, consistent):
        """The final files: checkpoint, tables and summaries, each on its own, so that a file
        that cannot be written (a full disk) costs only that file; they are named."""
        cfg = self.cfg
        if progress is not None:
            progress.close()
        interrupted = isinstance(stopped_by, Interrupted)
        per_run = [
            self._summary(self._wall_time(start), interrupted, self.variant, r)
            for r in range(self.n_runs)
        ]
        if separate:
            self.summaries = per_run
        else:
            config = self._config_dict()
            self.summaries = [aggregate_summary(per_run, cfg.seed, self.run_seeds, config)]
        failed: list[str] = []
        resumable = False
        if dirs and consistent and not isinstance(stopped_by, Diverged):
            resumable = self._save_checkpoint(dirs[0], start, failed)
        for r, d in enumerate(dirs):
            if r < len(writers):
                self._end_session(writers[r], self.summaries[r])
            state = self.learner.run_state(r if separate else None)
            failed_here = write_results(d, state, self.summaries[r])
            failed += failed_here
            if self.summaries[r]["completed"] and not failed_here:
                finish_run_dir(d)  # the run it replaces (previous/) goes only now
        if stopped_by is None and failed:
            stopped_by = WritesFailed()
        if stopped_by is not None:
            stopped_by.resumable = resumable and self.step_count < cfg.total_steps
            stopped_by.failed_writes = tuple(failed)
        return stopped_by

    def _end_session(self, writer: ScalarWriter, summary: dict) -> None:
        """The run's final numbers (``final/...``) and its session's end, for the HPARAMS tab,
        then the file closed. An interrupted run writes neither: its numbers are not final,
        and the resumed run, which drops what was logged after the checkpoint, writes them."""
        if not summary["interrupted"]:
            writer.add_scalars(final_metrics(summary), self.step_count)
            writer.end_session(self.step_count, summary["completed"] and not summary["diverged_at"])
        writer.close()

    # ------------------------------------------------------------------ checkpoints
    def _checkpoint_due(self) -> bool:
        interval = self.cfg.checkpoint_interval
        return (
            interval > 0
            and self.step_count % interval == 0
            and (
                self.step_count < self.cfg.total_steps  # the last one is written by _finish
            )
        )

    def _wall_time(self, start: float) -> float:
        return self._wall_before + time.perf_counter() - start

    def _save_checkpoint(self, run_dir: Path, start: float, failed: list[str] | None) -> bool:
        """Writes a checkpoint; a failure is named (in ``failed``, or warned about during
        training, which goes on: the older checkpoints stay)."""
        payload = self.state_dict(wall_time_s=self._wall_time(start), run_dir=run_dir)
        try:
            checkpoint.save(run_dir, payload, keep=self.cfg.checkpoint_keep)
        except OSError as error:
            name = checkpoint.checkpoint_dir(run_dir) / f"step_{self.step_count:010d}.pt"
            message = f"{name}: {error.strerror or error}"
            if failed is None:
                warnings.warn(f"could not write the checkpoint {message}", stacklevel=2)
            else:
                failed.append(message)
            return False
        return True

    def state_dict(self, wall_time_s: float = 0.0, run_dir: Path | None = None) -> dict:
        """A checkpoint of the whole training (see :mod:`dcm_torchrl.checkpoint`)."""
        evaluator = self.evaluator
        return {
            "format": checkpoint.FORMAT,
            "package": checkpoint.PACKAGE,
            "config": asdict(self.cfg),
            "trainer": {
                "step": self.step_count,
                "window_steps": self._window_steps,
                "histories": self.histories,
                "eval_histories": self.eval_histories,
                "diverged_at": self.diverged_at,
                "reference_eval": self._reference_eval,
                "wall_time_s": wall_time_s,
                "variant": getattr(self, "variant", ""),
                "env_label": getattr(self, "env_label", None),
                "run_dir": None if run_dir is None else str(run_dir),
                "point_variants": getattr(self, "point_variants", None),
                "run_dirs": [str(d) for d in getattr(self, "dirs", [])],
            },
            "learner": self.learner.training_state(),
            "metrics": self.metrics.state_dict(),
            "env": self.env.get_env_state(),
            "eval_env": None if evaluator is None else evaluator.env.get_env_state(),
            "evaluator": None if evaluator is None else evaluator.rng.get_state(),
        }

    def load_state_dict(self, payload: dict) -> None:
        """Restores :meth:`state_dict` into this trainer, which must have been built from the
        same config (the keys that differ are named otherwise)."""
        checkpoint.check_compatible(payload, self.cfg)
        saved = payload["trainer"]
        self.step_count = int(saved["step"])
        self._window_steps = int(saved["window_steps"])
        self.histories = copy.deepcopy(saved["histories"])
        self.eval_histories = copy.deepcopy(saved["eval_histories"])
        self.diverged_at = list(saved["diverged_at"])
        self._reference_eval = copy.deepcopy(saved["reference_eval"])
        self._wall_before = float(saved["wall_time_s"])
        self.learner.load_training_state(payload["learner"])
        self.metrics.load_state_dict(payload["metrics"])
        self.env.set_env_state(payload["env"])
        if self.evaluator is not None:
            self.evaluator.env.set_env_state(payload["eval_env"])
            self.evaluator.rng.set_state(payload["evaluator"])
        run_dir = saved["run_dir"]
        if run_dir is None and payload.get("path"):
            run_dir = str(Path(payload["path"]).parent.parent)
        self._resumed = {**saved, "run_dir": run_dir}

    @classmethod
    def from_checkpoint(cls, path: str | Path, **changes) -> Trainer:
        """The trainer of the run whose checkpoint is ``path`` (a run directory: its latest),
        ready to :meth:`train` on. ``changes``: keys that change no computed number
        (:data:`~dcm_torchrl.checkpoint.RESUMABLE_CHANGES`), e.g. ``total_steps`` to train
        longer."""
        payload = checkpoint.load(path)
        trainer = cls(checkpoint.config_from_checkpoint(payload, changes))
        trainer.load_state_dict(payload)
        return trainer

    # ------------------------------------------------------------------ evaluation
    def reference_evaluation(self, run: int = 0) -> dict[str, float]:
        """Greedy evaluation of the env's hand-coded policy (once), plus the BFS optimum."""
        return self._reference_evaluations()[run]

    def _reference_evaluations(self) -> list[dict[str, float]]:
        if self._reference_eval is None:
            env, R = self.env, self.n_runs
            out: list[dict[str, float]] = [{} for _ in range(R)]
            if hasattr(env, "reference_values"):  # once per training, off the hot path
                results = self.evaluator.evaluate(
                    reference_table(env), self.cfg.eval_steps, on_state_index=True
                )
                out = [{f"reference_{k}": v for k, v in res.items()} for res in results]
            if hasattr(env, "shortest_steps"):
                for r in range(R):
                    out[r]["shortest_steps"] = float(env.shortest_steps(run=r))
            self._reference_eval = out
        return self._reference_eval

    def evaluate(self, writers=()) -> list[dict[str, float]]:
        """Evaluation of the frozen tables, per run, logged under ``eval/``: the greedy policy,
        and (``eval_sample``) the exploration policy at its current value under
        ``eval/sample/``, next to the reference policy's numbers."""
        q, steps = self.learner.action_values, self.cfg.eval_steps
        results = self.evaluator.evaluate(q, steps)
        if self.cfg.eval_sample:
            sampled = self.evaluator.evaluate(q, steps, act=self.learner.policy.sample_with)
            for result, other in zip(results, sampled, strict=True):
                result.update({f"sample/{k}": v for k, v in other.items()})
        for r, result in enumerate(results):
            result.update(self._reference_evaluations()[r])
            if "steps_to_finish" in result and "shortest_steps" in result:
                result["steps_to_finish_over_shortest"] = (
                    result["steps_to_finish"] / result["shortest_steps"]
                )
            history = self.eval_histories[r]
            history.setdefault("step", []).append(self.step_count)
            for key, value in result.items():
                history.setdefault(key, []).append(value)
        self._write(writers, results, lambda key: f"eval/{key}")
        if self.episode_images is not None:
            self.episode_images.log(writers, q, self.step_count)
        return results

    # ------------------------------------------------------------------ logging
    def _write(self, writers, windows: list[dict[str, float]], tag) -> None:
        """One writer per run, or one writer for the mean (and ``<key>_std``) over runs."""
        if not writers:
            return
        step = self.step_count
        if len(writers) == len(windows):  # one event per run and window
            for writer, window in zip(writers, windows, strict=True):
                values = {tag(k): v for k, v in window.items() if not math.isnan(v)}
                writer.add_scalars(values, step)
                writer.flush()
            return
        writer, values = writers[0], {}
        for key, (mean, std) in mean_std_by_key(windows).items():
            if not math.isnan(mean):
                values[tag(key)], values[tag(f"{key}_std")] = mean, std
        writer.add_scalars(values, step)
        writer.flush()

    def _check_finite(self) -> None:
        """Records the first window at which a run's table holds inf or NaN (a divergence).

        One reduction per logging window, off the hot path. With ``on_divergence=continue``
        training goes on, so that the curves show what a diverged learner does; with ``stop``
        (the default) it ends once every run has diverged (:class:`Diverged`, raised after the
        window is logged). Either way the summary says when it happened.
        """
        for run, ok in enumerate(self.learner.finite_runs().tolist()):
            if not ok and self.diverged_at[run] is None:
                self.diverged_at[run] = self.step_count
                warnings.warn(
                    f"run {run} (seed {self.run_seeds[run]}): Q table not finite at step "
                    f"{self.step_count}; the update diverged (see docs/theory.md)",
                    stacklevel=2,
                )

    def _log(self, writers, steps_per_second: float, progress) -> None:
        self._check_finite()
        self._log_window(writers, steps_per_second, progress)
        if self.cfg.on_divergence == "stop" and all(d is not None for d in self.diverged_at):
            raise Diverged(self.step_count)

    def _log_window(self, writers, steps_per_second: float, progress) -> None:
        windows = self.metrics.pop_window(self._window_steps)
        self._window_steps = 0
        step = self.step_count
        for window, history in zip(windows, self.histories, strict=True):
            window["steps_per_second"] = steps_per_second
            window["agent_steps_per_second"] = (
                steps_per_second * self.cfg.num_envs * self.n_runs * self.cfg.robots
            )
            history.setdefault("step", []).append(step)
            for key, value in window.items():
                if "robot_" not in key:  # per-robot curves go to TensorBoard only
                    history.setdefault(key, []).append(value)
        self._write(
            writers, windows, lambda key: f"{'perf' if 'per_second' in key else 'train'}/{key}"
        )
        if progress is not None:
            success_key = success_metric(self.env.success_name)
            mean = sum(w[success_key] for w in windows) / len(windows)
            progress.set_postfix({success_key: f"{mean:.1f}"}, refresh=True)

    def _config_dict(self, run: int | None = None) -> dict:
        """The resolved config; for one run of several, as if that run had been trained alone."""
        cfg = asdict(self.cfg)
        if run is not None and self.n_runs > 1:
            cfg.update(seed=self.run_seeds[run], runs=1)
        if run is not None and self.cfg.grid:  # a grid point's run, as if trained alone
            cfg.update(algo=asdict(self.run_algos[run]), grid={})
        return cfg

    def _summary(self, wall_time: float, interrupted: bool, variant: str, run: int = 0) -> dict:
        cfg = self.cfg
        return run_summary(
            env_label=self.env_label,
            algo=cfg.algo.name,
            variant=self.run_variants[run] if cfg.grid else variant,
            robots=cfg.robots,
            seed=self.run_seeds[run],
            num_envs=cfg.num_envs,
            runs_in_process=self.n_runs,
            steps=self.step_count,
            total_steps=cfg.total_steps,
            interrupted=interrupted,
            diverged_at=self.diverged_at[run],
            wall_time_s=wall_time,
            success_name=self.env.success_name,
            history=self.histories[run],
            eval_history=self.eval_histories[run],
            config=self._config_dict(run),
        )


#: The progress bar's description while ``torch.compile`` compiles the training step.
COMPILING = "compiling (first step)"


def _progress_bar(total: int, enabled: bool, initial: int = 0):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True, mininterval=0.5)
