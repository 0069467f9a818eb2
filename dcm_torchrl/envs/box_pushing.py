"""Searching for a box and pushing it to the exit together (the paper's case study 1, IV.A)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torchrl.data import Bounded

from dcm_torchrl.envs import grid
from dcm_torchrl.envs.base import GridTaskConfig, MultiRobotGridEnv, State
from dcm_torchrl.envs.layout import box_candidates, parse_layout
from dcm_torchrl.render import SceneItem, SceneLandmark

#: The default map: 10 x 10, 14 interior walls, everything reachable.
DEFAULT_LAYOUT = """
S.........
..#...#...
..#...#...
..........
.###..###.
..........
...#..#...
...#..#...
..........
.........E
"""


@dataclass
class BoxPushingConfig(GridTaskConfig):
    """The task's options (``conf/env/box_pushing.yaml``); :class:`BoxPushingEnv` takes them.

    ``step_reward`` is also the reward of a successful push; ``bump_reward`` applies while
    searching.
    """

    name: str = "box_pushing"
    layout: str = DEFAULT_LAYOUT  # ASCII map: '#' wall, 'S' start, 'E' exit, '.' free
    find_reward: float = 180.0  # search: entering the box's cell
    disagree_reward: float = -90.0  # push: the robots chose different directions
    blocked_reward: float = -90.0  # push: all agreed, but a wall or the edge blocks the box
    exit_reward: float = 180.0  # push: the box reaches the exit (the task is finished)
    redraw_box: bool = False  # True: a new box cell every episode (else one per run)

    def __post_init__(self):
        super().__post_init__()
        try:
            box_candidates(parse_layout(self.layout))
        except ValueError as err:
            raise ValueError(f"env.layout is not a valid map: {err}") from None


class BoxPushingEnv(MultiRobotGridEnv):
    """``n`` robots search a walled grid for a static box, then push it to the exit together.

    **Search phase.** All robots start on ``S``. A robot moving into a wall or off the grid stays
    and gets ``bump_reward`` (-90); a robot entering the box's cell gets ``find_reward`` (+180, on
    top of the move's -1) and **waits** there (its actions are ignored, reward 0) until every robot
    has found the box; any other move gives ``step_reward`` (-1). Robots learn where things are only
    by bumping into them: a searching robot's state is its own cell.

    **Push phase** (every robot at the box). Each robot's state is the box's cell, in a separate
    part of its table. Each robot chooses a direction:

    - not all agree: the box stays, ``disagree_reward`` (-90) to each;
    - all agree but the box's next cell is a wall or off the grid: the box stays,
      ``blocked_reward`` (-90) to each;
    - all agree and the box moves: ``step_reward`` (-1) to each, or ``exit_reward`` (+180) to each
      when the box reaches ``E``, which terminates the episode: one **task finished**.

    The robots move with the box. Truncation after ``max_steps``.

    **The box** sits on a free cell (not ``S`` or ``E``, reachable from ``S``, connected to ``E``)
    drawn once from the env's random stream (after ``set_seed``, at the next full reset) and kept
    across episodes, the same in every environment of a run so that one set of tables can
    learn one map (each of ``n_runs`` independent runs draws its own, from the key of its first
    environment); ``redraw_box=True`` draws a new cell for every episode of every environment.

    **States** (``S = 2 H W + 1``): a searching robot's own cell ``c`` in ``[0, H W)``; during the
    push, ``H W + box cell``; a waiting robot, the single waiting state ``2 H W``.

    **Features** (``encoding="features"``, 17 floats, coordinates divided by the side minus 1):
    own cell (2), box (2), exit (2), phase one-hot (search, push, waiting; 3) and the local wall
    view, 1 for each of the 8 cells around the robot that is a wall or off the grid (row-major,
    the robot's own cell left out). During the push the robots stand on the box. A waiting
    robot's features are zero but for its phase, so that, as with the index, all waiting robots
    look alike. Unlike the index, the features tell a searching robot where the box is.

    Keys: those of :class:`~dcm_torchrl.envs.base.MultiRobotGridEnv` plus ``"box_position"``
    ``[B, 2]`` int64.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = BoxPushingEnv(n_robots=2, num_envs=4, seed=0)
        >>> check_env_specs(env)
        >>> env = BoxPushingEnv(n_robots=2, render_mode="ansi", seed=0)
        >>> _ = env.reset()
        >>> print(env.render())  # doctest: +SKIP

    Pictures (``render_mode="ansi"`` or ``"rgb_array"``): the map (walls, ``S``, ``E``), the
    box ``B`` (a brown square), the robots by id, marked ``waits`` at the box while others
    search and ``pushes`` once all are there.
    """

    success_name = "tasks"
    reference_name = "the BFS policy"
    STREAM_BOX = 101
    phase_names = ("search", "push")

    Config = BoxPushingConfig

    def __init__(self, config: BoxPushingConfig | None = None, **options):
        config, run = self._split_options(config, options)
        self.config = config
        self.map = parse_layout(config.layout)
        H, W = self.map.height, self.map.width
        self.n_cells = H * W
        n_states = self.count_states(config)
        self.waiting_state = n_states - 1  # the last index, after the search and push parts
        self.step_reward = float(config.step_reward)
        self.bump_reward = float(config.bump_reward)
        self.find_reward = float(config.find_reward)
        self.disagree_reward = float(config.disagree_reward)
        self.blocked_reward = float(config.blocked_reward)
        self.exit_reward = float(config.exit_reward)
        self.redraw_box = bool(config.redraw_box)
        self._draw_home = True
        self._fixed_home: torch.Tensor | None = None  # [R] box cell per run, set by adopt_layout
        super().__init__(
            height=H,
            width=W,
            n_states=n_states,
            max_steps=config.max_steps,
            encoding=config.encoding,
            render_mode=config.render_mode,
            **run,
        )
        self.walls = self.map.walls.to(self.device)  # [H * W]
        self.wall_view = self._local_wall_view()  # [H * W, 8]
        # Constants of the features, made once rather than every step.
        self._coordinate_scale = torch.tensor(
            [1.0 / max(H - 1, 1), 1.0 / max(W - 1, 1)], device=self.device
        )  # [2]
        self._kept_while_waiting = torch.zeros(
            self.N_FEATURES, dtype=torch.bool, device=self.device
        )
        self._kept_while_waiting[8] = True  # the "waiting" phase flag
        self.candidates = box_candidates(self.map).to(self.device)  # [K] cells the box may use
        self.exit_position = grid.cell_position(
            torch.tensor(self.map.exit, device=self.device), W
        )  # [2]
        self.start_position = grid.cell_position(
            torch.tensor(self.map.start, device=self.device), W
        )  # [2]
        # What every picture of the map shows, made once.
        self._map_scene = {
            "walls": frozenset(divmod(c, W) for c in self.map.walls.nonzero().flatten().tolist()),
            "landmarks": (
                SceneLandmark("start", "S", divmod(self.map.start, W)),
                SceneLandmark("exit", "E", divmod(self.map.exit, W)),
            ),
        }

    @classmethod
    def count_states(cls, config: BoxPushingConfig) -> int:
        """``2 H W + 1``: a search state per cell, a push state per box cell, one waiting state."""
        grid_map = parse_layout(config.layout)
        return 2 * grid_map.height * grid_map.width + 1

    @classmethod
    def count_features(cls, config: BoxPushingConfig) -> int:
        return cls.N_FEATURES

    # ------------------------------------------------------------------ hooks
    def _extra_specs(self) -> dict:
        B = self.batch_size
        high = torch.tensor([self.height - 1, self.width - 1], device=self.device).expand(*B, 2)
        return {
            "box_position": Bounded(
                torch.zeros_like(high), high, shape=(*B, 2), dtype=torch.int64, device=self.device
            )
        }

    def _extra_observations(self, state: State) -> dict[str, torch.Tensor]:
        return {"box_position": state["box"]}

    def _set_seed(self, seed: int | None) -> None:
        super()._set_seed(seed)
        self._draw_home = True  # a new seed draws a new box cell at the next full reset

    def _draw_box_cells(self) -> torch.Tensor:
        """A box cell per environment ``[B]`` from its own stream."""
        pick = self.rng.randint(self.candidates.numel(), (), self.STREAM_BOX)  # [B]
        return self.candidates[pick]  # [B] flat cells

    def _per_run(self, home: torch.Tensor) -> torch.Tensor:
        """``[R]`` -> ``[B]``: each run's value for all of its environments."""
        return home.repeat_interleave(self.envs_per_run)

    def _spawn(self, rows: torch.Tensor | None = None) -> State:
        n, dev = self.n_robots, self.device
        if self.redraw_box:
            home = self._draw_box_cells()  # [B]
        elif self._fixed_home is not None and (self._draw_home or self._state is None):
            home = self._per_run(self._fixed_home)
            self._draw_home = False
        elif self._draw_home or self._state is None:
            # One box per run: the draw of the run's first environment.
            home = self._per_run(self.run_view(self._draw_box_cells())[:, 0])
            self._draw_home = False
        else:
            home = self._state["box_home"]
        if rows is not None:  # the box cells are [B] whichever way they come: keep the rows
            home = home.index_select(0, rows)
        B = self.spawn_size(rows)
        return {
            "position": self.start_position.expand(B, n, 2).clone(),  # [B, n, 2] everyone on S
            "box": grid.cell_position(home, self.width),  # [B, 2]
            "box_home": home,  # [B] flat cell, kept across episodes
            "waiting": torch.zeros(B, n, dtype=torch.bool, device=dev),  # [B, n]
            "found": torch.zeros(B, n, dtype=torch.bool, device=dev),  # [B, n] reached the box
        }

    def _advance(self, state: State, action: torch.Tensor):
        H, W = self.height, self.width
        position, box, found = state["position"], state["box"], state["found"]
        pushing = found.all(-1)  # [B] push phase at the start of this step

        # Search phase: robots that have not found the box move on their own.
        searching = ~found  # [B, n] (all False in pushing envs)
        moved, bumped = grid.move(position, action, self.move_table, H, W, self.walls)
        position = torch.where(searching.unsqueeze(-1), moved, position)
        search_reward = torch.where(bumped, self.bump_reward, self.step_reward)
        now_found = searching & grid.same_cell(position, box.unsqueeze(1))  # [B, n]
        search_reward = torch.where(searching, search_reward + self.find_reward * now_found, 0.0)
        found = found | now_found

        # Push phase: the box moves only if every robot chose the same direction.
        agree = (action == action[:, :1]).all(-1)  # [B]
        box_next, box_blocked = grid.move(box, action[:, 0], self.move_table, H, W, self.walls)
        box_moves = pushing & agree & ~box_blocked  # [B]
        at_exit = grid.same_cell(box_next, self.exit_position)  # [B]
        push_reward = torch.where(
            ~agree,
            self.disagree_reward,
            torch.where(
                box_blocked,
                self.blocked_reward,
                torch.where(at_exit, self.exit_reward, self.step_reward),
            ),
        )  # [B]
        box = torch.where(box_moves.unsqueeze(-1), box_next, box)
        position = torch.where(pushing.view(-1, 1, 1), box.unsqueeze(1), position)

        reward = torch.where(
            pushing.unsqueeze(-1), push_reward.unsqueeze(-1), search_reward
        )  # [B, n]
        terminated = box_moves & at_exit
        waiting = found & ~found.all(-1, keepdim=True)  # found the box, others still searching
        next_state = {
            "position": position,
            "box": box,
            "box_home": state["box_home"],
            "waiting": waiting,
            "found": found,
        }
        return next_state, reward, terminated

    #: Feature layout: own (2), box (2), exit (2), phase one-hot (3), local wall view (8).
    N_FEATURES = 17

    def _feature_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.zeros(self.N_FEATURES), torch.ones(self.N_FEATURES)

    def _local_wall_view(self) -> torch.Tensor:
        """``[H W, 8]``: 1 where a neighbour of the cell (row-major 3 x 3, centre left out) is a
        wall or off the grid."""
        H, W = self.height, self.width
        padded = torch.ones(H + 2, W + 2)
        padded[1:-1, 1:-1] = self.map.walls.view(H, W).float()
        view = padded.unfold(0, 3, 1).unfold(1, 3, 1).reshape(H * W, 9)  # [C, 9]
        return view[:, [0, 1, 2, 3, 5, 6, 7, 8]].contiguous().to(self.device)

    def _features(self, state: State) -> torch.Tensor:
        position, box, waiting = state["position"], state["box"], state["waiting"]
        B, n = waiting.shape
        scale = self._coordinate_scale  # [2]
        pushing = state["found"].all(-1, keepdim=True).expand(B, n)  # [B, n]
        searching = ~pushing & ~waiting
        phase = torch.stack((searching, pushing, waiting), -1).float()  # [B, n, 3]
        coords = torch.cat(
            (
                position * scale,  # [B, n, 2]
                (box * scale).unsqueeze(1).expand(B, n, 2),
                (self.exit_position * scale).expand(B, n, 2),
            ),
            -1,
        )  # [B, n, 6]
        view = self.wall_view[grid.cell_index(position, self.width)]  # [B, n, 8]
        features = torch.cat((coords, phase, view), -1)  # [B, n, 17]
        # A waiting robot keeps only its phase flag.
        return features.masked_fill(waiting.unsqueeze(-1) & ~self._kept_while_waiting, 0.0)

    def _observe(self, state: State) -> torch.Tensor:
        own = grid.cell_index(state["position"], self.width)  # [B, n] search states
        push = (self.n_cells + grid.cell_index(state["box"], self.width)).unsqueeze(-1)  # [B, 1]
        index = torch.where(state["found"].all(-1, keepdim=True), push, own)
        return torch.where(state["waiting"], self.waiting_state, index)  # [B, n]

    # ------------------------------------------------------------------ phases and references
    def phase_of(self, observation: torch.Tensor) -> torch.Tensor:
        """0 for search states, 1 for push states, -1 for the waiting state; ``[*B]`` int64
        (None under ``encoding="features"``: phases label a table's per-entry dQ)."""
        if self.encoding != "index":
            return None
        phase = (observation >= self.n_cells).long()
        return phase.masked_fill(observation == self.waiting_state, -1)

    def adopt_layout(self, other: MultiRobotGridEnv) -> None:
        if self.redraw_box:
            return  # every episode draws its own box anyway
        if other.n_runs != self.n_runs:
            raise ValueError(f"adopt_layout: {other.n_runs} runs, this env has {self.n_runs}")
        self._fixed_home = other.run_view(other.state["box_home"])[:, 0].clone()  # [R]
        self._draw_home = True
        if self._state is not None:
            self._reset_where(None)

    def get_env_state(self) -> dict:
        """Adds the box's layout bookkeeping: whether the next full reset draws a new box, and
        the cells an evaluation env adopted."""
        return {
            **super().get_env_state(),
            "draw_home": self._draw_home,
            "fixed_home": self._fixed_home,
        }

    def set_env_state(self, saved: dict) -> None:
        """Restores :meth:`get_env_state`'s output (or a hand-made ``state``/``rng`` pair, as
        tests place robots: the layout bookkeeping then stays as it is)."""
        super().set_env_state(saved)
        self._draw_home = bool(saved.get("draw_home", self._draw_home))
        fixed = saved.get("fixed_home", self._fixed_home)
        self._fixed_home = None if fixed is None else fixed.to(self.device)

    def box_home(self, run: int = 0) -> int:
        """The box's cell (flat index) of run ``run`` (its first environment)."""
        if self._state is None:
            raise RuntimeError("call reset() first: the box is drawn at the first reset")
        return int(self._state["box_home"][run * self.envs_per_run])

    def shortest_steps(self, run: int = 0) -> int:
        """BFS optimum for a run's box: walk from S to the box, then push the box to E."""
        home = self.box_home(run)
        walk = grid.bfs_distances(self.map.walls, self.height, self.width, self.map.start)[home]
        push = grid.bfs_distances(self.map.walls, self.height, self.width, self.map.exit)[home]
        return int(walk + push)

    def reference_values(self, run: int = 0) -> torch.Tensor:
        """The BFS policy as a fixed Q table ``[S, A]`` (for the box of run ``run``).

        Exactly one action per state scores 1: the first move that shortens the robot's walk to
        the box (search states) or the box's way to the exit (push states). A single best action
        means every robot pushes the same way.
        """
        home = self.box_home(run)
        cells = grid.cell_position(torch.arange(self.n_cells), self.width)  # [C, 2]
        values = torch.zeros(self.n_states, self.n_actions)
        for part, goal in ((0, home), (1, self.map.exit)):
            dist = grid.bfs_distances(self.map.walls, self.height, self.width, goal)  # [C]
            nxt, blocked = grid.move(
                cells.unsqueeze(1).expand(-1, self.n_actions, 2),
                torch.arange(self.n_actions).expand(self.n_cells, -1),
                self.move_table.cpu(),
                self.height,
                self.width,
                self.map.walls,
            )
            better = (
                (~blocked)
                & (dist[grid.cell_index(nxt, self.width)] < dist.unsqueeze(-1))
                & (dist >= 0).unsqueeze(-1)
            )
            first = better & (better.long().cumsum(-1) == 1)  # [C, A] one best move
            values[part * self.n_cells : (part + 1) * self.n_cells] = first.float()
        return values.to(self.device)

    def _robot_status(self, state: State, env_index: int) -> list[str | None]:
        if bool(state["found"][env_index].all()):
            return ["pushes"] * self.n_robots
        return super()._robot_status(state, env_index)

    def _scene_parts(self, state: State, env_index: int) -> dict:
        row, col = state["box"][env_index].tolist()
        return {"items": (SceneItem("box", "B", (row, col), shape="square"),), **self._map_scene}
