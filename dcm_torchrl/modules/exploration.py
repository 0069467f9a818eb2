"""Action selection from Q values: Boltzmann (the paper's, eq. 15) and epsilon-greedy.

Both are TensorDict modules reading ``("agents", "action_value")`` ``[*B, n, A]`` and writing
``("agents", "action")`` ``[*B, n]``. Under TorchRL's ``set_exploration_type(DETERMINISTIC)``
(or MODE/MEAN) they act greedily, as evaluation expects. Each owns a ``torch.Generator`` so a
run's actions are reproducible and the generator state can be checkpointed.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type


def boltzmann_sample(
    q: torch.Tensor, temperature: float | torch.Tensor, generator: torch.Generator
) -> torch.Tensor:
    """Samples ``a ~ softmax(Q(s, .) / T)`` along the last dim with the Gumbel-max trick.

    ``argmax(Q / T + G)`` with ``G`` standard Gumbel noise has exactly the softmax distribution
    and never exponentiates: Q values in the hundreds (``exp(180)`` overflows float32) are fine.
    """
    u = torch.rand(q.shape, generator=generator, device=q.device, dtype=q.dtype)
    gumbel = -torch.log(-torch.log(u.clamp_min(torch.finfo(q.dtype).tiny)))
    return (q / temperature + gumbel).argmax(-1)


def greedy_random_ties(q: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """``argmax`` along the last dim, choosing uniformly among tied maxima.

    Plain ``argmax`` returns the first maximum: with a zero-initialised table every robot would
    then always pick action 0, which is no way to explore (or to evaluate an untrained state).
    """
    best = q == q.max(-1, keepdim=True).values  # [*B, A]
    noise = torch.rand(q.shape, generator=generator, device=q.device)
    return (best * (1.0 + noise)).argmax(-1)


def epsilon_greedy_sample(
    q: torch.Tensor, epsilon: float | torch.Tensor, generator: torch.Generator
) -> torch.Tensor:
    """Greedy action (random tie-breaking), replaced by a uniform one with probability epsilon."""
    explore = torch.rand(q.shape[:-1], generator=generator, device=q.device) < epsilon
    uniform = torch.randint(0, q.shape[-1], q.shape[:-1], generator=generator, device=q.device)
    return torch.where(explore, uniform, greedy_random_ties(q, generator))


@dataclass(frozen=True)
class Schedule:
    """A value annealed from ``start`` to ``end`` over ``steps`` steps, then held at ``end``.

    ``kind="linear"`` interpolates the value (the usual choice for epsilon); ``"geometric"``
    interpolates its logarithm (for a temperature: 100 -> 1 spends as long above 10 as below).
    ``steps=0`` or ``end=None`` means a constant ``start``.
    """

    start: float
    end: float | None = None
    steps: int = 0
    kind: str = "linear"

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
        frac = max(step / self.steps, 0.0)
        if frac >= 1.0:
            return self.end
        if self.kind == "linear":
            return self.start + frac * (self.end - self.start)
        return self.start * (self.end / self.start) ** frac


def _acting_greedily() -> bool:
    return exploration_type() not in (ExplorationType.RANDOM, None)


class _ActionSelector(TensorDictModuleBase):
    """Shared plumbing: keys, generator, greedy switch. Subclasses define :meth:`sample`."""

    def __init__(
        self,
        action_value_key=("agents", "action_value"),
        action_key=("agents", "action"),
        seed: int | None = None,
        device: torch.device | str = "cpu",
    ):
        super().__init__()
        self.in_keys = [action_value_key]
        self.out_keys = [action_key]
        self.generator = torch.Generator(device=device)
        if seed is not None:
            self.generator.manual_seed(seed)

    def sample(self, q: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def set_step(self, step: int) -> None:
        """Moves the exploration parameter along its schedule (called once per training step)."""

    def select(self, q: torch.Tensor) -> torch.Tensor:
        """Actions ``[*B, n]`` for action values ``[*B, n, A]`` (greedy when evaluating)."""
        return q.argmax(-1) if _acting_greedily() else self.sample(q)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.select(tensordict.get(self.in_keys[0])))
        return tensordict


class BoltzmannPolicy(_ActionSelector):
    """``p(a | s) = exp(Q(s,a)/T) / sum_b exp(Q(s,b)/T)`` (paper eq. 15, T = 1 there).

    ``temperature`` is a plain attribute; with ``schedule`` (a :class:`Schedule` of
    temperatures) :meth:`set_step` anneals it.
    """

    def __init__(self, temperature: float = 1.0, schedule: Schedule | None = None, **kwargs):
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature}")
        super().__init__(**kwargs)
        self.schedule = schedule
        self.temperature = float(temperature if schedule is None else schedule(0))

    def set_step(self, step: int) -> None:
        if self.schedule is not None:
            self.temperature = self.schedule(step)

    def sample(self, q: torch.Tensor) -> torch.Tensor:
        return boltzmann_sample(q, self.temperature, self.generator)


class EpsilonGreedyPolicy(_ActionSelector):
    """Greedy with probability ``1 - epsilon``, uniform otherwise."""

    def __init__(self, epsilon: float = 0.1, schedule: Schedule | None = None, **kwargs):
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
        super().__init__(**kwargs)
        self.schedule = schedule
        self.epsilon = float(epsilon if schedule is None else schedule(0))

    def set_step(self, step: int) -> None:
        if self.schedule is not None:
            self.epsilon = self.schedule(step)

    def sample(self, q: torch.Tensor) -> torch.Tensor:
        return epsilon_greedy_sample(q, self.epsilon, self.generator)
