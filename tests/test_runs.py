"""Independent runs in one process, and the counter-based random streams they rest on."""

from __future__ import annotations

import json

import pytest
import torch
from helpers import config

from dcm_torchrl import rng as rng_module
from dcm_torchrl.envs import BoxPushingEnv, MovingTargetEnv
from dcm_torchrl.rng import MASK32, CounterRNG, env_keys, mix32, mix32_bits, stream_salt
from dcm_torchrl.trainer import Trainer


# ---------------------------------------------------------------------------- the RNG
def lowbias32(x: int) -> int:
    """The hash written out on Python ints: the reference the tensor mixes must reproduce."""
    x ^= x >> 16
    x = (x * 0x7FEB352D) & 0xFFFFFFFF
    x ^= x >> 15
    x = (x * 0x846CA68B) & 0xFFFFFFFF
    return x ^ (x >> 16)


def test_mix32_matches_a_python_reference():
    xs = [0, 1, 2, 12345, 2**31 - 1, 2**31, 2**32 - 1]
    assert mix32(torch.tensor(xs)).tolist() == [lowbias32(x) for x in xs]


def test_the_int32_mix_has_the_bits_of_the_int64_one():
    """Draws hash in int32 lanes (wrapping multiplies, masked shifts): every 32-bit pattern
    mixes to the bits of the unsigned hash."""
    gen = torch.Generator().manual_seed(0)
    xs = torch.cat(
        (
            torch.tensor([0, 1, -1, 2**31 - 1, -(2**31), 0x7FEB352D, -0x7B935975]),
            torch.randint(-(2**31), 2**31, (100_000,), generator=gen),
        )
    )  # int64 holding int32 values
    mixed = mix32_bits(xs.to(torch.int32))
    assert mixed.dtype == torch.int32
    expected = [lowbias32(x) for x in (xs & MASK32).tolist()]
    assert (mixed.long() & MASK32).tolist() == expected


@pytest.mark.parametrize("per_run", [300, 2], ids=["tensor draw", "host draw"])
def test_draws_are_the_documented_formula(per_run):
    """``bits`` is ``mix32((key ^ salt) + element * golden)`` in 32 bits, ``uniform`` its top
    24 bits plus a half over 2**24: the int64 formula written out, which the int32 lanes of
    :class:`CounterRNG` (and, for a small draw, its Python ints) must reproduce bit for bit."""
    rng = CounterRNG(env_keys([0, 5], per_run=per_run))
    rng.advance(2**32 + 17)  # a clock past 32 bits
    salt = stream_salt(rng.counter, 3)
    element = torch.arange(6, dtype=torch.int64) * 0x9E3779B9  # [E]
    expected = mix32((rng.keys ^ salt).unsqueeze(-1) + element).view(2 * per_run, 2, 3)
    assert (expected.numel() <= rng_module.HOST_DRAW_LIMIT) == (per_run == 2)
    assert torch.equal(rng.bits((2, 3), 3), expected)
    top = (expected >> 8).to(torch.float32)
    assert torch.equal(rng.uniform((2, 3), 3), (top + 0.5) * (1.0 / (1 << 24)))
    assert torch.equal(rng.randint(7, (2, 3), 3), (expected * 7) >> 32)


