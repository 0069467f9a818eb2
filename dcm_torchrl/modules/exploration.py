"""Action selection from Q values: Boltzmann (the paper's, eq. 15) and epsilon-greedy.

Both are TensorDict modules reading ``("agents", "action_value")`` ``[*B, n, A]`` and writing
``("agents", "action")`` ``[*B, n]``. Under TorchRL's ``set_exploration_type(DETERMINISTIC)``
(or MODE/MEAN) they act greedily, as evaluation expects.

**Greedy** means, everywhere the package acts greedily (this greedy mode, epsilon-greedy's
greedy part, the evaluator, :func:`~dcm_torchrl.modules.q_value_actor`): the argmax, ties
broken uniformly at random from a seeded stream (:class:`RandomTies`). Plain ``argmax`` takes
the first maximum, and the ties that matter are real: an unvisited state of a zero-initialised
table ties all its actions, and the first one (up) is then every robot's choice there.

Random numbers are counter-based (:mod:`dcm_torchrl.rng`): row ``b`` of the leading batch dim
(an environment) has its own key, derived from its run's seed and its index within the run, so
a run's actions are the same alone or inside a batch of runs, and the state (a counter) is
trivially checkpointed. The sampling functions also accept a ``torch.Generator``.

Each selector draws **one uniform per robot** and inverts the cumulative distribution, instead
of one Gumbel variate per action: a quarter of the random bits, and no logarithms.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type

from dcm_torchrl.compiled import DeviceValue, RunValues, tracing
from dcm_torchrl.ops import take_rows
from dcm_torchrl.rng import CounterRNG, env_keys

Random = CounterRNG | torch.Generator


def _uniform(shape, generator: Random, device, stream: int = 0) -> torch.Tensor:
    """Uniform floats ``shape`` in ``(0, 1)``; a :class:`CounterRNG` keys the leading dim."""
    if isinstance(generator, torch.Generator):
        return torch.rand(shape, generator=generator, device=device).clamp_min(1e-12)
    return generator.uniform(shape[1:], stream)  # [K, *rest], K = shape[0]


def _cumsum(weights: torch.Tensor) -> torch.Tensor:
    """``weights.cumsum(-1)``, bit for bit. ATen's CPU cumsum of float32 adds in float64 and
    rounds each partial sum; a CPU graph cannot fuse that op (inductor calls ATen for it, which
    splits the fused step in two), so inside one the same float64 sums are written out."""
    if not tracing() or weights.device.type != "cpu":  # a GPU's cumsum adds in float32, fuses
        return weights.cumsum(-1)
    wide = weights.double()
    partial, sums = wide[..., 0], [weights[..., 0]]
    for i in range(1, weights.shape[-1]):
        partial = partial + wide[..., i]
        sums.append(partial.to(weights.dtype))
    return torch.stack(sums, -1)


def _pick(weights: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Index ``i`` with ``cumsum(w)[i-1] <= u * sum(w) < cumsum(w)[i]`` along the last dim:
    a draw with probability ``w_i / sum(w)`` (``weights [*B, A]`` non-negative, ``u [*B]`` in
    ``(0, 1)``). See :func:`_pick_cumulative`."""
    return _pick_cumulative(_cumsum(weights), u)


