"""TorchRL's QValueModule / EGreedyModule on the package's envs (q_value_actor), and one greedy
semantics: the argmax, ties broken uniformly at random, through every greedy path."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictSequential
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import EGreedyModule, QValueModule

from dcm_torchrl.envs import BoxPushingEnv, MovingTargetEnv
from dcm_torchrl.evaluation import GreedyEvaluator
from dcm_torchrl.modules import (
    BoltzmannPolicy,
    EpsilonGreedyPolicy,
    QTable,
    q_value_actor,
    q_value_module,
)

E, STEPS = 64, 50  # 64 envs x 2 robots x 50 steps = 6400 greedy actions per path


def tied_table(env) -> QTable:
    """Every state's best actions are 1 (down) and 3 (right), tied; 0 and 2 are worse."""
    table = QTable(env.n_robots, env.n_states, env.n_actions)
    table.table.data[..., 1] = table.table.data[..., 3] = 1.0
    return table


def frequencies(actions: torch.Tensor) -> list[float]:
    return (torch.bincount(actions.flatten(), minlength=4) / actions.numel()).tolist()


def deterministic_rollout(env, policy) -> torch.Tensor:
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return env.rollout(STEPS, policy, break_when_any_done=False)["agents", "action"]


def evaluator_actions(env, table) -> torch.Tensor:
    """The actions the greedy evaluation plays (its default policy), as the env receives them."""
    played, step = [], env.step_tensors
    env.step_tensors = lambda action, **kw: played.append(action) or step(action, **kw)
    GreedyEvaluator(env, seed=0).evaluate(table, STEPS)
    return torch.stack(played[:STEPS])


def test_every_greedy_path_breaks_ties_the_same_way():
    env = MovingTargetEnv(n_robots=2, num_envs=E, seed=0)
    table = tied_table(env)
    paths = {
        "evaluator": evaluator_actions(env, table),
        "q_value_actor": deterministic_rollout(env, q_value_actor(table, env)),
        **{
            f"{type(p).__name__} greedy": deterministic_rollout(
                env, TensorDictSequential(q_value_module(table), p)
            )
            for p in (BoltzmannPolicy(seed=0), EpsilonGreedyPolicy(epsilon=1.0, seed=0))
        },
    }
    for name, actions in paths.items():
        up, down, left, right = frequencies(actions)
        assert up == left == 0.0, name  # only the maxima
        assert abs(down - 0.5) < 0.03, (name, down)  # 5 standard deviations
    # TorchRL's own QValueModule takes the first maximum: down, always.
    first = deterministic_rollout(env, q_value_actor(table, env, ties="first"))
    assert frequencies(first)[1] == 1.0


def test_greedy_ties_are_seeded_and_leave_the_exploration_stream_alone():
    env = MovingTargetEnv(n_robots=2, num_envs=4, seed=0)
    table = tied_table(env)
    a = deterministic_rollout(env, q_value_actor(table, env, seed=3))
    assert torch.equal(a, deterministic_rollout(env, q_value_actor(table, env, seed=3)))
    assert not torch.equal(a, deterministic_rollout(env, q_value_actor(table, env, seed=4)))
    policy = BoltzmannPolicy(seed=0)
    deterministic_rollout(env, TensorDictSequential(q_value_module(table), policy))
    assert policy.rng.counter == 0 and policy.greedy.rng.counter == STEPS


@pytest.mark.parametrize("env_class", [MovingTargetEnv, BoxPushingEnv])
def test_torchrl_q_value_and_egreedy_modules_roll_out_the_env(env_class):
    env = env_class(n_robots=2, num_envs=4, seed=0)
    table = tied_table(env)
    explore = EGreedyModule(env.full_action_spec_unbatched, eps_init=0.5, action_key=env.action_key)
    for actor in (q_value_actor(table, env), q_value_actor(table, env, ties="first")):
        td = env.rollout(20, TensorDictSequential(actor, explore), break_when_any_done=False)
        assert td["agents", "action"].shape == (4, 20, 2)
        assert td["agents", "chosen_action_value"].shape == (4, 20, 2, 1)
        assert set(td["agents", "action"].unique().tolist()) == {0, 1, 2, 3}  # it explores
    # What q_value_actor builds, by hand: TorchRL's module with the env's Composite and keys.
    stock = QValueModule(
        spec=env.full_action_spec_unbatched,
        action_value_key=("agents", "action_value"),
        out_keys=[env.action_key, ("agents", "action_value"), ("agents", "chosen_action_value")],
    )
    td = env.rollout(5, TensorDictSequential(q_value_module(table), stock))
    assert (td["agents", "action"] == 1).all()
