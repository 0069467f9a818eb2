"""Rules, specs, resets and seeding of the moving-target environment."""

from __future__ import annotations

import pytest
import torch
from helpers import actions, place
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from dcm_torchrl.envs import MovingTargetEnv

UP, DOWN, LEFT, RIGHT = range(4)


@pytest.mark.parametrize("n", [1, 2, 4, 8, 32])
@pytest.mark.parametrize("observation", ["relative", "absolute"])
def test_check_env_specs(n, observation):
    env = MovingTargetEnv(n_robots=n, num_envs=3, observation=observation, seed=0)
    check_env_specs(env)


def test_keys_and_shapes():
    env = MovingTargetEnv(n_robots=3, num_envs=5, seed=0)
    td = env.rollout(4)
    assert td["agents", "observation"].shape == (5, 4, 3)
    assert td["agents", "observation"].dtype == torch.int64
    assert td["agents", "action"].shape == (5, 4, 3)
    assert td["next", "agents", "reward"].shape == (5, 4, 3, 1)
    assert td["next", "agents", "waiting"].dtype == torch.bool
    assert td["next", "done"].shape == (5, 4, 1)
    assert env.n_states == 362 and env.holding_state == 361
    assert MovingTargetEnv(n_robots=1, observation="absolute").n_states == 10_001


def test_move_and_step_reward():
    env = MovingTargetEnv(n_robots=4, target_moves=False, seed=0)
    env.reset()
    place(env, [[5, 5], [5, 5], [5, 5], [5, 5]], target=[0, 9])
    t = env.step_tensors(actions(UP, DOWN, LEFT, RIGHT))
    assert env.state["position"][0].tolist() == [[4, 5], [6, 5], [5, 4], [5, 6]]
    assert t.reward[0].tolist() == [-1.0] * 4
    assert not t.terminated.any() and not t.truncated.any()


@pytest.mark.parametrize("walls", [False, True])
def test_the_move_lookup_is_grid_move_on_every_cell_and_move(walls):
    """``grid.MoveLookup`` (what the env steps with) against ``grid.move`` (the rule): every
    cell and move of a non-square grid, with and without walls, in a batch of any shape."""
    from dcm_torchrl.envs import grid

    H, W = 3, 4
    wall = torch.zeros(H * W, dtype=torch.bool)
    if walls:
        wall[[1, 6, 11]] = True
    table = grid.deltas()
    lookup = grid.MoveLookup(H, W, table, wall if walls else None)
    cells = grid.cell_position(torch.arange(H * W), W)  # [C, 2]
    position = cells.repeat_interleave(5, 0).view(H * W, 5, 2)  # [C, 5, 2] every (cell, move)
    action = torch.arange(5).repeat(H * W, 1)  # [C, 5]
    expected = grid.move(position, action, table, H, W, wall if walls else None)
    got = lookup(position, action)
    for a, b in zip(got, expected, strict=True):
        assert torch.equal(a, b) and a.dtype == b.dtype
    assert (
        expected[1].any() and not expected[1][~wall, 4].any()
    )  # blocked; stay never is (off walls)


def test_boundary_bump_stays_with_penalty():
    env = MovingTargetEnv(n_robots=4, target_moves=False, seed=0)
    env.reset()
    place(env, [[0, 3], [9, 3], [3, 0], [3, 9]], target=[5, 5])
    t = env.step_tensors(actions(UP, DOWN, LEFT, RIGHT))
    assert env.state["position"][0].tolist() == [[0, 3], [9, 3], [3, 0], [3, 9]]
    assert t.reward[0].tolist() == [-90.0] * 4


def test_grab_then_hold():
    env = MovingTargetEnv(n_robots=2, target_moves=False, seed=0)
    env.reset()
    place(env, [[4, 4], [0, 0]], target=[4, 5])
    t = env.step_tensors(actions(RIGHT, DOWN))
    assert t.reward[0].tolist() == [179.0, -1.0]  # +180 on top of the move's -1
    assert t.next_waiting[0].tolist() == [True, False]
    assert t.next_observation[0, 0] == env.holding_state
    # A holder's action is ignored and it earns nothing.
    t = env.step_tensors(actions(UP, DOWN))
    assert env.state["position"][0, 0].tolist() == [4, 5]
    assert t.reward[0, 0] == 0.0 and t.waiting[0, 0]


