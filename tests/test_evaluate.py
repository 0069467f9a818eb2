"""Issue 13: ``scripts/evaluate.py run=<run dir>`` evaluates a trained run on fresh seeds.

The runs are trained once for the module (2 robots, tens of steps, episodes cut at 40 steps),
so the numbers are those of barely trained tables; what is tested is the loading (tables,
networks, batches of runs, interrupted runs), the episode count, the comparison with the
reference and the refusals, each one line and exit status 2.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest
from helpers import ROOT, config
from test_checkpoints import signal_at

from dcm_torchrl import evaluate
from dcm_torchrl.modules import Schedule
from dcm_torchrl.signals import Interrupted
from dcm_torchrl.trainer import Trainer

SMALL = ("robots=2", "total_steps=60", "num_envs=4", "eval_interval=0", "log_interval=20",
         "env.max_steps=40")  # fmt: skip
MLP = ("q=mlp", "q.learning_starts=20", "q.batch_size=16", "q.num_cells=16")
EPISODES = "episodes=40"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Run directories of tiny trainings, by name."""
    root = tmp_path_factory.mktemp("runs")
    trainings = {
        "table": SMALL,
        "separate": (*SMALL, "runs=2"),
        "aggregate": (*SMALL, "runs=2", "log_runs=aggregate"),
        "mlp": (*SMALL, *MLP),
        "mlp_aggregate": (*SMALL, *MLP, "runs=2", "log_runs=aggregate"),
        "robots_3": ("robots=3", "total_steps=10", "num_envs=2", "eval_interval=0"),
        "box": ("env=box_pushing", *SMALL, "total_steps=10", "seed=5"),
    }
    for name, overrides in trainings.items():
        Trainer(config(*overrides)).train(root / name / "seed_0")
    # Stopped by a real SIGINT at step 30 of 100, its temperature annealed 1 -> 0.1 over 60.
    annealed = ("algo.temperature_final=0.1", "algo.anneal_steps=60")
    trainer = signal_at(Trainer(config(*SMALL, "total_steps=100", *annealed)), 30)
    with pytest.raises(Interrupted):
        trainer.train(root / "interrupted" / "seed_0")
    return {name: root / name for name in (*trainings, "interrupted")}


def evaluated(capsys, *args: str) -> tuple[dict, str]:
    """``evaluate.main(args)`` (exit status 0): the JSON it wrote and what it printed."""
    assert evaluate.main(list(args)) == 0
    out = capsys.readouterr().out
    options = evaluate.parse_args(list(args))
    return json.loads(options["out"].read_text()), out


def refused(capsys, *args: str) -> str:
    """``evaluate.main(args)`` exits with 2 and one line ``error: ...``; that line."""
    assert evaluate.main(list(args)) == 2
    captured = capsys.readouterr()
    line = captured.err.strip()
    assert line.startswith("error: ") and "\n" not in line and "Traceback" not in line
    return line


def test_a_tabular_run_is_evaluated_against_the_reference(runs, capsys, tmp_path):
    run_dir = runs["table"] / "seed_0"
    result, out = evaluated(capsys, f"run={run_dir}", EPISODES)
    (entry,) = result["runs"]
    assert result["command"]["seed"] == evaluate.DEFAULT_SEED == entry["eval_seed"]
    assert (entry["status"], entry["step"], entry["total_steps"]) == ("completed", 60, 60)
    learned, reference = entry["learned"], entry["reference"]
    for res in (learned, reference):
        assert res["episodes"] == 40  # each from its own start state, played to its end
        assert res["episodes_finished"] + res["episodes_truncated"] == 40
        assert res["success_rate_low"] <= res["success_rate"] <= res["success_rate_high"]
        assert res["steps_per_episode"] <= 40  # env.max_steps=40: a truncated one counts 40
        rate = 1000 * res["episodes_finished"] / (40 * res["steps_per_episode"])
        assert res["captures_per_1000_steps"] == pytest.approx(rate)
    assert reference["success_rate"] == 1.0  # the chaser catches the target within 40 steps
    assert entry["ratio_to_reference"]["success_rate"] == pytest.approx(learned["success_rate"])
    assert "greedy" in out and "reference" in out and "ratio to reference" in out
    assert f"wrote {run_dir / 'evaluation.json'}" in out
    # The same seed plays the same episodes; another seed other start states.
    again, _ = evaluated(capsys, f"run={run_dir}", EPISODES, f"out={tmp_path / 'again.json'}")
    assert again["runs"][0]["learned"] == learned
    other, _ = evaluated(capsys, f"run={run_dir}", EPISODES, "seed=7", f"out={tmp_path / 'o.json'}")
    assert other["runs"][0]["reference"] != reference


