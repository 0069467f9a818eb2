"""Convergence analysis of the tabular updates: the paper's Theorem 1 (section III.B), generalised.

The paper linearises DCM-MultiQ around a fixed greedy policy. Once every robot keeps taking the
same action in the same state, ``V = Q`` and the ``n`` robots' entries of one joint transition obey
(eq. 6-9)

    dQ = A Q + B R,      A = W - alpha I,   W = alpha gamma f,   B = alpha I      # all [n, n]

and the code applies the *discrete* iteration ``Q_{k+1} = (I + A) Q_k + B R``. This module builds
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
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from types import SimpleNamespace
from typing import NamedTuple

import torch

from dcm_torchrl.envs.base import Transition
from dcm_torchrl.io import atomic_write
from dcm_torchrl.objectives.correlation import (
    StaticCorrelation,
    check_row_stochastic,
    identity,
    make_correlation,
    neighbors,
    self_weighted,
    uniform,
)

DTYPE = torch.float64  # the analysis, and the empirical check, run in double precision
TOL = 1e-9  # eigenvalues within TOL of a boundary (0, the unit circle) count as on it


# ---------------------------------------------------------------------------- inputs
@contextmanager
def default_dtype(dtype: torch.dtype):
    """Temporarily builds new tensors in ``dtype`` (the package's builders use the default)."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(previous)


def _check_gamma(gamma: float) -> float:
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma={gamma} is not allowed; it must be in [0, 1)")
    return float(gamma)


def _rates(alpha, n: int) -> torch.Tensor:
    """``alpha`` as per-robot rates ``[n]``: a scalar, or one rate per robot (a hysteretic piece)."""
    rate = torch.as_tensor(alpha, dtype=DTYPE).expand(n)  # [n]
    if not (torch.isfinite(rate).all() and (rate > 0).all()):
        raise ValueError(f"alpha={alpha} is not allowed; every rate must be finite and > 0")
    return rate


def as_correlation(matrix, n: int | None = None) -> torch.Tensor:
    """``matrix`` as a float64 correlation matrix ``[n, n]``; a clear error if it is not one.

    Why not just ``check_row_stochastic``: the analysis takes matrices from the command line, so
    the error must show the matrix that was given, not only what is wrong with it.
    """
    try:
        f = torch.as_tensor(matrix, dtype=DTYPE)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"matrix={matrix!r} is not a square matrix of numbers") from None
    if n is not None and tuple(f.shape) != (n, n):
        raise ValueError(
            f"matrix={f.tolist()} has shape {tuple(f.shape)}; {n} robots need an [{n}, {n}] matrix"
        )
    try:
        check_row_stochastic(f)
    except ValueError as err:
        raise ValueError(f"matrix={f.tolist()} is not a correlation matrix: {err}") from None
    return f


# ---------------------------------------------------------------------------- the linear system
class LinearUpdate(NamedTuple):
    """``dQ = A Q + B R`` for the n entries of one joint transition, linearised with ``V = Q``."""

    A: torch.Tensor  # [n, n] state matrix (eq. 8)
    B: torch.Tensor  # [n, n] how the rewards enter: alpha I (DCM), s 1 1^T (VDN)
    W: torch.Tensor  # [n, n] the bootstrap part of A: alpha gamma f (eq. 6)

    @property
    def M(self) -> torch.Tensor:
        """The discrete iteration matrix ``I + A`` ``[n, n]``: ``Q_{k+1} = M Q_k + B R``."""
        return torch.eye(self.A.shape[-1], dtype=self.A.dtype) + self.A


