"""Rules of the box search-and-push environment on small hand-drawn maps."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from dcm_torchrl.envs import BoxPushingEnv
from dcm_torchrl.envs.layout import box_candidates, parse_layout

UP, DOWN, LEFT, RIGHT = range(4)

# (0,0)=S, wall at (0,3) and (2,1), E at (2,3).
SMALL = """
S..#
....
.#.E
"""


def make(n=2, num_envs=1, **kwargs):
    env = BoxPushingEnv(n_robots=n, num_envs=num_envs, layout=SMALL, seed=0, **kwargs)
    env.reset()
    return env


def place(env, position, box, found=None):
    B, n = env.num_envs, env.n_robots
    position = torch.as_tensor(position).expand(B, n, 2).clone()
    box = torch.as_tensor(box).expand(B, 2).clone()
    found = (
        torch.zeros(B, n, dtype=torch.bool)
        if found is None
        else torch.as_tensor(found).expand(B, n).clone()
    )
    waiting = found & ~found.all(-1, keepdim=True)
    env.set_env_state(
        {
            "state": {
                "position": position,
                "box": box,
                "box_home": box[:, 0] * env.width + box[:, 1],
                "waiting": waiting,
                "found": found,
                "step_count": torch.zeros(B, dtype=torch.int64),
            },
            "rng": env.rng.get_state(),
        }
    )


def act(*a):
    return torch.tensor([list(a)])


@pytest.mark.parametrize("n", [1, 2, 4, 8, 32])
def test_check_env_specs(n):
    check_env_specs(BoxPushingEnv(n_robots=n, num_envs=3, seed=0))


@pytest.mark.parametrize(
    "layout, message",
    [
        ("", "layout is empty"),
        ("S..\n..\n..E", "row 1 has 2 cells"),
        ("S.x\n..E", "row 0 has ['x']"),
        ("...\n..E", "exactly one 'S'"),
        ("S.E\n..E", "exactly one 'E' (exit), found 2"),
        ("SE", "no cell for the box"),
        ("S#.\n##.\n..E", "no cell for the box"),
    ],
)
def test_bad_maps_are_rejected(layout, message):
    with pytest.raises(ValueError) as err:
        box_candidates(parse_layout(layout))
    assert message in str(err.value)


def test_map_parsing():
    m = parse_layout(SMALL)
    assert (m.height, m.width, m.start, m.exit) == (3, 4, 0, 11)
    assert m.walls.nonzero().squeeze(-1).tolist() == [3, 9]
    assert m.render() == "S..#\n....\n.#.E"


def test_everyone_starts_on_s_and_the_box_on_a_valid_cell():
    env = make(n=3, num_envs=5)
    assert (env.state["position"] == 0).all()
    assert env.box_home() in box_candidates(env.map).tolist()
    assert (env.state["box_home"] == env.box_home()).all()  # one box for the batch


def test_bump_into_edge_and_wall():
    env = make()
    place(env, [[0, 0], [0, 2]], box=[1, 3])
    t = env.step_tensors(act(UP, RIGHT))  # edge; wall at (0, 3)
    assert env.state["position"][0].tolist() == [[0, 0], [0, 2]]
    assert t.reward[0].tolist() == [-90.0, -90.0]
    t = env.step_tensors(act(DOWN, DOWN))
    assert env.state["position"][0].tolist() == [[1, 0], [1, 2]] and t.reward[0].tolist() == [
        -1.0,
        -1.0,
    ]


def test_find_and_wait():
    env = make()
    place(env, [[0, 0], [0, 2]], box=[1, 2])
    t = env.step_tensors(act(RIGHT, DOWN))
    assert t.reward[0].tolist() == [-1.0, 179.0]
    assert t.next_waiting[0].tolist() == [False, True]
    assert t.next_observation[0, 1] == env.waiting_state
    t = env.step_tensors(act(DOWN, LEFT))  # the waiting robot's LEFT is ignored
    assert env.state["position"][0].tolist() == [[1, 1], [1, 2]]
    assert t.reward[0].tolist() == [-1.0, 0.0] and t.waiting[0].tolist() == [False, True]


def test_last_robot_to_find_starts_the_push_phase():
    env = make()
    place(env, [[1, 1], [1, 2]], box=[1, 2], found=[False, True])
    t = env.step_tensors(act(RIGHT, UP))
    assert t.reward[0].tolist() == [179.0, 0.0]
    assert not t.next_waiting.any()
    push_state = env.n_cells + 1 * env.width + 2
    assert t.next_observation[0].tolist() == [push_state, push_state]
    assert env.phase_of(t.next_observation)[0].tolist() == [1, 1]


def test_disagree_blocked_push_and_exit():
    env = make()
    place(env, [[1, 2], [1, 2]], box=[1, 2], found=[True, True])
    t = env.step_tensors(act(RIGHT, DOWN))  # disagree
    assert t.reward[0].tolist() == [-90.0, -90.0] and env.state["box"][0].tolist() == [1, 2]
    t = env.step_tensors(act(DOWN, DOWN))  # (2, 2) is free: box moves, robots follow
    assert t.reward[0].tolist() == [-1.0, -1.0] and env.state["box"][0].tolist() == [2, 2]
    assert env.state["position"][0].tolist() == [[2, 2], [2, 2]]
    t = env.step_tensors(act(DOWN, DOWN))  # off the grid: blocked
    assert t.reward[0].tolist() == [-90.0, -90.0] and env.state["box"][0].tolist() == [2, 2]
    t = env.step_tensors(act(LEFT, LEFT))  # wall at (2, 1): blocked
    assert t.reward[0].tolist() == [-90.0, -90.0] and not t.terminated.any()
    t = env.step_tensors(act(RIGHT, RIGHT))  # onto E
    assert t.reward[0].tolist() == [180.0, 180.0] and t.terminated.all()


def test_single_robot_pushes_alone():
    env = make(n=1)
    place(env, [[1, 2]], box=[1, 3], found=[False])
    t = env.step_tensors(act(RIGHT))  # finds the box: push phase at once
    assert t.next_observation[0, 0] == env.n_cells + 7 and not t.next_waiting.any()
    t = env.step_tensors(act(DOWN))
    assert t.terminated.all() and t.reward[0, 0] == 180.0


def test_truncation():
    env = make(max_steps=2)
    place(env, [[0, 0], [0, 0]], box=[1, 3])
    assert [env.step_tensors(act(UP, UP)).truncated.item() for _ in range(2)] == [False, True]


def test_partial_reset_and_box_kept_across_episodes():
    env = make(num_envs=4)
    home = env.box_home()
    acts = torch.randint(0, 4, (50, 4, 2), generator=torch.Generator().manual_seed(0))
    for k in range(50):
        t = env.step_tensors(acts[k])
        env.reset_finished(t.terminated | t.truncated)
    before = {k: v.clone() for k, v in env.state.items()}
    mask = torch.tensor([True, False, True, False])
    env.reset(TensorDict({"_reset": mask.unsqueeze(-1)}, batch_size=[4]))
    for key, value in env.state.items():
        assert torch.equal(value[~mask], before[key][~mask]), key
    assert (env.state["position"][mask] == 0).all() and (env.state["box_home"] == home).all()
    box = env.state["box"][mask]
    assert (box[:, 0] * env.width + box[:, 1] == home).all()


def test_redraw_box_every_episode():
    env = BoxPushingEnv(n_robots=1, num_envs=200, seed=1, redraw_box=True)
    env.reset()
    assert env.state["box_home"].unique().numel() > 10


def test_seed_decides_the_box():
    a, b = BoxPushingEnv(seed=3), BoxPushingEnv(seed=3)
    a.reset(), b.reset()
    assert a.box_home() == b.box_home()
    drawn = set()
    for s in range(20):
        e = BoxPushingEnv(seed=s)
        e.reset()
        drawn.add(e.box_home())
    assert len(drawn) > 5


def test_bfs_shortest_and_reference_policy_achieve_it():
    env = make(n=2, num_envs=1)
    place(env, [[0, 0], [0, 0]], box=[1, 1])
    # walk S(0,0) -> (1,1): 2 moves; push (1,1) -> E(2,3): right, right, down = 3
    assert env.shortest_steps() == 5
    values = env.reference_values()
    steps = 0
    while True:
        obs, _ = env.observation()
        t = env.step_tensors(values[obs].argmax(-1))
        steps += 1
        if t.terminated.any() or steps > 20:
            break
    assert steps == 5


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 4), seed=st.integers(0, 2**31 - 1), steps=st.integers(1, 80))
def test_invariants_under_random_actions(n, seed, steps):
    env = BoxPushingEnv(n_robots=n, num_envs=8, max_steps=40, seed=seed)
    env.reset()
    walls = env.walls
    gen = torch.Generator().manual_seed(seed)
    allowed = {-1.0, -90.0, 179.0, 90.0, 0.0, 180.0}
    for _ in range(steps):
        before = {k: v.clone() for k, v in env.state.items()}
        t = env.step_tensors(torch.randint(0, 4, (8, n), generator=gen))
        pos, box = env.state["position"], env.state["box"]
        assert (
            (pos >= 0)
            & (pos[..., 0] < env.height).unsqueeze(-1)
            & (pos[..., 1] < env.width).unsqueeze(-1)
        ).all()
        assert not walls[pos[..., 0] * env.width + pos[..., 1]].any()
        assert not walls[box[:, 0] * env.width + box[:, 1]].any()
        assert set(t.reward.flatten().tolist()) <= allowed
        waited = before["waiting"]
        assert torch.equal(pos[waited], before["position"][waited])
        assert (t.reward[waited] == 0).all()
        # Rewards of the push phase are shared by the team.
        pushing = before["found"].all(-1)
        assert (t.reward[pushing] == t.reward[pushing][:, :1]).all()
        env.reset_finished(t.terminated | t.truncated)
