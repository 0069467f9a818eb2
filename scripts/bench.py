"""Throughput benchmark: agent-steps per second of the envs, action selection and training.

    python scripts/bench.py                       # full run: a few minutes on a 2-core CPU
    python scripts/bench.py --quick               # ~30 s smoke run
    python scripts/bench.py --device cuda --batch 1024,16384,65536
    python scripts/bench.py --neural-only          # the neural step (q=mlp) at B = 1024, n = 8
    python scripts/bench.py --sweep-only           # a 90-run grid as one process vs 90 processes
    python scripts/bench.py --in-turns --batch 16384 --robots 8 --native --compile --repeats 7

An *agent-step* is one robot in one environment advancing one step, so a joint step of ``B``
environments with ``n`` robots is ``B * n`` agent-steps. Three levels of the package are timed,
each a superset of the previous one, so that their differences say where time goes:

1. ``env``: ``env.step_tensors`` + ``env.reset_finished`` with precomputed random actions;
2. ``act``: as 1, with the actions chosen from the Q tables (``QTable`` + ``BoltzmannPolicy``);
3. ``train``: ``Trainer.train_step()``: as 2, plus the tabular update and the metrics;
4. ``compiled`` (with ``--compile``): ``train`` with ``compile=true``, the step fused by
   ``torch.compile`` (each configuration compiles once, ~40 s on a 2-core CPU, not timed);
5. ``native`` (with ``--native``): ``train`` with ``native=true``, the hand-written C++ /
   OpenMP step (moving target only; built once, about a second, not timed).

With ``--neural`` (or ``--neural-only``) the **neural training step** is timed too:
``Trainer.train_step()`` with ``q=mlp`` (the default MLP, replay buffer past
``learning_starts``, so every step takes its Adam steps) at ``--neural-batch`` x
``--neural-robots`` (default B = 1024, n = 8) for each observation of ``--neural-obs``, with a
breakdown of where its time goes (a timer around each real call of the step).

With ``--sweep`` (or ``--sweep-only``) the **sweep case** is timed too: a 3 alpha x 3
correlation x 10 seed grid (``grid.*``) as one ``train.py`` process, against the same 90 runs as
one process each (``--sweep-sample`` of them measured, extrapolated); see
:mod:`dcm_torchrl.benchmark.sweep`.

Two ways to batch are timed: the **shared** learner (``B`` environments feed one set of
tables) and, with ``--runs``, **independent runs** (``runs=B``, one environment and one
``[n, S, A]`` table each, the paper's single-environment learner ``B`` times over).

Two references tell whether the package's numbers are good: (a) a raw-torch batched loop of
the same moving-target rules with the same DCM update (unfused eager torch, what one would write
by hand), timed at the same ``B`` and ``n``, and (b) a plain-Python single-environment loop
(lists, ints, ``random``), the speed of the obvious non-batched implementation. TorchRL's public
``step_and_maybe_reset`` is timed at a few ``B`` to show what its tensordict API costs over the
lean path.

Each measurement warms up, calibrates an iteration count so that one repetition lasts about
``--seconds``, and reports the median of ``--repeats`` repetitions. Writes ``bench.json`` (every
number, with the machine) and ``bench.md`` (the tables printed here) into ``--out``.

This script is the command line only; the code lives in ``dcm_torchrl/benchmark/``:
``references.py`` (the two references, written plainly and importing nothing else of the
package), ``harness.py`` (the measurements and ratios) and ``report.py`` (the tables).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch

from dcm_torchrl.benchmark.harness import bench_in_turns, ratios, run_all, torchrl_robots
from dcm_torchrl.benchmark.neural import NEURAL_ENV_OPTIONS
from dcm_torchrl.benchmark.report import format_report, machine_info
from dcm_torchrl.benchmark.sweep import bench_sweep
from dcm_torchrl.config import ENV_CONFIGS
from dcm_torchrl.io import write_json, write_text

#: Presets; an option given on the command line wins over them.
FULL = {
    "batch": "1,64,1024,16384",
    "robots": "2,8,32",
    "envs": "moving_target,box_pushing",
    "repeats": 3,
    "seconds": 0.5,
    "neural_batch": "1024",
    "neural_robots": "8",
}
QUICK = {
    "batch": "1,1024",
    "robots": "2,8",
    "envs": "moving_target,box_pushing",
    "repeats": 3,
    "seconds": 0.12,
    "neural_batch": "1024",
    "neural_robots": "8",
}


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
        "--native", action="store_true", help="also time train with native=true (the C++ step)"
    )
    parser.add_argument(
        "--runs",
        action="store_true",
        help="also time independent runs (runs=B, one env each) next to the shared learner",
    )
    parser.add_argument(
        "--neural",
        action="store_true",
        help="also time the neural training step (q=mlp) and where its time goes",
    )
    parser.add_argument(
        "--neural-only",
        action="store_true",
        help="time only the neural training step (no tabular grid, no references)",
    )
    parser.add_argument(
        "--sweep",
        action="store_true",
        help="also time a 3 x 3 x 10-seed grid as one batched train.py against 90 processes",
    )
    parser.add_argument(
        "--sweep-only", action="store_true", help="time only the sweep case (no grid of B, n)"
    )
    parser.add_argument(
        "--in-turns",
        action="store_true",
        help="only (c) and the package's train levels at each B x n (moving target), timed in "
        "turns, round after round (--repeats rounds): ratios robust to a drifting load",
    )
    parser.add_argument("--sweep-steps", type=int, default=100_000, help="steps of each run")
    parser.add_argument(
        "--sweep-extra",
        default="",
        help="train.py overrides for both sides of the sweep case, e.g. eval_interval=0",
    )
    parser.add_argument(
        "--sweep-sample", type=int, default=2, help="sequential jobs measured (extrapolated)"
    )
    parser.add_argument("--neural-batch", default=None, help="B of the neural step (1024)")
    parser.add_argument("--neural-robots", default=None, help="n of the neural step (8)")
    parser.add_argument(
        "--neural-obs",
        default=",".join(NEURAL_ENV_OPTIONS),
        help=f"observations of the neural step: {','.join(NEURAL_ENV_OPTIONS)}",
    )
    args = parser.parse_args(argv)
    preset = QUICK if args.quick else FULL
    for key, value in preset.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    args.batch, args.robots = _ints(args.batch), _ints(args.robots)
    args.neural_batch, args.neural_robots = _ints(args.neural_batch), _ints(args.neural_robots)
    args.neural_obs = [o for o in args.neural_obs.split(",") if o]
    for o in args.neural_obs:
        if o not in NEURAL_ENV_OPTIONS:
            parser.error(f"unknown --neural-obs {o!r}; choose from {list(NEURAL_ENV_OPTIONS)}")
    args.neural = args.neural or args.neural_only
    args.sweep = args.sweep or args.sweep_only
    args.tabular = not (args.neural_only or args.sweep_only or args.in_turns)
    if args.neural_only or args.sweep_only or args.in_turns:
        args.no_references = True
    if args.sweep and (args.sweep_steps < 1 or args.sweep_sample < 1):
        parser.error("--sweep-steps and --sweep-sample must be >= 1")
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
    results = run_all(args, device) if args.tabular or args.neural else []
    in_turns = []
    if args.in_turns:
        for B in args.batch:
            for n in args.robots:
                in_turns.append(bench_in_turns(B, n, args, device))
    sweep = None
    if args.sweep:
        extra = tuple(args.sweep_extra.split())
        sweep = bench_sweep(args.sweep_steps, args.sweep_sample, args.out / "sweep", extra)
    machine["load_avg_end"] = list(os.getloadavg())
    data = {
        "machine": machine,
        "settings": {
            "batch": args.batch,
            "robots": args.robots,
            "envs": args.envs,
            "torchrl_batch": args.torchrl_batch,
            "torchrl_robots": torchrl_robots(args.robots),
            "repeats": args.repeats,
            "seconds": args.seconds,
            "quick": args.quick,
            "compile": args.compile,
            "native": args.native,
            "in_turns": args.in_turns,
            "runs": args.runs,
            "tabular": args.tabular,
            "neural": args.neural,
            "neural_obs": args.neural_obs,
            "neural_batch": args.neural_batch,
            "neural_robots": args.neural_robots,
            "sweep": args.sweep,
            "sweep_steps": args.sweep_steps,
            "sweep_sample": args.sweep_sample,
            "sweep_extra": args.sweep_extra,
            "device": str(device),
            "argv": sys.argv[1:] if argv is None else list(argv),
        },
        "results": results,
        "sweep": sweep,
        "in_turns": in_turns,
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
