"""The batched multi-robot grid environment that both forage tasks build on.

A subclass describes one task with four small hooks: how an episode starts (:meth:`_spawn`), how
the world advances under a joint action (:meth:`_advance`), what each robot observes
(:meth:`_observe`), and which extra entries it exposes (:meth:`_extra_specs` /
:meth:`_extra_observations`). Everything else is shared here: the TorchRL specs in the
multi-agent layout, step counting and truncation, partial resets, seeding, and a lean tensor
path for the trainer.

Why a lean path: TorchRL's public ``step``/``step_and_maybe_reset`` validate and copy
tensordicts, which costs far more than the arithmetic of a grid step when there are few
environments. The trainer therefore calls :meth:`step_tensors` and :meth:`reset_finished`,
which run the very same ``_transition``/``_reset_where`` code as ``_step``/``_reset``; a test
checks both paths produce identical transitions.

Random numbers are counter-based (:mod:`dcm_torchrl.rng`): every draw is a hash of the
environment's key, the env clock (steps taken by the batch), a stream id and an element index.
Two consequences. TorchRL resets only when some environment is done, whereas a sync-free trainer
resets "where done" every step; because a reset's draws depend only on the clock, not on how
many resets came before, both paths stay bit-identical without pre-drawing anything. And an
environment's key comes from its run's seed and its index within the run, so **independent
runs** (``n_runs`` blocks of ``num_envs / n_runs`` environments, run-major) draw exactly what
each would draw alone.

All state is a dict of tensors with leading dimension ``num_envs`` plus the RNG's keys and
clock; :meth:`get_env_state` / :meth:`set_env_state` save and restore it exactly.

Pictures follow gymnasium's convention, which TorchRL's own envs keep (``metadata``,
``render_mode`` fixed when the env is built, ``render()`` without a mode): ``render_mode="ansi"``
makes :meth:`render` return text, ``"rgb_array"`` an image. Because the env is batched,
``render(env_index)`` draws one of its environments (the first by default). A task only
describes what its picture shows (:meth:`scene`); :mod:`dcm_torchrl.render` draws it.
"""

from __future__ import annotations

import dataclasses
import inspect
import warnings
from typing import Any, ClassVar

import numpy as np
import torch
from omegaconf import MISSING
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from dcm_torchrl.checks import check, check_at_least
from dcm_torchrl.compiled import host_read_is_free
from dcm_torchrl.envs import grid
from dcm_torchrl.render import (
    RENDER_MODES,
    Scene,
    SceneRobot,
    require_pillow,
    scene_image,
    scene_text,
)
from dcm_torchrl.rng import CounterRNG, env_keys, run_seeds
from dcm_torchrl.transition import Transition

State = dict[str, torch.Tensor]

#: How a robot's observation is written: its local state index (what a table looks up) or float
#: features (what a network reads); ``env.encoding``.
ENCODINGS = ("index", "features")


@dataclasses.dataclass
class GridTaskConfig:
    """What every task's config shares: the episode length and the two rewards of a move.

    Each task extends it (``MovingTargetConfig``, ``BoxPushingConfig``) and is its env's
    :attr:`MultiRobotGridEnv.Config`.
    """

    name: str = MISSING
    max_steps: int = 500  # truncate an episode after this many steps
    step_reward: float = -1.0  # reward of an ordinary move
    bump_reward: float = -90.0  # reward of a move into a wall or off the grid (the robot stays)
    # index (tables) | features (networks) | null: what the Q function takes (train.py's q=)
    encoding: str | None = None
    # null (no pictures) | ansi (render() returns text) | rgb_array (an image; needs Pillow)
    render_mode: str | None = None

    def __post_init__(self):
        check_at_least("env.max_steps", self.max_steps, 1)
        check(
            self.encoding is None or self.encoding in ENCODINGS,
            f"env.encoding={self.encoding!r} is not allowed; choose one of {list(ENCODINGS)} "
            "(or null: what the Q function takes)",
        )
        check(
            self.render_mode is None or self.render_mode in RENDER_MODES,
            f"env.render_mode={self.render_mode!r} is not allowed; choose one of "
            f"{list(RENDER_MODES)} (or null: no pictures)",
        )