def update_matrix(f, alpha, gamma: float) -> LinearUpdate:
    """DCM-MultiQ (IQL is ``f = I``): ``W = D gamma f``, ``A = W - D``, ``B = D``, ``D = diag(alpha)``.

    ``alpha`` is a scalar (the paper) or a per-robot rate ``[n]``: a hysteretic learner moves
    robot i with ``alpha`` or ``beta`` depending on the sign of its TD error, so each sign pattern
    is one linear piece with its own ``D``. ``gamma = 0`` is the non-bootstrapping case (a
    terminal transition, or ``s' != s`` with ``V(s')`` held fixed).
    """
    f = as_correlation(f)
    D = torch.diag(_rates(alpha, f.shape[-1]))  # [n, n]
    W = _check_gamma(gamma) * D @ f  # [n, n]
    return LinearUpdate(A=W - D, B=D, W=W)


def vdn_step(n: int, alpha: float, step: str) -> float:
    """VDN's per-entry step ``s``: ``alpha / n`` (``step=joint``) or ``alpha`` (``per_robot``)."""
    if step not in ("joint", "per_robot"):
        raise ValueError(f"step={step!r} is not allowed; choose one of ['joint', 'per_robot']")
    _rates(alpha, 1)
    return alpha / n if step == "joint" else float(alpha)


def vdn_update(n: int, alpha: float, gamma: float, step: str) -> LinearUpdate:
    """VDN: one team TD error ``sum R + gamma sum V - sum Q`` moves every entry by ``s`` times it.

    With ``V = Q``: ``dQ_i = s (sum_j R_j + (gamma - 1) sum_j Q_j)`` for every i, so
    ``A = s (gamma - 1) 1 1^T``: eigenvalue ``-s n (1 - gamma)`` along ``1`` and 0 on the
    ``n - 1`` directions orthogonal to it, which the update never moves (only the sum is learnt).
    """
    s = vdn_step(n, alpha, step)
    ones = torch.ones(n, n, dtype=DTYPE)  # [n, n]
    gamma = _check_gamma(gamma)
    return LinearUpdate(A=s * (gamma - 1.0) * ones, B=s * ones, W=s * gamma * ones)


# ---------------------------------------------------------------------------- spectra
class Spectrum(NamedTuple):
    """Eigenvalues of ``A`` and ``I + A`` and the two stability criteria (batched over ``...``)."""

    eig_A: torch.Tensor  # [..., n] complex, sorted by real part
    eig_M: torch.Tensor  # [..., n] complex, 1 + eig_A: eigenvalues of I + A
    max_real: torch.Tensor  # [...] max Re eig(A): the continuous-time criterion is < 0
    radius: torch.Tensor  # [...] rho(I + A): the discrete-time criterion is < 1
    marginal: torch.Tensor  # [...] int, eigenvalues of A at 0: directions the update never moves
    radius_off_marginal: torch.Tensor  # [...] rho(I + A) over the other eigenvalues


def spectrum(A: torch.Tensor) -> Spectrum:
    """Spectrum of ``A [..., n, n]`` and of the iteration matrix ``I + A``."""
    eig = torch.linalg.eigvals(A.to(DTYPE))  # [..., n] complex
    scale = max(1.0, A.abs().max().item()) if A.numel() else 1.0
    snap = (
        TOL * scale
    )  # rounding noise: an exact 0 (VDN) comes out as 1e-17, a real value as x+1e-17i
    eig = torch.complex(
        torch.where(eig.real.abs() <= snap, 0.0, eig.real),
        torch.where(eig.imag.abs() <= snap, 0.0, eig.imag),
    )
    eig = eig.gather(-1, eig.real.argsort(-1))  # sorted by real part
    eig_M = 1.0 + eig
    zero = eig.abs() <= snap  # [..., n]
    off = torch.where(zero, torch.zeros_like(eig_M.real), eig_M.abs())
    return Spectrum(
        eig_A=eig,
        eig_M=eig_M,
        max_real=eig.real.max(-1).values,
        radius=eig_M.abs().max(-1).values,
        marginal=zero.sum(-1),
        radius_off_marginal=off.max(-1).values,
    )


