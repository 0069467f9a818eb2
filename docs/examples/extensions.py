"""An environment, an algorithm and a correlation matrix of your own (docs/extending.md).

Importing this module registers all three; train with them from a script that imports it
before it hands over to train.py's entry point::

    python docs/examples/train_with_extensions.py env=rendezvous robots=3
    python docs/examples/train_with_extensions.py algo.correlation=ring robots=4
    python docs/examples/train_with_extensions.py algo=team_iql robots=4

``tests/test_extending.py`` checks each part; ``tests/test_docs.py`` runs the commands.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from dcm_torchrl.algorithms import make_learner
from dcm_torchrl.checks import check_at_least
from dcm_torchrl.compose import register_algorithm, register_env
from dcm_torchrl.config import IQLConfig
from dcm_torchrl.envs import grid
from dcm_torchrl.envs.base import GridTaskConfig, MultiRobotGridEnv, State
from dcm_torchrl.objectives import MultiRobotTDLoss, register_correlation


# ---------------------------------------------------------------------- 1. an environment
@dataclass
class RendezvousConfig(GridTaskConfig):
    """``env=rendezvous``: the task's options, validated here (and by ``env.*=`` overrides)."""

    name: str = "rendezvous"
    grid_size: int = 5
    meet_reward: float = 50.0  # every robot's reward when the team stands on one cell

    def __post_init__(self):
        super().__post_init__()
        check_at_least("env.grid_size", self.grid_size, 2)


class RendezvousEnv(MultiRobotGridEnv):
    """The robots meet: the episode ends when all of them stand on one cell.

    Robot ``i`` sees the offset to robot ``i + 1`` (mod ``n``), ``(2 G - 1)^2`` local states;
    every move costs ``step_reward``, a move off the grid ``bump_reward``, and the step on which
    they meet pays everyone ``meet_reward``. No robot ever waits.
    """

    Config = RendezvousConfig
    success_name = "meetings"  # the metric: meetings_per_1000_steps

    def __init__(self, config: RendezvousConfig | None = None, **options):
        config, run = self._split_options(config, options)
        self.config = config
        self.grid_size = config.grid_size
        super().__init__(
            height=config.grid_size,
            width=config.grid_size,
            n_states=self.count_states(config),
            max_steps=config.max_steps,
            encoding=config.encoding,
            render_mode=config.render_mode,
            **run,
        )

    @classmethod
    def count_states(cls, config: RendezvousConfig) -> int:
        return (2 * config.grid_size - 1) ** 2

    def _spawn(self) -> State:
        B, n, G = self.num_envs, self.n_robots, self.grid_size
        cell = self.rng.randint(G * G, (n,), self.STREAM_SPAWN)  # [B, n] one draw per robot
        return {
            "position": grid.cell_position(cell, G),  # [B, n, 2]
            "waiting": torch.zeros(B, n, dtype=torch.bool, device=self.device),  # [B, n]
        }

    def _advance(self, state: State, action: torch.Tensor):
        G = self.grid_size
        position, bumped = grid.move(state["position"], action, self.move_table, G, G)
        reward = torch.where(bumped, self.config.bump_reward, self.config.step_reward)  # [B, n]
        met = grid.same_cell(position, position[:, :1]).all(-1)  # [B] all on robot 0's cell
        reward = reward + self.config.meet_reward * met.unsqueeze(-1)  # [B, n]
        return {"position": position, "waiting": state["waiting"]}, reward, met

    def _observe(self, state: State) -> torch.Tensor:
        G, position = self.grid_size, state["position"]
        offset = position.roll(-1, dims=1) - position + (G - 1)  # [B, n, 2] in [0, 2G - 2]
        return offset[..., 0] * (2 * G - 1) + offset[..., 1]  # [B, n]


register_env(RendezvousEnv)


# ------------------------------------------------------------------------ 2. an algorithm
@dataclass
class TeamIQLConfig(IQLConfig):
    """``algo=team_iql``: IQL's options (alpha, gamma, exploration, ...), another name."""

    name: str = "team_iql"


class TeamRewardLoss(MultiRobotTDLoss):
    """Independent learners on the team's reward: ``y_i = mean_j R_j + gamma V_i(s'_i)``.

    Each robot bootstraps on its own value, as in IQL, but is paid what the team earns, so a
    robot learns from a teammate's success (and pays for its bumps).
    """

    def td_error(self, q_taken, next_q, reward, terminated, waiting, next_position=None):
        reward, acting, update = self._waiting_rules(reward, waiting)  # [B, n] each
        team = reward.mean(-1, keepdim=True).expand_as(reward)  # mean_j R_j   [B, n]
        V = next_q.detach().amax(-1)  # V_i(s'_i)   [B, n]
        not_done = (~terminated).unsqueeze(-1).to(reward.dtype)  # [B, 1]
        y = team + self.gamma * not_done * V  # [B, n]
        return y - q_taken, update


def build_team_iql(cfg: TeamIQLConfig, env, seed, dtype=None, q=None):
    return make_learner(cfg, env, seed, TeamRewardLoss, dtype=dtype, q=q)


register_algorithm("team_iql", TeamIQLConfig, build_team_iql)


# -------------------------------------------------------------- 3. a correlation matrix
def ring(n: int, self_weight: float, dtype=None) -> torch.Tensor:
    """``algo.correlation=ring``: robot i mixes its own value (weight ``self_weight``) with its
    two neighbours' on a ring of robot ids, ``f [n, n]``, each row summing to 1."""
    eye = torch.eye(n, dtype=dtype)
    if n == 1:
        return eye
    neighbours = eye.roll(1, dims=1) + eye.roll(-1, dims=1)  # 2 on each row (1 + 1 if n == 2)
    return self_weight * eye + (1 - self_weight) * neighbours / neighbours.sum(-1, keepdim=True)


register_correlation("ring", ring)
