"""The exact tabular step ``Q <- Q + alpha * delta`` (paper eq. 2), batched, without autograd.

With one environment this is the paper's update: ``(1 - alpha) Q + alpha y``. With ``B``
environments in lockstep several of them can hit the same ``(robot, state, action)`` entry in
one step. The rule here: **the entry moves by alpha times the mean of their TD errors**, i.e.
towards the mean of their targets, ``Q <- (1 - alpha) Q + alpha * mean(y)``. That keeps one
step of size alpha per entry per joint step whatever B is (a sum would take steps of
``k * alpha`` and diverge), and reduces to the single-environment rule when there are no
duplicates.

Implementation: each sample adds ``alpha * delta / count(entry)`` with ``index_add_`` into the
flat table, so the cost is O(B n) per step, never O(table), and nothing synchronises with the
host. With independent runs (a ``[R, n, S, A]`` table) the flat index includes the run's offset,
so duplicates are counted, and averaged, within a run only: each run is exactly the learner it
would be alone.

**Hysteresis** (Matignon et al., 2007; the paper's reference [11]): with ``beta`` set, an entry
whose mean TD error is negative moves with the smaller rate ``beta`` instead of ``alpha``, so a
robot is slow to unlearn a good action after a teammate's exploratory miscoordination.

**Step-size decay.** With a ``schedule`` the rates at step ``t`` are ``alpha_t`` and
``beta * alpha_t / alpha``: the TD errors are scaled by ``alpha_t / alpha`` (a 0-dim device
value, so that a compiled step does not recompile as it changes). Why decay at all: with a
constant alpha near 1 each entry is roughly its last target, and DCM's targets mix in the other
robots' values, so the final table holds whatever situation wrote each entry last.
"""

from __future__ import annotations

import torch

from dcm_torchrl.compiled import DeviceValue, RunValues, opaque_when_compiled
from dcm_torchrl.modules.qtable import QTable
from dcm_torchrl.ops import take_rows
from dcm_torchrl.transition import Transition


