"""Convergence analysis of the tabular updates: the paper's Theorem 1 (section III.B), generalised.

The paper linearises DCM-MultiQ around a fixed greedy policy. Once every robot keeps taking the
same action in the same state, ``V = Q`` and the ``n`` robots' entries of one joint transition obey
(eq. 6-9)

    dQ = A Q + B R,      A = W - alpha I,   W = alpha gamma f,   B = alpha I      # all [n, n]

and the code applies the *discrete* iteration ``Q_{k+1} = (I + A) Q_k + B R``. The analysis builds
``(A, B)`` for every update the package implements (DCM with any row-stochastic ``f``, IQL, the
two hysteretic pieces, VDN's two step sizes), computes spectra, fixed points and stability
limits, and iterates the *real* update (:class:`~dcm_torchrl.objectives.TabularQUpdate` on a
:class:`~dcm_torchrl.modules.QTable`) on a self-loop, so that the linear model is checked
against the code rather than against itself. The maths and its limits are in docs/theory.md.

Two criteria, not one:

- continuous time (the paper's proof, eq. 10-11): every ``Re eig(A) < 0``;
- discrete time (what the code does): the spectral radius ``rho(I + A) < 1``.

For a row-stochastic ``f`` and ``0 < alpha <= 1`` both hold and ``rho(I + A) = 1 - alpha (1 -
gamma)`` exactly (:func:`general_bound`); VDN's per-robot step shows that they differ.

The modules, each for one thing:

- :mod:`~dcm_torchrl.analysis.linear`: the linear system, spectra, bounds, random matrices, and
  what a config linearises to (through the algorithm registry);
- :mod:`~dcm_torchrl.analysis.empirical`: the real update code iterated on a self-loop;
- :mod:`~dcm_torchrl.analysis.report`: one config's report, the sweep over all, as dicts and
  markdown (for ``scripts/analyze.py``);
- :mod:`~dcm_torchrl.analysis.plots`: their figures (for ``scripts/analyze.py``; imports
  matplotlib when it draws, and is not imported here).

This package re-exports the first three modules' public names, so that
``from dcm_torchrl import analysis as an; an.spectrum(...)`` works.
"""

from dcm_torchrl.analysis.empirical import (
    empirical_check,
    iterate_update,
    measured_rate,
    self_loop_learner,
    self_loop_transition,
    single_thread,
    used_correlation,
)
from dcm_torchrl.analysis.from_config import algo_label, correlation_of, linearise, theory_of
from dcm_torchrl.analysis.linear import (
    DTYPE,
    TOL,
    GeneralBound,
    LinearUpdate,
    Spectrum,
    as_correlation,
    fixed_point,
    general_bound,
    layout_statistics,
    modal_coordinates,
    random_permutations,
    random_positions,
    random_row_stochastic,
    spectrum,
    step_limit,
    uniform_closed_form,
    update_matrix,
    update_matrix_batch,
    vdn_critical_robots,
    vdn_update,
)
from dcm_torchrl.analysis.report import analyze, format_report, format_sweep, json_ready, sweep

__all__ = [
    "DTYPE",
    "TOL",
    "GeneralBound",
    "LinearUpdate",
    "Spectrum",
    "algo_label",
    "analyze",
    "as_correlation",
    "correlation_of",
    "empirical_check",
    "fixed_point",
    "format_report",
    "format_sweep",
    "general_bound",
    "iterate_update",
    "json_ready",
    "layout_statistics",
    "linearise",
    "measured_rate",
    "modal_coordinates",
    "random_permutations",
    "random_positions",
    "random_row_stochastic",
    "self_loop_learner",
    "self_loop_transition",
    "single_thread",
    "spectrum",
    "step_limit",
    "sweep",
    "theory_of",
    "uniform_closed_form",
    "update_matrix",
    "update_matrix_batch",
    "used_correlation",
    "vdn_critical_robots",
    "vdn_update",
]
