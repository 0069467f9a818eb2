"""Catching a randomly moving target on a grid (the paper's case study 2, section IV.B)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torchrl.data import Bounded

from dcm_torchrl.checks import check_at_least, check_choice
from dcm_torchrl.compiled import host_read_is_free
from dcm_torchrl.envs import grid
from dcm_torchrl.envs.base import GridTaskConfig, MultiRobotGridEnv, State
from dcm_torchrl.ops import take_rows
from dcm_torchrl.render import SceneItem

OBSERVATIONS = ("relative", "absolute")


@dataclass
class MovingTargetConfig(GridTaskConfig):
    """The task's options (``conf/env/moving_target.yaml``); :class:`MovingTargetEnv` takes them."""

    name: str = "moving_target"
    grid_size: int = 10  # side of the square grid
    observation: str = "relative"  # "relative": target offset (361 states); "absolute": both cells
    grab_reward: float = 180.0  # bonus for grabbing the target
    target_moves: bool = True  # False: the target never moves (a sanity-check variant)

    def __post_init__(self):
        super().__post_init__()
        check_at_least("env.grid_size", self.grid_size, 2)
        check_choice("env.observation", self.observation, OBSERVATIONS)


class MovingTargetEnv(MultiRobotGridEnv):
    """``n`` robots catch one randomly moving target on a ``grid_size x grid_size`` grid.

    Rules of one step, in order:

    1. Every robot that is not holding the target moves (up, down, left, right). A move off the
       grid leaves it in place with ``bump_reward`` (-90); any other move gives ``step_reward`` (-1).
    2. A robot that ends on the target's cell grabs it (``grab_reward``, +180, on top of its move
       reward) and holds it from then on: its actions are ignored and it gets reward 0.
    3. If nobody holds the target, the target moves uniformly among {stay, up, down, left, right}
       (off-grid means stay); a robot on its new cell grabs it (+180).
    4. When every robot holds the target the episode terminates: one **capture**. After
       ``max_steps`` steps it is truncated.

    Reset: the target is drawn uniformly over the cells, then each robot uniformly over the
    other cells (so each robot is marginally uniform and the target never starts on a robot).

    Robot i's local state ``s_i``:

    - ``observation="relative"`` (default): the target's offset ``(d_row, d_col)`` from the robot,
      ``(2 G - 1)^2`` states (361 for G = 10), plus one **holding state** (index 361).
    - ``observation="absolute"``: ``(own cell, target cell)``, ``G^4`` states, plus the holding state.

    With ``encoding="features"`` the same local state is written as float features, coordinates
    divided by ``G - 1``: ``relative``: ``(d_row, d_col, holding)`` in ``[-1, 1]^2 x {0, 1}``;
    ``absolute``: ``(own_row, own_col, target_row, target_col, d_row, d_col, holding)``: both
    cells and, computed from them, the offset between them (a small MLP learns to subtract
    slowly: on 2 robots, 20000 steps, seeds 0-4, greedy 59-109 captures per 1000 steps without
    the offset, 104-120 with it; the chaser makes 119). A holding robot's coordinates are
    zeroed, so that, as with the index, all holders look alike.

    The holding state is an index no searching robot ever has. This matters for DCM-MultiQ: if a
    holder shared an index with a searching robot (e.g. offset (0, 0)), the holders' values in the
    ``1/n`` mix could come from an entry trained by searching robots (see ``docs/results.md``).

    Keys: those of :class:`~dcm_torchrl.envs.base.MultiRobotGridEnv`, with ``waiting`` meaning
    "holds the target", plus ``"target_position"`` ``[B, 2]`` int64.

    Inside, the robots and the target are **flat cells** (``"cell"`` ``[B, n]``,
    ``"target_cell"`` ``[B]``, ``row * G + col``): a step moves them, and an observation is
    read, with one gather each from tables built once (:class:`~dcm_torchrl.envs.grid.
    MoveLookup`, :attr:`observation_table`), and no coordinates are computed. :attr:`state`
    and the tensordicts add ``"position"`` ``[B, n, 2]`` and ``"target"`` ``[B, 2]``;
    :meth:`set_env_state` takes either form (docs/performance.md, eighth round).

    Pictures (``render_mode="ansi"`` or ``"rgb_array"``): the target ``T`` (a red bullseye),
    the robots by id, the ones that hold it marked ``holds``.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = MovingTargetEnv(n_robots=2, num_envs=4, seed=0)
        >>> check_env_specs(env)
        >>> td = env.rollout(3)
        >>> td["next", "agents", "reward"].shape
        torch.Size([4, 3, 2, 1])
    """

    #: The most cells a grid may have for its observations to be tabled (:attr:`observation_table`
    #: holds ``2 C^2`` entries: 16 MiB at 1024 cells, a 32 x 32 grid); a larger grid computes
    #: them, which is slower but needs no memory.
    OBSERVATION_TABLE_CELLS = 1024

    success_name = "captures"
    reference_name = "the chaser"
    waiting_status = "holds"
    STREAM_TARGET_MOVE = 101

    Config = MovingTargetConfig

    def __init__(self, config: MovingTargetConfig | None = None, **options):
        config, run = self._split_options(config, options)
        self.config = config
        grid_size, observation = config.grid_size, config.observation
        self.grid_size = grid_size
        self.observation_mode = observation
        self.step_reward = float(config.step_reward)
        self.bump_reward = float(config.bump_reward)
        self.grab_reward = float(config.grab_reward)
        self.target_moves = bool(config.target_moves)
        n_states = self.count_states(config)
        self.holding_state = n_states - 1  # the last index
        super().__init__(
            height=grid_size,
            width=grid_size,
            n_states=n_states,
            max_steps=config.max_steps,
            encoding=config.encoding,
            render_mode=config.render_mode,
            **run,
        )
        # grid.move by lookup, and each entry's move reward: step, bump, 0 for a holder
        self.move_lookup = lookup = grid.MoveLookup(grid_size, grid_size, self.move_table)
        self.move_reward = torch.where(lookup.blocked, self.bump_reward, self.step_reward)
        self.move_reward[lookup.n_cells * lookup.n_moves :] = 0.0  # [2 C K] float32
        C, dev = grid_size * grid_size, self.device
        self.cell_position = grid.cell_position(torch.arange(C, device=dev), grid_size)  # [C, 2]
        # Every observation by (holding, target's cell, robot's cell): _observe's one gather.
        self.observation_table = None  # a network's features need none (state_index computes)
        if C <= self.OBSERVATION_TABLE_CELLS and self.encoding == "index":
            target = torch.arange(C, device=dev).repeat_interleave(C)  # [C C] target-major
            robot = torch.arange(C, device=dev).repeat(C)  # [C C]
            searching = self._observe_cells(target, robot)  # [C C]
            holding = torch.full_like(searching, self.holding_state)
            self.observation_table = torch.cat((searching, holding))  # [2 C C] int64

    @classmethod
    def count_states(cls, config: MovingTargetConfig) -> int:
        """``(2 G - 1)^2`` offsets (relative) or ``G^4`` cell pairs (absolute), plus the holding
        state."""
        G = config.grid_size
        searching = (2 * G - 1) ** 2 if config.observation == "relative" else (G * G) ** 2
        return searching + 1

    @classmethod
    def count_features(cls, config: MovingTargetConfig) -> int:
        """3 (relative: offset, holding) or 7 (absolute: both cells, offset, holding)."""
        return 3 if config.observation == "relative" else 7

    # ------------------------------------------------------------------ hooks
    def _extra_specs(self) -> dict:
        B, G = self.batch_size, self.grid_size
        return {
            "target_position": Bounded(
                0, G - 1, shape=(*B, 2), dtype=torch.int64, device=self.device
            )
        }

    def _extra_observations(self, state: State) -> dict[str, torch.Tensor]:
        return {"target_position": state["target"]}

    def _readable(self, state: State) -> State:
        return {
            **state,
            "position": take_rows(self.cell_position, state["cell"]),  # [B, n, 2]
            "target": take_rows(self.cell_position, state["target_cell"]),  # [B, 2]
        }

    def _internal(self, state: State) -> State:
        state = dict(state)
        # Coordinates, where given, say where things are (a hand-made state, an older
        # checkpoint, or env.state edited); cells given beside them must agree.
        for coordinates, cells in (("position", "cell"), ("target", "target_cell")):
            if coordinates not in state:
                continue
            derived = grid.cell_index(state.pop(coordinates), self.grid_size)  # [B, n] or [B]
            if cells in state and not torch.equal(state[cells], derived):
                raise ValueError(
                    f"{type(self).__name__}.set_env_state: {coordinates!r} and {cells!r} name "
                    f"different cells; give one of them"
                )
            state[cells] = derived
        return state

    def _scene_parts(self, state: State, env_index: int) -> dict:
        row, col = state["target"][env_index].tolist()
        return {"items": (SceneItem("target", "T", (row, col), shape="bullseye"),)}

    def _spawn(self, rows: torch.Tensor | None = None) -> State:
        B, n, C, dev = self.spawn_size(rows), self.n_robots, self.grid_size**2, self.device
        # One draw per env: element 0 places the target, elements 1..n the robots.
        bits = self.rng.bits((n + 1,), self.STREAM_SPAWN, rows=rows)  # [B, n + 1]
        target = (bits[:, 0] * C) >> 32  # [B] uniform over the cells
        robots = (bits[:, 1:] * (C - 1)) >> 32  # [B, n] uniform over the other cells
        robots = robots + (robots >= target.unsqueeze(-1)).long()  # skip the target's cell
        return {
            "cell": robots,  # [B, n]
            "target_cell": target,  # [B]
            "waiting": torch.zeros(B, n, dtype=torch.bool, device=dev),  # [B, n] holding
        }

    def _advance(self, state: State, action: torch.Tensor):
        cell, target, holding = state["cell"], state["target_cell"], state["waiting"]

        # 1. searching robots move; holders stay put and earn nothing (the lookup's frozen
        # half: no pass of their own). A key and one gather per output (docs/performance.md).
        lookup = self.move_lookup
        if not host_read_is_free(self.device):  # unchecked (base._check_actions): stay inside
            action = action.clamp(0, lookup.n_moves - 1)  # the cell's own entries (4+: stay)
        key = lookup.key(cell, action, frozen=holding)  # [B, n]
        cell = take_rows(lookup.next_cell, key)  # [B, n]
        reward = take_rows(self.move_reward, key)  # [B, n] step, bump or 0

        # 2. robots that stepped onto the target grab it.
        grabbed = (cell == target.unsqueeze(-1)) & ~holding  # [B, n]
        holding = holding | grabbed

        # 3. an unheld target moves (a held one is frozen); searching robots on its new cell
        # grab it.
        if self.target_moves:
            target_move = self.rng.randint(grid.N_MOVES + 1, (), self.STREAM_TARGET_MOVE)  # [B]
            target_key = lookup.key(target, target_move, frozen=holding.any(-1))  # [B]
            target = take_rows(lookup.next_cell, target_key)  # [B]
            caught = (cell == target.unsqueeze(-1)) & ~holding  # [B, n]
            grabbed = grabbed | caught
            holding = holding | caught

        reward = reward + self.grab_reward * grabbed
        # [B] capture; not holding.all(-1), which reduces a bool [B, n] 2-3x slower than any
        terminated = ~(~holding).any(-1)
        return {"cell": cell, "target_cell": target, "waiting": holding}, reward, terminated

    def reference_values(self, run: int = 0) -> torch.Tensor:
        """A hand-coded chaser as a fixed Q table ``[S, A]``: 1 for good moves, 0 otherwise.

        A good move closes the gap along the axis where the target is farther away (both axes
        when the gaps are equal). Greedy action selection with random tie-breaking on this table
        (Boltzmann at a tiny temperature) is the reference policy "each robot steps to reduce its
        distance to the target"; closing the larger gap first catches a moving target more often
        (about 119 captures per 1000 steps with 2 robots) than any distance-reducing move (113).
        """
        G = self.grid_size
        move = self.move_table[: grid.N_MOVES]  # [A, 2]
        if self.observation_mode == "relative":
            span = torch.arange(-(G - 1), G, device=self.device)
            offset = torch.cartesian_prod(span, span)  # [S-1, 2] target minus robot
        else:
            cells = grid.cell_position(torch.arange(G * G, device=self.device), G)  # [C, 2]
            own, target = cells.repeat_interleave(G * G, 0), cells.repeat(G * G, 1)
            offset = target - own  # [S-1, 2]
        gap = offset.abs()  # [S-1, 2]
        larger = gap >= gap.flip(-1)  # [S-1, 2] per axis: is this the (or a) larger gap?
        closes = (offset.unsqueeze(1) - move).abs() < gap.unsqueeze(1)  # [S-1, A, 2] per axis
        good = (closes & larger.unsqueeze(1)).any(-1)  # [S-1, A]
        values = torch.zeros(self.n_states, grid.N_MOVES, device=self.device)
        values[: self.holding_state] = good.float()
        return values  # [S, A]

    def _feature_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self.observation_mode == "relative":
            return torch.tensor([-1.0, -1.0, 0.0]), torch.ones(3)
        return torch.tensor([0.0, 0.0, 0.0, 0.0, -1.0, -1.0, 0.0]), torch.ones(7)

    def _features(self, state: State) -> torch.Tensor:
        state = self._readable(state)
        position, target, holding = state["position"], state["target"], state["waiting"]
        scale = 1.0 / (self.grid_size - 1)
        offset = target.unsqueeze(1) - position  # [B, n, 2]
        if self.observation_mode == "relative":
            coords = offset * scale
        else:
            target = target.unsqueeze(1).expand_as(position)
            coords = torch.cat((position, target, offset), -1) * scale  # [B, n, 6]
        coords = coords.masked_fill(holding.unsqueeze(-1), 0.0)  # [B, n, 2 or 6]
        return torch.cat((coords, holding.unsqueeze(-1)), -1).float()  # [B, n, F]

    def _observe(self, state: State) -> torch.Tensor:
        cell, target, holding = state["cell"], state["target_cell"], state["waiting"]
        if self.observation_table is None:  # a grid too large to table
            index = self._observe_cells(target.unsqueeze(-1), cell)  # [B, n]
            return torch.where(holding, self.holding_state, index)
        C = self.grid_size**2
        key = torch.add(cell, target.unsqueeze(-1), alpha=C)  # [B, n]
        key.add_(holding, alpha=C * C)
        return take_rows(self.observation_table, key)  # [B, n]

    def _observe_cells(self, target: torch.Tensor, robot: torch.Tensor) -> torch.Tensor:
        """A searching robot's local state from the flat cells of the target and the robot
        (broadcastable, e.g. ``[B, 1]`` and ``[B, n]``): :attr:`observation_table` is built
        from it."""
        G = self.grid_size
        if self.observation_mode == "absolute":
            return robot * (G * G) + target  # (own cell, target cell)
        # the offset (d_row + G - 1) * (2G - 1) + d_col + G - 1
        offset = grid.cell_position(target, G) - grid.cell_position(robot, G)  # [..., 2]
        return (offset[..., 0] + G - 1) * (2 * G - 1) + offset[..., 1] + G - 1