def test_held_target_does_not_move():
    env = MovingTargetEnv(n_robots=2, num_envs=64, seed=1)
    env.reset()
    place(env, [[4, 5], [0, 0]], target=[4, 5], waiting=[True, False])
    for _ in range(20):
        env.step_tensors(actions(UP, UP, num_envs=64))
        assert (env.state["target"] == torch.tensor([4, 5])).all()


def test_free_target_moves_uniformly_among_stay_and_four_moves():
    B = 20_000
    env = MovingTargetEnv(n_robots=1, num_envs=B, seed=2)
    env.reset()
    place(env, [[0, 0]], target=[5, 5])
    env.step_tensors(actions(UP, num_envs=B))  # robot bumps; the target moves once
    delta = env.state["target"] - torch.tensor([5, 5])
    assert (delta.abs().sum(-1) <= 1).all()
    counts = torch.stack(
        [
            (delta == torch.tensor(d)).all(-1).sum()
            for d in [(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)]
        ]
    )
    assert counts.sum() == B
    assert ((counts.float() / B - 0.2).abs() < 0.02).all(), counts


def test_target_off_grid_means_stay():
    B = 4000
    env = MovingTargetEnv(n_robots=1, num_envs=B, seed=3)
    env.reset()
    place(env, [[9, 9]], target=[0, 0])
    env.step_tensors(actions(DOWN, num_envs=B))
    target = env.state["target"]
    assert (target >= 0).all()
    stayed = (target == 0).all(-1).float().mean()
    assert abs(stayed - 0.6) < 0.05  # stay, up (blocked) and left (blocked): 3 of 5


def test_target_moving_onto_robot_is_grabbed():
    B = 4000
    env = MovingTargetEnv(n_robots=1, num_envs=B, seed=4)
    env.reset()
    # The robot bumps into the top wall at (0, 5); the target at (1, 5) moves up onto it w.p. 1/5.
    place(env, [[0, 5]], target=[1, 5])
    t = env.step_tensors(actions(UP, num_envs=B))
    caught = (env.state["target"] == torch.tensor([0, 5])).all(-1)
    assert torch.equal(t.next_waiting[:, 0], caught)
    assert torch.equal(t.terminated, caught)
    assert (t.reward[caught, 0] == 90.0).all()  # -90 bump + 180 grab
    assert (t.reward[~caught, 0] == -90.0).all()
    assert abs(caught.float().mean() - 0.2) < 0.03


def test_capture_terminates_when_everyone_holds():
    env = MovingTargetEnv(n_robots=3, target_moves=False, seed=0)
    env.reset()
    place(env, [[4, 5], [4, 4], [3, 5]], target=[4, 5], waiting=[True, False, False])
    t = env.step_tensors(actions(UP, RIGHT, UP))  # robot 1 grabs, robot 2 moves away
    assert t.next_waiting[0].tolist() == [True, True, False] and not t.terminated.any()
    t = env.step_tensors(actions(UP, UP, DOWN))
    assert not t.terminated.any()
    t = env.step_tensors(actions(UP, UP, DOWN))  # robot 2 reaches the target
    assert t.terminated.all() and t.reward[0].tolist() == [0.0, 0.0, 179.0]
    t2 = env.rollout(1)  # TorchRL view of a capture
    assert t2["next", "terminated"].dtype == torch.bool


def test_truncation_at_max_steps():
    env = MovingTargetEnv(n_robots=1, num_envs=2, max_steps=3, target_moves=False, seed=0)
    env.reset()
    place(env, [[0, 0]], target=[9, 9])
    flags = [env.step_tensors(actions(UP, num_envs=2)).truncated.tolist() for _ in range(3)]
    assert flags == [[False, False], [False, False], [True, True]]