def _pick_cumulative(cum: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """:func:`_pick` from the partial sums ``cum [*B, A]`` of the weights.

    The count runs over the first ``A - 1`` partial sums only, so that ``u * sum`` rounding up
    to the total still gives ``A - 1``; and it is a sum of ``A - 1`` comparisons on ``[*B]``
    rather than a reduction over a last dim of ``A`` (a broadcast last dim of 4 is the slow way
    on a CPU).
    """
    A = cum.shape[-1]
    x = u * cum[..., -1]  # [*B]
    if A == 1:
        return torch.zeros_like(x, dtype=torch.int64)
    index = (cum[..., 0] <= x).long()  # [*B]
    for i in range(1, A - 1):
        index += cum[..., i] <= x
    return index


def _rows(q: torch.Tensor) -> torch.Tensor:
    """``q`` with at least one leading dim (the keyed one)."""
    return q.unsqueeze(0) if q.ndim == 1 else q


def _per_row(x, q: torch.Tensor):
    """A scalar, or a ``[K]`` per-row (per-environment) value broadcast to ``q [K, ..., A]``
    in ``q``'s dtype (so that a float32 ``q`` meets a float32 value, as it meets a scalar)."""
    if isinstance(x, torch.Tensor) and x.ndim == 1:
        return x.view(-1, *([1] * (q.ndim - 1))).to(q.dtype)
    return x


#: The smallest exponent the Boltzmann weights use, with up to :data:`EXACT_CLAMP_ACTIONS`
#: actions: ``exp(-87)`` is the last float32 power of e above the denormals, and a CPU computes
#: a denormal ``exp`` 10-20x slower (Q values in the hundreds put most exponents there: it was
#: a tenth of a training step).
MIN_EXPONENT = -87.0

#: Up to this many actions (the grid tasks have 4) raising the exponents changes no draw. A
#: weight below ``e**-87`` (under ``2**-125``) moves a float64 partial sum only while the sum
#: is below ``2**-72``, and by at most one unit in its last place; a compared partial sum near
#: the scaled uniform (at least ``2**-40``, a ``torch.Generator``'s clamp) can only change if
#: that unit is carried up through exact rounding ties, which takes a sum of earlier weights
#: that is exactly a power of two and more weights after it than 4 actions leave (the largest
#: weight is exactly 1). With 6 actions a constructed case does change (tests/test_exploration.py),
#: so more actions keep the exact exponents.
EXACT_CLAMP_ACTIONS = 4


def boltzmann_weights(q: torch.Tensor, temperature: float | torch.Tensor) -> torch.Tensor:
    """The unnormalised Boltzmann weights ``exp(Q/T - max Q/T)`` of ``q [K, ..., A]`` (``[K]``
    temperatures: one per row), each row on its own: what :func:`boltzmann_sample` draws from.

    The maximum is subtracted before exponentiating, so Q values in the hundreds (``exp(180)``
    overflows float32) are fine, and exponents below :data:`MIN_EXPONENT` are raised to it where
    that changes no draw (:data:`EXACT_CLAMP_ACTIONS`). They are not normalised, because the
    inverse CDF (:func:`_pick`) scales the uniform by their total anyway. (ATen's softmax over a
    last dim of 4 actions is several times slower than these element-wise passes.)
    """
    z = q / _per_row(temperature, q)  # [K, ..., A]
    exponent = z - z.amax(-1, keepdim=True)  # [K, ..., A] <= 0
    if q.shape[-1] <= EXACT_CLAMP_ACTIONS:
        exponent.clamp_min_(MIN_EXPONENT)
    return torch.exp(exponent)  # [K, ..., A] in (0, 1], the max at 1


def greedy_weights(q: torch.Tensor) -> torch.Tensor:
    """1 at each row's maxima of ``q [..., A]``, else 0: a uniform draw among tied maxima."""
    return (q == q.amax(-1, keepdim=True)).to(q.dtype)  # [..., A]


def boltzmann_sample(
    q: torch.Tensor, temperature: float | torch.Tensor, generator: Random, stream: int = 0
) -> torch.Tensor:
    """Samples ``a ~ softmax(Q(s, .) / T)`` along the last dim (:func:`boltzmann_weights`);
    ``temperature`` may be ``[K]`` (one per row)."""
    rows = _rows(q)
    cum = _cumsum(boltzmann_weights(rows, temperature))  # [*B, A]
    return draw_cumulative(cum, generator, stream).view(q.shape[:-1])


def draw_cumulative(cum: torch.Tensor, generator: Random, stream: int = 0) -> torch.Tensor:
    """The inverse-CDF draw (:func:`_pick_cumulative`) from the partial sums ``cum [K, ..., A]``
    of some weights, with one uniform per row of ``stream``: Boltzmann's draw, and the greedy
    draw among tied maxima."""
    u = _uniform(cum.shape[:-1], generator, cum.device, stream)  # [K, ...]
    return _pick_cumulative(cum, u)


def greedy_random_ties(q: torch.Tensor, generator: Random, stream: int = 0) -> torch.Tensor:
    """``argmax`` along the last dim, choosing uniformly among tied maxima.

    Plain ``argmax`` returns the first maximum: with a zero-initialised table every robot would
    then always pick action 0, which is no way to explore (or to evaluate an untrained state).
    """
    rows = _rows(q)
    return draw_cumulative(_cumsum(greedy_weights(rows)), generator, stream).view(q.shape[:-1])


#: The stream id of :class:`RandomTies` (the samplers use 0 and 1).
GREEDY_STREAM = 2


def sized_for(rng: CounterRNG, seeds: list[int], rows: int) -> CounterRNG:
    """``rng`` with the keys of a batch of ``rows`` environments, ``len(seeds)`` runs of
    ``rows / len(seeds)`` each (run-major, :func:`~dcm_torchrl.rng.env_keys`); the keys are
    made again only when the batch size changes."""
    if rng.keys.numel() != rows:
        runs = len(seeds)
        if rows % runs:
            raise ValueError(f"batch of {rows} rows does not split into {runs} runs")
        rng.keys = env_keys(seeds, rows // runs, device=rng.device)
    return rng


class RandomTies:
    """The greedy action of ``q [K, ..., A]`` (``[A]``: one row), ties broken uniformly at
    random: :func:`greedy_random_ties` from a stream of its own, one draw per call.

    Row ``k`` of the leading dim is an environment: with ``seeds`` of ``R`` runs, ``K`` is ``R``
    blocks of environments (run-major) and environment ``e`` of run ``r`` has the key of
    :func:`~dcm_torchrl.rng.env_keys` for that seed, wherever it sits in the batch. The counter
    (:attr:`rng`) starts at 0 and advances once per call.
    """

    def __init__(self, seeds: list[int] | None = None, device: torch.device | str = "cpu"):
        self.seeds = [0] if seeds is None else [int(s) for s in seeds]
        self.rng = CounterRNG(torch.zeros(0, dtype=torch.int64, device=torch.device(device)))

    def __call__(self, q: torch.Tensor) -> torch.Tensor:
        sized_for(self.rng, self.seeds, _rows(q).shape[0])
        action = greedy_random_ties(q, self.rng, GREEDY_STREAM)
        self.rng.advance()
        return action


def epsilon_greedy_sample(
    q: torch.Tensor, epsilon: float | torch.Tensor, generator: Random
) -> torch.Tensor:
    """Greedy action (random tie-breaking), replaced by a uniform one with probability epsilon.

    One uniform ``u`` per robot decides both: ``u < epsilon`` explores, and then ``u / epsilon``
    is itself uniform and picks the action.
    """
    rows = _rows(q)
    cum = _cumsum(greedy_weights(rows))  # [*B, A]
    return epsilon_greedy_draw(cum, epsilon, generator).view(q.shape[:-1])


def epsilon_greedy_draw(
    cum: torch.Tensor, epsilon: float | torch.Tensor, generator: Random
) -> torch.Tensor:
    """:func:`epsilon_greedy_sample` from the partial sums ``cum [K, ..., A]`` of the greedy
    weights (:func:`greedy_weights`)."""
    u = _uniform(cum.shape[:-1], generator, cum.device, stream=1)  # [K, ...]
    A = cum.shape[-1]
    if isinstance(epsilon, torch.Tensor) and epsilon.ndim == 1:  # [K] float64, one per row
        eps = epsilon.view(-1, *([1] * (u.ndim - 1)))
        # A / eps in float64, then both in u's dtype: what a scalar epsilon gives, row by row
        scale, eps = (A / eps.clamp_min(1e-30)).to(u.dtype), eps.to(u.dtype)
    elif isinstance(epsilon, torch.Tensor):
        eps = epsilon
        scale = A / eps.clamp_min(1e-30)
    else:
        eps, scale = float(epsilon), A / max(float(epsilon), 1e-30)
    explore = u < eps
    uniform = (u * scale).long().clamp_max(A - 1)  # u / eps is uniform where u < eps
    greedy = draw_cumulative(cum, generator)  # stream 0: the greedy action, ties at random
    return torch.where(explore, uniform, greedy)


@dataclass(frozen=True)
class Schedule:
    """A value annealed from ``start`` to ``end`` over ``steps`` steps, then held at ``end``.

    ``kind="linear"`` interpolates the value (the usual choice for epsilon); ``"geometric"``
    interpolates its logarithm (for a temperature: 100 -> 1 spends as long above 10 as below).
    ``steps=0`` or ``end=None`` means a constant ``start``. ``delay``: steps held at ``start``
    before the annealing begins (e.g. a final low step-size phase).
    """

    start: float
    end: float | None = None
    steps: int = 0
    kind: str = "linear"
    delay: int = 0

    def __post_init__(self):
        if self.kind not in ("linear", "geometric"):
            raise ValueError(f"schedule kind must be 'linear' or 'geometric', got {self.kind!r}")
        positive = self.start > 0 and (self.end is None or self.end > 0)
        if self.kind == "geometric" and not positive:
            raise ValueError(
                f"a geometric schedule needs positive values, got {self.start} -> {self.end}"
            )

    def __call__(self, step: int) -> float:
        if self.end is None or self.steps <= 0:
            return self.start
        frac = max((step - self.delay) / self.steps, 0.0)
        if frac >= 1.0:
            return self.end
        if self.kind == "linear":
            return self.start + frac * (self.end - self.start)
        return self.start * (self.end / self.start) ** frac


def _acting_greedily() -> bool:
    return exploration_type() not in (ExplorationType.RANDOM, None)


class _ActionSelector(TensorDictModuleBase):
    """Shared plumbing: keys, random streams, greedy switch, and the sampling itself
    (:meth:`sample`, :meth:`sample_with`, :meth:`sample_rows`). Subclasses define the formula:
    each row's weights (:meth:`_row_weights`) and the draw from their partial sums
    (:meth:`_draw_cumulative`).

    Args:
        seed: the seed of a single run; or
        seeds: one seed per independent run; the leading batch dim of ``q`` is then
            ``len(seeds)`` blocks of environments (run-major), each keyed from its run's seed.
    """

    def __init__(
        self,
        value: float,
        schedule: Schedule | None = None,
        action_value_key=("agents", "action_value"),
        action_key=("agents", "action"),
        seed: int | None = None,
        device: torch.device | str = "cpu",
        seeds: list[int] | None = None,
    ):
        super().__init__()
        self.in_keys = [action_value_key]
        self.out_keys = [action_key]
        if seeds is None:
            seeds = [0 if seed is None else int(seed)]
        self.seeds = [int(s) for s in seeds]
        self.device = torch.device(device)
        self.rng = CounterRNG(torch.zeros(0, dtype=torch.int64, device=self.device))
        # Sampling reads the device tensor, so that a compiled step sees every new value of a
        # schedule without recompiling (dcm_torchrl.compiled); users read the host float.
        self.value = DeviceValue(
            value if schedule is None else schedule(0), self.device, value_at=schedule
        )
        # Greedy mode's tie-breaking: the same seeds, a stream and a counter of its own, so that
        # acting greedily never moves the exploration stream (nor a checkpoint's clock).
        self.greedy = RandomTies(self.seeds, self.device)

    def generator_for(self, rows: int) -> CounterRNG:
        """The stream for a batch of ``rows`` environments (keys made when the size changes)."""
        return sized_for(self.rng, self.seeds, rows)

    def _draw(self, q: torch.Tensor, fn) -> torch.Tensor:
        rng = self.generator_for(_rows(q).shape[0])
        action = fn(rng)
        rng.advance()
        return action

    def sample(self, q: torch.Tensor) -> torch.Tensor:
        """Exploration actions ``[*B, n]`` for action values ``q [*B, n, A]``, from this
        policy's stream (which then advances)."""
        return self._draw(q, lambda rng: self.sample_with(q, rng))

    def sample_with(self, q: torch.Tensor, rng: Random) -> torch.Tensor:
        """:meth:`sample` at the current exploration value from another stream (an
        evaluation's): the weights of each row, their partial sums, a draw per row."""
        rows = _rows(q)
        value = self._value(q)  # 0-dim, or [K] per row (a grid)
        cum = _cumsum(self._row_weights(rows, value))  # [K, ..., A]
        return self._draw_cumulative(cum, value, rng).view(q.shape[:-1])

    def sample_rows(self, table_rows: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """:meth:`sample` of ``take_rows(table_rows, index)``, the same draws, with the part of
        the selection that depends only on a row's values done once per table row.

        ``table_rows [N, A]``: every row of a table, ``R`` runs' blocks (run-major);
        ``index [K, n]``: each sample's row. A selection is per-row weights (Boltzmann's
        exponentials, the greedy maxima), their partial sums, then a draw per sample. The first
        two are element-wise along a row, so computing them on the ``N`` rows and gathering the
        partial sums equals computing them on the gathered rows bit for bit, and it is cheaper
        whenever ``N < K n``: a moving-target table has 362 states a robot against 16384
        environments' samples (docs/performance.md).
        """
        shape = index.shape
        index = index.reshape(1) if index.ndim == 0 else index  # the keyed dim, as in sample
        cum = take_rows(self.cumulative_rows(table_rows), index)  # [K, n, A]
        action = self._draw(cum, lambda rng: self._draw_cumulative(cum, self._value(cum), rng))
        return action.view(shape)  # [K, n]

    def cumulative_rows(self, table_rows: torch.Tensor) -> torch.Tensor:
        """The partial sums ``[N, A]`` of each table row's weights at the current exploration
        value: what :meth:`sample_rows` (and the native step, :mod:`dcm_torchrl.native`)
        draws from."""
        return _cumsum(self._row_weights(table_rows, self.value.rows(table_rows.shape[0])))

    def _row_weights(self, q: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
        """The selection's weights of each row of ``q [N, A]`` (``value``: 0-dim or ``[N]``)."""
        raise NotImplementedError

    def _draw_cumulative(self, cum: torch.Tensor, value: torch.Tensor, rng) -> torch.Tensor:
        """The draw from the partial sums ``cum [K, n, A]`` of the weights (``value``: 0-dim
        or ``[K]``)."""
        raise NotImplementedError

    def clock_state(self) -> dict:
        """Where the random streams are (their keys follow from the seeds and the batch size;
        the exploration value from the step, through :meth:`set_step`)."""
        return {"counter": self.rng.counter}

    def load_clock_state(self, state: dict) -> None:
        self.rng.counter = int(state["counter"])

    def set_step(self, step: int) -> None:
        """Moves the exploration parameter along its schedule (called once per training step)."""
        self.value.set_step(step)

    def set_run_values(self, schedules: list[Schedule]) -> None:
        """Gives each independent run its own exploration schedule (a grid,
        :mod:`dcm_torchrl.grid`), as :class:`~dcm_torchrl.compiled.RunValues` (float64)."""
        if len(schedules) != len(self.seeds):
            raise ValueError(f"{len(schedules)} schedules for {len(self.seeds)} runs")
        self.value = RunValues(schedules, self.device)

    def _value(self, q: torch.Tensor) -> torch.Tensor:
        """The exploration value for ``q [K, ..., A]``: 0-dim, or ``[K]`` per row (a grid)."""
        return self.value.rows(_rows(q).shape[0])

    def select(self, q: torch.Tensor) -> torch.Tensor:
        """Actions ``[*B, n]`` for action values ``[*B, n, A]``: greedy (ties broken at random,
        :attr:`greedy`) under a non-random exploration type, else :meth:`sample`."""
        return self.greedy(q) if _acting_greedily() else self.sample(q)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.select(tensordict.get(self.in_keys[0])))
        return tensordict


class BoltzmannPolicy(_ActionSelector):
    """``p(a | s) = exp(Q(s,a)/T) / sum_b exp(Q(s,b)/T)`` (paper eq. 15, T = 1 there).

    ``temperature`` reads and sets the exploration value; with ``schedule`` (a
    :class:`Schedule` of temperatures) :meth:`set_step` anneals it.
    """

    def __init__(self, temperature: float = 1.0, schedule: Schedule | None = None, **kwargs):
        super().__init__(temperature, schedule, **kwargs)  # T > 0: checked by the algo config

    temperature = property(lambda self: self.value.host, lambda self, v: self.value.set(v))

    def _row_weights(self, q, value):
        return boltzmann_weights(q, value)  # as boltzmann_sample

    def _draw_cumulative(self, cum, value, rng):
        return draw_cumulative(cum, rng)


class EpsilonGreedyPolicy(_ActionSelector):
    """Greedy with probability ``1 - epsilon``, uniform otherwise."""

    def __init__(self, epsilon: float = 0.1, schedule: Schedule | None = None, **kwargs):
        super().__init__(epsilon, schedule, **kwargs)  # in [0, 1]: checked by the algo config

    epsilon = property(lambda self: self.value.host, lambda self, v: self.value.set(v))

    def _row_weights(self, q, value):
        return greedy_weights(q)  # as epsilon_greedy_sample

    def _draw_cumulative(self, cum, value, rng):
        return epsilon_greedy_draw(cum, value, rng)
