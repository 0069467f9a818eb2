"""Interleaved A/B of two checkouts' eager speed: the training step and a grid's evaluation.

    git worktree add /tmp/before <commit>
    python scripts/ab.py --before /tmp/before --after . --pairs 3

On a noisy machine one build's timings can vary by 2x from one minute to the next, so a
``bench.py`` run of each commit, minutes apart, can show a "speed-up" that is the machine.
Here the two checkouts take turns, each in a fresh process that imports the package from that
checkout (``PYTHONPATH``), and each measurement is the best of its repetitions: what is left
is the code. Printed per pair:

- ``train``: eager ``Trainer.train_step()`` of ``python train.py``'s default learner at
  ``B = 16384, n = 8`` (the harness's :func:`~dcm_torchrl.benchmark.harness.train_config`),
  agent-steps/s, best of 5 x 20 steps;
- ``eval``: one greedy evaluation (200 steps) of a 90-run grid's evaluation env, 1440
  environments of 8 robots (``runs=90`` at the default ``eval_envs=16``), seconds, best of 3.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path


def measure(checkout: str) -> dict:
    """The two figures for the package importable from ``checkout`` (this process's)."""
    import torch

    import dcm_torchrl
    from dcm_torchrl.benchmark.harness import train_config
    from dcm_torchrl.trainer import Trainer

    here = str(Path(dcm_torchrl.__file__).resolve())
    if not here.startswith(str(Path(checkout).resolve())):
        raise SystemExit(f"imported {here}, not the checkout {checkout}")
    torch.set_num_threads(2)
    B, n = 16384, 8
    trainer = Trainer(train_config("moving_target", B, n, torch.device("cpu")))
    for _ in range(10):
        trainer.train_step()
    rates = []
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(20):
            trainer.train_step()
        rates.append(B * n * 20 / (time.perf_counter() - start))
    cfg = train_config("moving_target", 1, n, torch.device("cpu"), runs=True)
    trainer = Trainer(dataclasses.replace(cfg, runs=90, eval_interval=2000))
    q = trainer.learner.action_values
    seconds = []
    for _ in range(3):
        start = time.perf_counter()
        trainer.evaluator.evaluate(q, 200)
        seconds.append(time.perf_counter() - start)
    return {"train": max(rates), "eval": min(seconds)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--before", help="checkout measured first in each pair")
    parser.add_argument("--after", help="checkout measured second in each pair")
    parser.add_argument("--pairs", type=int, default=3, help="alternations (default 3)")
    parser.add_argument("--child", help=argparse.SUPPRESS)  # measure this checkout, print JSON
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(measure(args.child)))
        return 0
    if not (args.before and args.after):
        parser.error("--before and --after are both needed")
    if args.pairs < 1:
        parser.error(f"--pairs must be at least 1, got {args.pairs}")
    sides = {"before": args.before, "after": args.after}
    for name, path in sides.items():
        if not (Path(path) / "dcm_torchrl" / "__init__.py").is_file():
            parser.error(f"--{name} {path!r} is not a checkout (no dcm_torchrl/__init__.py)")
    print("| pair | train before, agent-steps/s | train after | after / before "
          "| eval before, s | eval after | before / after |")  # fmt: skip
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for pair in range(1, args.pairs + 1):
        got = {}
        for name, path in sides.items():
            env = {**os.environ, "PYTHONPATH": str(Path(path).resolve())}
            done = subprocess.run(
                [sys.executable, __file__, "--child", path],
                env=env, capture_output=True, text=True, check=True,
            )  # fmt: skip
            got[name] = json.loads(done.stdout.strip().splitlines()[-1])
        b, a = got["before"], got["after"]
        print(
            f"| {pair} | {b['train'] / 1e6:.2f} M | {a['train'] / 1e6:.2f} M "
            f"| {a['train'] / b['train']:.2f}x | {b['eval']:.2f} | {a['eval']:.2f} "
            f"| {b['eval'] / a['eval']:.2f}x |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
