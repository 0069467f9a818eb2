"""The timing harness of ``scripts/bench.py``: what is run, how it is timed, what is recorded.

An *agent-step* is one robot in one environment advancing one step, so a joint step of ``B``
environments with ``n`` robots is ``B * n`` agent-steps. Three levels of the package are timed
(:data:`~dcm_torchrl.benchmark.LEVELS`), each a superset of the previous one, so that their
differences say where time goes, plus the fused ``train`` step
(:data:`~dcm_torchrl.benchmark.COMPILED`) with ``--compile``. The references of
:mod:`dcm_torchrl.benchmark.references` are timed at the same levels, and TorchRL's public
``step_and_maybe_reset`` at the ``env`` level.

Every measurement appends one row (a dict, see :func:`record`) to a results list; :func:`ratios`
relates the package's rows to the references'. ``args`` below is anything with the attributes
of the CLI's namespace that a function reads (``seconds``, ``repeats``, ``compile``, and for
:func:`run_all` the grid: ``envs``, ``batch``, ``robots``, ``runs``, ``torchrl_batch``,
``no_references``).
"""

from __future__ import annotations

import dataclasses
import os
import random
import resource
import statistics
import time
from collections.abc import Callable

import torch

from dcm_torchrl.benchmark import COMPILED, LEVELS, NATIVE, TRAIN_LEVELS
from dcm_torchrl.benchmark.references import (
    CarefulMovingTarget,
    PythonMovingTarget,
    TorchMovingTarget,
)
from dcm_torchrl.benchmark.report import fmt_rate
from dcm_torchrl.config import ENV_CONFIGS, DCMConfig, TrainConfig
from dcm_torchrl.envs import make_env
from dcm_torchrl.trainer import Trainer

#: Distinct precomputed action tensors cycled through by the ``env`` level (avoids one giant
#: ``[steps, B, n]`` tensor at large B while not replaying one action forever).
ACTION_POOL = 8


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


#: The configuration of each level that does ``train``'s work (:data:`TRAIN_LEVELS`).
LEVEL_CONFIG = {
    "train": {"compile": False, "native": False},
    COMPILED: {"compile": True, "native": False},
    NATIVE: {"compile": False, "native": True},
}


def other_train_levels(args) -> list[str]:
    """The levels besides ``train`` that ``args`` asks for (``--compile``, ``--native``)."""
    asked = {COMPILED: args.compile, NATIVE: getattr(args, "native", False)}
    return [level for level, on in asked.items() if on]


def level_trainer(cfg: TrainConfig, level: str) -> Trainer | None:
    """A Trainer of ``cfg`` on ``level``'s step, or None where that step does not apply (the
    native step warns why and the Trainer would train on the torch step)."""
    trainer = Trainer(dataclasses.replace(cfg, **LEVEL_CONFIG[level]))
    impl = {"train": "eager"}.get(level, level)
    return trainer if trainer.step_impl == impl else None


def measure_in_turns(
    steps: dict[str, Callable[[int], object]], *, seconds: float, rounds: int, device
) -> dict[str, list[float]]:
    """Per-iteration times of several steps, measured in turns: each round times every step
    once (``~seconds`` each, iterations calibrated by :func:`measure`), so that a round's
    ratios compare steps under the same load. On a shared machine the load drifts over a
    benchmark's minutes; ratios of measurements taken minutes apart drift with it."""
    iters = {
        name: measure(fn, seconds=seconds, repeats=1, device=device)["iters"]
        for name, fn in steps.items()
    }
    times: dict[str, list[float]] = {name: [] for name in steps}
    i = 0
    for _ in range(rounds):
        for name, fn in steps.items():
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            t0 = time.perf_counter()
            for _ in range(iters[name]):
                fn(i)
                i += 1
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            times[name].append((time.perf_counter() - t0) / iters[name])
    return times


def bench_in_turns(B: int, n: int, args, device) -> dict:
    """The careful reference (c) and the package's training steps (eager ``train``; compiled
    and native with ``--compile`` / ``--native``) at ``B`` environments and ``n`` robots,
    timed in turns (:func:`measure_in_turns`); each round's throughput ratio to (c)."""
    cfg = train_config("moving_target", B, n, device)
    ref = CarefulMovingTarget(B, n, device=device, seed=0)
    steps: dict[str, Callable[[int], object]] = {"careful": lambda i: ref.train_step()}
    for level in ("train", *other_train_levels(args)):
        trainer = level_trainer(cfg, level)
        if trainer is not None:
            trainer.train_step()  # compiles, if it does (not timed)
            steps[level] = lambda i, t=trainer: t.train_step()
    times = measure_in_turns(steps, seconds=args.seconds, rounds=args.repeats, device=device)
    careful = times["careful"]
    return {
        "B": B,
        "n": n,
        "agent_steps_per_s": {k: [B * n / t for t in v] for k, v in times.items()},
        "vs_careful": {
            k: [c / t for c, t in zip(careful, v, strict=True)]
            for k, v in times.items()
            if k != "careful"
        },
        "load_1min": os.getloadavg()[0],
    }


def reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def peak_memory_mb(device: torch.device) -> float:
    """CUDA: peak allocated since :func:`reset_peak`. CPU: the process's peak RSS so far."""
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def record(results: list, name: str, env: str, level: str, B: int, n: int, m: dict, mem: float):
    """Appends the row of one :func:`measure` of ``name`` (``package``, ``runs``, ``torchrl``,
    ``raw_torch``, ``python``) at ``B`` environments and ``n`` robots, prints its line."""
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
def train_config(env_name: str, B: int, n: int, device, runs: bool = False) -> TrainConfig:
    """The configuration the package is timed with: ``python train.py``'s defaults (DCM with
    the uniform ``f``, frozen waiting robots, Boltzmann at T = 1) without greedy evaluations.

    ``runs``: ``B`` independent runs of one environment each instead of ``B`` environments
    sharing one learner.
    """
    return TrainConfig(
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


def bench_package(env_name, B, n, args, device, results, runs: bool = False) -> None:
    """The three levels on one Trainer (levels 1-2 reuse its env, table and policy).

    ``runs``: ``B`` independent runs of one environment each (impl ``"runs"``) instead of
    ``B`` environments sharing one learner (impl ``"package"``).
    """
    cfg = train_config(env_name, B, n, device, runs=runs)
    impl = "runs" if runs else "package"
    reset_peak(device)
    trainer = Trainer(cfg)
    env, learner = trainer.env, trainer.learner
    gen = torch.Generator(device=device)
    gen.manual_seed(1)
    actions = torch.randint(0, env.n_actions, (ACTION_POOL, B, n), generator=gen, device=device)
    positions = learner.reads_positions  # as the training step asks

    def env_only(i):
        t = env.step_tensors(actions[i % ACTION_POOL], with_positions=positions)
        env.reset_finished(t.terminated | t.truncated)

    def with_action(i):
        observation, _ = env.observation()  # [B, n]
        action = learner.act(observation)  # [B, n] actions, as training takes them
        t = env.step_tensors(action, with_positions=positions)
        env.reset_finished(t.terminated | t.truncated)

    def train(i):
        trainer.train_step()

    # No torch.no_grad() here: Trainer.train() runs without it, and so must what we time.
    timing = {"seconds": args.seconds, "repeats": args.repeats, "device": device}
    for level, step in zip(LEVELS, (env_only, with_action, train), strict=True):
        m = measure(step, **timing)
        record(results, impl, env_name, level, B, n, m, peak_memory_mb(device))
    others = other_train_levels(args)
    if others:
        del trainer, env, learner  # the memory of the level measured next is its own
    for level in others:
        reset_peak(device)
        other = level_trainer(cfg, level)
        if other is None:  # it warned why (another env, a GPU)
            continue
        other.train_step()  # compiles, if it does (not timed)
        m = measure(lambda i, t=other: t.train_step(), **timing)
        record(results, impl, env_name, level, B, n, m, peak_memory_mb(device))


def bench_torchrl(env_name, B, n, args, device, results) -> None:
    """TorchRL's public path: ``step_and_maybe_reset`` on a tensordict, random actions."""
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


def bench_careful(B, n, args, device, results) -> None:
    """Reference (c), the careful eager loop: only its ``train`` level (a whole step)."""
    reset_peak(device)
    ref = CarefulMovingTarget(B, n, device=device, seed=0)
    m = measure(
        lambda i: ref.train_step(), seconds=args.seconds, repeats=args.repeats, device=device
    )
    record(results, "careful", "moving_target", "train", B, n, m, peak_memory_mb(device))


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
        ref_level = "train" if r["level"] in TRAIN_LEVELS else r["level"]  # the same work
        raw = by_key.get(("raw_torch", r["env"], ref_level, r["B"], r["n"]))
        careful = by_key.get(("careful", r["env"], ref_level, r["B"], r["n"]))
        py = by_key.get(("python", r["env"], ref_level, 1, r["n"]))
        tl = by_key.get(("torchrl", *key))
        out.append(
            {
                "env": r["env"],
                "level": r["level"],
                "B": r["B"],
                "n": r["n"],
                "vs_careful": (
                    r["agent_steps_per_s"] / careful["agent_steps_per_s"] if careful else None
                ),
                "vs_raw_torch": r["agent_steps_per_s"] / raw["agent_steps_per_s"] if raw else None,
                "vs_python": r["agent_steps_per_s"] / py["agent_steps_per_s"] if py else None,
                "vs_torchrl_api": r["agent_steps_per_s"] / tl["agent_steps_per_s"] if tl else None,
            }
        )
    return out


def torchrl_robots(robots: list[int]) -> int:
    """The one ``n`` at which TorchRL's API is timed: the middle of the ``--robots`` values."""
    return robots[len(robots) // 2]


def run_all(args, device: torch.device) -> list[dict]:
    """Every measurement of the grid, in the order printed: the package per env (each ``B``
    and ``n``, with independent runs next to it), TorchRL's API at the middle ``n``, the neural
    step (``args.neural``: each of ``neural_obs``, ``neural_batch``, ``neural_robots``), then
    the references. ``args.tabular`` False skips the package and TorchRL rows. Returns the
    rows."""
    results: list[dict] = []
    torchrl_n = torchrl_robots(args.robots)
    for env_name in args.envs if getattr(args, "tabular", True) else ():
        for B in args.batch:
            for n in args.robots:
                bench_package(env_name, B, n, args, device, results)
                if args.runs:
                    bench_package(env_name, B, n, args, device, results, runs=True)
        for B in args.torchrl_batch:
            bench_torchrl(env_name, B, torchrl_n, args, device, results)
    if getattr(args, "neural", False):
        from dcm_torchrl.benchmark.neural import bench_neural  # it imports this module

        for label in args.neural_obs:
            for B in args.neural_batch:
                for n in args.neural_robots:
                    bench_neural(label, B, n, args, device, results)
    if not args.no_references:
        for B in args.batch:
            for n in args.robots:
                bench_careful(B, n, args, device, results)
                bench_raw_torch(B, n, args, device, results)
        for n in args.robots:
            bench_python(n, args, results)
    return results