class TabularQUpdate:
    """Applies a loss module's TD errors to a :class:`QTable` in place.

    Args:
        loss_module: provides ``td_error`` (e.g. :class:`~dcm_torchrl.objectives.DCMLoss`)
            and owns ``q_network``, which must be a :class:`QTable`.
        alpha: learning rate in ``(0, 1]``.
        beta: learning rate for negative TD errors (hysteretic learning); ``None``: ``alpha``.
            Both come validated from the algorithm's config dataclass.
        schedule: the step size along training (a ``Schedule`` starting at ``alpha``), or None
            for a constant one; :meth:`set_step` moves it.
        duplicates: whether several samples of one step can hit one entry (more than one
            environment per run). False spares the table-sized scratch memory of the mean
            rule; it is allocated on first need anyway.
    """

    def __init__(
        self,
        loss_module,
        alpha: float,
        beta: float | None = None,
        duplicates: bool = True,
        schedule=None,
    ):
        table = loss_module.q_network
        if not isinstance(table, QTable):
            raise TypeError(f"TabularQUpdate needs a QTable, got {type(table).__name__}")
        self.loss = loss_module
        self.table = table
        self.alpha = float(alpha)
        self.beta = None if beta is None else float(beta)
        # alpha_t / alpha, 1 until the first set_step (the schedule starts at alpha)
        self._scale = (
            DeviceValue(
                1.0, table.table.device, value_at=lambda step, a=self.alpha: schedule(step) / a
            )
            if schedule is not None
            else None
        )
        # Scratch buffers in the table's dtype (a float64 table must not meet float32 counts),
        # table-sized, so not allocated when no entry can repeat (one env per run).
        self._counts = self._sums = None
        if duplicates:
            self._allocate_scratch()

    def _allocate_scratch(self) -> None:
        table = self.table.table
        size = table.numel()
        self._counts = torch.zeros(size, dtype=table.dtype, device=table.device)
        sums_size = size if self.beta is not None else 0  # only hysteresis sums the errors
        self._sums = torch.zeros(sums_size, dtype=table.dtype, device=table.device)

    def set_run_rates(self, alphas: list[float], betas: list, schedules: list, rows: int) -> None:
        """Gives each independent run its own step sizes (a grid's points, :mod:`dcm_torchrl.grid`).

        ``alphas``, ``betas`` (None: no hysteresis), ``schedules`` (None: constant): one per run
        of ``rows`` environments each (run-major). The samples then carry their run's rates as
        tensors, and each run steps exactly as it would alone.
        """
        table = self.table.table
        n = self.table.n_agents
        per_sample = rows * n  # the samples of one run, [B, n] flattened

        def samples(values: list[float]) -> torch.Tensor:  # [R] -> [B * n]
            column = torch.tensor(values, dtype=table.dtype, device=table.device)
            return column.repeat_interleave(per_sample)

        self.alpha = samples(alphas)
        hysteretic = any(b is not None for b in betas)
        self.beta = (
            samples([a if b is None else b for a, b in zip(alphas, betas, strict=True)])
            if hysteretic
            else None
        )
        if hysteretic and self._counts is not None and self._sums.numel() == 0:
            self._allocate_scratch()  # hysteresis sums the TD errors per entry
        self._scale = None
        if any(sch is not None for sch in schedules):  # alpha_t / alpha per run, as one run's
            scales = [
                (lambda step, s=sch, a=alpha: s(step) / a) if sch is not None else (lambda _: 1.0)
                for sch, alpha in zip(schedules, alphas, strict=True)
            ]
            self._scale = RunValues(scales, table.device, dtype=table.dtype)

    def set_step(self, step: int) -> None:
        """Moves the step size along its schedule (once per training step)."""
        if self._scale is not None:
            self._scale.set_step(step)

    @property
    def current_alpha(self) -> float:
        if isinstance(self.alpha, torch.Tensor):
            raise ValueError("a grid's runs have a step size each; read it from their configs")
        return self.alpha if self._scale is None else self.alpha * self._scale.host

    @torch.no_grad()
    def step(self, t: Transition) -> dict[str, torch.Tensor]:
        """Updates the table from one batched transition.

        Only the taken entries ``Q_i(s_i, a_i)`` are read for the current states (one gather of
        ``B n`` values, not a ``[B, n, A]`` lookup).

        Returns, per sample, as tensors (no sync): ``dq [B, n]``, the change of the sample's
        entry, and ``share [B, n]``, ``1 / (samples that hit the entry)`` (0 where the robot was
        not updated), so that ``sum(share * x)`` sums ``x`` over distinct updated entries.
        """
        flat_table = self.table.table.data.view(-1)  # [R * n * S * A]
        rows = self.table.rows(t.observation)  # [B, n]
        index = torch.add(t.action, rows, alpha=self.table.n_actions)  # [B, n] one pass
        q_taken = take_rows(flat_table, index)  # [B, n]
        next_q = self._next_values(t.next_observation)  # [B, n, A] or V_j as [B, n, 1]
        delta, update = self.loss.td_error(
            q_taken, next_q, t.reward, t.terminated, t.waiting, t.next_position
        )  # [B, n], [B, n]
        if self._scale is not None:  # alpha_t / alpha: 0-dim float64, or a grid's [B, 1] rows
            delta = delta * self._scale.rows(delta.shape[0], trailing=1)  # in delta's dtype
        weight = update.reshape(-1).to(delta.dtype)  # [B*n] 1 for updated samples
        samples = (index.reshape(-1), q_taken.reshape(-1), delta.reshape(-1), weight)  # [B*n]
        if t.observation.shape[0] == self.table.n_runs:  # one env per run: no entry repeats
            dq, share = _step_unique(flat_table, *samples, self.alpha, self.beta)
        else:
            if self._counts is None:  # built with duplicates=False, yet given duplicates
                self._allocate_scratch()
            mean = scatter_mean if not isinstance(self.alpha, torch.Tensor) else scatter_mean_rates
            dq, share = mean(
                flat_table, self._counts, self._sums, *samples, self.alpha, self.beta
            )  # [B*n] each
        return {"dq": dq.view_as(delta), "share": share.view_as(delta)}  # [B, n] each

    def _next_values(self, next_observation: torch.Tensor) -> torch.Tensor:
        """``Q_j(s'_j, .)`` ``[B, n, A]``; or, for a loss that reads only their max
        (``bootstraps_on_max``) and a batch with more samples than the table has rows, each
        row's max taken once on the table and gathered: ``V_j(s'_j)`` as ``[B, n, 1]``."""
        rows = self.table.rows(next_observation)  # [B, n]
        table = self.table.flat_rows().detach()  # [R * n * S, A]
        if getattr(self.loss, "bootstraps_on_max", False) and self.table.has_fewer_rows_than(rows):
            return take_rows(table.amax(-1, keepdim=True), rows)  # [B, n, 1]
        return take_rows(table, rows)  # [B, n, A]


