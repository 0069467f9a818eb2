"""Convergence analysis of a learner's update (paper section III.B, Theorem 1; docs/theory.md).

    python scripts/analyze.py robots=8 algo=dcm algo.alpha=0.9 algo.gamma=0.9
    python scripts/analyze.py algo=dcm algo.correlation=neighbors samples=2000
    python scripts/analyze.py robots=3 algo=dcm 'matrix=[[0.5,0.5,0],[0,1,0],[0.2,0.3,0.5]]'
    python scripts/analyze.py algo=vdn algo.step=per_robot robots=24
    python scripts/analyze.py sweep=true out=runs/analysis/sweep   # the figures of docs/theory.md

Prints a markdown report (the eigenvalues of A and I + A, both stability criteria, the closed
form for the uniform f, the bound for any row-stochastic f, and a check against the real update
code) and writes ``report.md``, ``report.json``, ``spectrum.png`` (and ``layouts.png`` for a
dynamic f) to ``out``; with ``sweep=true``: ``sweep.md``, ``sweep.json``, ``spectra.png``,
``vdn_step.png`` and ``neighbors.png``.
"""

import re
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

from dcm_torchrl import analysis
from dcm_torchrl.analysis import plots
from dcm_torchrl.config import validated
from dcm_torchrl.io import write_json, write_text
from dcm_torchrl.train import CONFIG_DIR  # also registers the schemas (analyze_schema included)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.=-]+", "-", text).strip("-")


def run(cfg: DictConfig) -> Path:
    """Validates the composed config, analyses, prints the report; returns the output directory."""
    config = validated(cfg)  # dataclasses: __post_init__ validates every value
    algo, n = config.algo, config.robots
    analysis.theory_of(algo)  # refuses an algorithm with no update to analyse (algo=reference)
    options = {
        "samples": config.samples,
        "grid_size": config.grid_size,
        "seed": config.seed,
        "empirical_steps": config.empirical_steps,
    }
    tag = f"alpha{algo.alpha:g}_gamma{algo.gamma:g}"
    if config.sweep:
        if config.matrix is not None:
            raise ValueError("matrix= analyses one learner; it cannot be combined with sweep=true")
        out = Path(config.out or f"runs/analysis/robots_{n}/sweep_{tag}")
        extra = {k: getattr(algo, k, None) for k in ("self_weight", "radius", "beta")}
        result = analysis.sweep(algo.alpha, algo.gamma, n, **extra, **options)
        text = analysis.format_sweep(result)
        write_text(out / "sweep.md", text + "\n")
        write_json(out / "sweep.json", analysis.json_ready(result))
        plots.plot_sweep(result, out / "spectra.png")
        plots.plot_vdn_step(algo.alpha, algo.gamma, out / "vdn_step.png")
        dynamic = [report for report in result["reports"] if report["layouts"]]
        plots.plot_layouts(dynamic[0], out / "neighbors.png")
    else:
        report = analysis.analyze(algo, n, matrix=config.matrix, **options)
        out = Path(config.out or f"runs/analysis/robots_{n}/{_slug(report['algo'])}_{tag}")
        text = analysis.format_report(report)
        write_text(out / "report.md", text + "\n")
        write_json(out / "report.json", analysis.json_ready(report))
        plots.plot_report(report, out / "spectrum.png")
        if report["layouts"]:
            plots.plot_layouts(report, out / "layouts.png")
    print(text)
    print(f"\nwrote {out}/")
    return out


@hydra.main(config_path=CONFIG_DIR, config_name="analyze", version_base=None)
def main(cfg: DictConfig) -> None:
    try:
        run(cfg)
    except ValueError as err:  # bad input: one clear line, no traceback
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