def uniform_closed_form(n: int, alpha: float, gamma: float) -> torch.Tensor:
    """Eq. (13)/(14): the eigenvalues of ``A`` for ``f = 1/n``, sorted, ``[n]``.

    ``f = 1 1^T / n`` has eigenvalue 1 on ``1`` and 0 on its orthogonal complement, so
    ``A = alpha (gamma f - I)`` has ``-alpha (1 - gamma)`` once and ``-alpha`` ``n - 1`` times.
    """
    if n < 1:
        raise ValueError(f"n={n} is not allowed; it must be >= 1")
    alpha, gamma = float(_rates(alpha, 1)[0]), _check_gamma(gamma)
    eig = torch.full((n,), -alpha, dtype=DTYPE)  # [n]
    eig[0] = -alpha * (1 - gamma)
    return eig.sort().values


class GeneralBound(NamedTuple):
    """What holds for *every* row-stochastic ``f`` (docs/theory.md, "The general statement")."""

    max_real: float  # max Re eig(A) = alpha (gamma - 1) < 0, attained on 1
    radius: float  # rho(I + A) <= |1 - alpha| + alpha gamma (= 1 - alpha (1 - gamma) if alpha <= 1)
    alpha_stable: float  # the radius bound is < 1 for alpha < 2 / (1 + gamma)


def general_bound(alpha: float, gamma: float) -> GeneralBound:
    """The bound for any row-stochastic ``f``: eigenvalues ``mu`` of ``f`` satisfy ``|mu| <= 1``.

    ``eig(A) = alpha (gamma mu - 1)`` so ``Re <= alpha (gamma - 1)``; ``eig(I + A) = 1 - alpha +
    alpha gamma mu`` so ``|.| <= |1 - alpha| + alpha gamma``. Both are attained by ``mu = 1``
    (``f 1 = 1``), so for ``alpha <= 1`` every ``f`` has the same ``rho(I + A) = 1 - alpha (1 -
    gamma)``: the correlation matrix changes the fast modes and the fixed point, not the rate.
    """
    alpha, gamma = float(_rates(alpha, 1)[0]), _check_gamma(gamma)
    return GeneralBound(
        max_real=alpha * (gamma - 1.0),
        radius=abs(1.0 - alpha) + alpha * gamma,
        alpha_stable=2.0 / (1.0 + gamma),
    )


def step_limit(A: torch.Tensor, step: float) -> float:
    """The largest ``step'`` for which the iteration with ``A * step' / step`` is stable.

    ``A`` is proportional to its step size (alpha, beta, or VDN's alpha), so an eigenvalue
    ``lam`` becomes ``c lam`` and ``|1 + c lam| < 1`` iff ``c < -2 Re(lam) / |lam|^2``. Zero
    eigenvalues (VDN's marginal directions) stay at 1 for every step and are left out; ``inf``
    if nothing else is left, 0 if some ``Re(lam) >= 0`` (unstable for every step).
    """
    lam = torch.linalg.eigvals(A.to(DTYPE))  # [n]
    lam = lam[lam.abs() > TOL * max(1.0, A.abs().max().item())]
    if lam.numel() == 0:
        return math.inf
    if (lam.real >= 0).any():
        return 0.0
    return float(step * (-2.0 * lam.real / lam.abs().pow(2)).min())


def vdn_critical_robots(alpha: float, gamma: float, step: str) -> int | None:
    """The smallest ``n`` at which VDN's step is unstable: ``s n (1 - gamma) >= 2``; None if none.

    ``joint`` (``s = alpha / n``): ``alpha (1 - gamma) >= 2`` does not depend on n, so for
    ``alpha <= 1`` it never happens. ``per_robot`` (``s = alpha``): ``n >= 2 / (alpha (1 - gamma))``.
    """
    gamma = _check_gamma(gamma)
    vdn_step(1, alpha, step)  # validates alpha and step
    if step == "joint":
        return 1 if alpha * (1 - gamma) >= 2 - TOL else None
    return max(1, math.ceil(2.0 / (alpha * (1.0 - gamma)) - TOL))


