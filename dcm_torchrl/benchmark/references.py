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

__all__ = ["CarefulMovingTarget", "PythonMovingTarget", "TorchDraws", "TorchMovingTarget"]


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


# ============================================================================ reference (c)
class TorchDraws:
    """The random quantities of :class:`CarefulMovingTarget`, each drawn once, into the buffers
    it is given, from one ``torch.Generator``. A test swaps in the package's counter-based
    streams (same protocol) to hold the reference to the package step by step."""

    def __init__(self, generator: torch.Generator):
        self.gen = generator

    def action_uniforms(self, out: torch.Tensor) -> None:
        """``out [B, n]`` float32, uniform in [0, 1): one per robot, for the inverse CDF."""
        out.uniform_(generator=self.gen)

    def target_moves(self, out: torch.Tensor) -> None:
        """``out [B]`` int32: the target's move, uniform in {up, down, left, right, stay}."""
        out.random_(0, 5, generator=self.gen)

    def spawn(self, envs: torch.Tensor, cells: int, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Start draws of the environments ``envs [k]`` that reset: the target's cell
        ``[k]`` in ``[0, C)`` and each robot's ``[k, n]`` in ``[0, C - 1)`` (the reference then
        skips the target's cell)."""
        k = envs.numel()
        target = torch.randint(0, cells, (k,), generator=self.gen, dtype=torch.int32)
        robots = torch.randint(0, cells - 1, (k, n), generator=self.gen, dtype=torch.int32)
        return target, robots


class CarefulMovingTarget:
    """Reference (c): the moving target and DCM-MultiQ written for speed in plain eager torch.

    The yardstick every ratio of ``docs/performance.md`` is taken against: the same rules and
    the same update as :class:`TorchMovingTarget` (and so as the package's default
    ``python train.py``: relative observation, uniform ``f = 1/n``, frozen holders, Boltzmann
    by one uniform per robot and the inverse CDF), written the way a careful engineer writes a
    hot loop by hand:

    - **flat int32 state**: each robot is one cell index, the target one cell; moves, bumps,
      rewards and observations are **lookup tables** (``[C * 4]`` next cell and move reward,
      ``[C * 5]`` target move, ``[C * C]`` observation index), so a step is one gather each
      instead of coordinate arithmetic on ``[B, n, 2]``;
    - **preallocated buffers**, written with ``out=`` and in-place ops: no per-step allocation
      (on a CPU a fresh large tensor costs page faults);
    - **one draw per random quantity**: one uniform per robot, one move per target, and start
      states only for the environments that reset (a host read of ``done.any()``, which is
      free on a CPU);
    - no TensorDict, no modules, no metrics, no host sync but that one read.

    ``draws`` supplies the random numbers (:class:`TorchDraws` by default); a test gives it the
    package's counter-based streams and compares every state, reward, done and Q value.
    """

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
        draws=None,
    ):
        B, n, G = num_envs, n_robots, grid_size
        self.B, self.n, self.G, self.max_steps = B, n, G, max_steps
        self.alpha, self.gamma, self.temperature = alpha, gamma, temperature
        self.step_reward, self.bump_reward, self.grab_reward = step_reward, bump_reward, grab_reward
        dev = self.device = torch.device(device)
        if draws is None:
            gen = torch.Generator(device=dev)
            gen.manual_seed(seed)
            draws = TorchDraws(gen)
        self.draws = draws
        C = self.C = G * G
        self.holding_state = (2 * G - 1) ** 2
        self.n_states = S = self.holding_state + 1
        self.n_actions = A = 4
        i32 = torch.int32
        # Lookup tables, built once.
        moves = ((-1, 0), (1, 0), (0, -1), (0, 1), (0, 0))  # up, down, left, right, stay
        cell = torch.arange(C)
        row, col = cell // G, cell % G
        nxt = []
        for dr, dc in moves:
            r, c = row + dr, col + dc
            inside = (r >= 0) & (r < G) & (c >= 0) & (c < G)
            nxt.append((torch.where(inside, r * G + c, cell), inside))
        robot_next = torch.stack([x for x, _ in nxt[:A]], -1)  # [C, 4]
        inside = torch.stack([x for _, x in nxt[:A]], -1)  # [C, 4]
        reward = torch.where(inside, step_reward, bump_reward).to(torch.float32)  # [C, 4]
        # Keyed by holding * 4C + cell * 4 + action: a holder's half of each table keeps it in
        # its cell with reward 0, so holders need no pass of their own.
        stay = cell[:, None].expand(C, A)
        self.move_cell = torch.cat((robot_next, stay)).reshape(-1).to(i32).to(dev)  # [2 C 4]
        self.move_reward = torch.cat((reward, torch.zeros(C, A))).reshape(-1).to(dev)
        self.target_cell = torch.stack([x for x, _ in nxt], -1).reshape(-1).to(i32).to(dev)
        offset = (row[:, None] - row[None, :] + G - 1) * (2 * G - 1) + (
            col[:, None] - col[None, :] + G - 1
        )
        # Keyed by holding * C^2 + target * C + cell: a holder's half is the holding state.
        holds = torch.full((C * C,), self.holding_state)
        self.obs_table = torch.cat((offset.reshape(-1), holds)).to(i32).to(dev)  # [2 C^2]
        self.row_base = (torch.arange(n, dtype=i32) * S).to(dev)  # [n] robot i's first row
        # The tables and their scratch (counts of duplicate entries, kept at zero).
        self.q = torch.zeros(n * S * A, device=dev)  # flat [n * S * A]
        self.q2d = self.q.view(n * S, A)
        self.counts = torch.zeros_like(self.q)

        def buf(*shape, dtype=torch.float32):
            return torch.empty(shape, dtype=dtype, device=dev)

        # State (double-buffered where a step reads the old value after writing the new one).
        self.cell, self.cell_next = buf(B, n, dtype=i32), buf(B, n, dtype=i32)
        self.target, self.target_next = buf(B, dtype=i32), buf(B, dtype=i32)
        self.holding, self.holding_next = buf(B, n, dtype=torch.bool), buf(B, n, dtype=torch.bool)
        self.steps = torch.zeros(B, dtype=i32, device=dev)
        self.obs, self.obs_next = buf(B, n, dtype=i32), buf(B, n, dtype=i32)
        # Per-step scratch.
        self.rows, self.key, self.entry = (
            buf(B, n, dtype=i32),
            buf(B, n, dtype=i32),
            buf(B, n, dtype=i32),
        )
        self.q_rows, self.cum, self.top = buf(B, n, A), buf(B, n, A), buf(B, n, 1)
        self.below = buf(B, n, A, dtype=torch.bool)
        self.u, self.threshold = buf(B, n), buf(B, n)
        self.action = buf(B, n, dtype=torch.int64)
        self.reward, self.delta, self.q_taken = buf(B, n), buf(B, n), buf(B, n)
        self.weight, self.share = buf(B, n), buf(B, n)
        self.grabbed, self.caught, self.free_robot = (buf(B, n, dtype=torch.bool) for _ in range(3))
        self.free, self.terminated, self.done = (buf(B, dtype=torch.bool) for _ in range(3))
        self.t_move, self.t_key = buf(B, dtype=i32), buf(B, dtype=i32)
        self.o_key = buf(B, n, dtype=i32)
        self.value, self.mixed, self.not_done = buf(B, n), buf(B, 1), buf(B, 1)
        self.holding.zero_()
        self._reset(torch.arange(B, device=dev))

    # ------------------------------------------------------------------ pieces
    def _observe(self, target, cell, holding, out) -> None:
        """``out [B, n]``: the target's offset as a state index, the holding state for holders."""
        torch.add(cell, target.unsqueeze(1), alpha=self.C, out=self.o_key)  # target * C + cell
        self.o_key.add_(holding, alpha=self.C * self.C)
        torch.index_select(self.obs_table, 0, self.o_key.view(-1), out=out.view(-1))

    def _reset(self, envs: torch.Tensor) -> None:
        """Fresh starts for the environments ``envs [k]``: target uniform, robots elsewhere."""
        target, robots = self.draws.spawn(envs, self.C, self.n)  # [k], [k, n]
        robots = robots + (robots >= target.unsqueeze(1)).to(robots.dtype)  # skip the target
        self.cell[envs] = robots.to(self.cell.dtype)
        self.target[envs] = target.to(self.target.dtype)
        self.holding[envs] = False
        self.steps[envs] = 0
        self._observe(self.target, self.cell, self.holding, self.obs)  # [B, n]

    def _act(self) -> torch.Tensor:
        """Boltzmann actions ``[B, n]``: the inverse CDF of ``softmax(Q(s, .) / T)``, from the
        weights ``exp(Q/T - max Q/T)`` (not normalised: the uniform is scaled by their total)."""
        B, n, A = self.B, self.n, self.n_actions
        torch.add(self.row_base, self.obs, out=self.rows)  # [B, n] row of (robot, state)
        torch.index_select(self.q2d, 0, self.rows.view(-1), out=self.q_rows.view(B * n, A))
        if self.temperature != 1.0:
            self.q_rows.div_(self.temperature)
        torch.amax(self.q_rows, -1, keepdim=True, out=self.top)  # [B, n, 1]
        torch.sub(self.q_rows, self.top, out=self.q_rows)
        torch.exp(self.q_rows, out=self.cum)  # [B, n, A] unnormalised weights (max 1)
        torch.cumsum(self.cum, -1, out=self.cum)
        self.draws.action_uniforms(self.u)  # [B, n]
        torch.mul(self.u, self.cum[..., -1], out=self.threshold)
        torch.le(self.cum, self.threshold.unsqueeze(-1), out=self.below)
        torch.sum(self.below, -1, out=self.action)
        return self.action.clamp_max_(A - 1)  # [B, n]

    def train_step(self) -> None:
        """One joint step of every environment, its DCM update and the partial reset."""
        action = self._act()
        cell, target, holding = self.cell, self.target, self.holding
        new_cell, new_target, new_holding = self.cell_next, self.target_next, self.holding_next

        # 1. searching robots move (blocked moves stay and bump); holders stay, earn 0.
        torch.add(action, cell, alpha=4, out=self.key)
        self.key.add_(holding, alpha=4 * self.C)
        flat_key = self.key.view(-1)
        torch.index_select(self.move_cell, 0, flat_key, out=new_cell.view(-1))
        torch.index_select(self.move_reward, 0, flat_key, out=self.reward.view(-1))
        # 2. grabs by a move.
        torch.logical_not(holding, out=self.free_robot)
        torch.eq(new_cell, target.unsqueeze(1), out=self.grabbed)
        self.grabbed.logical_and_(self.free_robot)
        torch.logical_or(holding, self.grabbed, out=new_holding)
        # 3. an unheld target moves; robots on its new cell grab it.
        torch.any(new_holding, -1, out=self.free)
        self.free.logical_not_()
        self.draws.target_moves(self.t_move)  # [B]
        torch.mul(target, 5, out=self.t_key)
        self.t_key.add_(self.t_move)
        torch.index_select(self.target_cell, 0, self.t_key, out=new_target)
        torch.where(self.free, new_target, target, out=new_target)
        torch.eq(new_cell, new_target.unsqueeze(1), out=self.caught)
        self.caught.logical_and_(new_holding.logical_not())
        self.grabbed.logical_or_(self.caught)
        new_holding.logical_or_(self.caught)
        self.reward.add_(self.grabbed, alpha=self.grab_reward)
        # 4. capture when everybody holds; truncation after max_steps.
        torch.all(new_holding, -1, out=self.terminated)
        self.steps.add_(1)
        torch.ge(self.steps, self.max_steps, out=self.done)
        self.done.logical_or_(self.terminated)
        self._observe(new_target, new_cell, new_holding, self.obs_next)

        # DCM: y_i = R_i + gamma (1 - terminated) sum_j V_j / n; each entry moves by alpha
        # times the mean TD error of the samples that hit it; holders are frozen.
        n, A = self.n, self.n_actions
        torch.add(self.row_base, self.obs_next, out=self.rows)
        torch.index_select(self.q2d, 0, self.rows.view(-1), out=self.q_rows.view(-1, A))
        torch.amax(self.q_rows, -1, out=self.value)  # [B, n] V_j(s'_j)
        torch.sum(self.value, -1, keepdim=True, out=self.mixed)
        self.mixed.mul_(1.0 / n)  # [B, 1] the uniform f's mix
        torch.logical_not(self.terminated, out=self.free)  # `free` is read no more this step
        self.not_done.copy_(self.free.unsqueeze(1)).mul_(self.gamma)
        self.mixed.mul_(self.not_done)
        torch.add(self.row_base, self.obs, out=self.entry)
        self.entry.mul_(A).add_(action)
        flat_entry = self.entry.view(-1)
        torch.index_select(self.q, 0, flat_entry, out=self.q_taken.view(-1))
        delta = torch.add(self.reward, self.mixed, out=self.delta)  # [B, n] y_i
        delta.sub_(self.q_taken)  # TD error
        torch.logical_not(holding, out=self.free_robot)
        self.weight.copy_(self.free_robot)
        self.counts.index_add_(0, flat_entry, self.weight.view(-1))
        torch.index_select(self.counts, 0, flat_entry, out=self.share.view(-1))
        torch.div(self.weight, self.share.clamp_min_(1.0), out=self.share)
        self.counts.zero_()
        delta.mul_(self.alpha).mul_(self.share)
        self.q.index_add_(0, flat_entry, delta.view(-1))

        # Next state, then the partial reset of the finished environments.
        self.cell, self.cell_next = new_cell, cell
        self.target, self.target_next = new_target, target
        self.holding, self.holding_next = new_holding, holding
        self.obs, self.obs_next = self.obs_next, self.obs
        if bool(self.done.any()):  # a host read, free on a CPU
            self._reset(self.done.nonzero().squeeze(1))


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
