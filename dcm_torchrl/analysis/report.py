"""Reports: the analysis of one algorithm config, or of all of them (the sweep), as data and text.

Why a module of its own: :func:`analyze` and :func:`sweep` gather the linear algebra
(:mod:`dcm_torchrl.analysis.linear`) and the empirical check
(:mod:`dcm_torchrl.analysis.empirical`) into one JSON-ready dict per config, and
:func:`format_report` / :func:`format_sweep` turn it into the markdown that
``scripts/analyze.py`` prints and docs/theory.md quotes. Nothing here computes theory of its own;
it serves that script only.
"""

from __future__ import annotations

import math

import torch

from dcm_torchrl.analysis.empirical import empirical_check
from dcm_torchrl.analysis.from_config import algo_label, correlation_of, linearise, theory_of
from dcm_torchrl.analysis.linear import (
    DTYPE,
    TOL,
    LinearUpdate,
    general_bound,
    layout_statistics,
    random_permutations,
    random_positions,
    random_row_stochastic,
    spectrum,
    step_limit,
    uniform_closed_form,
    update_matrix_batch,
    vdn_critical_robots,
)
from dcm_torchrl.config import DCMConfig, HystereticConfig, IQLConfig, VDNConfig
from dcm_torchrl.objectives.vdn import vdn_entry_rate


def group_eigenvalues(eig: torch.Tensor, tol: float = 1e-6) -> list[tuple[complex, int]]:
    """``[(value, multiplicity)]`` of eigenvalues ``[n]``, merging those within ``tol``."""
    groups: list[list] = []
    for z in eig.tolist():
        for g in groups:
            if abs(g[0] - z) <= tol:
                g[1] += 1
                break
        else:
            groups.append([complex(z), 1])
    return [(g[0], g[1]) for g in groups]


def format_complex(z: complex, digits: int = 4) -> str:
    if abs(z.imag) <= 1e-12 * max(1.0, abs(z)):
        return f"{z.real:.{digits}g}"
    return f"{z.real:.{digits}g}{z.imag:+.{digits}g}i"


def format_eigenvalues(eig: torch.Tensor) -> str:
    """E.g. ``-0.9 (x7), -0.09``."""
    return ", ".join(
        format_complex(z) + (f" (x{k})" if k > 1 else "") for z, k in group_eigenvalues(eig)
    )


def case_summary(case: str, piece: str, rate_name: str, rate: float, system: LinearUpdate) -> dict:
    """One row of a report: a linear piece, its spectrum and both criteria, as plain numbers."""
    spec = spectrum(system.A)
    marginal = int(spec.marginal)
    radius, off = float(spec.radius), float(spec.radius_off_marginal)
    if marginal == 0:
        verdict = "converges" if radius < 1 - TOL else "does not converge"
    else:
        verdict = f"{marginal} directions never move; the rest " + (
            "converges" if off < 1 - TOL else "does not converge"
        )
    return {
        "case": case,
        "piece": piece,
        "rate_name": rate_name,
        "rate": rate,
        "eig_A": [[z.real, z.imag] for z in spec.eig_A.tolist()],
        "eig_A_text": format_eigenvalues(spec.eig_A),
        "eig_M_text": format_eigenvalues(spec.eig_M),
        "max_real": float(spec.max_real),
        "continuous_stable": float(spec.max_real) < -TOL,
        "radius": radius,
        "discrete_stable": radius < 1 - TOL,
        "marginal": marginal,
        "radius_off_marginal": off,
        "step_limit": step_limit(system.A, rate),
        "verdict": verdict,
    }


