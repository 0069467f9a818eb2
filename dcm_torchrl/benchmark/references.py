"""The two yardsticks of the benchmark: the moving-target task and DCM-MultiQ written plainly.

``scripts/bench.py`` times the package against them, so that its numbers mean something:

(a) :class:`TorchMovingTarget`, a raw-torch batched loop of the same rules with the same DCM
    update (unfused eager torch, what one would write by hand), timed at the same ``B`` and
    ``n`` as the package;
(b) :class:`PythonMovingTarget`, a plain-Python single-environment loop (lists, ints,
    ``random``), the speed of the obvious non-batched implementation.

They deliberately import nothing from the rest of the package (only torch and the standard
library): a yardstick that shared the package's code would share its costs and its bugs.
``tests/test_bench.py`` holds them to the package's rules instead: the same rewards, grabs and
captures as :class:`~dcm_torchrl.envs.MovingTargetEnv` on hand-made states and in the statistics
of a random run, the same update as the package's DCM learner, and the defaults of the configs
that the package is timed with.
"""

from __future__ import annotations

import math
import random

import torch

__all__ = ["PythonMovingTarget", "TorchMovingTarget"]


# ============================================================================ reference (a)
class TorchMovingTarget:
    """Reference (a): the moving-target task and DCM-MultiQ as one plain batched torch loop.

    Same rules as :class:`dcm_torchrl.envs.MovingTargetEnv` (relative observation, rewards
    -1 / -90 / +180, holders frozen, capture when all hold, truncation after ``max_steps``) and
    the same update as ``TabularQUpdate`` with the uniform correlation ``f = 1/n`` and frozen
    waiting robots. Deliberately written the straightforward way: state as a handful of
    tensors, one eager op per line, no TensorDict, no modules, no metrics. It is the yardstick
    for how much the package's structure (hooks, Transition, loss module, metrics) costs.
    """

    MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1), (0, 0))  # up, down, left, right, stay

    def __init__(
        self,
        num_envs: int,
        n_robots: int,
        *,
        grid_size: int = 10,
        max_steps: int = 500,
        alpha: float = 0.9,
        gamma: float = 0.9,
        temperature: float = 1.0,
        step_reward: float = -1.0,
        bump_reward: float = -90.0,
        grab_reward: float = 180.0,
        device: torch.device | str = "cpu",
        seed: int = 0,
    ):
        self.B, self.n, self.G = num_envs, n_robots, grid_size
        self.max_steps = max_steps
        self.alpha, self.gamma, self.temperature = alpha, gamma, temperature
        self.step_reward, self.bump_reward, self.grab_reward = step_reward, bump_reward, grab_reward
        self.device = torch.device(device)
        self.gen = torch.Generator(device=self.device)
        self.gen.manual_seed(seed)
        self.moves = torch.tensor(self.MOVES, dtype=torch.int64, device=self.device)  # [5, 2]
        self.holding_state = (2 * grid_size - 1) ** 2
        self.n_states = self.holding_state + 1
        self.n_actions = 4
        S, A = self.n_states, self.n_actions
        self.q = torch.zeros(n_robots * S * A, device=self.device)  # flat [n * S * A]
        self.counts = torch.zeros_like(self.q)  # scratch for duplicate counts, kept at 0
        self.row = torch.arange(n_robots, device=self.device) * S  # [n] first row of robot i
        self.position, self.target = self.spawn()  # [B, n, 2], [B, 2]
        self.holding = torch.zeros(num_envs, n_robots, dtype=torch.bool, device=self.device)
        self.steps = torch.zeros(num_envs, dtype=torch.int64, device=self.device)  # [B]

    def spawn(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Target uniform over the cells, each robot uniform over the other cells."""
        B, n, G = self.B, self.n, self.G
        C = G * G
        target = torch.randint(0, C, (B,), generator=self.gen, device=self.device)  # [B]
        robots = torch.randint(0, C - 1, (B, n), generator=self.gen, device=self.device)
        robots = robots + (robots >= target[:, None]).long()  # [B, n] skip the target's cell
        position = torch.stack((robots // G, robots % G), -1)  # [B, n, 2]
        return position, torch.stack((target // G, target % G), -1)  # [B, 2]

    def observe(self, position, target, holding) -> torch.Tensor:
        """Target offset as a state index, the holding state for holders; ``[B, n]``."""
        G = self.G
        offset = target[:, None, :] - position + (G - 1)  # [B, n, 2] in [0, 2G-2]
        index = offset[..., 0] * (2 * G - 1) + offset[..., 1]  # [B, n]
        return torch.where(holding, self.holding_state, index)

    def env_step(self, action: torch.Tensor, obs: torch.Tensor | None = None):
        """One joint step ``action [B, n]``, then a partial reset of the finished envs.

        Returns ``(obs, waiting, reward, next_obs, terminated)``, all ``[B, n]`` except
        ``terminated [B]``; ``next_obs`` is before the reset.
        """
        G = self.G
        position, target, holding = self.position, self.target, self.holding
        if obs is None:
            obs = self.observe(position, target, holding)  # [B, n]

        # 1. searching robots move; off-grid moves stay and bump.
        candidate = position + self.moves[action]  # [B, n, 2]
        bumped = ((candidate < 0) | (candidate >= G)).any(-1)  # [B, n]
        stay = bumped | holding  # [B, n]
        new_position = torch.where(stay[..., None], position, candidate)  # [B, n, 2]
        reward = torch.where(bumped, self.bump_reward, self.step_reward)  # [B, n]
        reward = torch.where(holding, 0.0, reward)

        # 2. grab where a searching robot stands on the target.
        grabbed = (new_position == target[:, None, :]).all(-1) & ~holding  # [B, n]
        new_holding = holding | grabbed

        # 3. an unheld target moves (stay/up/down/left/right); robots on its new cell grab it.
        free = ~new_holding.any(-1)  # [B]
        target_move = torch.randint(0, 5, (self.B,), generator=self.gen, device=self.device)
        target_candidate = target + self.moves[target_move]  # [B, 2]
        target_blocked = ((target_candidate < 0) | (target_candidate >= G)).any(-1)  # [B]
        target_moves = free & ~target_blocked  # [B]
        new_target = torch.where(target_moves[:, None], target_candidate, target)  # [B, 2]
        caught = (new_position == new_target[:, None, :]).all(-1) & ~new_holding  # [B, n]
        grabbed = grabbed | caught
        new_holding = new_holding | caught
        reward = reward + self.grab_reward * grabbed.float()

        # 4. capture when everybody holds; truncation after max_steps.
        terminated = new_holding.all(-1)  # [B]
        steps = self.steps + 1  # [B]
        truncated = (steps >= self.max_steps) & ~terminated  # [B]
        next_obs = self.observe(new_position, new_target, new_holding)  # [B, n]

        # Partial reset: a fresh start is drawn every step and kept where the env is done.
        done = terminated | truncated  # [B]
        spawn_position, spawn_target = self.spawn()
        self.position = torch.where(done[:, None, None], spawn_position, new_position)
        self.target = torch.where(done[:, None], spawn_target, new_target)
        self.holding = new_holding & ~done[:, None]
        self.steps = torch.where(done, 0, steps)
        return obs, holding, reward, next_obs, terminated

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """Boltzmann actions ``[B, n]`` by the Gumbel-max trick."""
        q = self.q.view(-1, self.n_actions)[self.row + obs]  # [B, n, A]
        u = torch.rand(q.shape, generator=self.gen, device=self.device)  # [B, n, A]
        gumbel = -torch.log(-torch.log(u.clamp_min(torch.finfo(u.dtype).tiny)))
        return (q / self.temperature + gumbel).argmax(-1)  # [B, n]

    def update(self, obs, waiting, action, reward, next_obs, terminated) -> None:
        """DCM step: each entry moves by alpha times the mean TD error of its samples."""
        A = self.n_actions
        table = self.q.view(-1, A)  # [n * S, A]
        next_value = table[self.row + next_obs].max(-1).values  # [B, n] V_j(s'_j)
        mixed = next_value.mean(-1, keepdim=True)  # [B, 1] sum_j V_j / n
        target = reward + self.gamma * (~terminated)[:, None].float() * mixed  # [B, n]
        index = ((self.row + obs) * A + action).reshape(-1)  # [B * n] flat entry
        delta = target.reshape(-1) - self.q[index]  # [B * n]
        weight = (~waiting).reshape(-1).float()  # [B * n] frozen holders
        self.counts.index_add_(0, index, weight)
        share = weight / self.counts[index].clamp_min(1.0)  # [B * n] 1 / duplicates
        self.q.index_add_(0, index, self.alpha * delta * share)
        self.counts.index_fill_(0, index, 0.0)

    def train_step(self) -> None:
        obs = self.observe(self.position, self.target, self.holding)  # [B, n]
        action = self.act(obs)
        _, waiting, reward, next_obs, terminated = self.env_step(action, obs)
        self.update(obs, waiting, action, reward, next_obs, terminated)


# ============================================================================ reference (b)
class PythonMovingTarget:
    """Reference (b): one moving-target environment and DCM-MultiQ in plain Python.

    The same rules and update as :class:`TorchMovingTarget` with ``B = 1``, on lists and ints
    with the ``random`` module and the Q tables as one flat list. This is what a single
    environment costs without any tensor library, i.e. the number batching has to beat.
    """

    MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1), (0, 0))

    def __init__(
        self,
        n_robots: int,
        *,
        grid_size: int = 10,
        max_steps: int = 500,
        alpha: float = 0.9,
        gamma: float = 0.9,
        temperature: float = 1.0,
        seed: int = 0,
    ):
        self.n, self.G, self.max_steps = n_robots, grid_size, max_steps
        self.alpha, self.gamma, self.temperature = alpha, gamma, temperature
        self.rng = random.Random(seed)
        self.holding_state = (2 * grid_size - 1) ** 2
        self.n_states = self.holding_state + 1
        self.n_actions = 4
        self.q = [0.0] * (n_robots * self.n_states * self.n_actions)
        self.reset()

    def reset(self) -> None:
        G, C = self.G, self.G * self.G
        t = self.rng.randrange(C)
        self.target = [t // G, t % G]
        self.position = []
        for _ in range(self.n):
            r = self.rng.randrange(C - 1)
            r += r >= t
            self.position.append([r // G, r % G])
        self.holding = [False] * self.n
        self.steps = 0

    def observe(self) -> list[int]:
        G, (tr, tc) = self.G, self.target
        span = 2 * G - 1
        return [
            self.holding_state if h else (tr - r + G - 1) * span + (tc - c + G - 1)
            for (r, c), h in zip(self.position, self.holding, strict=True)
        ]

    def env_step(self, action: list[int], obs: list[int] | None = None):
        """Same contract as :meth:`TorchMovingTarget.env_step`, for one environment."""
        G = self.G
        if obs is None:
            obs = self.observe()
        waiting = list(self.holding)
        target = self.target
        reward = [0.0] * self.n
        for i in range(self.n):
            if self.holding[i]:
                continue
            dr, dc = self.MOVES[action[i]]
            r, c = self.position[i][0] + dr, self.position[i][1] + dc
            if 0 <= r < G and 0 <= c < G:
                self.position[i] = [r, c]
                reward[i] = -1.0
            else:
                reward[i] = -90.0
            if self.position[i] == target:
                self.holding[i] = True
                reward[i] += 180.0
        if not any(self.holding):
            dr, dc = self.MOVES[self.rng.randrange(5)]
            r, c = target[0] + dr, target[1] + dc
            if 0 <= r < G and 0 <= c < G:
                self.target = target = [r, c]
                for i in range(self.n):
                    if self.position[i] == target:
                        self.holding[i] = True
                        reward[i] += 180.0
        terminated = all(self.holding)
        self.steps += 1
        next_obs = self.observe()
        if terminated or self.steps >= self.max_steps:
            self.reset()
        return obs, waiting, reward, next_obs, terminated

    def act(self, obs: list[int]) -> list[int]:
        A, S, q, T, rand = self.n_actions, self.n_states, self.q, self.temperature, self.rng.random
        action = []
        for i, s in enumerate(obs):
            base = (i * S + s) * A
            best, best_a = -math.inf, 0
            for a in range(A):
                v = q[base + a] / T - math.log(-math.log(rand() or 1e-300))
                if v > best:
                    best, best_a = v, a
            action.append(best_a)
        return action

    def update(self, obs, waiting, action, reward, next_obs, terminated) -> None:
        A, S, q = self.n_actions, self.n_states, self.q
        mixed = 0.0
        if not terminated:
            for j, s in enumerate(next_obs):
                base = (j * S + s) * A
                mixed += max(q[base : base + A])
            mixed /= self.n
        for i in range(self.n):
            if waiting[i]:
                continue
            k = (i * S + obs[i]) * A + action[i]
            q[k] += self.alpha * (reward[i] + self.gamma * mixed - q[k])

    def train_step(self) -> None:
        obs = self.observe()
        action = self.act(obs)
        _, waiting, reward, next_obs, terminated = self.env_step(action, obs)
        self.update(obs, waiting, action, reward, next_obs, terminated)
