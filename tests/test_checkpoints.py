"""Issue 12, item 10: checkpoints, and a resumed run that is bit for bit the run in one go.

Every case trains N steps in one go, and N steps with a real signal at N/2 (``os.kill`` of this
process from inside the loop, at a step that is no checkpoint step), then resumes from the
checkpoint that signal wrote. Tables (or networks, optimiser, buffer), environment state, every
learning curve, every evaluation and every TensorBoard scalar must be identical; only the
timing curves (``perf/``, ``*_per_second``) differ, since they measure the clock.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest
import torch
from helpers import config
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from dcm_torchrl import checkpoint
from dcm_torchrl.checkpoint import CheckpointError
from dcm_torchrl.signals import Diverged, Interrupted, WritesFailed
from dcm_torchrl.trainer import Trainer

# env.max_steps=30: episodes end (and restart) across the stop, and an evaluation, which plays
# the episodes it started to their end, stays short.
SHORT = ("total_steps=120", "log_interval=15", "eval_interval=40", "eval_steps=30",
         "checkpoint_interval=50", "eval_envs=4", "num_envs=4", "env.max_steps=30")  # fmt: skip


def signal_at(trainer: Trainer, step: int, signum=signal.SIGINT) -> Trainer:
    """Makes ``trainer`` send itself ``signum`` right after its training step ``step``."""
    train_step = trainer.train_step

    def step_then_signal():
        out = train_step()
        if trainer.step_count == step:
            os.kill(os.getpid(), signum)
        return out

    trainer.train_step = step_then_signal
    return trainer


def scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar TensorBoard shows for ``run_dir`` (all its event files, purges applied)."""
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {
        tag: [(e.step, e.value) for e in acc.Scalars(tag)]
        for tag in acc.Tags()["scalars"]
        if not tag.startswith("perf/")
    }


def curves(history: dict) -> dict:
    return {
        k: [None if v != v else v for v in values]
        for k, values in history.items()
        if "per_second" not in k
    }


def learnt(trainer: Trainer) -> dict[str, torch.Tensor]:
    return trainer.learner.state_dict()


def assert_same_run(a: Trainer, b: Trainer, dirs_a: list[Path], dirs_b: list[Path]) -> None:
    for key, value in learnt(a).items():
        assert torch.equal(learnt(b)[key], value), key
    for key, value in a.env.state.items():
        assert torch.equal(b.env.state[key], value), key
    assert b.env.rng.counter == a.env.rng.counter
    assert b.learner.policy.rng.counter == a.learner.policy.rng.counter
    for sa, sb in zip(a.summaries, b.summaries, strict=True):
        assert curves(sb["history"]) == curves(sa["history"])
        assert curves(sb["eval_history"]) == curves(sa["eval_history"])
        assert sb["completed"] and sb["steps"] == sa["steps"]
    for da, db in zip(dirs_a, dirs_b, strict=True):
        assert len(list(db.glob("events.out.tfevents.*"))) == 2  # the run's and the resumed run's
        assert scalars(db) == scalars(da), db


def one_go_and_resumed(tmp_path: Path, *overrides: str, signal_step: int = 70, leaf: str = "."):
    """The same run trained in one go (``a``) and stopped by a signal then resumed (``b``;
    ``leaf``: the run directory below it that holds the checkpoint)."""
    a = Trainer(config(*SHORT, *overrides))
    a.train(tmp_path / "a")
    b = signal_at(Trainer(config(*SHORT, *overrides)), signal_step)
    with pytest.raises(Interrupted) as stop:
        b.train(tmp_path / "b")
    assert stop.value.step == signal_step and stop.value.resumable
    resumed = Trainer.from_checkpoint(tmp_path / "b" / leaf)
    assert resumed.step_count == signal_step
    resumed.train()
    return a, resumed


CASES = [
    pytest.param(["env=moving_target", "robots=3", f"algo={algo}"], id=f"moving_target-{algo}")
    for algo in ("dcm", "iql", "vdn", "hysteretic", "reference")
] + [
    pytest.param(["env=box_pushing", f"algo={algo}"], id=f"box_pushing-{algo}")
    for algo in ("dcm", "iql", "vdn", "hysteretic", "reference")
] + [
    pytest.param(["env=moving_target", "robots=2", "algo=dcm", "algo.waiting=learn",
                  "algo.temperature_final=0.1", "algo.anneal_steps=100"], id="annealed"),
    pytest.param(["env=moving_target", "robots=2", "algo=dcm", "q=mlp", "q.learning_starts=20",
                  "q.batch_size=16", "q.num_cells=16"], id="moving_target-dcm-mlp"),
    pytest.param(["env=box_pushing", "algo=vdn", "q=mlp", "q.learning_starts=20",
                  "q.batch_size=16", "q.num_cells=16", "q.hard_update_interval=7"],
                 id="box_pushing-vdn-mlp-hard-update"),
]  # fmt: skip