def _keys(node, prefix="", elided=None):
    """Every key path of a JSON value (``.runs[].learned.success_rate``), and in ``elided``
    those of a ``{"...": ...}``, which stands for keys the doc does not spell out."""
    if isinstance(node, dict) and "..." in node:
        elided.add(prefix)
        return {prefix}
    keys = {prefix}
    if isinstance(node, dict):
        for key, value in node.items():
            keys |= _keys(value, f"{prefix}.{key}", elided)
    elif isinstance(node, list) and node:
        keys |= _keys(node[0], f"{prefix}[]", elided)
    return keys


def test_the_json_in_the_docs_is_what_evaluate_writes(runs, capsys):
    """docs/evaluation.md shows ``evaluation.json``: the same keys as the file written here."""
    from test_docs import blocks

    (block,) = [b for b in blocks("json") if b.page.name == "evaluation.md"]
    elided: set[str] = set()
    shown = _keys(json.loads(block.code), elided=elided)
    written = _keys(evaluated(capsys, f"run={runs['table'] / 'seed_0'}", EPISODES)[0], elided=set())
    extra = shown - written
    assert not extra, f"the doc shows keys evaluate.py does not write: {sorted(extra)}"
    missing = {k for k in written - shown if not any(k.startswith(f"{e}.") for e in elided)}
    assert not missing, f"evaluate.py writes keys the doc does not show: {sorted(missing)}"


def test_episodes_beyond_one_batch_come_from_fresh_seeds(runs, capsys, monkeypatch, tmp_path):
    monkeypatch.setattr(evaluate, "MAX_ENVS_PER_RUN", 16)
    run_dir = runs["table"] / "seed_0"
    result, _ = evaluated(capsys, f"run={run_dir}", "episodes=40", f"out={tmp_path / 'e.json'}")
    (entry,) = result["runs"]
    assert entry["episodes_per_batch"] == 16  # batches of 16, 16 and 8
    assert entry["learned"]["episodes"] == entry["reference"]["episodes"] == 40


def test_a_batch_of_runs_separate_and_aggregate(runs, capsys):
    separate, _ = evaluated(capsys, f"run={runs['separate']}", EPISODES)  # both seed_* dirs
    assert [e["seed"] for e in separate["runs"]] == [0, 1]
    assert [e["runs_in_file"] for e in separate["runs"]] == [1, 1]
    assert (runs["separate"] / "evaluation.json").exists()
    aggregate, out = evaluated(capsys, f"run={runs['aggregate'] / 'seed_0'}", EPISODES)
    assert [(e["run"], e["seed"]) for e in aggregate["runs"]] == [(0, 0), (1, 1)]
    assert "[run 1 of 2]" in out
    # Run r of the aggregate is the run of seed r trained alone (bit for bit), and every run
    # plays the same start states: the same numbers, however the run was saved.
    for a, s in zip(aggregate["runs"], separate["runs"], strict=True):
        assert a["learned"] == s["learned"] and a["reference"] == s["reference"]


def test_network_runs_one_and_a_stack(runs, capsys):
    single, _ = evaluated(capsys, f"run={runs['mlp'] / 'seed_0'}", EPISODES)
    (entry,) = single["runs"]
    assert entry["q"] == "mlp" and entry["learned"]["episodes"] == 40
    stack, _ = evaluated(capsys, f"run={runs['mlp_aggregate'] / 'seed_0'}", EPISODES)
    assert [e["seed"] for e in stack["runs"]] == [0, 1]
    assert stack["runs"][0]["learned"] == entry["learned"]  # run 0 of the stack is seed 0


def test_an_interrupted_run_is_evaluated_at_its_step(runs, capsys):
    result, out = evaluated(capsys, f"run={runs['interrupted']}", EPISODES)
    (entry,) = result["runs"]
    assert (entry["status"], entry["step"], entry["total_steps"]) == ("interrupted", 30, 100)
    assert "interrupted: the table at step 30 of 100" in out


def test_policy_sample_plays_the_exploration_policy_at_its_value(runs, capsys, tmp_path):
    out_file = tmp_path / "sample.json"
    result, out = evaluated(
        capsys, f"run={runs['table'] / 'seed_0'}", "policy=sample", EPISODES, f"out={out_file}"
    )
    policy = result["runs"][0]["policy"]
    # the moving target's DCM preset anneals T from 1 to 0.1 over the run: its final value
    assert policy == {"name": "sample", "exploration": "boltzmann", "temperature": 0.1,
                      "at_step": 60}  # fmt: skip
    assert "sample temperature=0.1" in out
    # Annealed and stopped at step 30: the temperature the run had there.
    result, _ = evaluated(
        capsys, f"run={runs['interrupted']}", "policy=sample", EPISODES, f"out={out_file}"
    )
    expected = Schedule(1.0, 0.1, 60, "geometric")(30)
    assert result["runs"][0]["policy"]["temperature"] == pytest.approx(expected)
    assert result["runs"][0]["learned"]["episodes"] == 40