def _scatter_mean(
    flat_table: torch.Tensor,
    counts: torch.Tensor,
    sums: torch.Tensor,
    index: torch.Tensor,
    q_old: torch.Tensor,
    delta: torch.Tensor,
    weight: torch.Tensor,
    alpha: float,
    beta: float | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``Q[e] += rate(e) * mean(delta over the samples of entry e)`` for every hit entry ``e``.

    ``flat_table``: the flattened table (updated in place); ``counts``, ``sums``: zeroed
    scratch of the same size, left zeroed. ``index``, ``q_old``, ``delta``, ``weight`` ``[N]``:
    each sample's entry, its value before the step, TD error and 1 (0: the sample does not
    update). Returns ``(dq, share)`` ``[N]``: the change of each sample's entry and
    ``weight / count(entry)``.
    """
    counts.index_add_(0, index, weight)
    share = weight / take_rows(counts, index).clamp_min(1.0)  # 1/count(entry) per updated sample
    _clear(counts, index)
    mean_delta = None
    if beta is not None:  # the sign of the entry's mean TD error picks its rate
        sums.index_add_(0, index, delta * share)
        mean_delta = take_rows(sums, index)  # [N] the mean TD error of each sample's entry
        _clear(sums, index)
    rate = _rate(mean_delta, delta, alpha, beta)
    flat_table.index_add_(0, index, torch.mul(delta, rate).mul_(share))  # rate delta share
    # Each entry's dQ is rate * mean(delta) over its samples; weighting samples by `share`
    # (1/count) counts every distinct entry once in the statistics.
    return take_rows(flat_table, index) - q_old, share


def _step_unique(
    flat_table: torch.Tensor,
    index: torch.Tensor,
    q_old: torch.Tensor,
    delta: torch.Tensor,
    weight: torch.Tensor,
    alpha: float,
    beta: float | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_scatter_mean` when every sample has an entry of its own (one env per run).

    Each ``(run, robot)`` row then holds exactly one sample, so the mean over an entry's
    samples is the sample itself: no counting, no scratch memory, and a plain store instead of
    a scatter-add (which a compiled step fuses). Same numbers as the general rule.
    """
    rate = _rate(delta, delta, alpha, beta)  # an entry's mean TD error is its sample's
    new = q_old + rate * delta * weight  # [N]
    flat_table.index_put_((index,), new)
    return new - q_old, weight


def _rate(mean_delta, delta: torch.Tensor, alpha, beta):
    """The step size of each sample: ``alpha``, or ``beta`` where its entry's mean TD error is
    negative (hysteresis); a ``[N]`` tensor in ``delta``'s dtype (exact for float64 tables).
    ``alpha``, ``beta``: floats, or ``[N]`` per-sample tensors (a grid's runs)."""
    if beta is None:
        return alpha
    if isinstance(beta, torch.Tensor):
        return torch.where(mean_delta < 0, beta, alpha)
    return torch.full_like(delta, alpha).masked_fill_(mean_delta < 0, beta)


def _clear(scratch: torch.Tensor, index: torch.Tensor) -> None:
    """Zeroes the scratch entries at ``index``: all of them when that is cheaper (small table)."""
    if scratch.numel() <= 8 * index.numel():
        scratch.zero_()
    else:
        scratch.index_fill_(0, index, 0.0)


def _scatter_mean_shapes(flat_table, counts, sums, index, q_old, delta, weight, alpha, beta):
    return torch.empty_like(delta), torch.empty_like(delta)


def _scatter_mean_rates(
    flat_table: torch.Tensor,
    counts: torch.Tensor,
    sums: torch.Tensor,
    index: torch.Tensor,
    q_old: torch.Tensor,
    delta: torch.Tensor,
    weight: torch.Tensor,
    alpha: torch.Tensor,
    beta: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_scatter_mean` with per-sample rates ``alpha``, ``beta`` ``[N]`` (a grid)."""
    return _scatter_mean(flat_table, counts, sums, index, q_old, delta, weight, alpha, beta)


#: :func:`_scatter_mean`, called as an opaque op by a compiled step: inductor's CPU scatter-add (a
#: compare-and-swap loop per element) is several times slower than ATen's ``index_add_``.
scatter_mean = opaque_when_compiled(
    "dcm_torchrl::scatter_mean_",
    _scatter_mean,
    mutates_args=("flat_table", "counts", "sums"),
    fake=_scatter_mean_shapes,
)

#: :func:`scatter_mean` with per-sample rates (a grid's runs), the same opaque op for a graph.
scatter_mean_rates = opaque_when_compiled(
    "dcm_torchrl::scatter_mean_rates_",
    _scatter_mean_rates,
    mutates_args=("flat_table", "counts", "sums"),
    fake=_scatter_mean_shapes,
)