def _where_env(mask: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``torch.where`` with a per-environment ``[B]`` mask broadcast over trailing dims."""
    return torch.where(mask.view(mask.shape + (1,) * (a.ndim - 1)), a, b)


class MultiRobotGridEnv(EnvBase):
    """Base class: ``n_robots`` robots on a ``height x width`` grid, ``num_envs`` in lockstep.

    Keys (``B = num_envs``, ``n = n_robots``), TorchRL multi-agent layout:

    - ``("agents", "observation")``: with ``encoding="index"`` (the default) ``[B, n]`` int64,
      robot i's local state index ``s_i`` in ``[0, n_states)``; with ``encoding="features"``
      ``[B, n, n_features]`` float32, the same local state as bounded float features (what a
      network reads; each task documents its features). :meth:`state_index` gives the index
      under either encoding.
    - ``("agents", "waiting")``: ``[B, n]`` bool, True for a robot that has finished its part
      (holds the target, or waits at the box) and whose action is ignored.
    - ``("agents", "position")``: ``[B, n, 2]`` int64 ``(row, col)``.
    - ``("agents", "action")``: ``[B, n]`` int64 in ``[0, 4)``: up, down, left, right.
    - ``("agents", "reward")``: ``[B, n, 1]`` float.
    - ``"step_count"``: ``[B, 1]`` int64, steps taken in the current episode.
    - ``"done"``, ``"terminated"``, ``"truncated"``: ``[B, 1]`` bool, shared by the team.
      ``terminated`` is the task's success (a capture, a finished task); ``truncated`` comes
      after ``max_steps`` steps.
    """

    batch_locked = True
    #: gymnasium's (and TorchRL's) declaration of what :meth:`render` can return.
    metadata: ClassVar[dict[str, Any]] = {"render_modes": list(RENDER_MODES), "render_fps": 4}
    #: What a robot whose ``waiting`` flag is set does, as its picture says ("holds", "waits").
    waiting_status: ClassVar[str] = "waits"
    #: What one termination is called in metrics, e.g. ``"captures"``.
    success_name: str = "successes"
    reference_name: str = "the reference policy"  # what the end-of-run block compares with
    #: Names of the learning phases whose dQ is logged apart (see :meth:`phase_of`).
    phase_names: tuple[str, ...] = ()
    n_actions = grid.N_MOVES
    #: Stream ids of the env's draws (tasks may add their own above 100).
    STREAM_SPAWN = 1
    #: The task's config dataclass: its fields are the constructor's task options, validated there.
    Config: ClassVar[type]
    #: Constructor options that size and seed the batch rather than describe the task.
    RUN_OPTIONS: ClassVar[dict[str, Any]] = {
        "n_robots": 2,
        "num_envs": 1,
        "device": "cpu",
        "seed": None,
        "n_runs": 1,
    }

    def __init__(
        self,
        *,
        n_robots: int,
        num_envs: int,
        height: int,
        width: int,
        n_states: int,
        max_steps: int,
        device: torch.device | str = "cpu",
        seed: int | None = None,
        n_runs: int = 1,
        encoding: str | None = "index",
        render_mode: str | None = None,
    ):
        # n_robots, num_envs >= 1 are TrainConfig's rules (robots, num_envs); how the batch
        # splits into runs is the env's own.
        if n_runs < 1 or num_envs % n_runs:
            raise ValueError(f"num_envs={num_envs} must be a multiple of n_runs={n_runs} >= 1")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.n_robots = n_robots
        self.num_envs = num_envs
        self.height = height
        self.width = width
        self.n_states = n_states
        self.max_steps = max_steps
        self.n_runs = n_runs
        self.encoding = "index" if encoding is None else encoding  # validated by the Config
        self.render_mode = render_mode  # validated by the Config
        if render_mode == "rgb_array":
            require_pillow()  # now, not at the first frame
        self.envs_per_run = num_envs // n_runs
        self.run_seeds = list(range(n_runs))
        self.rng = CounterRNG(env_keys(self.run_seeds, self.envs_per_run, device=self.device))
        self.move_table = grid.deltas(self.device)
        self._spawn_takes_rows = "rows" in inspect.signature(self._spawn).parameters
        self._state: State | None = None
        self._obs: torch.Tensor | None = None  # [B, n] (or [B, n, F]) observation, encoded
        self._make_specs()
        if seed is not None:
            self.set_seed(seed)

    @classmethod
    def _split_options(cls, config, options: dict) -> tuple[Any, dict[str, Any]]:
        """``(task config, run options)`` from a subclass constructor's arguments.

        Task options are the fields of :attr:`Config` (given as ``config``, as keywords, or
        both: keywords win) and are validated by it, so an env built directly and one built
        from ``conf/env/*.yaml`` accept and reject exactly the same values.
        """
        run = {k: options.pop(k, v) for k, v in cls.RUN_OPTIONS.items()}
        fields = {f.name for f in dataclasses.fields(cls.Config)} - {"name"}
        unknown = sorted(set(options) - fields)
        if unknown:
            raise TypeError(
                f"{cls.__name__} got unknown option(s) {unknown}; task options are "
                f"{sorted(fields)}, run options {sorted(cls.RUN_OPTIONS)}"
            )
        config = dataclasses.replace(config if config is not None else cls.Config(), **options)
        return config, run

    @classmethod
    def count_states(cls, config) -> int:
        """``S``, the local states per robot (the rows of a robot's table) of a task config,
        computed without building the env: the constructor and the up-front memory check
        (:mod:`dcm_torchrl.memory`) both take it from here."""
        raise NotImplementedError

    @classmethod
    def count_features(cls, config) -> int:
        """``F``, the features per robot under ``encoding="features"``, without building the env
        (what :attr:`n_features` reads off the spec once built)."""
        raise NotImplementedError(f"{cls.__name__} has no feature encoding")

    # ------------------------------------------------------------------ task hooks
    def _spawn(self, rows: torch.Tensor | None = None) -> State:
        """A fresh start state for every environment (drawn from ``self.rng`` at its clock).

        Must contain ``"waiting"`` ``[B, n]`` and the robots' places: ``"position"``
        ``[B, n, 2]``, or another form that :meth:`_readable` turns into it; ``"step_count"`` is
        added here.

        ``rows`` (optional in a subclass): ``[K]`` indices of the environments that restart;
        then the start states of just those, ``[K, ...]``, equal to rows ``rows`` of the full
        draw (``self.rng.bits(shape, stream, rows=rows)`` draws exactly that; a per-environment
        ``[B]`` tensor is indexed by ``rows``; see :meth:`spawn_size`). Why: eager on a CPU, a
        partial reset then draws, writes and observes the few environments that restart
        instead of all ``B``, so a task that takes ``rows`` also promises that :meth:`_observe`
        (and :meth:`_features`) work on a state of any number of rows. A subclass whose
        ``_spawn`` takes no ``rows`` keeps the reset of every row, as before.
        """
        raise NotImplementedError

    def spawn_size(self, rows: torch.Tensor | None) -> int:
        """How many environments a :meth:`_spawn` of ``rows`` makes (``B`` for None)."""
        return self.num_envs if rows is None else rows.numel()

    def _advance(
        self, state: State, action: torch.Tensor
    ) -> tuple[State, torch.Tensor, torch.Tensor]:
        """Applies the joint ``action [B, n]``; returns ``(next_state, reward [B, n], terminated [B])``.

        Must not modify ``state`` in place.
        """
        raise NotImplementedError

    def _observe(self, state: State) -> torch.Tensor:
        """Local state indices ``[B, n]`` int64."""
        raise NotImplementedError

    def _features(self, state: State) -> torch.Tensor:
        """The same local states as float features ``[B, n, F]`` (``encoding="features"``)."""
        raise NotImplementedError(f"{type(self).__name__} has no feature encoding")

    def _feature_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(low [F], high [F])`` of :meth:`_features`; ``F`` is :attr:`n_features`."""
        raise NotImplementedError(f"{type(self).__name__} has no feature encoding")

    def _extra_specs(self) -> dict:
        """Task-specific root observation specs (leaf specs with shape ``[B, ...]``)."""
        return {}

    def _extra_observations(self, state: State) -> dict[str, torch.Tensor]:
        """The tensors of :meth:`_extra_specs` from a :meth:`_readable` state."""
        return {}

    def _readable(self, state: State) -> State:
        """``state`` as its readers take it: with ``"position"`` ``[B, n, 2]``, what TorchRL's
        tensordicts, pictures, :attr:`state` and dynamic correlation matrices read.

        A task that keeps its robots in another form (the moving target: flat cells, so that
        a step moves them with one gather and no coordinates) adds the coordinates here, on
        demand, so the training step never computes them.
        """
        return state

    def _internal(self, state: State) -> State:
        """The inverse of :meth:`_readable` for a state given to :meth:`set_env_state` (a
        hand-made or an older checkpoint's state may name coordinates the task keeps in
        another form)."""
        return state

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        B, n, dev = self.batch_size, self.n_robots, self.device
        high = torch.tensor([self.height - 1, self.width - 1], device=dev).expand(*B, n, 2)
        self.full_observation_spec = Composite(
            agents=Composite(
                observation=self._observation_spec(),
                waiting=Categorical(2, shape=(*B, n), dtype=torch.bool, device=dev),
                position=Bounded(
                    low=torch.zeros_like(high),
                    high=high,
                    shape=(*B, n, 2),
                    dtype=torch.int64,
                    device=dev,
                ),
                shape=(*B, n),
                device=dev,
            ),
            step_count=Bounded(0, self.max_steps, shape=(*B, 1), dtype=torch.int64, device=dev),
            **self._extra_specs(),
            shape=B,
            device=dev,
        )
        self.full_action_spec = Composite(
            agents=Composite(
                action=Categorical(self.n_actions, shape=(*B, n), dtype=torch.int64, device=dev),
                shape=(*B, n),
                device=dev,
            ),
            shape=B,
            device=dev,
        )
        self.full_reward_spec = Composite(
            agents=Composite(
                reward=Unbounded(shape=(*B, n, 1), device=dev), shape=(*B, n), device=dev
            ),
            shape=B,
            device=dev,
        )
        flag = Categorical(2, shape=(*B, 1), dtype=torch.bool, device=dev)
        self.full_done_spec = Composite(
            done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=B, device=dev
        )

    def _observation_spec(self):
        B, n, dev = self.batch_size, self.n_robots, self.device
        if self.encoding == "index":
            return Categorical(self.n_states, shape=(*B, n), dtype=torch.int64, device=dev)
        low, high = self._feature_bounds()  # [F]
        shape = (*B, n, low.numel())
        return Bounded(
            low=low.to(dev).expand(shape),
            high=high.to(dev).expand(shape),
            shape=shape,
            dtype=torch.float32,
            device=dev,
        )

    @property
    def n_features(self) -> int | None:
        """``F``, the features per robot (None under ``encoding="index"``)."""
        if self.encoding == "index":
            return None
        return self.full_observation_spec["agents", "observation"].shape[-1]

    def _encode(self, state: State) -> torch.Tensor:
        """The observation under :attr:`encoding`: ``[B, n]`` indices or ``[B, n, F]`` features."""
        return self._observe(state) if self.encoding == "index" else self._features(state)

    # ------------------------------------------------------------------ shared state machine
    def _fresh_state(self, rows: torch.Tensor | None = None) -> State:
        state = self._spawn() if rows is None else self._spawn(rows)
        size = self.spawn_size(rows)
        state["step_count"] = torch.zeros(size, dtype=torch.int64, device=self.device)
        return state

    def _transition(self, action: torch.Tensor, with_positions: bool = True) -> Transition:
        """Advances every environment by one joint step (the single source of truth).

        The pre-step observation is the one cached when the state was made (no recomputation).
        ``with_positions``: whether the transition carries ``next_position`` (else None).
        """
        if self._state is None:
            raise RuntimeError(f"{type(self).__name__}: call reset() before stepping")
        if action.is_floating_point() or action.is_complex():  # metadata: free anywhere
            raise TypeError(
                f"{type(self).__name__}: actions are integer move indices, got dtype {action.dtype}"
            )
        if host_read_is_free(self.device):  # eager on a CPU: one pass, no sync, no graph
            self._check_actions(action)
        state = self._state
        observation = self._current_observation()
        next_state, reward, terminated = self._advance(state, action)
        self.rng.advance()  # the step's draws used the clock before this step
        step_count = state["step_count"] + 1
        next_state["step_count"] = step_count
        truncated = (step_count >= self.max_steps) & ~terminated
        next_observation = self._encode(next_state)
        self._state, self._obs = next_state, next_observation
        return Transition(
            observation=observation,
            waiting=state["waiting"],
            action=action,
            reward=reward,
            next_observation=next_observation,
            next_waiting=next_state["waiting"],
            terminated=terminated,
            truncated=truncated,
            next_position=self._readable(next_state)["position"] if with_positions else None,
        )

    def _check_actions(self, action: torch.Tensor) -> None:
        """Refuses an action outside ``[0, n_actions)`` by name: a task's lookup tables (the
        moving target's moves) would read another cell's entry for it, not fail. Made eager on
        a CPU only (elsewhere it would be a sync or a graph break); there a task keeps a bad
        action from reading another cell's entry by clamping it (the moving target: to its
        move table, so that 4 and above stay)."""
        if action.numel() == 0:
            return
        low, high = (int(x) for x in torch.aminmax(action))
        if low < 0 or high >= self.n_actions:
            bad = low if low < 0 else high
            names = grid.ACTION_NAMES if self.n_actions == len(grid.ACTION_NAMES) else ()
            meaning = f" ({', '.join(names)})" if names else ""
            raise ValueError(
                f"{type(self).__name__}: action {bad} is not one of 0..{self.n_actions - 1}"
                f"{meaning}"
            )

    def _current_observation(self) -> torch.Tensor:
        if self._obs is None:
            self._obs = self._encode(self._state)
        return self._obs

    def _reset_where(self, mask: torch.Tensor | None) -> None:
        """Restarts the environments where ``mask [B]`` is True (all of them when ``None``).

        The start states are drawn at the current clock whether or not anything resets, so a
        partial reset every step (the trainer) and one only when something is done (TorchRL)
        give the same episodes. A full reset then moves the clock on, so that two full resets in
        a row start different episodes.
        """
        rows_known = self._spawn_takes_rows and host_read_is_free(self.device)
        if mask is not None and self._state is not None and rows_known:
            # Eager on a CPU the restarting rows are known for free: draw, write and observe
            # only those (the same numbers as below, row for row).
            rows = mask.nonzero().squeeze(-1)  # [K]
            spawn = self._fresh_state(rows)
            observation = self._current_observation()
            self._state = {k: v.index_copy(0, rows, spawn[k]) for k, v in self._state.items()}
            self._obs = observation.index_copy(0, rows, self._encode(spawn))
            return
        spawn = self._fresh_state()
        if mask is None or self._state is None:
            self._state = spawn
            self.rng.advance()
        else:
            self._state = {k: _where_env(mask, spawn[k], v) for k, v in self._state.items()}
        # Observed now, not lazily: the cache is then a tensor at the start of every step,
        # which a compiled step relies on (a None there would be a different graph).
        self._obs = self._encode(self._state)

    def phase_of(self, observation: torch.Tensor) -> torch.Tensor | None:
        """Phase index of each state ``[*B]`` (into :attr:`phase_names`, -1 for none), or None.

        ``observation``: an observation under this env's :attr:`encoding`.
        """
        return None

    def adopt_layout(self, other: MultiRobotGridEnv) -> None:
        """Makes this env's episodes use ``other``'s fixed layout (e.g. the box's cell).

        An evaluation env needs the training env's map but a random stream of its own.
        """

    # ------------------------------------------------------------------ lean path (trainer)
    def step_tensors(self, action: torch.Tensor, with_positions: bool = True) -> Transition:
        """One joint step without tensordicts; see the module docstring.

        ``with_positions=False`` leaves the transition's ``next_position`` None: the trainer asks
        for the robots' coordinates only when its loss reads them (a dynamic correlation
        matrix), because a task may have to compute them (the moving target keeps cells).
        """
        return self._transition(action, with_positions)

    def reset_finished(self, done: torch.Tensor) -> None:
        """Partial reset of the environments where ``done [B]`` is True, without a sync.

        Eager on CPU, a step in which nothing is done skips the reset: reading ``done.any()``
        there is no device sync and costs far less than drawing a start state for every
        environment. It changes no number, because start states depend only on the clock. On
        CUDA that read would be a sync, and in a compiled step a graph break, so both always
        reset "where done".
        """
        if host_read_is_free(self.device) and not bool(done.any()):
            return
        self._reset_where(done)

    def observation(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Current ``(observation [B, n] or [B, n, F], waiting [B, n])``."""
        return self._current_observation(), self._state["waiting"]

    def state_index(self) -> torch.Tensor:
        """Current local state indices ``[B, n]`` under either encoding (what a fixed table,
        such as the reference policy, looks up)."""
        if self.encoding == "index":
            return self._current_observation()
        return self._observe(self._state)

    @property
    def state(self) -> State:
        """The current state tensors, with the robots' ``"position"`` ``[B, n, 2]`` (read-only:
        do not modify; see :meth:`_readable`)."""
        return None if self._state is None else self._readable(self._state)

    # ------------------------------------------------------------------ pictures
    def render(self, env_index: int = 0) -> str | np.ndarray | None:
        """A picture of environment ``env_index`` under :attr:`render_mode`: text (``"ansi"``,
        :func:`~dcm_torchrl.render.scene_text`) or ``uint8 [H_px, W_px, 3]`` (``"rgb_array"``,
        :func:`~dcm_torchrl.render.scene_image`); None, with a warning, without a render mode
        (as gymnasium does)."""
        if self.render_mode is None:
            warnings.warn(
                f"{type(self).__name__}.render() was called without a render_mode; build the env "
                f"with render_mode= one of {list(RENDER_MODES)}",
                stacklevel=2,
            )
            return None
        scene = self.scene(env_index)
        return scene_text(scene) if self.render_mode == "ansi" else scene_image(scene)

    def scene(self, env_index: int = 0) -> Scene:
        """What a picture of environment ``env_index`` shows: the robots (with what they do,
        :meth:`_robot_status`), the step, and the task's part (:meth:`_scene_parts`)."""
        if self._state is None:
            raise RuntimeError(f"{type(self).__name__}: call reset() before render()")
        state = self._readable(self._state)
        cells = state["position"][env_index].tolist()  # [n][2]
        status = self._robot_status(state, env_index)
        return Scene(
            height=self.height,
            width=self.width,
            robots=tuple(SceneRobot((r, c), s) for (r, c), s in zip(cells, status, strict=True)),
            step=int(state["step_count"][env_index]),
            max_steps=self.max_steps,
            **self._scene_parts(state, env_index),
        )

    def _robot_status(self, state: State, env_index: int) -> list[str | None]:
        """What each robot of environment ``env_index`` does, None while it searches."""
        waiting = state["waiting"][env_index].tolist()  # [n]
        return [self.waiting_status if w else None for w in waiting]

    def _scene_parts(self, state: State, env_index: int) -> dict[str, Any]:
        """The task's part of :meth:`scene`: ``items``, ``walls``, ``landmarks`` (see
        :class:`~dcm_torchrl.render.Scene`)."""
        return {}

    # ------------------------------------------------------------------ TorchRL overrides
    def _observation_td(self) -> TensorDict:
        state = self._readable(self._state)
        agents = TensorDict(
            {
                "observation": self._current_observation(),
                "waiting": state["waiting"],
                "position": state["position"],
            },
            batch_size=(*self.batch_size, self.n_robots),
            device=self.device,
        )
        return TensorDict(
            {
                "agents": agents,
                "step_count": state["step_count"].unsqueeze(-1),
                **self._extra_observations(state),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():  # noqa: SIM118 (TensorDict)
            mask = tensordict.get("_reset").reshape(self.batch_size)
        self._reset_where(mask)
        out = self._observation_td()
        zeros = torch.zeros(*self.batch_size, 1, dtype=torch.bool, device=self.device)
        out.update({"done": zeros, "terminated": zeros.clone(), "truncated": zeros.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        t = self._transition(tensordict.get(("agents", "action")), with_positions=False)
        out = self._observation_td()
        out.set(("agents", "reward"), t.reward.unsqueeze(-1))
        out.set("terminated", t.terminated.unsqueeze(-1))
        out.set("truncated", t.truncated.unsqueeze(-1))
        out.set("done", (t.terminated | t.truncated).unsqueeze(-1))
        return out

    def _set_seed(self, seed: int | None) -> None:
        """Run ``r`` gets seed ``seed + r`` (see :meth:`set_run_seeds`)."""
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self.set_run_seeds(run_seeds(seed, self.n_runs))

    def set_run_seeds(self, seeds: list[int]) -> None:
        """Gives run ``r`` the random streams of a run seeded ``seeds[r]``, restarting the clock.

        Environment ``e`` of run ``r`` then draws exactly what environment ``e`` of a
        single-run env seeded ``seeds[r]`` draws.
        """
        if len(seeds) != self.n_runs:
            raise ValueError(f"need {self.n_runs} run seeds, got {len(seeds)}")
        self.run_seeds = [int(s) for s in seeds]
        self.rng = CounterRNG(env_keys(self.run_seeds, self.envs_per_run, device=self.device))

    def run_view(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, ...]`` -> ``[R, E, ...]``: environments grouped by run."""
        return x.view(self.n_runs, self.envs_per_run, *x.shape[1:])

    # ------------------------------------------------------------------ checkpointing
    def get_env_state(self) -> dict:
        """Everything needed to continue exactly: state tensors and the RNG (keys, clock)."""
        return {
            "state": None
            if self._state is None
            else {k: v.clone() for k, v in self._state.items()},
            "rng": self.rng.get_state(),
        }

    def set_env_state(self, saved: dict) -> None:
        """Restores :meth:`get_env_state`'s output."""
        state = saved["state"]
        if state is not None:
            state = self._internal({k: v.to(self.device) for k, v in state.items()})
        self._state = state
        self._obs = None if state is None else self._encode(self._state)
        self.rng.set_state(saved["rng"])
