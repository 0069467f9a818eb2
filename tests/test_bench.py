"""scripts/bench.py: its smallest run writes sane files, and its references obey the env's rules.

The references are only a yardstick if they simulate the same task as the package. Their random
streams differ from the env's by design, so they are compared on hand-made states where no
randomness matters, and on the statistics of a long random-action run.
"""

from __future__ import annotations

import importlib.util
import json
import os
import random
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
import torch
from helpers import place

from dcm_torchrl.envs import MovingTargetEnv

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "bench.py"


def _load_bench():
    spec = importlib.util.spec_from_file_location("bench", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


bench = _load_bench()
HOLD = MovingTargetEnv(n_robots=1).holding_state  # 361 on the default 10 x 10 grid


def test_smallest_run_writes_json_and_markdown(tmp_path):
    out = tmp_path / "bench"
    cmd = [
        sys.executable,
        str(SCRIPT),
        "--quick",
        "--batch",
        "4",
        "--robots",
        "2",
        "--repeats",
        "1",
        "--seconds",
        "0.01",
        "--runs",
        "--out",
        str(out),
    ]
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    subprocess.run(cmd, cwd=tmp_path, env=env, check=True, timeout=120, capture_output=True)
    data = json.loads((out / "bench.json").read_text())
    assert {"machine", "settings", "results", "ratios", "wall_s"} <= data.keys()
    assert {"cpu", "torch_threads", "torch", "device", "load_avg_start", "load_avg_end"} <= data[
        "machine"
    ].keys()
    rows = data["results"]
    seen = {(r["impl"], r["env"], r["level"]) for r in rows}
    for env in ("moving_target", "box_pushing"):
        for level in bench.LEVELS:
            assert ("package", env, level) in seen
        assert ("torchrl", env, "env") in seen
        assert ("runs", env, "train") in seen  # independent runs, runs=B num_envs=1
    for level in bench.LEVELS:
        assert ("raw_torch", "moving_target", level) in seen
        assert ("python", "moving_target", level) in seen
    for r in rows:
        for key in ("agent_steps_per_s", "ns_per_agent_step", "steps_per_s", "peak_mem_mb"):
            assert r[key] > 0, (r["impl"], r["env"], r["level"], key)
        assert r["iters"] >= 1 and len(r["times_s"]) == 1
    assert data["settings"]["runs"] and not data["settings"]["compile"]
    mt = [r for r in data["ratios"] if r["env"] == "moving_target"]
    assert len(mt) == 3 and all(r["vs_raw_torch"] > 0 and r["vs_python"] > 0 for r in mt)
    assert all(r["vs_raw_torch"] is None for r in data["ratios"] if r["env"] == "box_pushing")
    md = (out / "bench.md").read_text()
    assert "| moving_target | 4 | 2 |" in md and "step_and_maybe_reset" in md
    assert "| moving_target | train | 4 | 2 |" in md  # the independent-runs table


# ------------------------------------------------------------------ the references' rules
def _set_raw(ref, position, target, holding, steps=0):
    B, n = ref.B, ref.n
    ref.position = torch.as_tensor(position).expand(B, n, 2).clone()
    ref.target = torch.as_tensor(target).expand(B, 2).clone()
    ref.holding = torch.as_tensor(holding, dtype=torch.bool).expand(B, n).clone()
    ref.steps = torch.full((B,), steps)


def _set_py(ref, position, target, holding, steps=0):
    ref.position = [list(p) for p in position]
    ref.target = list(target)
    ref.holding = list(holding)
    ref.steps = steps


# (robot positions, target, holding, actions, rewards, terminated): no target move can matter,
# because the target is held or too far from every robot.
CASES = [
    ([[5, 5], [5, 4], [0, 0]], [5, 5], [True, False, False], [0, 3, 0], [0, 179, -90], False),
    ([[5, 5], [4, 5]], [5, 5], [True, False], [2, 1], [0, 179], True),
    ([[0, 0], [9, 9], [2, 2]], [5, 5], [False, False, False], [2, 1, 3], [-90, -90, -1], False),
]


@pytest.mark.parametrize("case", range(len(CASES)))
def test_references_match_the_env_on_deterministic_steps(case):
    position, target, holding, action, reward, terminated = CASES[case]
    B, n = 16, len(position)
    env = MovingTargetEnv(n_robots=n, num_envs=B, seed=0)
    place(env, position, target, holding)
    t = env.step_tensors(torch.tensor(action).expand(B, n))
    raw = bench.TorchMovingTarget(B, n, seed=0)
    _set_raw(raw, position, target, holding)
    _, waiting, r, next_obs, term = raw.env_step(torch.tensor(action).expand(B, n))
    assert torch.equal(r, t.reward) and torch.equal(r[0], torch.tensor(reward, dtype=r.dtype))
    assert torch.equal(term, t.terminated) and bool(term[0]) == terminated
    assert torch.equal(waiting, t.waiting)
    if any(holding):  # a held target cannot move: the whole next state is determined
        assert torch.equal(next_obs, t.next_observation)
    else:  # robots move deterministically; each target moved at most one cell
        assert torch.equal(raw.position, t.next_position)
        for tgt in (raw.target, env.state["target"]):
            assert ((tgt - torch.tensor(target)).abs().sum(-1) <= 1).all()
    py = bench.PythonMovingTarget(n, seed=0)
    _set_py(py, position, target, holding)
    _, w, r_py, _, term_py = py.env_step(list(action))
    assert r_py == reward and term_py == terminated and w == list(holding)


def test_raw_reference_truncates_and_resets():
    raw = bench.TorchMovingTarget(4, 2, max_steps=10, seed=0)
    _set_raw(raw, [[0, 0], [9, 9]], [5, 5], [False, False], steps=9)
    raw.env_step(torch.zeros(4, 2, dtype=torch.int64))
    assert (raw.steps == 0).all()
    # A fresh spawn: nobody holds, nobody on the target.
    assert not raw.holding.any()
    assert not (raw.position == raw.target[:, None]).all(-1).any()


def _stats(rewards: torch.Tensor, waiting: torch.Tensor, terminated: int, env_steps: int):
    searching = rewards[~waiting]
    counts = Counter(searching.tolist())
    total = searching.numel()
    return {
        "values": set(rewards.unique().tolist()),
        "bump": counts[-90.0] / total,
        "grab": (counts[179.0] + counts[90.0]) / total,
        "waiting": waiting.float().mean().item(),
        "captures": terminated / env_steps,
    }


def _invariants(waiting, reward, next_obs, terminated):
    assert (reward[waiting] == 0).all()  # holders earn nothing
    holds_next = next_obs == HOLD
    assert torch.equal(terminated, holds_next.all(-1))  # capture iff everybody holds
    grabbed = (reward == 179) | (reward == 90)
    assert torch.equal(grabbed, holds_next & ~waiting)  # +180 exactly for new holders


def test_raw_reference_has_the_env_statistics():
    B, T, n = 1024, 150, 2
    gen = torch.Generator().manual_seed(5)
    env = MovingTargetEnv(n_robots=n, num_envs=B, seed=0)
    env.reset()
    raw = bench.TorchMovingTarget(B, n, seed=1)
    runs = {"env": [], "raw": []}  # (reward [B, n], waiting [B, n], terminated [B]) per step
    for _ in range(T):
        action = torch.randint(0, 4, (B, n), generator=gen)
        t = env.step_tensors(action)
        env.reset_finished(t.terminated | t.truncated)
        _invariants(t.waiting, t.reward, t.next_observation, t.terminated)
        _, w, r, nxt, term = raw.env_step(action)
        _invariants(w, r, nxt, term)
        runs["env"].append((t.reward, t.waiting, t.terminated))
        runs["raw"].append((r, w, term))
    s = {}
    for key, steps in runs.items():
        reward, waiting, terminated = (torch.stack(x) for x in zip(*steps, strict=True))
        s[key] = _stats(reward, waiting, int(terminated.sum()), B * T)
    assert s["env"]["values"] <= {-90.0, -1.0, 0.0, 90.0, 179.0}
    assert s["raw"]["values"] <= {-90.0, -1.0, 0.0, 90.0, 179.0}
    assert {-90.0, -1.0, 0.0, 179.0} <= s["env"]["values"] & s["raw"]["values"]
    assert s["raw"]["bump"] == pytest.approx(s["env"]["bump"], rel=0.05)
    assert s["raw"]["grab"] == pytest.approx(s["env"]["grab"], rel=0.15)
    assert s["raw"]["waiting"] == pytest.approx(s["env"]["waiting"], abs=0.02)
    assert s["raw"]["captures"] == pytest.approx(s["env"]["captures"], rel=0.3)


def test_python_reference_rules_hold_on_a_random_run():
    py = bench.PythonMovingTarget(3, max_steps=50, seed=0)
    rng = random.Random(0)
    values = Counter()
    for _ in range(5000):
        _, waiting, reward, next_obs, terminated = py.env_step([rng.randrange(4) for _ in range(3)])
        for w, r, s in zip(waiting, reward, next_obs, strict=True):
            assert r == 0.0 if w else r in (-90.0, -1.0, 90.0, 179.0)
            assert (r in (90.0, 179.0)) == (s == HOLD and not w)
            values[r] += 1
        assert terminated == all(s == HOLD for s in next_obs)
    assert {-90.0, -1.0, 0.0, 179.0} <= values.keys()


def test_compiled_level_is_timed_and_reported(tmp_path):
    out = tmp_path / "bench"
    cmd = [
        sys.executable,
        str(SCRIPT),
        *("--envs", "moving_target", "--batch", "4", "--robots", "2"),
        *("--repeats", "1", "--seconds", "0.01", "--compile", "--out", str(out)),
    ]
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    subprocess.run(cmd, cwd=tmp_path, env=env, check=True, timeout=400, capture_output=True)
    data = json.loads((out / "bench.json").read_text())
    compiled = [r for r in data["results"] if r["level"] == bench.COMPILED]
    assert len(compiled) == 1 and compiled[0]["impl"] == "package"
    assert compiled[0]["agent_steps_per_s"] > 0
    ratio = [r for r in data["ratios"] if r["level"] == bench.COMPILED]
    assert ratio and ratio[0]["vs_raw_torch"] > 0  # against the raw-torch train step
    md = (out / "bench.md").read_text()
    assert (
        "`compiled`" in md
        and "| B | n | raw train agent-steps/s | env | act | train | compiled |" in md
    )