def test_box_pushing_is_evaluated_on_the_box_of_its_training(runs, capsys, monkeypatch):
    """The box's cell is drawn from the training seed (once per run): the evaluation plays the
    training's box, with start states and actions of its own seed."""
    from dcm_torchrl import evaluation
    from dcm_torchrl.envs import make_env

    boxes = []

    class Recording(evaluation.GreedyEvaluator):
        def evaluate(self, *args, **kwargs):
            out = super().evaluate(*args, **kwargs)
            boxes.append(self.env.box_home())
            return out

    monkeypatch.setattr(evaluation, "GreedyEvaluator", Recording)
    result, _ = evaluated(capsys, f"run={runs['box'] / 'seed_0'}", "episodes=8")
    training = make_env(config("env=box_pushing").env, n_robots=2, num_envs=4, seed=5)
    training.reset()
    fresh = make_env(config("env=box_pushing").env, n_robots=2, num_envs=8, seed=1_000_000)
    fresh.reset()
    assert training.box_home() != fresh.box_home()  # so the test tells them apart
    assert boxes == [training.box_home()] * 2  # the learned policy's and the reference's
    reference = result["runs"][0]["reference"]
    assert reference["success_rate"] == 1.0  # the BFS policy, shortest_steps on this map
    assert reference["steps_to_finish"] == training.shortest_steps()
    assert "tasks_per_1000_steps" in reference


@pytest.fixture
def copy_of(runs, tmp_path):
    """A copy of a run directory, to damage."""

    def copy(name: str, as_name: str):
        target = tmp_path / as_name
        shutil.copytree(runs[name] / "seed_0", target, ignore=shutil.ignore_patterns("eval*.json"))
        return target

    return copy


def test_bad_run_directories_are_refused_in_one_line(runs, copy_of, capsys, tmp_path):
    line = refused(capsys, f"run={tmp_path / 'nothing'}")
    assert "no such directory" in line
    tables_only = tmp_path / "tables_only"
    tables_only.mkdir()
    shutil.copy(runs["table"] / "seed_0" / "qtable.pt", tables_only / "qtable.pt")
    assert "no config.yaml" in refused(capsys, f"run={tables_only}")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "no run here" in refused(capsys, f"run={empty}")

    no_tables = copy_of("table", "no_tables")
    (no_tables / "qtable.pt").unlink()
    assert "no qtable.pt" in refused(capsys, f"run={no_tables}")
    assert not (no_tables / "evaluation.json").exists()


def test_damaged_or_foreign_tables_are_refused(runs, copy_of, capsys):
    truncated = copy_of("table", "truncated")
    data = (truncated / "qtable.pt").read_bytes()
    (truncated / "qtable.pt").write_bytes(data[: len(data) // 2])
    assert "unreadable (truncated or damaged?)" in refused(capsys, f"run={truncated}")

    foreign = copy_of("table", "foreign")  # a robots=3 run's tables in a robots=2 run's dir
    shutil.copy(runs["robots_3"] / "seed_0" / "qtable.pt", foreign / "qtable.pt")
    line = refused(capsys, f"run={foreign}")
    assert "[3, 362, 4]" in line and "[2, 362, 4]" in line
    assert "robots 3 in the file, 2 from robots=2" in line

    one_run = copy_of("aggregate", "one_run")  # [R, n, S, A] where one run's [n, S, A] is expected
    shutil.copy(runs["table"] / "seed_0" / "qtable.pt", one_run / "qtable.pt")
    assert "the file holds one run's tables" in refused(capsys, f"run={one_run}")

    network = copy_of("mlp", "network")  # tables where a network is expected
    shutil.copy(runs["table"] / "seed_0" / "qtable.pt", network / "qtable.pt")
    assert "these are tables" in refused(capsys, f"run={network}")
    shutil.copy(runs["mlp_aggregate"] / "seed_0" / "qtable.pt", network / "qtable.pt")
    line = refused(capsys, f"run={network}")  # a stack of 2 networks where one is expected
    assert "a stack of 2 runs' networks" in line and "runs=1" in line


def test_bad_command_lines_are_refused(runs, capsys):
    run = f"run={runs['table'] / 'seed_0'}"
    assert "unknown key 'foo'" in refused(capsys, run, "foo=1")
    assert "run=<run dir> is required" in refused(capsys, "episodes=3")
    assert "policy=best is not allowed" in refused(capsys, run, "policy=best")
    assert "episodes=0 is not allowed" in refused(capsys, run, "episodes=0")
    assert "is not key=value" in refused(capsys, run, "--episodes")


def test_the_script_and_its_entry_point(tmp_path):
    script = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "evaluate.py"), f"run={tmp_path / 'none'}"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert script.returncode == 2
    assert script.stderr.strip() == f"error: run={tmp_path / 'none'}: no such directory"
    assert 'dcm-evaluate = "dcm_torchrl.evaluate:main"' in (ROOT / "pyproject.toml").read_text()
