"""The batched training loop: B environments in lockstep feeding one set of Q tables.

One iteration, for all environments and robots at once::

    q      = Q(s)                       # [B, n, A]
    a      ~ Boltzmann(q / T)           # [B, n]
    s', R  = env.step(a)                # lean tensor path, same code as env.step
    Q     <- Q + alpha * mean(delta)    # TabularQUpdate, delta from the loss module
    reset the environments that are done (partial reset, no host sync)

Logging happens every ``log_interval`` steps, off the hot path. A run directory holds the
TensorBoard events, ``summary.json`` (the learning curve and final numbers), ``qtable.pt`` and the
resolved ``config.yaml``; all are written atomically, and Ctrl-C still writes them.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict
from pathlib import Path

import torch
from omegaconf import OmegaConf

from dcm_torchrl.algorithms import build_learner
from dcm_torchrl.config import TrainConfig
from dcm_torchrl.envs import make_env
from dcm_torchrl.evaluation import GreedyEvaluator, table_lookup
from dcm_torchrl.io import save_torch, write_json, write_text
from dcm_torchrl.metrics import TrainingMetrics

#: Seed offsets of the action-selection and evaluation generators, so that no two share a stream.
POLICY_SEED_OFFSET = 1_000_003
EVAL_SEED_OFFSET = 2_000_003
#: Files a run writes; ``prepare_run_dir`` removes them before a run with ``exists=overwrite``.
RUN_FILES = ("summary.json", "qtable.pt", "config.yaml")


def resolve_device(name: str) -> torch.device:
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            f"device={name!r} is not available here (torch.cuda.is_available() is False); use device=cpu"
        )
    return device


def prepare_run_dir(run_dir: Path, exists: str) -> None:
    """Refuses (``exists=error``) or clears (``overwrite``) the artefacts of an earlier run."""
    old = [run_dir / f for f in RUN_FILES if (run_dir / f).exists()]
    old += sorted(run_dir.glob("events.out.tfevents.*"))
    if not old:
        return
    if exists == "error":
        raise FileExistsError(
            f"run directory {run_dir} already holds a run ({old[0].name}); "
            "pass exists=overwrite or choose another seed/config"
        )
    for f in old:
        f.unlink()


class Trainer:
    """Builds env + learner from a :class:`TrainConfig` and runs the loop."""

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self.device = resolve_device(cfg.device)
        self.env = make_env(
            cfg.env, n_robots=cfg.robots, num_envs=cfg.num_envs, device=self.device, seed=cfg.seed
        )
        self.learner = build_learner(cfg.algo, self.env, seed=cfg.seed + POLICY_SEED_OFFSET)
        self.metrics = TrainingMetrics(
            cfg.num_envs, cfg.robots, self.env.success_name, self.device, self.env.phase_names
        )
        self.step_count = 0
        self.history: dict[str, list[float]] = {}
        self.eval_history: dict[str, list[float]] = {}
        self.env.reset()
        self.evaluator = None
        if cfg.eval_interval > 0:
            eval_env = make_env(
                cfg.env,
                n_robots=cfg.robots,
                num_envs=cfg.eval_envs,
                device=self.device,
                seed=cfg.seed + EVAL_SEED_OFFSET,
            )
            eval_env.reset()
            eval_env.adopt_layout(self.env)
            self.evaluator = GreedyEvaluator(eval_env, seed=cfg.seed + EVAL_SEED_OFFSET)
        self._reference_eval: dict[str, float] | None = None

    # ------------------------------------------------------------------ the loop
    def train_step(self):
        """One joint step of every environment, with its update."""
        self.learner.policy.set_step(self.step_count)
        observation, _ = self.env.observation()  # [B, n]
        q = self.learner.q_table(observation)  # [B, n, A]
        action = self.learner.policy.sample(q)  # [B, n]
        t = self.env.step_tensors(action)
        stats = self.learner.update.step(t)
        self.metrics.record(t, stats, self.env.phase_of(t.observation))
        self.env.reset_finished(t.terminated | t.truncated)
        self.step_count += 1
        return t

    def train(
        self, run_dir: str | Path | None = None, variant: str = "", env_label: str | None = None
    ) -> dict:
        """Runs ``total_steps`` joint steps, logging to ``run_dir`` (nothing is written if None).

        ``variant`` names what sets this run apart from its algorithm's defaults (Hydra's
        override dirname, e.g. ``"algo.waiting=learn"``); comparisons group runs by it.
        ``env_label`` names the env config (e.g. ``box_pushing_rooms``; default ``env.name``).
        """
        self.env_label = env_label or self.cfg.env.name
        cfg = self.cfg
        run_dir = Path(run_dir) if run_dir is not None else None
        writer = None
        if run_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            prepare_run_dir(run_dir, cfg.exists)
            write_text(
                run_dir / "config.yaml",
                OmegaConf.to_yaml(OmegaConf.structured(self._config_dict())),
            )
            writer = SummaryWriter(log_dir=str(run_dir))
        progress = _progress_bar(cfg.total_steps, cfg.progress)
        interrupted = False
        start = window_start = time.perf_counter()
        window_steps = 0
        try:
            while self.step_count < cfg.total_steps:
                self.train_step()
                window_steps += 1
                if self.step_count % cfg.log_interval == 0 or self.step_count == cfg.total_steps:
                    now = time.perf_counter()
                    self._log(writer, window_steps / max(now - window_start, 1e-9), progress)
                    window_start, window_steps = now, 0
                if self.evaluator is not None and (
                    self.step_count % cfg.eval_interval == 0 or self.step_count == cfg.total_steps
                ):
                    self.evaluate(writer)
                    window_start = time.perf_counter()  # evaluation time is not training time
                elif progress is not None and self.step_count % 100 == 0:
                    progress.update(100)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            if progress is not None:
                progress.close()
            summary = self._summary(time.perf_counter() - start, interrupted, variant)
            if run_dir is not None:
                writer.close()
                save_torch(run_dir / "qtable.pt", self.learner.q_table.state_dict())
                write_json(run_dir / "summary.json", summary)
        if interrupted:
            raise KeyboardInterrupt
        return summary

    # ------------------------------------------------------------------ evaluation
    def reference_evaluation(self) -> dict[str, float]:
        """Greedy evaluation of the env's hand-coded policy (computed once), plus the BFS optimum."""
        if self._reference_eval is None:
            env, out = self.env, {}
            if hasattr(env, "reference_values"):
                reference = table_lookup(env.reference_values())
                result = self.evaluator.evaluate(reference, self.cfg.eval_steps)
                out = {f"reference_{k}": v for k, v in result.items()}
            if hasattr(env, "shortest_steps"):
                out["shortest_steps"] = float(env.shortest_steps())
            self._reference_eval = out
        return self._reference_eval

    def evaluate(self, writer=None) -> dict[str, float]:
        """Greedy evaluation of the current tables, logged under ``eval/``."""
        result = self.evaluator.evaluate(self.learner.q_table, self.cfg.eval_steps)
        result.update(self.reference_evaluation())
        if "steps_to_finish" in result and "shortest_steps" in result:
            result["steps_to_finish_over_shortest"] = (
                result["steps_to_finish"] / result["shortest_steps"]
            )
        self.eval_history.setdefault("step", []).append(self.step_count)
        for key, value in result.items():
            self.eval_history.setdefault(key, []).append(value)
            if writer is not None:
                writer.add_scalar(f"eval/{key}", value, self.step_count)
        if writer is not None:
            writer.flush()
        return result

    # ------------------------------------------------------------------ logging
    def _log(self, writer, steps_per_second: float, progress) -> None:
        window = self.metrics.pop_window(self.cfg.num_envs)
        step = self.step_count
        window["steps_per_second"] = steps_per_second
        window["agent_steps_per_second"] = steps_per_second * self.cfg.num_envs * self.cfg.robots
        self.history.setdefault("step", []).append(step)
        for key, value in window.items():
            if "robot_" not in key:  # per-robot curves go to TensorBoard only
                self.history.setdefault(key, []).append(value)
        if writer is not None:
            for key, value in window.items():
                group = "perf" if "per_second" in key else "train"
                if not math.isnan(value):
                    writer.add_scalar(f"{group}/{key}", value, step)
            writer.flush()
        if progress is not None:
            progress.n = step
            success_key = f"{self.env.success_name}_per_1000_steps"
            progress.set_postfix({success_key: f"{window[success_key]:.1f}"}, refresh=True)

    def _config_dict(self) -> dict:
        cfg = asdict(self.cfg)
        return cfg

    def _summary(self, wall_time: float, interrupted: bool, variant: str) -> dict:
        cfg = self.cfg
        success_key = f"{self.env.success_name}_per_1000_steps"
        curve = self.history.get(success_key, [])
        tail = curve[-max(1, len(curve) // 10) :]  # last 10 % of the windows
        return {
            "env": self.env_label,
            "algo": cfg.algo.name,
            "variant": variant,
            "label": f"{cfg.algo.name}[{variant}]" if variant else cfg.algo.name,
            "robots": cfg.robots,
            "seed": cfg.seed,
            "num_envs": cfg.num_envs,
            "steps": self.step_count,
            "total_steps": cfg.total_steps,
            "completed": self.step_count >= cfg.total_steps,
            "interrupted": interrupted,
            "wall_time_s": wall_time,
            "success_metric": success_key,
            "final": {
                success_key: sum(tail) / len(tail) if tail else float("nan"),
                **{f"eval/{k}": v[-1] for k, v in self.eval_history.items() if k != "step"},
            },
            "history": self.history,
            "eval_history": self.eval_history,
            "config": self._config_dict(),
        }


def _progress_bar(total: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="step", dynamic_ncols=True, mininterval=0.5)