def test_partial_reset_touches_only_masked_envs():
    env = MovingTargetEnv(n_robots=2, num_envs=6, seed=5)
    env.reset()
    env.step_tensors(torch.zeros(6, 2, dtype=torch.int64))
    before = {k: v.clone() for k, v in env.state.items()}
    mask = torch.tensor([True, False, True, False, False, True])
    td = TensorDict({"_reset": mask.unsqueeze(-1)}, batch_size=[6])
    out = env.reset(td)
    after = env.state
    for key in before:
        assert torch.equal(after[key][~mask], before[key][~mask]), key
    assert (after["step_count"][mask] == 0).all()
    assert torch.equal(out["agents", "position"][mask], after["position"][mask])


def test_reset_never_puts_target_on_a_robot():
    env = MovingTargetEnv(n_robots=8, num_envs=5000, seed=6)
    env.reset()
    for _ in range(3):
        on = (env.state["position"] == env.state["target"].unsqueeze(1)).all(-1)
        assert not on.any()
        env.step_tensors(torch.zeros(5000, 8, dtype=torch.int64))
        env.reset_finished(torch.ones(5000, dtype=torch.bool))
    # Each robot's start cell is (close to) uniform over the 100 cells.
    spawn = env._readable(env._fresh_state())["position"]  # the start states a reset now uses
    cells = spawn[:, 0, 0] * 10 + spawn[:, 0, 1]
    assert torch.bincount(cells, minlength=100).min() > 20


def test_seeding_reproduces_and_differs():
    def rollout(seed):
        env = MovingTargetEnv(n_robots=2, num_envs=4, seed=seed)
        torch.manual_seed(0)  # rollout's random actions come from the global generator
        return env.rollout(50, break_when_any_done=False)

    a, b, c = rollout(7), rollout(7), rollout(8)
    assert torch.equal(a["next", "agents", "observation"], b["next", "agents", "observation"])
    assert not torch.equal(a["next", "agents", "observation"], c["next", "agents", "observation"])


def test_env_state_round_trip_continues_exactly():
    env = MovingTargetEnv(n_robots=2, num_envs=8, seed=10)
    env.reset()
    acts = torch.randint(0, 4, (40, 8, 2), generator=torch.Generator().manual_seed(1))
    for k in range(10):
        t = env.step_tensors(acts[k])
        env.reset_finished(t.terminated | t.truncated)
    saved = env.get_env_state()
    first = [env.step_tensors(acts[k]).next_observation for k in range(10, 20)]
    env.set_env_state(saved)
    again = [env.step_tensors(acts[k]).next_observation for k in range(10, 20)]
    assert all(torch.equal(x, y) for x, y in zip(first, again, strict=True))


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(1, 5),
    grid_size=st.integers(2, 6),
    seed=st.integers(0, 2**31 - 1),
    steps=st.integers(1, 60),
)
def test_invariants_under_random_actions(n, grid_size, seed, steps):
    env = MovingTargetEnv(n_robots=n, num_envs=8, grid_size=grid_size, max_steps=25, seed=seed)
    env.reset()
    gen = torch.Generator().manual_seed(seed)
    allowed_searching = {-1.0, -90.0, 179.0, 90.0}
    for _ in range(steps):
        before = {k: v.clone() for k, v in env.state.items()}
        t = env.step_tensors(torch.randint(0, 4, (8, n), generator=gen))
        state = env.state
        pos = state["position"]
        assert ((pos >= 0) & (pos < grid_size)).all()
        assert ((state["target"] >= 0) & (state["target"] < grid_size)).all()
        # Holders never move, earn nothing, and stay holders; searchers never stand on the target.
        held = before["waiting"]
        assert torch.equal(pos[held], before["position"][held])
        assert (t.reward[held] == 0).all() and state["waiting"][held].all()
        assert set(t.reward[~held].tolist()) <= allowed_searching
        on_target = (pos == state["target"].unsqueeze(1)).all(-1)
        assert torch.equal(on_target, state["waiting"])
        # The holding state is used by holders and by nobody else.
        assert torch.equal(t.next_observation == env.holding_state, t.next_waiting)
        assert torch.equal(t.terminated, state["waiting"].all(-1))
        env.reset_finished(t.terminated | t.truncated)


