"""Action selection from Q values: Boltzmann (the paper's, eq. 15) and epsilon-greedy.

Both are TensorDict modules reading ``("agents", "action_value")`` ``[*B, n, A]`` and writing
``("agents", "action")`` ``[*B, n]``. Under TorchRL's ``set_exploration_type(DETERMINISTIC)``
(or MODE/MEAN) they act greedily, as evaluation expects. Each owns a ``torch.Generator`` so a
run's actions are reproducible and the generator state can be checkpointed.
"""

from __future__ import annotations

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


def epsilon_greedy_sample(
    q: torch.Tensor, epsilon: float | torch.Tensor, generator: torch.Generator
) -> torch.Tensor:
    """Greedy action, replaced by a uniform one with probability ``epsilon``."""
    explore = torch.rand(q.shape[:-1], generator=generator, device=q.device) < epsilon
    uniform = torch.randint(0, q.shape[-1], q.shape[:-1], generator=generator, device=q.device)
    return torch.where(explore, uniform, q.argmax(-1))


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

    def select(self, q: torch.Tensor) -> torch.Tensor:
        """Actions ``[*B, n]`` for action values ``[*B, n, A]`` (greedy when evaluating)."""
        return q.argmax(-1) if _acting_greedily() else self.sample(q)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.select(tensordict.get(self.in_keys[0])))
        return tensordict


class BoltzmannPolicy(_ActionSelector):
    """``p(a | s) = exp(Q(s,a)/T) / sum_b exp(Q(s,b)/T)`` (paper eq. 15, T = 1 there).

    ``temperature`` is a plain attribute so a schedule can change it between steps.
    """

    def __init__(self, temperature: float = 1.0, **kwargs):
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature}")
        super().__init__(**kwargs)
        self.temperature = float(temperature)

    def sample(self, q: torch.Tensor) -> torch.Tensor:
        return boltzmann_sample(q, self.temperature, self.generator)


class EpsilonGreedyPolicy(_ActionSelector):
    """Greedy with probability ``1 - epsilon``, uniform otherwise."""

    def __init__(self, epsilon: float = 0.1, **kwargs):
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
        super().__init__(**kwargs)
        self.epsilon = float(epsilon)

    def sample(self, q: torch.Tensor) -> torch.Tensor:
        return epsilon_greedy_sample(q, self.epsilon, self.generator)