def analyze(cfg, n: int, *, matrix=None, samples=1000, grid_size=10, seed=0, empirical_steps=500):
    """The full report for one algorithm config and ``n`` robots (a JSON-ready dict).

    Rows: the self-loop (``V = Q``, the paper's case) and the terminal case (no bootstrap), one
    per linear piece. For a dynamic ``f`` (neighbors), ``samples`` random layouts on a
    ``grid_size`` square grid: the rows show the worst layout, ``layouts`` the distribution.
    """
    generator = torch.Generator().manual_seed(seed)
    layouts, position = None, None
    theory = theory_of(cfg)
    if matrix is None and theory.dynamic(cfg):
        positions = random_positions(samples, n, grid_size, generator)  # [S, n, 2]
        f_all = theory.correlation(cfg, n, positions)  # [S, n, n]
        layouts = layout_statistics(f_all, cfg.alpha, cfg.gamma)
        position = positions[layouts["worst"]]  # [n, 2]
        layouts["worst_position"] = position.tolist()
    f = correlation_of(cfg, n, matrix=matrix, position=position)  # [n, n] or None
    cases = [
        case_summary(case, piece, rate_name, rate, system)
        for case, terminal in (("self-loop", False), ("terminal", True))
        for piece, rate_name, rate, system in linearise(cfg, n, f, terminal)
    ]
    if layouts:  # the rows show one layout: say which
        for c in cases:
            c["piece"] = c["piece"] or f"worst of {samples} layouts"
    report = {
        "algo": algo_label(cfg, matrix),
        "name": cfg.name,
        "robots": n,
        "alpha": cfg.alpha,
        "gamma": cfg.gamma,
        "f": None if f is None else f.tolist(),
        "cases": cases,
        "layouts": layouts,
    }
    if theory.team:
        s = vdn_entry_rate(cfg.alpha, n, cfg.step)
        report["vdn"] = {
            "step": cfg.step,
            "s": s,
            "factor_self_loop": 1 - s * n * (1 - cfg.gamma),
            "factor_terminal": 1 - s * n,
            "critical_robots_self_loop": vdn_critical_robots(cfg.alpha, cfg.gamma, cfg.step),
            "critical_robots_terminal": vdn_critical_robots(cfg.alpha, 0.0, cfg.step),
        }
    else:
        rates = {c["rate_name"]: c["rate"] for c in cases}
        report["bound"] = {name: general_bound(r, cfg.gamma)._asdict() for name, r in rates.items()}
        is_uniform = torch.allclose(f, torch.full((n, n), 1.0 / n, dtype=DTYPE), atol=1e-6)
        if is_uniform:
            report["closed_form"] = {}
            for c in (c for c in cases if c["case"] == "self-loop"):
                closed = uniform_closed_form(n, c["rate"], cfg.gamma)
                numeric = torch.tensor([z[0] for z in c["eig_A"]], dtype=DTYPE).sort().values
                report["closed_form"][c["rate_name"]] = {
                    "closed_form": format_eigenvalues(closed),
                    "numerical": c["eig_A_text"],
                    "max_abs_difference": float((closed - numeric).abs().max()),
                }
    if empirical_steps:
        check = empirical_check(cfg, n, matrix=matrix, position=position, steps=empirical_steps)
        report["empirical"] = {
            "steps": empirical_steps,
            "q_star": check["q_star"].tolist(),
            "final_error": check["final_error"],
            "measured_rate": check["measured"],
            "predicted_rate": check["predicted"],
            **({"orthogonal_drift": check["orthogonal_drift"]} if theory.team else {}),
        }
    return report


