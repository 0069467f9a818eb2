"""``native=true``: the C++ step must train exactly like the torch step, and step aside cleanly.

The eager torch step is the reference. Every case trains the same configuration both ways and
compares the tables, the environments' states, both random clocks and every learning curve bit
for bit; the cases cover each branch of moving_target_step.cpp (the mix's four forms, the
waiting modes, schedules, both observations, a fixed target, one env per run).
"""

from __future__ import annotations

import re
import warnings

import pytest
import torch
from helpers import config
from test_checkpoints import SHORT, assert_same_run, curves, signal_at

from dcm_torchrl.native import build
from dcm_torchrl.native.step import SIMD_BITS, WALKS
from dcm_torchrl.signals import Interrupted
from dcm_torchrl.trainer import Trainer

CASES = [
    # the default task at more samples than table rows (per-row sums gathered), uniform f
    ["robots=8", "num_envs=64"],
    ["robots=2", "num_envs=400", "preset=paper"],
    # independent runs of one environment each: each (run, robot) row has one sample
    ["robots=3", "num_envs=1", "runs=3"],
    ["robots=4", "num_envs=16", "runs=2", "algo=iql"],  # f = I
    ["robots=4", "num_envs=16", "algo.correlation=self"],  # a I + b 11^T
    ["robots=4", "num_envs=16", "algo.waiting=excluded"],
    ["robots=4", "num_envs=16", "algo.waiting=learn", "algo.waiting_reward=-2"],
    # annealed temperature and step size, a discount of its own
    ["robots=3", "num_envs=20", "algo.alpha_final=0.1", "algo.alpha_anneal_steps=100",
     "algo.temperature=5", "algo.temperature_final=0.5", "algo.anneal_steps=80", "algo.gamma=0.7"],
    ["robots=2", "num_envs=8", "env.observation=absolute", "env.grid_size=5"],
    # a target that never moves and short episodes: many restarts
    ["robots=2", "num_envs=50", "env.target_moves=false", "env.max_steps=15"],
]  # fmt: skip

# Cases of the vector walk (AVX-512, sixteen samples at a time): a team of 2, 4 or 8, a
# shared table with more samples than rows (small grids keep that small). Each is also trained
# with the walk turned off, so that both walks are checked on a CPU that has both.
VECTOR_CASES = [
    ["robots=8", "num_envs=401", "env.grid_size=5"],  # an odd B: the last env robot by robot
    ["robots=4", "num_envs=130", "runs=2", "algo=iql", "env.grid_size=4"],  # runs inside a vector
    ["robots=2", "num_envs=202", "algo.correlation=self", "env.grid_size=4"],
    ["robots=4", "num_envs=150", "algo.waiting=excluded", "env.grid_size=4"],
    ["robots=4", "num_envs=90", "algo.waiting=learn", "algo.waiting_reward=-2", "env.grid_size=4"],
    ["robots=8", "num_envs=200", "env.grid_size=4", "algo.alpha_final=0.1",
     "algo.alpha_anneal_steps=100", "algo.temperature=5", "algo.temperature_final=0.5",
     "algo.anneal_steps=80", "algo.gamma=0.7"],
    ["robots=2", "num_envs=300", "env.target_moves=false", "env.max_steps=15", "env.grid_size=5"],
    ["robots=4", "num_envs=600", "env.observation=absolute", "env.grid_size=4"],
]  # fmt: skip


def assert_same_training(native: Trainer, torch_step: Trainer) -> None:
    assert native.step_impl == "native" and torch_step.step_impl == "eager"
    assert torch.equal(native.learner.q_table.table, torch_step.learner.q_table.table)
    assert native.learner.q_table.table.abs().sum() > 0
    for key, value in torch_step.env.state.items():
        assert torch.equal(native.env.state[key], value), key
    assert torch.equal(native.env.observation()[0], torch_step.env.observation()[0])
    assert native.env.rng.counter == torch_step.env.rng.counter
    assert native.learner.policy.rng.counter == torch_step.learner.policy.rng.counter
    for a, b in zip(native.histories, torch_step.histories, strict=True):
        assert curves(a) == curves(b)
    for a, b in zip(native.eval_histories, torch_step.eval_histories, strict=True):
        assert curves(a) == curves(b)


def train_both_ways(overrides) -> Trainer:
    """Trains ``overrides`` on the torch step and on the native step, asserts they trained the
    same, and returns the native trainer."""
    # env.max_steps first, so that a case's own wins: evaluations play their episodes out
    common = ["env.max_steps=40", *overrides, "total_steps=100", "log_interval=25",
              "eval_interval=50", "eval_steps=40"]  # fmt: skip
    torch_step = Trainer(config(*common))
    native = Trainer(config(*common, "native=true"))
    torch_step.train()
    native.train()
    assert_same_training(native, torch_step)
    return native