@pytest.mark.parametrize("overrides", CASES)
def test_a_resumed_run_is_bitwise_the_run_in_one_go(tmp_path, overrides):
    a, b = one_go_and_resumed(tmp_path, *overrides)
    assert_same_run(a, b, [tmp_path / "a"], [tmp_path / "b"])


@pytest.mark.parametrize("log_runs", ["separate", "aggregate"])
def test_a_resumed_batch_of_runs_is_bitwise_the_batch_in_one_go(tmp_path, log_runs):
    overrides = ("robots=2", "runs=3", f"log_runs={log_runs}", "seed=4")
    separate = log_runs == "separate"  # run directories seed_4..6; the batch's is seed_4's
    a, b = one_go_and_resumed(tmp_path, *overrides, leaf="seed_4" if separate else ".")
    if separate:
        dirs = [f"seed_{s}" for s in (4, 5, 6)]
        with pytest.raises(CheckpointError, match=r"trained in a batch of runs .*seed_4"):
            checkpoint.load(tmp_path / "b" / "seed_5")
        with pytest.raises(CheckpointError, match=r"holds the runs seed_4, seed_5, seed_6"):
            checkpoint.load(tmp_path / "b")
    else:
        dirs = ["."]
    assert_same_run(a, b, [tmp_path / "a" / d for d in dirs], [tmp_path / "b" / d for d in dirs])


def test_a_compiled_run_resumes_bitwise(tmp_path):
    """A compile=true run stopped by a signal resumes bit for bit. The compiled step is bitwise
    the eager one (tests/test_compile.py), so the reference is the eager run in one go, and
    the resumed half runs eagerly (``compile`` may change on resume): one compilation, not two,
    for the suite's time. It is the configuration tests/test_compile.py and tests/test_bench.py
    compile (B = 400, n = 2, the paper's settings, 500-step episodes, 20-step log windows), so
    that with a cold inductor cache it can be a cache hit (a minute of a cold suite)."""
    overrides = ("robots=2", "num_envs=400", "algo=dcm", "preset=paper", "eval_interval=0",
                 "log_interval=20", "env.max_steps=500")  # fmt: skip
    a = Trainer(config(*SHORT, *overrides))
    a.train(tmp_path / "a")
    b = signal_at(Trainer(config(*SHORT, *overrides, "compile=true")), 70)
    with pytest.raises(Interrupted):
        b.train(tmp_path / "b")
    resumed = Trainer.from_checkpoint(tmp_path / "b", compile=False)
    resumed.train()
    assert_same_run(a, resumed, [tmp_path / "a"], [tmp_path / "b"])


def test_resume_from_a_periodic_checkpoint_drops_what_was_logged_after_it(tmp_path):
    """A process killed without warning (SIGKILL) leaves its last periodic checkpoint and
    events logged after it; the resumed run's event file makes TensorBoard drop those, so the
    scalars are exactly the run's in one go."""
    a = Trainer(config(*SHORT))
    a.train(tmp_path / "a")
    b = signal_at(Trainer(config(*SHORT)), 90)
    with pytest.raises(Interrupted):
        b.train(tmp_path / "b")
    # As if killed at step 90 before it could write: only the checkpoint of step 50 is left.
    for path in checkpoint.checkpoints(tmp_path / "b"):
        if not path.name.endswith("0000000050.pt"):
            path.unlink()
    resumed = Trainer.from_checkpoint(tmp_path / "b")
    assert resumed.step_count == 50
    resumed.train()
    assert_same_run(a, resumed, [tmp_path / "a"], [tmp_path / "b"])


def test_a_run_keeps_its_latest_checkpoints_and_one_at_the_end(tmp_path):
    trainer = Trainer(config(*SHORT, "checkpoint_interval=20", "checkpoint_keep=3"))
    trainer.train(tmp_path)
    names = [p.name for p in checkpoint.checkpoints(tmp_path)]
    assert names == ["step_0000000080.pt", "step_0000000100.pt", "step_0000000120.pt"]
    payload = checkpoint.load(tmp_path)
    assert payload["trainer"]["step"] == 120
    # a finished run resumed with more steps trains on
    longer = Trainer.from_checkpoint(tmp_path, total_steps=150)
    assert longer.train()["steps"] == 150


def test_a_checkpoint_loads_with_weights_only(tmp_path):
    Trainer(config(*SHORT, "q=mlp", "q.learning_starts=20", "q.batch_size=16")).train(tmp_path)
    (path,) = checkpoint.checkpoints(tmp_path)[-1:]
    payload = torch.load(path, weights_only=True)  # no pickled code in the file
    assert payload["package"] == "dcm_torchrl" and payload["format"] == checkpoint.FORMAT