def format_report(report: dict) -> str:
    """A markdown report: the criteria per linear piece, the closed form, bound and check."""
    head = f"{report['algo']}, n={report['robots']}, alpha={report['alpha']:g}, gamma={report['gamma']:g}"
    lines = [
        f"### {head}",
        "",
        "| case | piece | eigenvalues of A | max Re(A) | Re<0 | rho(I+A) | rho<1 | stable for | verdict |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for c in report["cases"]:
        rho = f"{c['radius']:.4g}"
        if c["marginal"]:
            rho += f" (rest {c['radius_off_marginal']:.4g})"
        limit = (
            "any" if math.isinf(c["step_limit"]) else f"{c['rate_name']} < {c['step_limit']:.4g}"
        )
        lines.append(
            f"| {c['case']} | {c['piece'] or '-'} | {c['eig_A_text']} | {c['max_real']:.4g} | "
            f"{'yes' if c['continuous_stable'] else 'no'} | {rho} | "
            f"{'yes' if c['discrete_stable'] else 'no'} | {limit} | {c['verdict']} |"
        )
    lines.append("")
    for name, cf in (report.get("closed_form") or {}).items():
        lines.append(
            f"- uniform f, eq. (13)/(14) with {name}: closed form {cf['closed_form']}; numerical "
            f"{cf['numerical']}; max |difference| {cf['max_abs_difference']:.1e}"
        )
    rates = {c["rate_name"]: c["rate"] for c in report["cases"]}
    for name, b in (report.get("bound") or {}).items():
        lines.append(
            f"- any row-stochastic f with {name}={rates[name]:g}: max Re(A) <= {b['max_real']:.4g}, "
            f"rho(I+A) <= {b['radius']:.4g}"
        )
    if "vdn" in report:
        v = report["vdn"]
        crit = {}
        for case, when in (("self_loop", "s n (1 - gamma) >= 2"), ("terminal", "s n >= 2")):
            first = v[f"critical_robots_{case}"]
            crit[case] = f"unstable ({when}) from n = {first}" if first else "never unstable"
        lines.append(
            f"- VDN step={v['step']}: s={v['s']:.4g}; the sum moves by the factor "
            f"1 - s n (1 - gamma) = {v['factor_self_loop']:.4g} per step on a self-loop "
            f"({crit['self_loop']}), 1 - s n = {v['factor_terminal']:.4g} on a terminal "
            f"transition ({crit['terminal']})"
        )
    if report.get("layouts"):
        lay = report["layouts"]
        sm = lay["second_modulus"]
        lines.append(
            f"- {lay['samples']} random layouts: rho(I+A) max {lay['radius']['max']:.4g}; second "
            f"modulus min {sm['min']:.4g} / median {sm['median']:.4g} / max {sm['max']:.4g}; modes "
            f"at the slowest rate (graph components): {lay['slowest_multiplicity']}"
        )
    if report.get("empirical"):
        e = report["empirical"]
        pred = e["predicted_rate"]
        pred = (
            f"{pred:.4g}" if isinstance(pred, float) else f"between {pred[0]:.4g} and {pred[1]:.4g}"
        )
        lines.append(
            f"- real TabularQUpdate, self-loop, {e['steps']} steps: measured rate "
            f"{e['measured_rate']:.4g}, predicted {pred}; final error {e['final_error']:.2e}"
            + (
                f"; drift orthogonal to 1: {e['orthogonal_drift']:.1e}"
                if "orthogonal_drift" in e
                else ""
            )
        )
    return "\n".join(lines)


def json_ready(data):
    """``data`` without the private ``_`` keys (arrays kept for plots), tensors as lists."""
    if isinstance(data, dict):
        return {k: json_ready(v) for k, v in data.items() if not str(k).startswith("_")}
    if isinstance(data, list | tuple):
        return [json_ready(v) for v in data]
    if isinstance(data, torch.Tensor):
        return data.tolist()
    if isinstance(data, float) and not math.isfinite(data):
        return str(data)  # JSON has no inf / nan
    return data


# ---------------------------------------------------------------------------- the sweep
def sweep_configs(alpha: float, gamma: float, self_weight=None, radius=None, beta=None) -> list:
    """Every learning update the package offers, at one ``(alpha, gamma)``.

    ``self_weight``, ``radius``, ``beta``: None keeps the config dataclasses' defaults.
    """

    def given(**options):
        return {k: v for k, v in options.items() if v is not None}

    common = {"alpha": alpha, "gamma": gamma}
    return [
        DCMConfig(correlation="uniform", **common),
        DCMConfig(correlation="self", **given(self_weight=self_weight), **common),
        DCMConfig(correlation="neighbors", **given(radius=radius), **common),
        IQLConfig(**common),
        HystereticConfig(**given(beta=beta), **common),
        VDNConfig(step="joint", **common),
        VDNConfig(step="per_robot", **common),
    ]


def random_bound_check(n: int, alpha: float, gamma: float, generator, count: int = 300) -> dict:
    """The general bound on random row-stochastic ``f`` (dense, sparse, permutations)."""
    f = torch.cat(
        [
            random_row_stochastic(count, n, generator),
            random_row_stochastic(count, n, generator, sparsity=0.7),
            random_permutations(count // 3, n, generator),
        ]
    )  # [C, n, n]
    spec = spectrum(update_matrix_batch(f, alpha, gamma))
    bound = general_bound(alpha, gamma)
    return {
        "matrices": len(f),
        "max_real": float(spec.max_real.max()),
        "min_max_real": float(spec.max_real.min()),
        "radius": float(spec.radius.max()),
        "min_radius": float(spec.radius.min()),
        "bound_max_real": bound.max_real,
        "bound_radius": bound.radius,
        "holds": bool(
            (spec.max_real <= bound.max_real + TOL).all()
            and (spec.radius <= bound.radius + TOL).all()
        ),
        "_eig_M": spec.eig_M,  # [C, n]
    }


def sweep(
    alpha: float, gamma: float, n: int, *, self_weight=None, radius=None, beta=None, **options
):
    """``analyze`` for every config of :func:`sweep_configs`, plus the random-matrix check."""
    configs = sweep_configs(alpha, gamma, self_weight=self_weight, radius=radius, beta=beta)
    generator = torch.Generator().manual_seed(options.get("seed", 0))
    return {
        "robots": n,
        "alpha": alpha,
        "gamma": gamma,
        "reports": [analyze(cfg, n, **options) for cfg in configs],
        "random": random_bound_check(n, alpha, gamma, generator),
    }


def format_sweep(result: dict) -> str:
    """One summary table over the sweep, then each algorithm's own report."""
    r = result["random"]
    lines = [
        f"## Linearised updates, n={result['robots']}, alpha={result['alpha']:g}, "
        f"gamma={result['gamma']:g}",
        "",
        "| algorithm | case | piece | eigenvalues of A | max Re(A) | rho(I+A) | verdict |",
        "|---|---|---|---|---|---|---|",
    ]
    for rep in result["reports"]:
        for c in rep["cases"]:
            rho = f"{c['radius']:.4g}" + (
                f" (rest {c['radius_off_marginal']:.4g})" if c["marginal"] else ""
            )
            lines.append(
                f"| {rep['algo']} | {c['case']} | {c['piece'] or '-'} | {c['eig_A_text']} | "
                f"{c['max_real']:.4g} | {rho} | {c['verdict']} |"
            )
    lines += [
        "",
        f"{r['matrices']} random row-stochastic f (dense, sparse, permutations): max Re(A) in "
        f"[{r['min_max_real']:.4g}, {r['max_real']:.4g}] (bound {r['bound_max_real']:.4g}), "
        f"rho(I+A) in [{r['min_radius']:.4g}, {r['radius']:.4g}] (bound {r['bound_radius']:.4g}): "
        + ("the bound holds." if r["holds"] else "THE BOUND FAILS."),
    ]
    return "\n".join(lines + [""] + [format_report(rep) + "\n" for rep in result["reports"]])