@pytest.mark.parametrize("overrides", CASES, ids=lambda o: " ".join(o))
def test_the_native_step_trains_exactly_like_the_torch_step(overrides):
    train_both_ways(overrides)


@pytest.mark.parametrize("simd", ["avx512", "avx2", "0"])
@pytest.mark.parametrize("overrides", VECTOR_CASES, ids=lambda o: " ".join(o))
def test_every_walk_trains_exactly_like_the_torch_step(overrides, simd, monkeypatch):
    """Each walk this CPU has (AVX-512, AVX2; robot by robot always) is compared with the
    torch step, and says which it took: the widest of those allowed that the CPU has."""
    monkeypatch.setenv("DCM_TORCHRL_NATIVE_SIMD", simd)
    native = train_both_ways(overrides)
    assert (
        native._joint_step.walk
        == WALKS[min(SIMD_BITS[simd], build.load().dcm_native_vector_bits())]
    )


def test_an_unknown_simd_setting_is_refused(monkeypatch):
    monkeypatch.setenv("DCM_TORCHRL_NATIVE_SIMD", "sse9")
    with pytest.raises(ValueError, match="DCM_TORCHRL_NATIVE_SIMD='sse9'.*avx512"):
        Trainer(config("robots=2", "num_envs=4", "native=true"))


def test_torch_steps_between_native_steps_change_nothing():
    """The native step writes the env's state in place: it must copy what a torch step left
    (which that step's transition still holds) before writing, and pick up what it replaced."""
    common = ["robots=4", "num_envs=32", "total_steps=80", "log_interval=20", "eval_interval=0"]
    torch_step, mixed = Trainer(config(*common)), Trainer(config(*common, "native=true"))
    native_step = mixed._joint_step
    kept = []
    for k in range(80):
        torch_step.train_step()
        mixed._joint_step = native_step if k % 3 else mixed.joint_step
        t = mixed.train_step()
        if t is not None:
            tensors = {key: v for key, v in t._asdict().items() if v is not None}
            kept.append((t, {key: v.clone() for key, v in tensors.items()}))
    mixed._joint_step = native_step
    assert_same_training(mixed, torch_step)
    for t, values in kept:  # no transition was written over
        for key, value in values.items():
            assert torch.equal(getattr(t, key), value), key


def test_a_native_run_resumes_bitwise(tmp_path):
    """Stopped by a signal and resumed with native=true, the run is the torch run in one go."""
    overrides = ("robots=3", "runs=2")
    a = Trainer(config(*SHORT, *overrides))
    a.train(tmp_path / "a")
    b = signal_at(Trainer(config(*SHORT, *overrides, "native=true")), 70)
    with pytest.raises(Interrupted):
        b.train(tmp_path / "b")
    resumed = Trainer.from_checkpoint(tmp_path / "b" / "seed_0")
    assert resumed.step_impl == "native"
    resumed.train()
    dirs = ["seed_0", "seed_1"]
    assert_same_run(
        a, resumed, [tmp_path / "a" / d for d in dirs], [tmp_path / "b" / d for d in dirs]
    )


@pytest.mark.parametrize(
    "overrides, reason",
    [
        (["env=box_pushing"], "MovingTargetEnv's, not BoxPushingEnv's (env=box_pushing)"),
        (["algo=vdn"], "DCM's target (algo=dcm, iql), not VDNLoss's"),
        (["algo=hysteretic"], "no hysteresis"),
        (["algo.exploration=epsilon_greedy"], "Boltzmann actions"),
        (["grid.algo.alpha=[0.1,0.5]"], "a grid's per-run values"),
        (["q=mlp", "q.learning_starts=10", "q.batch_size=8"], "index observations"),
        (["algo=reference"], "tabular update"),
        (["robots=5"], "robots=5 takes another order"),  # ATen adds 5 in 4 lanes, then the 5th
        (["env.grid_size=33"], "observation table"),  # 1089 cells: computed, not tabled
    ],
)
def test_what_the_native_step_does_not_cover_trains_on_the_torch_step(overrides, reason):
    common = ["robots=2", *overrides, "num_envs=4", "total_steps=30", "eval_interval=0"]
    with pytest.warns(UserWarning, match=f"native=true: .*{re.escape(reason)}.*eager torch step"):
        trainer = Trainer(config(*common, "native=true"))
    assert trainer.step_impl == "eager"
    trainer.train()
    assert trainer.step_count == 30


