"""Eager against ``compile=true`` (or ``native=true``), step for step: how long they stay
bit-identical.

    python scripts/drift.py robots=8 num_envs=16384 --steps 1000
    python scripts/drift.py robots=8 num_envs=1 runs=1024 --steps 3000 --check-every 500
    python scripts/drift.py robots=8 num_envs=16384 --steps 3000 --against native

Arguments without ``--`` are ``train.py`` overrides (its defaults otherwise, without greedy
evaluations). Both trainers are built from the same configuration and trained side by side;
every ``--check-every`` steps their Q tables, env states and random clocks are compared. Prints
a one-row table and, with ``--out``, writes it as JSON. See :mod:`dcm_torchrl.benchmark.drift`.
"""

from __future__ import annotations

import argparse
import sys

from dcm_torchrl.benchmark.drift import AGAINST, measure_drift
from dcm_torchrl.compose import compose_config
from dcm_torchrl.io import write_json


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("overrides", nargs="*", help="train.py overrides, e.g. robots=8")
    parser.add_argument("--steps", type=int, default=1000, help="joint steps (default 1000)")
    parser.add_argument("--check-every", type=int, default=100, help="steps between checks")
    parser.add_argument(
        "--against", choices=AGAINST, default="compiled", help="the step compared with eager"
    )
    parser.add_argument("--out", help="write the result as JSON to this file")
    args = parser.parse_args(argv)
    bad = [o for o in args.overrides if "=" not in o]
    if bad:
        parser.error(f"overrides are key=value, got {bad}")
    if args.steps < 1 or args.check_every < 1:
        parser.error(
            f"--steps and --check-every must be >= 1, got {args.steps}, {args.check_every}"
        )
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    cfg = compose_config(["eval_interval=0", "progress=false", *args.overrides]).config
    r = measure_drift(cfg, args.steps, args.check_every, args.against)
    first = "none" if r["first_difference"] is None else f"by step {r['first_difference']}"
    print(
        f"against `{args.against}`:\n\n"
        "| overrides | envs | runs | n | steps | agent-steps | equal through step | first "
        "difference | Q entries differing at the end | runs differing | max abs difference |\n"
        "|---|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|\n"
        f"| `{' '.join(args.overrides) or '(defaults)'}` | {r['envs']} | {r['runs']} | "
        f"{r['robots']} | {r['steps']} | {r['agent_steps']:,} | {r['equal_until']} | {first} | "
        f"{r['differing_entries']} of {r['table_entries']:,} | {r['runs_differing']} of "
        f"{r['runs']} | {r['max_abs_difference']:.3g} |"
    )
    if args.out:
        write_json(args.out, {**r, "overrides": args.overrides})
    return r


if __name__ == "__main__":
    main()