def test_a_host_draw_is_the_tensor_draw(monkeypatch):
    """Small draws are hashed in Python ints: on 40 random draws (2 to 342 numbers, on both
    sides of the limit), the draws at the limit and just past it, with and without ``rows``
    (empty ones too), at counters past 32 bits and large streams, the tensors' numbers."""
    g = torch.Generator().manual_seed(0)
    cases = []  # (keys per run of 2 runs, shape, draw only some rows)
    for k in range(40):
        n_keys = int(torch.randint(1, 20, (), generator=g))
        dims = int(torch.randint(0, 3, (), generator=g))
        shape = tuple(torch.randint(1, 4, (dims,), generator=g).tolist())
        cases.append((n_keys, shape, k % 2 == 1))
    limit = rng_module.HOST_DRAW_LIMIT
    cases += [(limit // 4, (2,), False), (limit // 2, (), False), (limit // 2 + 1, (), False)]
    for k, (n_keys, shape, some_rows) in enumerate(cases):
        rng = CounterRNG(env_keys([k, k + 100], per_run=n_keys), counter=k * 2**31 + k)
        rows = torch.randperm(2 * n_keys, generator=g)[: n_keys // 2] if some_rows else None
        stream = int(torch.randint(0, 2**20, (), generator=g))
        draws = []
        for patched in (limit, -1):  # as shipped, then always in tensors (even an empty draw)
            monkeypatch.setattr(rng_module, "HOST_DRAW_LIMIT", patched)
            draws.append((rng.bits32(shape, stream, rows=rows), rng.uniform(shape, stream, rows=rows),
                          rng.randint(5, shape, stream, rows=rows)))  # fmt: skip
        for host, tensor in zip(*draws, strict=True):
            assert host.dtype == tensor.dtype and torch.equal(host, tensor), (k, shape, rows)


def test_uniform_bits_and_integers():
    rng = CounterRNG(env_keys([0, 1], per_run=500))
    u = rng.uniform((200,), stream=3)  # [1000, 200]
    assert u.shape == (1000, 200) and (u > 0).all() and (u < 1).all()
    counts = torch.histc(u, bins=20, min=0, max=1)
    expected = u.numel() / 20
    chi2 = ((counts - expected) ** 2 / expected).sum()
    assert chi2 < 60, chi2  # 19 degrees of freedom: p < 1e-5 beyond ~50
    k = rng.randint(7, (100,), stream=4)  # [1000, 100]
    freq = torch.bincount(k.flatten(), minlength=7).float() / k.numel()
    assert k.min() == 0 and k.max() == 6 and ((freq - 1 / 7).abs() < 0.005).all()
    # Neighbouring elements, keys, counters and streams are uncorrelated.
    assert abs(torch.corrcoef(torch.stack((u[:, 0], u[:, 1])))[0, 1]) < 0.1
    assert abs(torch.corrcoef(torch.stack((u[:-1, 0], u[1:, 0])))[0, 1]) < 0.1
    rng.advance()
    v = rng.uniform((200,), stream=3)
    assert abs(torch.corrcoef(torch.stack((u.flatten(), v.flatten())))[0, 1]) < 0.01
    w = rng.uniform((200,), stream=5)
    assert abs(torch.corrcoef(torch.stack((w.flatten(), v.flatten())))[0, 1]) < 0.01


def test_keys_do_not_depend_on_the_batch():
    alone = env_keys([12], per_run=3)
    batched = env_keys([10, 11, 12, 13], per_run=3)
    assert torch.equal(batched[6:9], alone)
    assert len(set(env_keys(list(range(100)), per_run=100).tolist())) == 10_000


def test_draws_of_some_keys_are_those_rows_of_the_draw_of_all():
    """``rows=`` draws only some keys (a partial reset's restarting environments), and
    they are exactly the rows of the full draw, at any counter."""
    rng = CounterRNG(env_keys([0, 1], per_run=50))
    rng.advance(7)
    rows = torch.tensor([99, 0, 42, 42, 3])
    assert torch.equal(rng.bits((3, 2), 5, rows=rows), rng.bits((3, 2), 5)[rows])
    assert torch.equal(rng.uniform((4,), 1, rows=rows), rng.uniform((4,), 1)[rows])
    assert torch.equal(rng.randint(9, (), 2, counter=3, rows=rows), rng.randint(9, (), 2, 3)[rows])
    assert rng.bits((2,), rows=rows[:0]).shape == (0, 2)


def test_rng_state_round_trip():
    rng = CounterRNG(env_keys([3], per_run=4))
    rng.advance(5)
    saved = rng.get_state()
    a = rng.uniform((8,))
    rng.advance(3)
    rng.set_state(saved)
    assert torch.equal(rng.uniform((8,)), a)


# ---------------------------------------------------------------------------- envs
@pytest.mark.parametrize("env_class", [MovingTargetEnv, BoxPushingEnv])
def test_a_run_inside_a_batch_of_envs_draws_what_it_draws_alone(env_class):
    E, n, T = 3, 2, 120
    options = {"redraw_box": True} if env_class is BoxPushingEnv else {}
    alone = env_class(n_robots=n, num_envs=E, max_steps=15, seed=12, **options)
    batch = env_class(n_robots=n, num_envs=4 * E, max_steps=15, seed=10, n_runs=4, **options)
    alone.reset(), batch.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(T):
        act = torch.randint(0, 4, (4 * E, n), generator=gen)
        t = batch.step_tensors(act)
        ta = alone.step_tensors(act[2 * E : 3 * E])
        for x, y in zip(t, ta, strict=True):
            assert torch.equal(x[2 * E : 3 * E], y)
        batch.reset_finished(t.terminated | t.truncated)
        alone.reset_finished(ta.terminated | ta.truncated)


def test_each_run_draws_its_own_box():
    env = BoxPushingEnv(n_robots=1, num_envs=2 * 5, n_runs=5, seed=0)
    env.reset()
    homes = env.run_view(env.state["box_home"])  # [R, E]
    assert (homes == homes[:, :1]).all()  # one box per run
    for r in range(5):
        alone = BoxPushingEnv(n_robots=1, num_envs=2, seed=r)
        alone.reset()
        assert alone.box_home() == env.box_home(run=r)


# ---------------------------------------------------------------------------- training
@pytest.mark.parametrize(
    "overrides",
    [
        ["algo=dcm"],
        ["algo=hysteretic", "algo.exploration=epsilon_greedy"],
        ["env=box_pushing", "algo=vdn", "eval_interval=100", "eval_steps=30", "eval_envs=2"],
    ],
)
def test_a_run_inside_runs_matches_the_run_trained_alone(overrides):
    common = ["robots=2", "num_envs=3", "total_steps=200", "log_interval=50", *overrides]
    together = Trainer(config(*common, "runs=4", "seed=10", "eval_interval=0"))
    alone = Trainer(config(*common, "runs=1", "seed=12", "eval_interval=0"))
    if "eval_interval=100" in overrides:
        together = Trainer(config(*common, "runs=4", "seed=10"))
        alone = Trainer(config(*common, "runs=1", "seed=12"))
    together.train(), alone.train()
    assert torch.equal(together.learner.q_table.table[2], alone.learner.q_table.table)
    perf = ("steps_per_second", "agent_steps_per_second")
    a = {k: v for k, v in together.histories[2].items() if k not in perf}
    b = {k: v for k, v in alone.history.items() if k not in perf}
    assert _nan_as_none(a) == _nan_as_none(b)  # NaN marks windows without data (equal here)
    assert _nan_as_none(together.eval_histories[2]) == _nan_as_none(alone.eval_history)
    assert together.learner.q_table.table[1].abs().sum() > 0
    assert not torch.equal(together.learner.q_table.table[1], alone.learner.q_table.table)


def test_runs_log_separately_in_the_standard_layout(tmp_path, train_py):
    train_py(
        "robots=2",
        "num_envs=2",
        "total_steps=60",
        "log_interval=30",
        "eval_interval=0",
        "progress=false",
        "seed=5",
        "runs=3",
        cwd=tmp_path,
    )
    base = (
        tmp_path
        / "runs/moving_target/robots_2/dcm/eval_interval=0,log_interval=30,num_envs=2,total_steps=60"
    )
    for seed in (5, 6, 7):
        summary = json.loads((base / f"seed_{seed}/summary.json").read_text())
        assert summary["seed"] == seed and summary["completed"]
        assert summary["label"] == "dcm[eval_interval=0,log_interval=30,num_envs=2,total_steps=60]"
        assert summary["config"]["runs"] == 1 and summary["config"]["seed"] == seed
        assert torch.load(base / f"seed_{seed}/qtable.pt")["table"].shape == (2, 362, 4)
        assert len(list((base / f"seed_{seed}").glob("events.out.tfevents.*"))) == 1

    from dcm_torchrl.results import find_summaries, group_runs

    groups = group_runs(find_summaries([tmp_path / "runs"]))
    assert len(groups) == 1 and sorted(groups[0].seeds) == [5, 6, 7]


def test_runs_log_as_one_aggregate(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cfg = config(
        "robots=2", "num_envs=2", "total_steps=60", "log_interval=30", "runs=3",
        "log_runs=aggregate", "eval_interval=0",
    )  # fmt: skip
    trainer = Trainer(cfg)
    summary = trainer.train(run_dir=tmp_path / "agg")
    assert summary["run_seeds"] == [0, 1, 2] and len(summary["final_per_run"]) == 3
    curves = [h["captures_per_1000_steps"] for h in trainer.histories]
    mean = [sum(p) / 3 for p in zip(*curves, strict=True)]
    assert summary["history"]["captures_per_1000_steps"] == pytest.approx(mean)
    assert len(summary["history"]["captures_per_1000_steps_std"]) == 2
    acc = EventAccumulator(str(tmp_path / "agg"))
    acc.Reload()
    tags = acc.Tags()["scalars"]
    assert "train/captures_per_1000_steps" in tags and "train/dq_mean_std" in tags
    assert torch.load(tmp_path / "agg/qtable.pt")["table"].shape == (3, 2, 362, 4)


def _nan_as_none(history: dict) -> dict:
    return {k: [None if v != v else v for v in values] for k, values in history.items()}


def _train(run_dir, steps=40, stop_at=None, monkeypatch=None):
    trainer = Trainer(
        config("robots=2", f"total_steps={steps}", "log_interval=10", "eval_interval=0")
    )
    if stop_at is not None:  # a Ctrl-C at step stop_at
        step = trainer.train_step

        def train_step():
            if trainer.step_count == stop_at:
                raise KeyboardInterrupt
            return step()

        monkeypatch.setattr(trainer, "train_step", train_step)
        with pytest.raises(KeyboardInterrupt):
            trainer.train(run_dir)
        return trainer
    trainer.train(run_dir)
    return trainer


def test_a_rerun_replaces_the_old_run_only_when_it_completes(tmp_path, monkeypatch):
    """Issue 12, item 2: while a rerun trains (and if it is stopped) the last complete run is in
    previous/; once the rerun completes, it is the run and previous/ is gone."""
    from dcm_torchrl.results import find_summaries

    run_dir = tmp_path / "run"
    _train(run_dir, steps=40)
    first = json.loads((run_dir / "summary.json").read_text())
    _train(run_dir, steps=80, stop_at=30, monkeypatch=monkeypatch)  # stopped rerun
    kept = json.loads((run_dir / "previous" / "summary.json").read_text())
    assert kept == first and (run_dir / "previous" / "qtable.pt").exists()
    assert json.loads((run_dir / "summary.json").read_text())["interrupted"]
    assert [s["steps"] for s in find_summaries([tmp_path])] == [30]  # previous/ is not a seed
    _train(run_dir, steps=80, stop_at=20, monkeypatch=monkeypatch)  # stopped again
    assert json.loads((run_dir / "previous" / "summary.json").read_text()) == first
    _train(run_dir, steps=80)  # completes
    assert not (run_dir / "previous").exists()
    assert json.loads((run_dir / "summary.json").read_text())["steps"] == 80


def test_a_move_aside_cut_short_is_finished_at_the_next_start(tmp_path):
    """A kill in the middle of moving the old run aside leaves it split between the directory
    and .previous.partial/; the next start puts it back together in previous/."""
    from dcm_torchrl.rundir import MOVING_ASIDE, prepare_run_dir

    run_dir = tmp_path / "run"
    _train(run_dir, steps=40)
    moving = run_dir / MOVING_ASIDE
    moving.mkdir()
    (run_dir / "summary.json").rename(moving / "summary.json")  # the kill: one file moved
    prepare_run_dir(run_dir, "overwrite")
    previous = run_dir / "previous"
    assert not moving.exists() and (previous / "summary.json").exists()
    assert (previous / "qtable.pt").exists() and (previous / "config.yaml").exists()
    assert not (run_dir / "qtable.pt").exists()


def test_sweep_jobs_that_differ_in_logging_keys_get_directories_of_their_own(tmp_path, train_py):
    """Issue 12, item 1: eval_steps and log_interval change what a run writes, so a sweep over
    them keeps four runs (it used to keep one summary.json of four)."""
    sweep = tmp_path / "sweep"
    train_py(
        "-m", "robots=2", "num_envs=2", "total_steps=100", "eval_interval=50", "env.max_steps=30",
        "eval_steps=10,20", "log_interval=25,50", "progress=false", f"hydra.sweep.dir={sweep}",
    )  # fmt: skip
    summaries = sorted(sweep.rglob("summary.json"))
    assert len(summaries) == 4
    settings = set()
    for path in summaries:
        config = json.loads(path.read_text())["config"]
        settings.add((config["eval_steps"], config["log_interval"]))
        written = (path.parent / "config.yaml").read_text()
        assert f"eval_steps: {config['eval_steps']}" in written  # one job's files per directory
    assert settings == {(10, 25), (10, 50), (20, 25), (20, 50)}