def test_missing_truncated_foreign_and_incompatible_checkpoints_are_named(tmp_path):
    with pytest.raises(CheckpointError, match="no such run directory"):
        checkpoint.load(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "summary.json").write_text("{}")
    with pytest.raises(CheckpointError, match=r"no checkpoint in .*empty/checkpoints"):
        checkpoint.load(tmp_path / "empty")
    run = tmp_path / "run"
    Trainer(config(*SHORT, "robots=2")).train(run)
    with pytest.raises(CheckpointError, match=r"qtable.pt is not a dcm_torchrl checkpoint"):
        checkpoint.load(run / "qtable.pt")
    latest = checkpoint.checkpoints(run)[-1]
    latest.write_bytes(latest.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match=r"step_0000000120.pt is unreadable .*1 left"):
        checkpoint.load(run)
    latest.unlink()
    payload = checkpoint.load(run)  # the one before
    for override, named in [
        ("robots=4", "robots: 2 in the checkpoint, 4 here"),
        ("env.grid_size=8", "env.grid_size: 10 in the checkpoint, 8 here"),
        ("algo=iql", "algo.name: 'dcm' in the checkpoint, 'iql' here"),
        ("env.observation=absolute", "env.observation: 'relative' in the checkpoint"),
    ]:
        other = Trainer(config(*SHORT, "robots=2", override))
        with pytest.raises(CheckpointError, match=f"is of another run: .*{named}"):
            other.load_state_dict(payload)
    with pytest.raises(CheckpointError, match=r"robots would change it. With resume only"):
        Trainer.from_checkpoint(run, robots=3)
    # A checkpoint of an older version lacks the keys added since: they take their defaults,
    # which is what that version did, so it still resumes.
    older = dict(payload, config=dict(payload["config"], env=dict(payload["config"]["env"])))
    for key in ("presets_applied", "eval_render"):
        del older["config"][key]
    del older["config"]["env"]["render_mode"]
    Trainer(config(*SHORT, "robots=2")).load_state_dict(older)


def test_a_diverged_run_keeps_its_last_good_checkpoint(tmp_path):
    """on_divergence=stop: no checkpoint of the diverged state; the last one is finite."""
    trainer = Trainer(config("algo=vdn", "algo.step=per_robot", "robots=8", "total_steps=3000",
                             "log_interval=25", "eval_interval=0", "checkpoint_interval=25"))  # fmt: skip
    with pytest.raises(Diverged) as stop:
        trainer.train(tmp_path)
    assert not stop.value.resumable
    payload = checkpoint.load(tmp_path)
    assert payload["trainer"]["step"] < stop.value.step
    assert payload["learner"]["module"]["q_table.table"].isfinite().all()


def test_a_file_that_cannot_be_written_is_named_and_the_others_are_written(tmp_path, monkeypatch):
    """A full disk: the tables of one run fail; every summary, and the other runs' tables, are
    written, and the run ends with WritesFailed naming the file."""
    import dcm_torchrl.rundir as rundir

    save_torch = rundir.save_torch

    def full_disk_for_seed_1(path, data):
        if "seed_1" in str(path):
            raise OSError(28, "No space left on device")
        return save_torch(path, data)

    monkeypatch.setattr(rundir, "save_torch", full_disk_for_seed_1)
    trainer = Trainer(config(*SHORT, "robots=2", "runs=3"))
    with pytest.raises(WritesFailed) as stop:
        trainer.train(tmp_path / "seed_0")
    assert stop.value.exit_code == 4
    assert stop.value.failed_writes == (f"{tmp_path}/seed_1/qtable.pt: No space left on device",)
    assert "could not write" in stop.value.report() and "seed_1/qtable.pt" in stop.value.report()
    for seed in (0, 1, 2):
        assert (tmp_path / f"seed_{seed}" / "summary.json").exists()
    assert (tmp_path / "seed_2" / "qtable.pt").exists()
    assert not (tmp_path / "seed_1" / "qtable.pt").exists()


def test_a_format_1_checkpoint_of_coordinates_resumes_bitwise(tmp_path):
    """Format 1 held the moving target's state as coordinates (``position``, ``target``);
    this version keeps flat cells and reads both: such a checkpoint resumes to the same run.
    A format it does not know is refused by number."""
    run = tmp_path / "run"
    Trainer(config(*SHORT, "robots=2", "checkpoint_interval=60")).train(run)
    path = checkpoint.checkpoints(run)[0]  # step 60
    payload = torch.load(path, weights_only=True)
    assert payload["format"] == checkpoint.FORMAT == 2
    width = 10
    for env_key in ("env", "eval_env"):  # as version 1 wrote them
        state = payload[env_key]["state"]
        cell, target = state.pop("cell"), state.pop("target_cell")
        state["position"] = torch.stack((cell // width, cell % width), -1)
        state["target"] = torch.stack((target // width, target % width), -1)
    payload["format"] = 1
    torch.save(payload, path)
    resumed = Trainer.from_checkpoint(path)
    resumed.train(tmp_path / "resumed")
    one_go = Trainer(config(*SHORT, "robots=2"))
    one_go.train(tmp_path / "one_go")
    a, b = learnt(resumed), learnt(one_go)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    payload["format"] = 99
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match=r"has format 99, .* reads formats \[1, 2\]"):
        checkpoint.load(path)
