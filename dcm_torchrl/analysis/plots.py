"""Plots of the reports: the spectra in the complex plane, VDN's step against n, the layouts.

Why a module of its own: the figures of docs/theory.md, drawn from the dicts of
:mod:`dcm_torchrl.analysis.report` for ``scripts/analyze.py`` only. matplotlib is imported when a
plot is drawn, not when this module (or the package) is imported, so the library never needs it.
"""

from __future__ import annotations

import math

import torch

from dcm_torchrl.analysis.linear import DTYPE, general_bound, vdn_critical_robots
from dcm_torchrl.analysis.report import group_eigenvalues
from dcm_torchrl.figures import new_figure, save_figure
from dcm_torchrl.objectives.vdn import vdn_entry_rate


def _complex(pairs) -> torch.Tensor:
    t = torch.as_tensor(pairs, dtype=DTYPE).reshape(-1, 2)
    return torch.complex(t[:, 0], t[:, 1])


def _circle(ax, centre: float, radius: float, **style) -> None:
    theta = torch.linspace(0, 2 * math.pi, 200)
    ax.plot(centre + radius * theta.cos(), radius * theta.sin(), **style)


def _points(ax, eig: torch.Tensor, shift: float = 0.0, text_offset=(4, 4), **style) -> None:
    """Eigenvalues as markers, with their multiplicity written next to them."""
    groups = group_eigenvalues(eig + shift)
    ax.scatter([z.real for z, _ in groups], [z.imag for z, _ in groups], **style)
    for z, k in groups:
        if k > 1:
            ax.annotate(
                f"x{k}",
                (z.real, z.imag),
                textcoords="offset points",
                xytext=text_offset,
                fontsize=7,
                color=style.get("color"),
            )


def plot_report(report: dict, path) -> None:
    """Two complex planes: eig(A) against Re = 0, eig(I + A) against the unit circle."""
    fig, (ax_a, ax_m) = new_figure(1, 2, figsize=(10.5, 5.4))
    first = report["cases"][0]
    if report.get("bound"):  # where any row-stochastic f puts the eigenvalues
        a, g = first["rate"], report["gamma"]
        _circle(ax_a, -a, a * g, color="0.6", ls="--", label="any row-stochastic f")
        _circle(ax_m, 1 - a, a * g, color="0.6", ls="--", label="any row-stochastic f")
    if report.get("layouts"):
        eig = report["layouts"]["_eig_M"].flatten()
        style = {"s": 6, "color": "tab:gray", "alpha": 0.15, "label": "all sampled layouts"}
        ax_a.scatter((eig - 1).real, (eig - 1).imag, **style)
        ax_m.scatter(eig.real, eig.imag, **style)
    markers = {"self-loop": "o", "terminal": "x"}
    for i, c in enumerate(report["cases"]):
        label = f"{c['case']}" + (f", {c['piece']}" if c["piece"] else "")
        style = {"marker": markers[c["case"]], "color": f"C{i}", "label": label, "zorder": 3}
        eig = _complex(c["eig_A"])
        offset = (4, 4 - 12 * i)  # rows sharing an eigenvalue keep their "xk" apart
        _points(ax_a, eig, text_offset=offset, **style)
        _points(ax_m, eig, shift=1.0, text_offset=offset, **style)
    ax_a.axvline(0, color="tab:red", lw=1, label="Re = 0 (continuous-time boundary)")
    _circle(ax_m, 0.0, 1.0, color="tab:red", lw=1, label="unit circle (discrete-time boundary)")
    ax_m.axvline(1, color="tab:red", lw=0.8, ls=":", label="Re = 1, i.e. Re(A) = 0")
    ax_a.set_title("eigenvalues of A (continuous time: Re < 0)")
    ax_m.set_title("eigenvalues of I + A (discrete update: |.| < 1)")
    for ax in (ax_a, ax_m):
        ax.set_xlabel("Re")
        ax.set_ylabel("Im")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2)
    fig.suptitle(
        f"{report['algo']}, n={report['robots']}, alpha={report['alpha']:g}, gamma={report['gamma']:g}"
    )
    save_figure(fig, path)