def fixed_point(system: LinearUpdate, reward, q0=None) -> torch.Tensor:
    """Where the iteration goes, ``[n]``: ``Q* = -A^{-1} B R`` (``= -A^{-1} alpha R`` for DCM).

    A singular ``A`` (VDN) determines only part of ``Q``: for a symmetric ``A`` the iteration
    keeps the component of ``q0`` in ``null(A)`` (``I + A`` is the identity there) and converges
    on ``range(A)``, so the limit is ``q0`` projected off ``range(A)`` plus the minimum-norm
    solution of ``A Q = -B R``.
    """
    A = system.A
    b = system.B @ torch.as_tensor(reward, dtype=DTYPE)  # [n]
    sv = torch.linalg.svdvals(A)
    if sv.min() > TOL * max(1.0, sv.max().item()):
        return torch.linalg.solve(A, -b)
    if not torch.allclose(A, A.T):
        raise ValueError("A is singular and not symmetric: the limit depends on its Jordan form")
    if q0 is None:
        raise ValueError("A is singular (e.g. VDN: only the sum is determined); pass q0, the start")
    pinv = torch.linalg.pinv(A)  # [n, n]
    particular = -pinv @ b  # [n] minimum-norm solution
    if not torch.allclose(A @ particular, -b, atol=1e-9):
        raise ValueError("no fixed point: B R is not in the range of A")
    q0 = torch.as_tensor(q0, dtype=DTYPE)
    return q0 - pinv @ A @ q0 + particular


