"""Throughput benchmark: agent-steps per second of the envs, action selection and training.

    python scripts/bench.py                       # full run: a few minutes on a 2-core CPU
    python scripts/bench.py --quick               # ~30 s smoke run
    python scripts/bench.py --device cuda --batch 1024,16384,65536

An *agent-step* is one robot in one environment advancing one step, so a joint step of ``B``
environments with ``n`` robots is ``B * n`` agent-steps. Three levels of the package are timed,
each a superset of the previous one, so that their differences say where time goes:

1. ``env``: ``env.step_tensors`` + ``env.reset_finished`` with precomputed random actions;
2. ``act``: as 1, with the actions chosen from the Q tables (``QTable`` + ``BoltzmannPolicy``);
3. ``train``: ``Trainer.train_step()``: as 2, plus the tabular update and the metrics;
4. ``compiled`` (with ``--compile``): ``train`` with ``compile=true``, the step fused by
   ``torch.compile`` (each configuration compiles once, ~40 s on a 2-core CPU, not timed).

Two ways to batch are timed: the **shared** learner (``B`` environments feed one set of
tables) and, with ``--runs``, **independent runs** (``runs=B``, one environment and one
``[n, S, A]`` table each, the paper's single-environment learner ``B`` times over).

Two references, written plainly below and not imported from the package, tell whether the
package's numbers are good: (a) a raw-torch batched loop of the same moving-target rules with
the same DCM update (unfused eager torch, what one would write by hand), timed at the same
``B`` and ``n``, and (b) a plain-Python single-environment loop (lists, ints, ``random``), the
speed of the obvious non-batched implementation. TorchRL's public ``step_and_maybe_reset``
is timed at a few ``B`` to show what its tensordict API costs over the lean path.

Each measurement warms up, calibrates an iteration count so that one repetition lasts about
``--seconds``, and reports the median of ``--repeats`` repetitions. Writes ``bench.json`` (every
number, with the machine) and ``bench.md`` (the tables printed here) into ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import math
import os
import platform
import random
import resource
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

from dcm_torchrl.config import BoxPushingConfig, DCMConfig, MovingTargetConfig, TrainConfig
from dcm_torchrl.io import write_json, write_text
from dcm_torchrl.trainer import Trainer

ENV_CONFIGS = {"moving_target": MovingTargetConfig, "box_pushing": BoxPushingConfig}
LEVELS = ("env", "act", "train")
COMPILED = "compiled"
#: Distinct precomputed action tensors cycled through by the ``env`` level (avoids one giant
#: ``[steps, B, n]`` tensor at large B while not replaying one action forever).
ACTION_POOL = 8

#: Presets; an option given on the command line wins over them.
FULL = {
    "batch": "1,64,1024,16384",
    "robots": "2,8,32",
    "envs": "moving_target,box_pushing",
    "repeats": 3,
    "seconds": 0.5,
}
QUICK = {
    "batch": "1,1024",
    "robots": "2,8",
    "envs": "moving_target,box_pushing",
    "repeats": 3,
    "seconds": 0.12,
}


# ============================================================================ reference (a)
class TorchMovingTarget:
    """Reference (a): the moving-target task and DCM-MultiQ as one plain batched torch loop.

    Same rules as :class:`dcm_torchrl.envs.MovingTargetEnv` (relative observation, rewards
    -1 / -90 / +180, holders frozen, capture when all hold, truncation after ``max_steps``) and
    the same update as ``TabularQUpdate`` with the uniform correlation ``f = 1/n`` and frozen
    waiting robots. Deliberately written the straightforward way: state as a handful of
    tensors, one eager op per line, no TensorDict, no modules, no metrics. It is the yardstick
    for how much the package's structure (hooks, Transition, loss module, metrics) costs.
    """

    MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1), (0, 0))  # up, down, left, right, stay

    def __init__(
        self,
        num_envs: int,
        n_robots: int,
        *,
        grid_size: int = 10,
        max_steps: int = 500,
        alpha: float = 0.9,
        gamma: float = 0.9,
        temperature: float = 1.0,
        step_reward: float = -1.0,
        bump_reward: float = -90.0,
        grab_reward: float = 180.0,
        device: torch.device | str = "cpu",
        seed: int = 0,
    ):
        self.B, self.n, self.G = num_envs, n_robots, grid_size
        self.max_steps = max_steps
        self.alpha, self.gamma, self.temperature = alpha, gamma, temperature
        self.step_reward, self.bump_reward, self.grab_reward = step_reward, bump_reward, grab_reward
        self.device = torch.device(device)
        self.gen = torch.Generator(device=self.device)
        self.gen.manual_seed(seed)
        self.moves = torch.tensor(self.MOVES, dtype=torch.int64, device=self.device)  # [5, 2]
        self.holding_state = (2 * grid_size - 1) ** 2
        self.n_states = self.holding_state + 1
        self.n_actions = 4
        S, A = self.n_states, self.n_actions
        self.q = torch.zeros(n_robots * S * A, device=self.device)  # flat [n * S * A]
        self.counts = torch.zeros_like(self.q)  # scratch for duplicate counts, kept at 0
        self.row = torch.arange(n_robots, device=self.device) * S  # [n] first row of robot i
        self.position, self.target = self.spawn()  # [B, n, 2], [B, 2]
        self.holding = torch.zeros(num_envs, n_robots, dtype=torch.bool, device=self.device)
        self.steps = torch.zeros(num_envs, dtype=torch.int64, device=self.device)  # [B]

    def spawn(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Target uniform over the cells, each robot uniform over the other cells."""
        B, n, G = self.B, self.n, self.G
        C = G * G
        target = torch.randint(0, C, (B,), generator=self.gen, device=self.device)  # [B]
        robots = torch.randint(0, C - 1, (B, n), generator=self.gen, device=self.device)
        robots = robots + (robots >= target[:, None]).long()  # [B, n] skip the target's cell
        position = torch.stack((robots // G, robots % G), -1)  # [B, n, 2]
        return position, torch.stack((target // G, target % G), -1)  # [B, 2]

    def observe(self, position, target, holding) -> torch.Tensor:
        """Target offset as a state index, the holding state for holders; ``[B, n]``."""
        G = self.G
        offset = target[:, None, :] - position + (G - 1)  # [B, n, 2] in [0, 2G-2]
        index = offset[..., 0] * (2 * G - 1) + offset[..., 1]  # [B, n]
        return torch.where(holding, self.holding_state, index)

    def env_step(self, action: torch.Tensor, obs: torch.Tensor | None = None):
        """One joint step ``action [B, n]``, then a partial reset of the finished envs.

        Returns ``(obs, waiting, reward, next_obs, terminated)``, all ``[B, n]`` except
        ``terminated [B]``; ``next_obs`` is before the reset.
        """
        G = self.G
        position, target, holding = self.position, self.target, self.holding
        if obs is None:
            obs = self.observe(position, target, holding)  # [B, n]

        # 1. searching robots move; off-grid moves stay and bump.
        candidate = position + self.moves[action]  # [B, n, 2]
        bumped = ((candidate < 0) | (candidate >= G)).any(-1)  # [B, n]
        stay = bumped | holding  # [B, n]
        new_position = torch.where(stay[..., None], position, candidate)  # [B, n, 2]
        reward = torch.where(bumped, self.bump_reward, self.step_reward)  # [B, n]
        reward = torch.where(holding, 0.0, reward)

        # 2. grab where a searching robot stands on the target.
        grabbed = (new_position == target[:, None, :]).all(-1) & ~holding  # [B, n]
        new_holding = holding | grabbed

        # 3. an unheld target moves (stay/up/down/left/right); robots on its new cell grab it.
        free = ~new_holding.any(-1)  # [B]
        target_move = torch.randint(0, 5, (self.B,), generator=self.gen, device=self.device)
        target_candidate = target + self.moves[target_move]  # [B, 2]
        target_blocked = ((target_candidate < 0) | (target_candidate >= G)).any(-1)  # [B]
        target_moves = free & ~target_blocked  # [B]
        new_target = torch.where(target_moves[:, None], target_candidate, target)  # [B, 2]
        caught = (new_position == new_target[:, None, :]).all(-1) & ~new_holding  # [B, n]
        grabbed = grabbed | caught
        new_holding = new_holding | caught
        reward = reward + self.grab_reward * grabbed.float()

        # 4. capture when everybody holds; truncation after max_steps.
        terminated = new_holding.all(-1)  # [B]
        steps = self.steps + 1  # [B]
        truncated = (steps >= self.max_steps) & ~terminated  # [B]
        next_obs = self.observe(new_position, new_target, new_holding)  # [B, n]

        # Partial reset: a fresh start is drawn every step and kept where the env is done.
        done = terminated | truncated  # [B]
        spawn_position, spawn_target = self.spawn()
        self.position = torch.where(done[:, None, None], spawn_position, new_position)
        self.target = torch.where(done[:, None], spawn_target, new_target)
        self.holding = new_holding & ~done[:, None]
        self.steps = torch.where(done, 0, steps)
        return obs, holding, reward, next_obs, terminated

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """Boltzmann actions ``[B, n]`` by the Gumbel-max trick."""
        q = self.q.view(-1, self.n_actions)[self.row + obs]  # [B, n, A]
        u = torch.rand(q.shape, generator=self.gen, device=self.device)  # [B, n, A]
        gumbel = -torch.log(-torch.log(u.clamp_min(torch.finfo(u.dtype).tiny)))
        return (q / self.temperature + gumbel).argmax(-1)  # [B, n]

    def update(self, obs, waiting, action, reward, next_obs, terminated) -> None:
        """DCM step: each entry moves by alpha times the mean TD error of its samples."""
        A = self.n_actions
        table = self.q.view(-1, A)  # [n * S, A]
        next_value = table[self.row + next_obs].max(-1).values  # [B, n] V_j(s'_j)
        mixed = next_value.mean(-1, keepdim=True)  # [B, 1] sum_j V_j / n
        target = reward + self.gamma * (~terminated)[:, None].float() * mixed  # [B, n]
        index = ((self.row + obs) * A + action).reshape(-1)  # [B * n] flat entry
        delta = target.reshape(-1) - self.q[index]  # [B * n]
        weight = (~waiting).reshape(-1).float()  # [B * n] frozen holders
        self.counts.index_add_(0, index, weight)
        share = weight / self.counts[index].clamp_min(1.0)  # [B * n] 1 / duplicates
        self.q.index_add_(0, index, self.alpha * delta * share)
        self.counts.index_fill_(0, index, 0.0)

    def train_step(self) -> None:
        obs = self.observe(self.position, self.target, self.holding)  # [B, n]
        action = self.act(obs)
        _, waiting, reward, next_obs, terminated = self.env_step(action, obs)
        self.update(obs, waiting, action, reward, next_obs, terminated)


# ============================================================================ reference (b)
class PythonMovingTarget:
    """Reference (b): one moving-target environment and DCM-MultiQ in plain Python.

    The same rules and update as :class:`TorchMovingTarget` with ``B = 1``, on lists and ints
    with the ``random`` module and the Q tables as one flat list. This is what a single
    environment costs without any tensor library, i.e. the number batching has to beat.
    """

    MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1), (0, 0))

    def __init__(
        self,
        n_robots: int,
        *,
        grid_size: int = 10,
        max_steps: int = 500,
        alpha: float = 0.9,
        gamma: float = 0.9,
        temperature: float = 1.0,
        seed: int = 0,
    ):
        self.n, self.G, self.max_steps = n_robots, grid_size, max_steps
        self.alpha, self.gamma, self.temperature = alpha, gamma, temperature
        self.rng = random.Random(seed)
        self.holding_state = (2 * grid_size - 1) ** 2
        self.n_states = self.holding_state + 1
        self.n_actions = 4
        self.q = [0.0] * (n_robots * self.n_states * self.n_actions)
        self.reset()

    def reset(self) -> None:
        G, C = self.G, self.G * self.G
        t = self.rng.randrange(C)
        self.target = [t // G, t % G]
        self.position = []
        for _ in range(self.n):
            r = self.rng.randrange(C - 1)
            r += r >= t
            self.position.append([r // G, r % G])
        self.holding = [False] * self.n
        self.steps = 0

    def observe(self) -> list[int]:
        G, (tr, tc) = self.G, self.target
        span = 2 * G - 1
        return [
            self.holding_state if h else (tr - r + G - 1) * span + (tc - c + G - 1)
            for (r, c), h in zip(self.position, self.holding, strict=True)
        ]

    def env_step(self, action: list[int], obs: list[int] | None = None):
        """Same contract as :meth:`TorchMovingTarget.env_step`, for one environment."""
        G = self.G
        if obs is None:
            obs = self.observe()
        waiting = list(self.holding)
        target = self.target
        reward = [0.0] * self.n
        for i in range(self.n):
            if self.holding[i]:
                continue
            dr, dc = self.MOVES[action[i]]
            r, c = self.position[i][0] + dr, self.position[i][1] + dc
            if 0 <= r < G and 0 <= c < G:
                self.position[i] = [r, c]
                reward[i] = -1.0
            else:
                reward[i] = -90.0
            if self.position[i] == target:
                self.holding[i] = True
                reward[i] += 180.0
        if not any(self.holding):
            dr, dc = self.MOVES[self.rng.randrange(5)]
            r, c = target[0] + dr, target[1] + dc
            if 0 <= r < G and 0 <= c < G:
                self.target = target = [r, c]
                for i in range(self.n):
                    if self.position[i] == target:
                        self.holding[i] = True
                        reward[i] += 180.0
        terminated = all(self.holding)
        self.steps += 1
        next_obs = self.observe()
        if terminated or self.steps >= self.max_steps:
            self.reset()
        return obs, waiting, reward, next_obs, terminated

    def act(self, obs: list[int]) -> list[int]:
        A, S, q, T, rand = self.n_actions, self.n_states, self.q, self.temperature, self.rng.random
        action = []
        for i, s in enumerate(obs):
            base = (i * S + s) * A
            best, best_a = -math.inf, 0
            for a in range(A):
                v = q[base + a] / T - math.log(-math.log(rand() or 1e-300))
                if v > best:
                    best, best_a = v, a
            action.append(best_a)
        return action

    def update(self, obs, waiting, action, reward, next_obs, terminated) -> None:
        A, S, q = self.n_actions, self.n_states, self.q
        mixed = 0.0
        if not terminated:
            for j, s in enumerate(next_obs):
                base = (j * S + s) * A
                mixed += max(q[base : base + A])
            mixed /= self.n
        for i in range(self.n):
            if waiting[i]:
                continue
            k = (i * S + obs[i]) * A + action[i]
            q[k] += self.alpha * (reward[i] + self.gamma * mixed - q[k])

    def train_step(self) -> None:
        obs = self.observe()
        action = self.act(obs)
        _, waiting, reward, next_obs, terminated = self.env_step(action, obs)
        self.update(obs, waiting, action, reward, next_obs, terminated)


# ============================================================================ timing
def measure(
    step: Callable[[int], object], *, seconds: float, repeats: int, device: torch.device
) -> dict:
    """Median wall time of ``step(i)`` calls, scaled so one repetition lasts ``~seconds``.

    Warm-up first (the first calls of an op allocate and pick kernels), then an iteration count
    is calibrated from a short timed batch, so that slow configurations run one or two
    iterations and fast ones thousands, and every measurement costs about the same time.
    On CUDA the device is synchronised around each timed block (and only there).
    """
    cuda = device.type == "cuda"

    def sync():
        if cuda:
            torch.cuda.synchronize(device)

    i = 0
    start = time.perf_counter()
    while i < 2 or time.perf_counter() - start < 0.1 * seconds:
        step(i)
        i += 1
    sync()
    batch = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(batch):
            step(i)
            i += 1
        sync()
        elapsed = time.perf_counter() - t0
        if elapsed >= 0.1 * seconds:
            break
        batch *= 4
    iters = max(1, round(seconds * batch / elapsed))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(iters):
            step(i)
            i += 1
        sync()
        times.append(time.perf_counter() - t0)
    return {"iters": iters, "times_s": times, "per_iter_s": statistics.median(times) / iters}


def reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def peak_memory_mb(device: torch.device) -> float:
    """CUDA: peak allocated since :func:`reset_peak`. CPU: the process's peak RSS so far."""
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def record(results: list, name: str, env: str, level: str, B: int, n: int, m: dict, mem: float):
    rate = B * n / m["per_iter_s"]
    row = {
        "impl": name,
        "env": env,
        "level": level,
        "B": B,
        "n": n,
        "agent_steps_per_s": rate,
        "ns_per_agent_step": 1e9 / rate,
        "steps_per_s": 1.0 / m["per_iter_s"],
        "iters": m["iters"],
        "times_s": m["times_s"],
        "peak_mem_mb": mem,
        "load_1min": os.getloadavg()[0],  # other work on the machine skews the numbers
    }
    results.append(row)
    spread = (max(m["times_s"]) - min(m["times_s"])) / statistics.median(m["times_s"])
    print(
        f"  {name:<10} {env:<13} {level:<8} B={B:<6} n={n:<3} {fmt_rate(rate):>9} agent-steps/s"
        f"  {1e9 / rate:9.1f} ns/agent-step  x{m['iters']:<6} spread {100 * spread:4.1f}%",
        flush=True,
    )
    return row


# ============================================================================ the runs
def bench_package(env_name, B, n, args, device, results, runs: bool = False) -> None:
    """The three levels on one Trainer (levels 1-2 reuse its env, table and policy).

    ``runs``: ``B`` independent runs of one environment each (impl ``"runs"``) instead of
    ``B`` environments sharing one learner (impl ``"package"``).
    """
    cfg = TrainConfig(
        env=ENV_CONFIGS[env_name](),
        algo=DCMConfig(),
        robots=n,
        num_envs=1 if runs else B,
        runs=B if runs else 1,
        seed=0,
        device=str(device),
        progress=False,
        eval_interval=0,
    )
    impl = "runs" if runs else "package"
    reset_peak(device)
    trainer = Trainer(cfg)
    env, learner = trainer.env, trainer.learner
    gen = torch.Generator(device=device)
    gen.manual_seed(1)
    actions = torch.randint(0, env.n_actions, (ACTION_POOL, B, n), generator=gen, device=device)

    def env_only(i):
        t = env.step_tensors(actions[i % ACTION_POOL])
        env.reset_finished(t.terminated | t.truncated)

    def with_action(i):
        observation, _ = env.observation()  # [B, n]
        q = learner.q_table(observation)  # [B, n, A]
        t = env.step_tensors(learner.policy.sample(q))
        env.reset_finished(t.terminated | t.truncated)

    def train(i):
        trainer.train_step()

    # No torch.no_grad() here: Trainer.train() runs without it, and so must what we time.
    timing = {"seconds": args.seconds, "repeats": args.repeats, "device": device}
    for level, step in zip(LEVELS, (env_only, with_action, train), strict=True):
        m = measure(step, **timing)
        record(results, impl, env_name, level, B, n, m, peak_memory_mb(device))
    if args.compile:
        del trainer, env, learner
        reset_peak(device)
        compiled = Trainer(dataclasses.replace(cfg, compile=True))
        compiled.train_step()  # compiles (not timed)
        m = measure(lambda i: compiled.train_step(), **timing)
        record(results, impl, env_name, COMPILED, B, n, m, peak_memory_mb(device))


def bench_torchrl(env_name, B, n, args, device, results) -> None:
    """TorchRL's public path: ``step_and_maybe_reset`` on a tensordict, random actions."""
    from dcm_torchrl.envs import make_env

    reset_peak(device)
    env = make_env(ENV_CONFIGS[env_name](), n_robots=n, num_envs=B, device=device, seed=0)
    gen = torch.Generator(device=device)
    gen.manual_seed(1)
    actions = torch.randint(0, env.n_actions, (ACTION_POOL, B, n), generator=gen, device=device)
    state = {"td": env.reset()}

    def step(i):
        td = state["td"]
        td.set(("agents", "action"), actions[i % ACTION_POOL])
        _, state["td"] = env.step_and_maybe_reset(td)

    m = measure(step, seconds=args.seconds, repeats=args.repeats, device=device)
    record(results, "torchrl", env_name, "env", B, n, m, peak_memory_mb(device))


def bench_raw_torch(B, n, args, device, results) -> None:
    reset_peak(device)
    ref = TorchMovingTarget(B, n, device=device, seed=0)
    gen = torch.Generator(device=device)
    gen.manual_seed(1)
    actions = torch.randint(0, 4, (ACTION_POOL, B, n), generator=gen, device=device)

    def env_only(i):
        ref.env_step(actions[i % ACTION_POOL])

    def with_action(i):
        obs = ref.observe(ref.position, ref.target, ref.holding)
        ref.env_step(ref.act(obs), obs)

    def train(i):
        ref.train_step()

    for level, step in zip(LEVELS, (env_only, with_action, train), strict=True):
        m = measure(step, seconds=args.seconds, repeats=args.repeats, device=device)
        record(results, "raw_torch", "moving_target", level, B, n, m, peak_memory_mb(device))


def bench_python(n, args, results) -> None:
    ref = PythonMovingTarget(n, seed=0)
    rng = random.Random(1)
    actions = [[rng.randrange(4) for _ in range(n)] for _ in range(ACTION_POOL)]

    def env_only(i):
        ref.env_step(actions[i % ACTION_POOL])

    def with_action(i):
        obs = ref.observe()
        ref.env_step(ref.act(obs), obs)

    def train(i):
        ref.train_step()

    cpu = torch.device("cpu")
    for level, step in zip(LEVELS, (env_only, with_action, train), strict=True):
        m = measure(step, seconds=args.seconds, repeats=args.repeats, device=cpu)
        record(results, "python", "moving_target", level, 1, n, m, peak_memory_mb(cpu))


def ratios(results: list) -> list[dict]:
    """Package throughput over each reference's (> 1: the package is faster)."""
    by_key = {(r["impl"], r["env"], r["level"], r["B"], r["n"]): r for r in results}
    out = []
    for r in results:
        if r["impl"] != "package":
            continue
        key = (r["env"], r["level"], r["B"], r["n"])
        ref_level = "train" if r["level"] == COMPILED else r["level"]  # same work, fused
        raw = by_key.get(("raw_torch", r["env"], ref_level, r["B"], r["n"]))
        py = by_key.get(("python", r["env"], ref_level, 1, r["n"]))
        tl = by_key.get(("torchrl", *key))
        out.append(
            {
                "env": r["env"],
                "level": r["level"],
                "B": r["B"],
                "n": r["n"],
                "vs_raw_torch": r["agent_steps_per_s"] / raw["agent_steps_per_s"] if raw else None,
                "vs_python": r["agent_steps_per_s"] / py["agent_steps_per_s"] if py else None,
                "vs_torchrl_api": r["agent_steps_per_s"] / tl["agent_steps_per_s"] if tl else None,
            }
        )
    return out


# ============================================================================ reporting
def fmt_rate(x: float | None) -> str:
    if x is None:
        return "-"
    for scale, unit in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if x >= scale:
            return f"{x / scale:.3g} {unit}"
    return f"{x:.3g}"


def fmt_ratio(x: float | None) -> str:
    if x is None:
        return "-"
    return f"{x:.3g}x" if x < 100 else f"{x:,.0f}x"


def _table(header: list[str], rows: list[list[str]], align: str) -> str:
    lines = ["| " + " | ".join(header) + " |"]
    lines.append("|" + "|".join("---:" if a == "r" else "---" for a in align) + "|")
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def machine_info(device: torch.device) -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import tensordict
    import torchrl

    info = {
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "python": platform.python_version(),
        "device": str(device),
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "load_avg_start": list(os.getloadavg()),
    }
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    return info


def format_report(data: dict) -> str:
    m, s = data["machine"], data["settings"]
    res = data["results"]
    get = {(r["impl"], r["env"], r["level"], r["B"], r["n"]): r for r in res}
    rat = {(r["env"], r["level"], r["B"], r["n"]): r for r in data["ratios"]}
    load = " / ".join(f"{x:.2f}" for x in m["load_avg_start"])
    load_end = " / ".join(f"{x:.2f}" for x in m.get("load_avg_end", m["load_avg_start"]))
    gpu = f" ({m['gpu']})" if "gpu" in m else ""
    out = [
        f"Machine: {m['cpu']}, {m['cpu_count']} CPUs, torch {m['torch']} with "
        f"{m['torch_threads']} threads, torchrl {m['torchrl']}, tensordict {m['tensordict']}, "
        f"Python {m['python']}; device {m['device']}{gpu}; {m['date']}.",
        f"Load average (1/5/15 min) at start {load}, at end {load_end}. "
        f"Median of {s['repeats']} repetitions of ~{s['seconds']} s each; "
        f"the whole run took {data['wall_s']:.0f} s.",
    ]
    busy = max([r["load_1min"] for r in res], default=0.0)
    if m["load_avg_start"][0] > 0.5 or busy > m["torch_threads"] + 0.5:
        out.append(
            "**Measured under load**: other work was running (1-min load "
            f"{m['load_avg_start'][0]:.2f} at start, up to {busy:.2f} during the run, which "
            f"itself adds up to {m['torch_threads']}); treat the numbers as pessimistic and noisy."
        )
    out.append("")
    pkg = [r for r in res if r["impl"] == "package" and r["level"] == "train"]
    levels = LEVELS + ((COMPILED,) if any(r["level"] == COMPILED for r in res) else ())

    out += [
        "### Package throughput (agent-steps/s, median)",
        "",
        "`env`: step_tensors + reset_finished, random actions; `act`: + Q lookup and Boltzmann; "
        "`train`: Trainer.train_step()"
        + ("; `compiled`: the same with compile=true" if COMPILED in levels else "")
        + ". ns/agent-step is of the last level.",
        "",
    ]
    rows = []
    for r in pkg:
        k = (r["env"], r["B"], r["n"])
        cells = [get.get(("package", k[0], lv, k[1], k[2])) for lv in levels]
        last = [c for c in cells if c][-1]
        rows.append(
            [
                r["env"],
                str(r["B"]),
                str(r["n"]),
                *(fmt_rate(c["agent_steps_per_s"]) if c else "-" for c in cells),
                f"{last['ns_per_agent_step']:,.0f}",
                f"{last['peak_mem_mb']:.0f}",
            ]
        )
    out += [
        _table(
            ["env", "B", "n", *levels, "ns/agent-step", "peak MB"],
            rows,
            "lrr" + "r" * (len(levels) + 2),
        ),
        "",
    ]

    raw_rows = []
    for r in pkg:
        if r["env"] != "moving_target":
            continue
        B, n = r["B"], r["n"]
        raw = get.get(("raw_torch", "moving_target", "train", B, n))
        if raw is None:
            continue
        raw_rows.append(
            [
                str(B),
                str(n),
                fmt_rate(raw["agent_steps_per_s"]),
                *(
                    fmt_ratio(rat.get(("moving_target", lv, B, n), {}).get("vs_raw_torch"))
                    for lv in levels
                ),
            ]
        )
    if raw_rows:
        out += [
            "### Against reference (a), raw batched torch (moving target)",
            "",
            "Package throughput / reference throughput at the same B and n, per level "
            "(> 1: the package is faster); `compiled` is compared with the raw `train`.",
            "",
            _table(
                ["B", "n", "raw train agent-steps/s", *levels],
                raw_rows,
                "rrr" + "r" * len(levels),
            ),
            "",
        ]

    py_rows = []
    pkg_mt = sorted({r["B"] for r in pkg if r["env"] == "moving_target"})
    for lv in LEVELS:
        for n in s["robots"]:
            py = get.get(("python", "moving_target", lv, 1, n))
            if py is None:
                continue
            cells = [lv, str(n), fmt_rate(py["agent_steps_per_s"])]
            for B in pkg_mt:
                cells.append(fmt_ratio(rat.get(("moving_target", lv, B, n), {}).get("vs_python")))
            raw1 = get.get(("raw_torch", "moving_target", lv, min(pkg_mt), n)) if pkg_mt else None
            cells.append(
                fmt_ratio(raw1["agent_steps_per_s"] / py["agent_steps_per_s"]) if raw1 else "-"
            )
            py_rows.append(cells)
    if py_rows:
        b0 = min(pkg_mt) if pkg_mt else "-"
        like = (
            "B=1 is the like-for-like single-environment comparison, larger B show what "
            "batching buys"
            if b0 == 1
            else "no B=1 was measured"
        )
        out += [
            "### Against reference (b), plain Python, one environment (moving target)",
            "",
            "Package throughput at B environments / the Python loop's (> 1: the package is "
            f"faster); {like}. Last column: raw torch at B={b0} / Python.",
            "",
            _table(
                [
                    "level",
                    "n",
                    "python agent-steps/s",
                    *(f"pkg B={B}" for B in pkg_mt),
                    f"raw B={b0}",
                ],
                py_rows,
                "lrr" + "r" * (len(pkg_mt) + 1),
            ),
            "",
        ]

    for env_name in s["envs"]:
        Bs = sorted({r["B"] for r in pkg if r["env"] == env_name})
        ns = sorted({r["n"] for r in pkg if r["env"] == env_name})
        if not Bs:
            continue
        for level in ("train", COMPILED) if COMPILED in levels else ("train",):
            rows = []
            for B in Bs:
                cells = [str(B)]
                for n in ns:
                    r = get.get(("package", env_name, level, B, n))
                    cells.append(f"{r['ns_per_agent_step']:,.0f}" if r else "-")
                rows.append(cells)
            out += [
                f"### Cost per agent-step, ns, `{level}` ({env_name}): rows B, columns n",
                "",
                "Flat along a row means the cost is linear in n; falling down a column is the "
                "per-step overhead being amortised over more environments.",
                "",
                _table(["B \\ n", *(f"n={n}" for n in ns)], rows, "r" * (len(ns) + 1)),
                "",
            ]

    run_rows = []
    for r in res:
        if r["impl"] != "runs" or r["level"] not in ("train", COMPILED):
            continue
        shared = get.get(("package", r["env"], r["level"], r["B"], r["n"]))
        run_rows.append(
            [
                r["env"],
                r["level"],
                str(r["B"]),
                str(r["n"]),
                fmt_rate(shared["agent_steps_per_s"]) if shared else "-",
                fmt_rate(r["agent_steps_per_s"]),
                fmt_ratio(r["agent_steps_per_s"] / shared["agent_steps_per_s"]) if shared else "-",
                f"{r['peak_mem_mb']:.0f}",
            ]
        )
    if run_rows:
        out += [
            "### Independent runs vs the shared learner (agent-steps/s)",
            "",
            "`runs`: B independent runs of one environment each (`runs=B num_envs=1`, "
            "B tables); `shared`: B environments feeding one table (`num_envs=B`).",
            "",
            _table(
                ["env", "level", "B", "n", "shared", "runs", "runs / shared", "peak MB"],
                run_rows,
                "llrrrrrr",
            ),
            "",
        ]

    tl_rows = []
    for r in res:
        if r["impl"] != "torchrl":
            continue
        lean = get.get(("package", r["env"], "env", r["B"], r["n"]))
        tl_rows.append(
            [
                r["env"],
                str(r["B"]),
                str(r["n"]),
                fmt_rate(lean["agent_steps_per_s"]) if lean else "-",
                fmt_rate(r["agent_steps_per_s"]),
                fmt_ratio(lean["agent_steps_per_s"] / r["agent_steps_per_s"]) if lean else "-",
            ]
        )
    if tl_rows:
        out += [
            "### TorchRL public API vs the lean path (env only, agent-steps/s)",
            "",
            _table(
                ["env", "B", "n", "step_tensors", "step_and_maybe_reset", "lean / TorchRL"],
                tl_rows,
                "lrrrrr",
            ),
            "",
        ]
    return "\n".join(out)


# ============================================================================ main
def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="~30 s smoke run (smaller grid)")
    parser.add_argument("--out", type=Path, default=Path("runs/bench"), help="output directory")
    parser.add_argument("--repeats", type=int, default=None, help="repetitions per measurement")
    parser.add_argument("--seconds", type=float, default=None, help="time per repetition (s)")
    parser.add_argument("--batch", default=None, help="numbers of environments B, e.g. 1,64")
    parser.add_argument("--robots", default=None, help="numbers of robots n, e.g. 2,8,32")
    parser.add_argument("--envs", default=None, help="moving_target,box_pushing")
    parser.add_argument(
        "--torchrl-batch",
        default=None,
        help="B for the TorchRL-API comparison (default: the --batch values <= 1024)",
    )
    parser.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:1, ...")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    parser.add_argument(
        "--no-references", action="store_true", help="skip the raw-torch and Python references"
    )
    parser.add_argument(
        "--compile", action="store_true", help="also time train with compile=true (slow: compiles)"
    )
    parser.add_argument(
        "--runs",
        action="store_true",
        help="also time independent runs (runs=B, one env each) next to the shared learner",
    )
    args = parser.parse_args(argv)
    preset = QUICK if args.quick else FULL
    for key, value in preset.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    args.batch, args.robots = _ints(args.batch), _ints(args.robots)
    args.envs = [e for e in args.envs.split(",") if e]
    for e in args.envs:
        if e not in ENV_CONFIGS:
            parser.error(f"unknown env {e!r}; choose from {sorted(ENV_CONFIGS)}")
    if args.torchrl_batch is None:
        args.torchrl_batch = [b for b in args.batch if b <= 1024] or [min(args.batch)]
    else:
        args.torchrl_batch = _ints(args.torchrl_batch)
    if args.repeats < 1 or args.seconds <= 0:
        parser.error("--repeats must be >= 1 and --seconds > 0")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print(f"--device {args.device}: CUDA is not available here", file=sys.stderr)
        return 2
    machine = machine_info(device)
    print(
        f"# {machine['cpu']} | {machine['cpu_count']} CPUs | torch {machine['torch']} "
        f"({machine['torch_threads']} threads) | device {device} | "
        f"load {' / '.join(f'{x:.2f}' for x in machine['load_avg_start'])}",
        flush=True,
    )
    start = time.perf_counter()
    results: list[dict] = []
    torchrl_n = args.robots[len(args.robots) // 2]
    for env_name in args.envs:
        for B in args.batch:
            for n in args.robots:
                bench_package(env_name, B, n, args, device, results)
                if args.runs:
                    bench_package(env_name, B, n, args, device, results, runs=True)
        for B in args.torchrl_batch:
            bench_torchrl(env_name, B, torchrl_n, args, device, results)
    if not args.no_references:
        for B in args.batch:
            for n in args.robots:
                bench_raw_torch(B, n, args, device, results)
        for n in args.robots:
            bench_python(n, args, results)
    machine["load_avg_end"] = list(os.getloadavg())
    data = {
        "machine": machine,
        "settings": {
            "batch": args.batch,
            "robots": args.robots,
            "envs": args.envs,
            "torchrl_batch": args.torchrl_batch,
            "torchrl_robots": torchrl_n,
            "repeats": args.repeats,
            "seconds": args.seconds,
            "quick": args.quick,
            "compile": args.compile,
            "runs": args.runs,
            "device": str(device),
            "argv": sys.argv[1:] if argv is None else list(argv),
        },
        "results": results,
        "ratios": [],
        "wall_s": time.perf_counter() - start,
    }
    data["ratios"] = ratios(results)
    report = format_report(data)
    print()
    print(report)
    write_json(args.out / "bench.json", data)
    write_text(args.out / "bench.md", report + "\n")
    print(f"wrote {args.out / 'bench.json'} and {args.out / 'bench.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