def plot_sweep(result: dict, path, xlim=(-1.3, 1.15)) -> None:
    """Left: eig(I + A) per update as rows on the real line; right: random f in the complex plane."""
    rows = [
        (f"{rep['algo']} {c['case']}" + (f" {c['piece']}" if c["piece"] else ""), c)
        for rep in result["reports"]
        for c in rep["cases"]
        if c["case"] == "self-loop" or rep["name"] == "vdn"
    ]
    fig, (ax_r, ax_c) = new_figure(
        1, 2, figsize=(13, 0.32 * len(rows) + 2.5), gridspec_kw={"width_ratios": [1.3, 1]}
    )
    ax_r.axvspan(-1, 1, color="tab:green", alpha=0.08, label="|.| < 1: the update converges")
    for y, (_, c) in enumerate(rows):
        eig = _complex(c["eig_A"]) + 1.0
        for g, (z, k) in enumerate(group_eigenvalues(eig)):
            x = min(max(z.real, xlim[0] + 0.03), xlim[1] - 0.03)
            clipped = x != z.real
            ax_r.scatter(
                x,
                y,
                marker="<" if clipped else "o",
                color="tab:red" if clipped else f"C{y % 10}",
                s=60 if clipped else 18 + 6 * k,
                zorder=3,
            )
            text = (
                f"{z.real:.3g}" + (f" x{k}" if k > 1 else "") + (" (off scale)" if clipped else "")
            )
            ax_r.annotate(
                text,
                (x, y),
                textcoords="offset points",
                xytext=(4, 5) if clipped else (0, 5 if g % 2 == 0 else -11),  # neighbours apart
                fontsize=6,
                ha="left" if clipped else "center",
            )
    ax_r.set_yticks(range(len(rows)), [label for label, _ in rows], fontsize=7)
    ax_r.invert_yaxis()
    ax_r.set_xlim(*xlim)
    ax_r.axvline(1, color="tab:red", lw=0.8, ls=":")
    real = all(abs(z[1]) == 0 for _, c in rows for z in c["eig_A"])
    what = "eigenvalues of I + A (all real here)" if real else "real parts of eig(I + A)"
    ax_r.set_xlabel(f"{what}; dotted: Re(A) = 0")
    ax_r.set_title("every update of the package, linearised (V = Q)")
    ax_r.grid(alpha=0.3, axis="x")
    ax_r.legend(fontsize=7, loc="upper left")

    alpha, gamma = result["alpha"], result["gamma"]
    eig = result["random"]["_eig_M"].flatten()
    ax_c.scatter(
        eig.real,
        eig.imag,
        s=4,
        alpha=0.25,
        color="tab:gray",
        label=f"{result['random']['matrices']} random row-stochastic f",
    )
    _circle(ax_c, 0.0, 1.0, color="tab:red", lw=1, label="unit circle")
    bound = general_bound(alpha, gamma)
    _circle(
        ax_c,
        1 - alpha,
        alpha * gamma,
        color="k",
        ls="--",
        lw=1,
        label="disc: centre 1 - alpha, radius alpha gamma",
    )
    _circle(
        ax_c,
        0.0,
        bound.radius,
        color="tab:blue",
        ls=":",
        lw=1,
        label=f"|z| = 1 - alpha (1 - gamma) = {bound.radius:.3g}",
    )
    ax_c.axvline(1, color="tab:red", lw=0.8, ls=":", label="Re(A) = 0")
    ax_c.set_aspect("equal", adjustable="datalim")
    ax_c.set_title("eig(I + A) for any row-stochastic f")
    ax_c.set_xlabel("Re")
    ax_c.set_ylabel("Im")
    ax_c.grid(alpha=0.3)
    ax_c.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2)
    fig.suptitle(f"n={result['robots']}, alpha={alpha:g}, gamma={gamma:g}")
    save_figure(fig, path)


def plot_vdn_step(alpha: float, gamma: float, path, n_max: int = 32) -> None:
    """VDN: the factor of the team sum per step, ``1 - s n (1 - gamma)``, against n."""
    fig, ax = new_figure(figsize=(7, 4))
    n = torch.arange(1, n_max + 1, dtype=DTYPE)
    for step, color in (("joint", "tab:blue"), ("per_robot", "tab:orange")):
        s = vdn_entry_rate(alpha, n, step)  # [n_max] or a number
        for g, ls, case in ((gamma, "-", "self-loop"), (0.0, "--", "terminal")):
            crit = vdn_critical_robots(alpha, g, step)
            when = f"unstable from n = {crit}" if crit else "never unstable"
            label = f"{step}, {case}: {when}"
            ax.plot(n, 1 - s * n * (1 - g), ls=ls, color=color, marker=".", label=label)
    ax.axhspan(-1, 1, color="tab:green", alpha=0.1, label="|factor| < 1: the sum converges")
    ax.set_ylim(-3, 1.2)
    ax.set_xlabel("robots n")
    ax.set_ylabel("factor per step of the team sum")
    ax.set_title(
        f"VDN, alpha={alpha:g}, gamma={gamma:g}: 1 - s n (1 - gamma), s = alpha/n or alpha"
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    save_figure(fig, path)


def plot_layouts(report: dict, path) -> None:
    """A dynamic ``f`` over sampled layouts: where the modes of ``I + A`` are, how many are slow."""
    lay = report["layouts"]
    alpha, gamma = report["alpha"], report["gamma"]
    slow = 1 - alpha * (1 - gamma)
    fig, (ax_h, ax_b) = new_figure(1, 2, figsize=(10, 3.8))
    ax_h.hist(lay["_eig_M"].real.flatten().numpy(), bins=60, color="tab:blue")
    ax_h.axvline(
        1 - alpha, color="k", ls="--", label=f"uniform f, n - 1 modes: 1 - alpha = {1 - alpha:.3g}"
    )
    ax_h.axvline(
        slow, color="tab:red", ls=":", label=f"slowest: 1 - alpha (1 - gamma) = {slow:.3g}"
    )
    ax_h.set_yscale("log")
    ax_h.set_xlabel("eigenvalues of I + A (real), all layouts")
    ax_h.set_ylabel("modes")
    ax_h.legend(fontsize=7, loc="upper center")
    counts = lay["slowest_multiplicity"]
    ax_b.bar([int(k) for k in counts], list(counts.values()), color="tab:gray")
    ax_b.set_xlabel(f"modes at the slowest rate {slow:.3g} (graph components)")
    ax_b.set_ylabel("layouts")
    fig.suptitle(f"{report['algo']}, n={report['robots']}, {lay['samples']} random layouts")
    save_figure(fig, path)
