"""Evaluation: how well does a learned policy do when it stops learning?

Training curves mix learning with exploration, and the tables keep learning as they act, so a
good training rate can hide a table that, frozen, loops forever in some situation (issue 13: a
DCM table with 89 captures per 1000 training steps made 8 greedily). The evaluator plays a frozen
policy on an environment of its own (the training env's layout, its own random stream) and
reports, per run:

- ``<success>_per_1000_steps``: successes per 1000 steps of one environment over the window of
  ``steps`` joint steps (the rate the training curve shows, and the paper's);
- the **episodes** that started in the window, each followed to its end (the window's last
  episodes are played out, with no new ones started, so long and looping episodes are not left
  out): ``episodes``, ``episodes_finished``, ``episodes_truncated``, ``success_rate`` (finished /
  episodes) with its 95 % Wilson interval (``success_rate_low``, ``success_rate_high``),
  ``truncation_rate``, ``steps_per_episode`` (mean length, a truncated episode counted at its
  cutoff) and ``steps_to_finish`` (mean length of the finished ones).

The policy is greedy (ties broken at random), or any ``act(q, rng)``, e.g. the exploration
policy's own sampling at its current temperature. Every evaluation starts from the same random
clocks, so every evaluation of a run (and the reference policy's) plays the same start states:
differences between evaluations are the policy's, not the draw's.

:meth:`GreedyEvaluator.play_episode` replays the first episode of chosen environments of an
evaluation as pictures (:class:`~dcm_torchrl.render.Scene`): what ``eval_render=true`` logs to
TensorBoard at every evaluation (:class:`EpisodeImages`) and ``scripts/evaluate.py gif=true``
animates.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch

from dcm_torchrl.envs import MultiRobotGridEnv
from dcm_torchrl.metrics import per_1000_steps, success_metric
from dcm_torchrl.modules import greedy_random_ties
from dcm_torchrl.render import Scene
from dcm_torchrl.rng import CounterRNG, env_keys, run_seeds

#: z of a two-sided 95 % interval.
Z95 = 1.959963984540054


def wilson_interval(successes: float, n: float, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (NaN for no trials).

    Why Wilson rather than ``p +- z sqrt(p(1-p)/n)``: it stays inside [0, 1] and does not
    collapse to a width of zero when every episode finishes (or none does).
    """
    if n <= 0:
        return float("nan"), float("nan")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    low, high = centre - half, centre + half
    # at p = 0 or 1 the bound is 0 or 1 exactly (the formula gives it up to rounding)
    return (0.0 if successes == 0 else max(0.0, low)), (1.0 if successes == n else min(1.0, high))


def greedy(q: torch.Tensor, rng: CounterRNG) -> torch.Tensor:
    """The greedy action, ties broken at random."""
    return greedy_random_ties(q, rng)


