"""Compare finished runs: a table of final performance and learning-curve plots.

    python scripts/compare.py runs/sweeps/2026-12-13_15-00-00 [--metric captures_per_1000_steps]

Reads every ``summary.json`` below the given directories, groups runs by (env, robots,
algorithm variant), prints a markdown table (final performance: interquartile mean over seeds with a 95 %
stratified-bootstrap confidence interval, and mean ± std; learning speed: the same IQM of
each run's mean over its whole curve) and writes ``table.md``,
``table.json`` and ``curves.png`` into ``--out`` (default: ``<first dir>/compare``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dcm_torchrl.io import write_json, write_text
from dcm_torchrl.results import find_summaries, format_table, group_runs, plot_curves, table_rows
from dcm_torchrl.stats import FINAL_FRACTION


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("paths", nargs="+", help="run or sweep directories")
    parser.add_argument(
        "--metric", default=None, help="history key (default: each run's success metric)"
    )
    parser.add_argument(
        "--final-fraction",
        type=float,
        default=FINAL_FRACTION,
        help=f"tail of the curve averaged as 'final' (default {FINAL_FRACTION})",
    )
    parser.add_argument("--out", type=Path, default=None, help="output directory")
    parser.add_argument("--title", default="", help="plot title")
    parser.add_argument(
        "--labels",
        nargs="+",
        default=None,
        help="run labels to keep, e.g. dcm iql 'vdn[algo.step=per_robot]'",
    )
    args = parser.parse_args(argv)

    summaries = find_summaries(args.paths)
    if not summaries:
        print(f"no summary.json found under {args.paths}", file=sys.stderr)
        return 1
    groups = group_runs(summaries, args.metric, args.final_fraction)
    if args.labels:
        keep = set(args.labels)
        groups = [g for g in groups if g.label in keep]
    if not groups:
        print("no completed runs found", file=sys.stderr)
        return 1
    rows = table_rows(groups)
    table = format_table(rows)
    print(table)
    out = args.out or Path(args.paths[0]) / "compare"
    write_text(out / "table.md", table + "\n")
    write_json(out / "table.json", rows)
    plot_curves(groups, out / "curves.png", args.title)
    print(f"\nwrote {out / 'table.md'}, {out / 'table.json'}, {out / 'curves.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