def modal_coordinates(errors: torch.Tensor, M: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Errors ``[K, n]`` in the eigenbasis of ``M``: ``(eig [n], coords [K, n])``, both complex.

    For ``e_{k+1} = M e_k`` each coordinate evolves on its own, ``c_{k+1} = eig * c_k``: the
    per-eigenvector rates the theory predicts (``M`` must be diagonalisable).
    """
    eig, V = torch.linalg.eig(M.to(DTYPE))  # [n], [n, n]
    coords = torch.linalg.solve(V, errors.to(V.dtype).T).T  # [K, n]
    return eig, coords


# ---------------------------------------------------------------------------- random matrices
def random_row_stochastic(
    count: int, n: int, generator: torch.Generator, sparsity: float = 0.0
) -> torch.Tensor:
    """``[count, n, n]`` random row-stochastic matrices; ``sparsity``: fraction of zeroed entries.

    The diagonal is never zeroed, so every row keeps some mass. Dense rows are uniform on the
    simplex (normalised exponentials); sparse ones exercise the boundary of the simplex.
    """
    f = -torch.rand(count, n, n, generator=generator, dtype=DTYPE).log()  # [count, n, n] Exp(1)
    keep = torch.rand(count, n, n, generator=generator, dtype=DTYPE) >= sparsity
    f = f * (keep | torch.eye(n, dtype=torch.bool))
    return f / f.sum(-1, keepdim=True)


def random_permutations(count: int, n: int, generator: torch.Generator) -> torch.Tensor:
    """``[count, n, n]`` permutation matrices: row-stochastic with every eigenvalue on |mu| = 1."""
    perm = torch.stack([torch.randperm(n, generator=generator) for _ in range(count)])
    return torch.nn.functional.one_hot(perm, n).to(DTYPE)  # [count, n, n]


def random_positions(count: int, n: int, grid_size: int, generator: torch.Generator):
    """``[count, n, 2]`` robot cells drawn uniformly and independently (robots may share a cell)."""
    return torch.randint(0, grid_size, (count, n, 2), generator=generator)


def layout_statistics(f: torch.Tensor, alpha: float, gamma: float) -> dict:
    """The spectra of ``I + A`` over sampled dynamic matrices ``f [S, n, n]``: worst case, spread.

    For every layout the slowest rate is the general bound (``f 1 = 1``), so the interesting
    numbers are the *second* modulus (how fast the non-consensus modes decay; it equals the
    slowest rate when the neighbour graph is disconnected) and how many modes decay at the
    slowest rate (for ``neighbors``: the number of connected components of the graph).
    """
    spec = spectrum(update_matrix_batch(f, alpha, gamma))
    moduli = spec.eig_M.abs().sort(-1, descending=True).values  # [S, n]
    second = moduli[:, 1] if moduli.shape[1] > 1 else torch.zeros(len(moduli), dtype=DTYPE)
    slowest = (moduli >= spec.radius.unsqueeze(-1) - TOL).sum(-1)  # [S]
    worst = _lexicographic_argmax(moduli)  # the slowest layout: most slow modes, then the next
    q = torch.tensor([0.0, 0.05, 0.5, 0.95, 1.0], dtype=DTYPE)

    def quantiles(x):
        return dict(
            zip(["min", "q05", "median", "q95", "max"], x.quantile(q).tolist(), strict=True)
        )

    counts = torch.bincount(slowest, minlength=f.shape[-1] + 1).tolist()
    return {
        "samples": len(f),
        "worst": worst,
        "radius": quantiles(spec.radius),
        "max_real": quantiles(spec.max_real),
        "second_modulus": quantiles(second),
        "slowest_multiplicity": {str(k): c for k, c in enumerate(counts) if c},
        "connected_fraction": counts[1] / len(f),
        "_second_modulus": second,  # [S] (keys with "_": for plots, left out of the JSON)
        "_eig_M": spec.eig_M,  # [S, n]
    }


def _lexicographic_argmax(x: torch.Tensor) -> int:
    """The row of ``x [S, n]`` that is largest in its first column, ties broken by the next."""
    keep = torch.ones(len(x), dtype=torch.bool)
    for column in x.T:
        column = torch.where(keep, column, -math.inf)
        keep &= column >= column.max() - TOL
    return int(keep.nonzero()[0])


def neighbors_double(position: torch.Tensor, radius: float) -> torch.Tensor:
    """The package's ``neighbors`` matrix ``[*B, n, n]`` in double precision.

    ``neighbors`` computes in float32, where ``1/3`` is off by 1e-8: enough to split the
    eigenvalue 1 of a 3-robot cluster from the others and miscount the slow modes. Its support
    (who is within ``radius``) is exact, so the rows are renormalised from it.
    """
    within = (neighbors(position, radius) > 0).to(DTYPE)  # [*B, n, n]
    return within / within.sum(-1, keepdim=True)


def update_matrix_batch(f: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """``A = alpha (gamma f - I)`` for a batch ``f [S, n, n]`` (checked row-stochastic), ``[S, n, n]``."""
    check_row_stochastic(f)
    alpha, gamma = float(_rates(alpha, 1)[0]), _check_gamma(gamma)
    return alpha * (gamma * f.to(DTYPE) - torch.eye(f.shape[-1], dtype=DTYPE))


# ---------------------------------------------------------------------------- from a config
def correlation_of(cfg, n: int, matrix=None, position=None) -> torch.Tensor | None:
    """The ``f [n, n]`` an algorithm config uses (None for VDN, which has no ``f``)."""
    if cfg.name == "vdn":
        if matrix is not None:
            raise ValueError(f"matrix= is only used by algo=dcm, got algo={cfg.name}")
        return None
    if matrix is not None:
        if cfg.name != "dcm":
            raise ValueError(f"matrix= is only used by algo=dcm, got algo={cfg.name}")
        return as_correlation(matrix, n)
    if cfg.name in ("iql", "hysteretic"):
        return torch.eye(n, dtype=DTYPE)
    if cfg.name != "dcm":
        raise ValueError(f"algo={cfg.name} has no learning update to analyse")
    if cfg.correlation == "neighbors":
        if position is None:
            raise ValueError("correlation=neighbors is dynamic: pass the robots' positions [n, 2]")
        return neighbors_double(torch.as_tensor(position), cfg.radius)  # [n, n]
    static = {"uniform": uniform, "identity": identity, "self": self_weighted}
    if cfg.correlation in static:  # built in double: StaticCorrelation would round to float32
        with default_dtype(DTYPE):
            options = (cfg.self_weight,) if cfg.correlation == "self" else ()
            return as_correlation(static[cfg.correlation](n, *options))
    module = make_correlation(cfg.correlation, n, self_weight=cfg.self_weight, radius=cfg.radius)
    return module().to(DTYPE)


def linearise(cfg, n: int, f: torch.Tensor | None, terminal: bool = False):
    """``[(piece, rate name, rate, LinearUpdate)]`` of an algorithm config, one per linear piece.

    Hysteresis (``beta``) makes the update piecewise linear: TD errors >= 0 move with alpha,
    negative ones with beta; both pure pieces are returned (a mix of signs is a diagonal ``D``
    between them, see docs/theory.md). ``terminal``: no bootstrapping (``gamma = 0``).
    """
    gamma = 0.0 if terminal else cfg.gamma
    if cfg.name == "vdn":
        return [("", "alpha", cfg.alpha, vdn_update(n, cfg.alpha, gamma, cfg.step))]
    beta = getattr(cfg, "beta", None)
    if beta is None:
        return [("", "alpha", cfg.alpha, update_matrix(f, cfg.alpha, gamma))]
    return [
        ("TD >= 0", "alpha", cfg.alpha, update_matrix(f, cfg.alpha, gamma)),
        ("TD < 0", "beta", beta, update_matrix(f, beta, gamma)),
    ]


def algo_label(cfg, matrix=None) -> str:
    """A short name for a config, e.g. ``dcm[uniform]``, ``vdn[per_robot]``."""
    if cfg.name == "dcm":
        detail = {"self": f"self w={cfg.self_weight:g}", "neighbors": f"neighbors r={cfg.radius:g}"}
        label = (
            "dcm[custom f]"
            if matrix is not None
            else f"dcm[{detail.get(cfg.correlation, cfg.correlation)}]"
        )
        return label if cfg.beta is None else f"{label}+beta={cfg.beta:g}"
    if cfg.name == "vdn":
        return f"vdn[{cfg.step}]"
    if cfg.name == "hysteretic":
        return f"hysteretic[beta={cfg.beta:g}]"
    return cfg.name


# ---------------------------------------------------------------------------- the real update code
def self_loop_learner(cfg, n: int, matrix=None, dtype: torch.dtype = DTYPE):
    """The package's own learner for ``cfg`` (``build_learner``) on one state with one action.

    One state and one action make ``V = Q`` exact, which is the paper's linearisation. The table
    is built in ``dtype`` (double by default, so that errors can be followed over many orders of
    magnitude); ``matrix`` replaces a DCM learner's correlation.
    """
    from dcm_torchrl.algorithms import build_learner

    env = SimpleNamespace(
        n_robots=n,
        n_runs=1,
        envs_per_run=2,  # the checks may step several copies of a transition at once
        n_states=1,
        n_actions=1,
        device=torch.device("cpu"),
    )
    with default_dtype(dtype):  # the table and the update's scratch buffers follow it
        learner = build_learner(cfg, env, seed=0)
    if matrix is not None:
        learner.loss.correlation = StaticCorrelation(as_correlation(matrix, n))
    return learner


def self_loop_transition(
    reward, position=None, terminal: bool = False, num_envs: int = 1, dtype=DTYPE
) -> Transition:
    """Every robot in state 0 takes action 0 and stays (``s' = s``), with fixed rewards ``[n]``.

    ``num_envs > 1`` repeats it: every environment hits the same entries, which the update
    averages, so the trajectory must not change. ``terminal``: the step terminates the episode.
    """
    reward = torch.as_tensor(reward, dtype=dtype)  # [n]
    n = reward.shape[0]
    zeros = torch.zeros(num_envs, n, dtype=torch.int64)  # [B, n]
    no = torch.zeros(num_envs, n, dtype=torch.bool)  # [B, n]
    position = torch.zeros(n, 2, dtype=torch.int64) if position is None else position
    return Transition(
        observation=zeros,
        waiting=no,
        action=zeros,
        reward=reward.expand(num_envs, n),
        next_observation=zeros,
        next_waiting=no,
        terminated=torch.full((num_envs,), terminal),
        truncated=torch.zeros(num_envs, dtype=torch.bool),
        next_position=torch.as_tensor(position, dtype=torch.int64).expand(num_envs, n, 2),
    )


@contextmanager
def single_thread():
    """Runs torch on one intra-op thread, then restores the previous count.

    Why: the self-loop's tensors have 8 elements, and on a shared CPU a reduction that wakes a
    second OpenMP thread waits for a scheduler slice: ``max(-1)`` on ``[1, 8, 1]`` took 7 ms with
    two threads and 3 us with one on the 2-core development machine.
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


@torch.no_grad()
def iterate_update(update, transition: Transition, steps: int) -> torch.Tensor:
    """Runs ``update.step(transition)`` ``steps`` times; the visited entries, ``[steps + 1, n]``."""
    obs, act = transition.observation[:1], transition.action[:1]  # [1, n]

    def entries():
        return update.table(obs).gather(-1, act.unsqueeze(-1))[0, :, 0].clone()  # [n]

    history = [entries()]
    with single_thread():
        for _ in range(steps):
            update.step(transition)
            history.append(entries())
    return torch.stack(history)  # [steps + 1, n]


def used_correlation(learner, transition: Transition) -> torch.Tensor | None:
    """The ``f [n, n]`` the loss actually uses (StaticCorrelation stores float32), or None."""
    correlation = getattr(learner.loss, "correlation", None)
    if correlation is None:
        return None
    f = correlation(transition.next_position[:1])  # [n, n] or [1, n, n]
    return f.reshape(f.shape[-2:]).to(DTYPE)


def measured_rate(errors: torch.Tensor, window: int = 20) -> float:
    """Geometric-mean ratio ``e_{k+1} / e_k`` over the last ``window`` steps above the noise."""
    errors = errors.to(DTYPE)
    floor = 1e-9 * max(1.0, errors.abs().max().item())
    valid = int((errors > floor).long().cumprod(0).sum())  # leading run of errors above it
    if valid < 2:
        return math.nan
    e = errors[max(0, valid - window - 1) : valid]
    return float((e[-1] / e[0]) ** (1.0 / (len(e) - 1)))


def empirical_check(
    cfg, n: int, *, matrix=None, position=None, reward=None, q0=None, steps=200, terminal=False
) -> dict:
    """Iterates the real update on a self-loop and compares it with the linear model.

    Returns the trajectory and the prediction: ``history [steps + 1, n]``, ``q_star [n]`` (the
    limit; for VDN it depends on ``q0``), ``predicted`` (the rate of the slowest mode that moves)
    and ``measured`` (the observed error ratio; for VDN on the sum, the only part that moves).
    """
    learner = self_loop_learner(cfg, n, matrix=matrix)
    reward = torch.linspace(-1.0, 2.0, n, dtype=DTYPE) if reward is None else reward
    q0 = torch.zeros(n, dtype=DTYPE) if q0 is None else torch.as_tensor(q0, dtype=DTYPE)
    learner.q_table.table.data[:, 0, 0] = q0
    t = self_loop_transition(reward, position=position, terminal=terminal)
    f = used_correlation(learner, t)
    pieces = linearise(cfg, n, f, terminal=terminal)
    history = iterate_update(learner.update, t, steps)  # [steps + 1, n]
    first = pieces[0][3]
    q_star = fixed_point(first, reward, q0)
    if cfg.name == "vdn":
        errors = (history.sum(-1) - q_star.sum()).abs()  # [steps + 1]
        ones = torch.ones(n, dtype=DTYPE) / math.sqrt(n)
        drift = history - q0 - ((history - q0) @ ones).unsqueeze(-1) * ones  # [steps + 1, n]
        extra = {"orthogonal_drift": float(drift.abs().max())}
        predicted = float(spectrum(first.A).radius_off_marginal)
    else:
        errors = (history - q_star).abs().max(-1).values  # [steps + 1] sup-norm error
        extra = {}
        radii = [float(spectrum(p[3].A).radius) for p in pieces]
        predicted = radii[0] if len(radii) == 1 else (min(radii), max(radii))
    return {
        "history": history,
        "q_star": q_star,
        "errors": errors,
        "predicted": predicted,
        "measured": measured_rate(errors),
        "final_error": float(errors[-1]),
        **extra,
    }


# ---------------------------------------------------------------------------- reports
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
    if n < 1:
        raise ValueError(f"robots={n} is not allowed; it must be >= 1")
    generator = torch.Generator().manual_seed(seed)
    layouts, position = None, None
    if cfg.name == "dcm" and matrix is None and cfg.correlation == "neighbors":
        positions = random_positions(samples, n, grid_size, generator)  # [S, n, 2]
        f_all = neighbors_double(positions, cfg.radius)  # [S, n, n]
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
    if cfg.name == "vdn":
        s = vdn_step(n, cfg.alpha, cfg.step)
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
            **({"orthogonal_drift": check["orthogonal_drift"]} if cfg.name == "vdn" else {}),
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
def sweep_configs(alpha: float, gamma: float, self_weight=0.5, radius=2.0, beta=0.1) -> list:
    """Every learning update the package offers, at one ``(alpha, gamma)``."""
    from dcm_torchrl.config import DCMConfig, HystereticConfig, IQLConfig, VDNConfig

    common = {"alpha": alpha, "gamma": gamma}
    return [
        DCMConfig(correlation="uniform", **common),
        DCMConfig(correlation="self", self_weight=self_weight, **common),
        DCMConfig(correlation="neighbors", radius=radius, **common),
        IQLConfig(**common),
        HystereticConfig(beta=beta, **common),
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


def sweep(alpha: float, gamma: float, n: int, *, self_weight=0.5, radius=2.0, beta=0.1, **options):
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


# ---------------------------------------------------------------------------- plots
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path) -> None:
    plt = _pyplot()
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)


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
    plt = _pyplot()
    fig, (ax_a, ax_m) = plt.subplots(1, 2, figsize=(10.5, 5.4))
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
    _save(fig, path)


def plot_sweep(result: dict, path, xlim=(-1.3, 1.15)) -> None:
    """Left: eig(I + A) per update as rows on the real line; right: random f in the complex plane."""
    plt = _pyplot()
    rows = [
        (f"{rep['algo']} {c['case']}" + (f" {c['piece']}" if c["piece"] else ""), c)
        for rep in result["reports"]
        for c in rep["cases"]
        if c["case"] == "self-loop" or rep["name"] == "vdn"
    ]
    fig, (ax_r, ax_c) = plt.subplots(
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
    _save(fig, path)


def plot_vdn_step(alpha: float, gamma: float, path, n_max: int = 32) -> None:
    """VDN: the factor of the team sum per step, ``1 - s n (1 - gamma)``, against n."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    n = torch.arange(1, n_max + 1, dtype=DTYPE)
    for step, color in (("joint", "tab:blue"), ("per_robot", "tab:orange")):
        s = alpha / n if step == "joint" else torch.full_like(n, alpha)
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
    _save(fig, path)


def plot_layouts(report: dict, path) -> None:
    """A dynamic ``f`` over sampled layouts: where the modes of ``I + A`` are, how many are slow."""
    plt = _pyplot()
    lay = report["layouts"]
    alpha, gamma = report["alpha"], report["gamma"]
    slow = 1 - alpha * (1 - gamma)
    fig, (ax_h, ax_b) = plt.subplots(1, 2, figsize=(10, 3.8))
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
    _save(fig, path)