def test_without_a_compiler_the_torch_step_trains(monkeypatch, tmp_path):
    monkeypatch.setattr(build, "_LIBRARY", None)
    monkeypatch.setenv("DCM_TORCHRL_CACHE", str(tmp_path))  # nothing built there yet
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    with pytest.warns(UserWarning, match="no C\\+\\+ compiler found.*eager torch step"):
        trainer = Trainer(config("robots=2", "num_envs=4", "native=true", "eval_interval=0"))
    assert trainer.step_impl == "eager"


def test_a_failed_build_names_the_error_and_leaves_no_file(monkeypatch, tmp_path):
    broken = tmp_path / "broken.cpp"
    broken.write_text('extern "C" int dcm_native_max_robots() { return }\n')
    monkeypatch.setattr(build, "_LIBRARY", None)
    monkeypatch.setattr(build, "SOURCE", broken)
    monkeypatch.setenv("DCM_TORCHRL_CACHE", str(tmp_path / "cache"))
    with pytest.raises(build.NativeUnavailable, match="could not build broken.cpp"):
        build.load()
    assert list((tmp_path / "cache").rglob("*")) == [tmp_path / "cache" / "native"]


def test_the_library_is_built_once_and_cached(monkeypatch, tmp_path):
    monkeypatch.setenv("DCM_TORCHRL_CACHE", str(tmp_path))
    path = build.build()
    assert path.parent == tmp_path / "native" and path.suffix == ".so"
    stamp = path.stat().st_mtime_ns
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert build.build() == path
    assert path.stat().st_mtime_ns == stamp
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no partial file left


def test_the_drift_script_compares_eager_and_native(capsys):
    from helpers import load_script

    drift = load_script("drift")
    result = drift.main(["robots=8", "num_envs=64", "--steps", "200", "--against", "native"])
    assert result["against"] == "native" and result["equal_at_end"]
    assert result["first_difference"] is None and result["equal_until"] == 200
    assert "against `native`" in capsys.readouterr().out
    with pytest.warns(UserWarning), pytest.raises(ValueError, match="native does not apply"):
        drift.main(["env=box_pushing", "--steps", "5", "--against", "native"])


@pytest.mark.parametrize(
    "walk, simd",
    [(["num_envs=64"], "avx512"), (["num_envs=130", "env.grid_size=4"], "avx512"),
     (["num_envs=130", "env.grid_size=4"], "avx2")],
    ids=["robot", "avx512", "avx2"],
)  # fmt: skip
def test_one_thread_trains_as_two(walk, simd, monkeypatch):
    """The threads split environments and robots, never one entry's sum: their number
    changes no number, on any walk (the second and third are the vector walks where the CPU
    has them).
    The counts are set here: a pytest-xdist worker runs at its share of the cores
    (tests/conftest.py), which may be one."""
    monkeypatch.setenv("DCM_TORCHRL_NATIVE_SIMD", simd)
    common = ["robots=8", *walk, "total_steps=60", "log_interval=20", "eval_interval=0"]
    torch_step = Trainer(config(*common))
    torch_step.train()
    threads = torch.get_num_threads()
    try:
        for count in (1, 2):
            torch.set_num_threads(count)
            native = Trainer(config(*common, "native=true"))
            native.train()
            assert_same_training(native, torch_step)
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize(
    "overrides, reason",
    [
        (["env.grab_reward=1e39"], "env.grab_reward=1e+39"),
        (["algo.waiting=learn", "algo.waiting_reward=-1e39"], "algo.waiting_reward=-1e+39"),
    ],
)
def test_what_the_native_step_would_compute_otherwise_is_refused(overrides, reason):
    with pytest.warns(UserWarning, match=re.escape(reason)):
        trainer = Trainer(config("robots=2", "num_envs=4", *overrides, "native=true"))
    assert trainer.step_impl == "eager"


def test_acting_on_another_batch_size_between_steps_changes_nothing():
    """An act on one environment's observations re-sizes the policy's keys; the next native
    step must draw with the batch's own keys again."""
    common = ["robots=4", "num_envs=16", "total_steps=40", "log_interval=20", "eval_interval=0"]
    torch_step, native = Trainer(config(*common)), Trainer(config(*common, "native=true"))
    for k in range(40):
        for trainer in (torch_step, native):
            trainer.train_step()
            if k % 7 == 3:
                trainer.learner.policy.sample(torch.zeros(1, 4, 4))  # advances its clock too
    assert_same_training(native, torch_step)