def test_cells_inside_coordinates_outside():
    """The env keeps flat cells; ``env.state``, the tensordicts and ``set_env_state`` speak
    coordinates as well, and a state given either way continues the same."""
    from dcm_torchrl.envs import grid

    env = MovingTargetEnv(n_robots=3, num_envs=6, grid_size=5, seed=3)
    env.reset()
    acts = torch.randint(0, 4, (30, 6, 3), generator=torch.Generator().manual_seed(0))
    for k in range(12):
        t = env.step_tensors(acts[k])
        env.reset_finished(t.terminated | t.truncated)
    inside, state = env._state, env.state
    assert set(inside) == {"cell", "target_cell", "waiting", "step_count"}
    assert torch.equal(state["position"], grid.cell_position(inside["cell"], 5))
    assert torch.equal(state["target"], grid.cell_position(inside["target_cell"], 5))
    td = env._observation_td()
    assert torch.equal(td["agents", "position"], state["position"])
    assert torch.equal(td["target_position"], state["target"])

    saved = env.get_env_state()
    assert set(saved["state"]) == set(inside)  # checkpoints keep the cells
    as_coordinates = {
        **saved,
        "state": {
            k: v for k, v in state.items() if k in ("position", "target", "waiting", "step_count")
        },
    }
    runs = []
    for form in (saved, as_coordinates):
        env.set_env_state(form)
        runs.append([env.step_tensors(acts[k]) for k in range(12, 20)])
    for a, b in zip(*runs, strict=True):
        for x, y in zip(a, b, strict=True):
            assert torch.equal(x, y)


def test_a_transition_without_positions_is_the_same_transition():
    env = MovingTargetEnv(n_robots=4, num_envs=16, seed=2)
    env.reset()
    action = torch.randint(0, 4, (16, 4), generator=torch.Generator().manual_seed(5))
    saved = env.get_env_state()
    with_positions = env.step_tensors(action)
    assert torch.equal(with_positions.next_position, env.state["position"])
    env.set_env_state(saved)
    without = env.step_tensors(action, with_positions=False)
    assert without.next_position is None
    assert all(torch.equal(x, y) for x, y in zip(with_positions[:-1], without[:-1], strict=True))


@pytest.mark.parametrize("observation", ["relative", "absolute"])
def test_the_observation_table_is_the_formula(observation):
    """A grid over ``OBSERVATION_TABLE_CELLS`` computes its observations instead of tabling
    them: both ways give the same index for every state (here on one small grid)."""
    env = MovingTargetEnv(n_robots=3, num_envs=64, grid_size=5, observation=observation, seed=1)
    env.reset()
    acts = torch.randint(0, 4, (20, 64, 3), generator=torch.Generator().manual_seed(2))
    for k in range(20):
        t = env.step_tensors(acts[k])
        table = env.observation_table
        env.observation_table = None
        assert torch.equal(env._observe(env._state), t.next_observation)
        env.observation_table = table
        env.reset_finished(t.terminated | t.truncated)
    big = MovingTargetEnv(n_robots=2, num_envs=2, grid_size=33, seed=0)
    assert big.observation_table is None
    check_env_specs(big)


def test_cells_and_coordinates_that_disagree_are_refused():
    env = MovingTargetEnv(n_robots=2, num_envs=3, seed=0)
    env.reset()
    state = {k: v.clone() for k, v in env.state.items()}  # cells and coordinates
    state["position"][0, 0] = (state["position"][0, 0] + 1) % 10  # moved by hand
    with pytest.raises(ValueError, match="'position' and 'cell' name different cells"):
        env.set_env_state({"state": state, "rng": env.rng.get_state()})
    del state["cell"]  # coordinates alone: taken as given
    env.set_env_state({"state": state, "rng": env.rng.get_state()})
    assert torch.equal(env.state["position"], state["position"])
    with pytest.raises(ValueError, match=r"flat cells shaped like the actions \(3, 2\)"):
        env.move_lookup.key(state["position"], torch.zeros(3, 2, dtype=torch.int64))