class GreedyEvaluator:
    """Plays a frozen policy for ``steps`` joint steps on ``env`` (all of its environments).

    Args:
        env: the evaluation env (its own instance; see :meth:`MultiRobotGridEnv.adopt_layout`).
        seed: seeds the action streams (run ``r`` of a multi-run env: ``seed + r``).
        seeds: instead, one seed per run (a grid's runs repeat the seeds of each point).
    """

    def __init__(self, env: MultiRobotGridEnv, seed: int = 0, seeds: list[int] | None = None):
        self.env = env
        seeds = run_seeds(seed, env.n_runs) if seeds is None else list(seeds)
        self.rng = CounterRNG(env_keys(seeds, env.envs_per_run, device=env.device))
        self._env_clock = env.rng.counter  # where every evaluation starts

    @torch.no_grad()
    def evaluate(
        self,
        q_values,
        steps: int,
        *,
        on_state_index: bool = False,
        act: Callable[[torch.Tensor, CounterRNG], torch.Tensor] = greedy,
    ) -> list[dict]:
        """Results per run of the env (one dict for a single-run env, in a list).

        ``q_values``: a callable ``observations -> [B, n, A]`` (a learner's action values, a
        QTable); ``on_state_index=True`` feeds it the state index whatever the env's encoding
        (a fixed table such as the reference policy's). ``act(q, rng)``: the actions ``[B, n]``
        (default: greedy).
        """
        env = self.env
        env.rng.counter, self.rng.counter = self._env_clock, 0  # the same episodes every time
        env.reset()
        B, dev = env.num_envs, env.device

        def step() -> tuple[torch.Tensor, torch.Tensor]:
            observation = env.state_index() if on_state_index else env.observation()[0]
            t = env.step_tensors(act(q_values(observation), self.rng), with_positions=False)
            self.rng.advance()
            env.reset_finished(t.terminated | t.truncated)
            return t.terminated, t.truncated

        length = torch.zeros(B, device=dev)  # [B] steps of each env's current episode
        window_successes = torch.zeros(B, device=dev)  # [B]
        # per env, over the episodes followed to their end: finished, truncated,
        # length sum of the finished ones, length sum of all
        episodes = torch.zeros(B, 4, device=dev)  # [B, 4]
        in_flight = torch.ones(B, dtype=torch.bool, device=dev)  # [B] an episode to follow
        for k in range(steps + env.max_steps):
            if k >= steps and not bool(in_flight.any()):  # the window's episodes are played out
                break
            terminated, truncated = step()
            length += 1
            ended = (terminated | truncated) & in_flight
            if k < steps:
                window_successes += terminated
            episodes += torch.stack(
                (terminated & ended, truncated & ended, length * (terminated & ended),
                 length * ended), -1
            )  # fmt: skip
            length *= ~(terminated | truncated)
            if k == steps - 1:  # the window ends: follow the episodes it started, no new ones
                in_flight &= length > 0
            elif k >= steps:
                in_flight &= ~ended
        window = env.run_view(window_successes.double()).sum(1).tolist()  # [R]
        per_run = env.run_view(episodes.double()).sum(1).tolist()  # [R][4]
        results = []
        for successes, (finished, truncated, finish_sum, length_sum) in zip(
            window, per_run, strict=True
        ):
            count = finished + truncated
            low, high = wilson_interval(finished, count)
            results.append(
                {
                    success_metric(env.success_name): per_1000_steps(
                        successes, steps, env.envs_per_run
                    ),
                    "episodes": count,
                    "episodes_finished": finished,
                    "episodes_truncated": truncated,
                    # NaN, not absent, when nothing ended: every evaluation logs the same keys
                    "success_rate": finished / count if count else float("nan"),
                    "success_rate_low": low,
                    "success_rate_high": high,
                    "truncation_rate": truncated / count if count else float("nan"),
                    "steps_per_episode": length_sum / count if count else float("nan"),
                    "steps_to_finish": finish_sum / finished if finished else float("nan"),
                }
            )
        return results

    @torch.no_grad()
    def play_episode(
        self,
        q_values,
        env_indices: Sequence[int] = (0,),
        max_steps: int | None = None,
        *,
        act: Callable[[torch.Tensor, CounterRNG], torch.Tensor] = greedy,
    ) -> list[list[Scene]]:
        """The first episode of each environment ``env_indices`` of an evaluation, as scenes.

        It starts as :meth:`evaluate` does (the same clocks, the same action draws), so it is
        the very episode the evaluation counts for that environment: a picture of a number in
        the logs. One list per index: the start state, then the state after every step, up to
        the episode's end or ``max_steps`` steps (default and at most ``env.max_steps``, where
        every episode is cut off). The env is left mid-play; the next :meth:`evaluate` restarts
        it as always.
        """
        env = self.env
        env.rng.counter, self.rng.counter = self._env_clock, 0
        env.reset()
        limit = env.max_steps if max_steps is None else min(max_steps, env.max_steps)
        indices = list(env_indices)
        films = [[env.scene(i)] for i in indices]
        playing = list(range(len(indices)))  # the films whose episode goes on
        for _ in range(limit):
            if not playing:
                break
            t = env.step_tensors(
                act(q_values(env.observation()[0]), self.rng), with_positions=False
            )
            self.rng.advance()
            ended = (t.terminated | t.truncated)[indices].tolist()  # [len(indices)]
            for k in playing:
                films[k].append(env.scene(indices[k]))
            playing = [k for k in playing if not ended[k]]
        return films


class EpisodeImages:
    """``eval_render=true``: at every evaluation, a strip of frames of a greedy episode as a
    TensorBoard image (tag :data:`TAG`), so that what the numbers mean can be seen.

    The episode is the evaluation's own, the first one of its first environment (of each run;
    :meth:`GreedyEvaluator.play_episode`): every evaluation starts from the same state, so the
    images of a run show one start played by ever better tables. ``frames`` evenly spaced
    frames, the first and the last included (:func:`~dcm_torchrl.render.evenly_spaced`), drawn
    at ``cell_px`` pixels a cell. Pillow is checked for when this is made, not at the first
    evaluation.
    """

    TAG = "eval/episode"

    def __init__(self, evaluator: GreedyEvaluator, frames: int = 6, cell_px: int = 20):
        from dcm_torchrl.render import require_pillow

        require_pillow()
        self.evaluator = evaluator
        self.frames = frames
        self.cell_px = cell_px

    def log(self, writers, q_values, step: int) -> None:
        """One image per writer: per run (one writer each), or run 0's for an aggregate."""
        from dcm_torchrl.render import evenly_spaced, frame_strip, scene_image

        if not writers:
            return
        env = self.evaluator.env
        runs = env.n_runs if len(writers) == env.n_runs else 1
        films = self.evaluator.play_episode(q_values, [r * env.envs_per_run for r in range(runs)])
        for writer, scenes in zip(writers, films, strict=True):
            shown = evenly_spaced(scenes, self.frames)
            frames = [scene_image(scene, self.cell_px) for scene in shown]  # [H, W, 3] each
            writer.add_image(self.TAG, frame_strip(frames), step)
            writer.flush()
