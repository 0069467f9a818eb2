"""The linear algebra of the theory: each update as ``dQ = A Q + B R``, its spectrum and bounds.

Why a module of its own: this is the theory itself (docs/theory.md, sections 1-5), pure functions
of matrices and numbers that need neither the learner code nor any output format. The empirical
check, the reports and the plots all build on it. The linear system of each update itself
(:func:`update_matrix`, :func:`vdn_update`) lives with the objectives
(:mod:`dcm_torchrl.objectives.linearised`), where the algorithm registry takes it from; this
module adds spectra, bounds, fixed points and random matrices.

Scalar inputs (``alpha``, ``gamma``, ``n``, VDN's step) are validated where they are declared, in
the config dataclasses (:mod:`dcm_torchrl.config`) and ``AnalyzeConfig``; a matrix, which may come
from the command line, is checked here (:func:`as_correlation`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from dcm_torchrl.objectives.correlation import check_row_stochastic
from dcm_torchrl.objectives.linearised import (
    DTYPE,
    LinearUpdate,
    as_correlation,
    update_matrix,
    vdn_update,
)

__all__ = ["DTYPE", "LinearUpdate", "as_correlation", "update_matrix", "vdn_update"]  # + below

TOL = 1e-9  # eigenvalues within TOL of a boundary (0, the unit circle) count as on it


def update_matrix_batch(f: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """``A = alpha (gamma f - I)`` for a batch ``f [S, n, n]`` (checked row-stochastic), ``[S, n, n]``."""
    check_row_stochastic(f)
    alpha, gamma = float(alpha), float(gamma)
    return alpha * (gamma * f.to(DTYPE) - torch.eye(f.shape[-1], dtype=DTYPE))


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
    # rounding noise: an exact 0 (VDN) comes out as 1e-17, a real value as x+1e-17i
    snap = TOL * scale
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
    alpha, gamma = float(alpha), float(gamma)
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
    alpha, gamma = float(alpha), float(gamma)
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
