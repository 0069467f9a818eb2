"""The benchmark: its references obey the package's rules, and its tables show what it measured.

The references (``dcm_torchrl/benchmark/references.py``) are only a yardstick if they simulate
the same task and learn by the same rule as the package. Their random streams differ from the
env's by design, so they are compared with it on hand-made states where no randomness matters,
on the statistics of a long random-action run, and on the update of one and the same transition;
the Python reference is held to the raw-torch one step by step, with the same random draws.

``scripts/bench.py`` runs in-process through ``main(argv)`` at the smallest sizes: one eager run
of every level and table, and one ``--compile`` run (the only compilation here) shared by the
tests of the compiled level. No test asserts a speed: they check that every number in the
tables is the measured one, or the ratio of two measured ones.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import io
import json
import math
import random
import statistics
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
import torch._dynamo.utils
from helpers import place

from dcm_torchrl.benchmark import COMPILED, LEVELS, NEURAL, harness, neural
from dcm_torchrl.benchmark.references import (
    CarefulMovingTarget,
    PythonMovingTarget,
    TorchMovingTarget,
)
from dcm_torchrl.benchmark.report import fmt_rate, fmt_ratio
from dcm_torchrl.config import ENV_CONFIGS, MLPQConfig
from dcm_torchrl.envs import MovingTargetEnv, make_env
from dcm_torchrl.rng import CounterRNG
from dcm_torchrl.trainer import Trainer

ROOT = Path(__file__).resolve().parents[1]


def _load_script(name: str):
    """A script of ``scripts/`` as a module (scripts are files, not an importable package)."""
    spec = importlib.util.spec_from_file_location(f"{name}_script", ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


bench = _load_script("bench")
CAREFUL_TITLE = "Against the careful reference (c), eager torch written for speed (moving target)"
HOLD = MovingTargetEnv(n_robots=1).holding_state  # 361 on the default 10 x 10 grid
TINY = ("--repeats", "1", "--seconds", "0.01")  # one repetition of ~10 ms per measurement


def _run_main(argv: list[str]) -> dict:
    """``bench.main(argv)`` in this process; its return code, stdout and the two files."""
    out = Path(argv[argv.index("--out") + 1])
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        rc = bench.main(argv)
    return {
        "rc": rc,
        "stdout": stdout.getvalue(),
        "data": json.loads((out / "bench.json").read_text()),
        "md": (out / "bench.md").read_text(),
        "out": out,
    }


def _tables(md: str) -> dict[str, list[dict[str, str]]]:
    """The markdown tables of a report by section title, each row as ``{header: cell}``.

    A header that repeats is suffixed: the package table's level ``env`` is ``"env (2)"``.
    """
    tables, title, header = {}, None, None
    for line in md.splitlines():
        if line.startswith("### "):
            title, header = line[4:], None
        elif line.startswith("|") and title is not None:
            cells = [c.strip() for c in line.strip("|").split("|")]
            if header is None:
                header = [c if c not in cells[:i] else f"{c} (2)" for i, c in enumerate(cells)]
                tables[title] = []
            elif not all(set(c) <= set("-:") for c in cells):
                tables[title].append(dict(zip(header, cells, strict=True)))
    return tables


def _by_key(data: dict) -> dict[tuple, dict]:
    return {(r["impl"], r["env"], r["level"], r["B"], r["n"]): r for r in data["results"]}


def _rate(rows, *key) -> float:
    return rows[key]["agent_steps_per_s"]


# ------------------------------------------------------------------ the command line
@pytest.fixture(scope="module")
def eager_run(tmp_path_factory):
    """The smallest run of every eager level, table and reference (both envs, independent
    runs, B = 1 for the like-for-like Python comparison and B = 4 for a batch)."""
    out = tmp_path_factory.mktemp("bench") / "eager"
    argv = ["--quick", "--batch", "1,4", "--robots", "2", *TINY, "--runs", "--out", str(out)]
    return _run_main(argv)


@pytest.fixture(scope="module")
def compiled_run(tmp_path_factory):
    """One ``--compile`` run (one configuration, compiled once), shared by the tests of the
    compiled level; ``torch.compile`` is spied on to count what gets compiled."""
    out = tmp_path_factory.mktemp("bench") / "compiled"
    compiled = []
    real_compile = torch.compile

    def spy(fn, *args, **kwargs):
        compiled.append(fn)
        return real_compile(fn, *args, **kwargs)

    # B = 400: 800 samples against the table's 724 rows, so the fused step takes the per-row
    # paths of acting and bootstrapping (tests/test_compile.py compiles the same configuration)
    argv = ["--envs", "moving_target", "--batch", "400", "--robots", "2", *TINY, "--compile"]
    graphs = torch._dynamo.utils.counters["stats"]
    before = graphs["unique_graphs"]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(torch, "compile", spy)
        run = _run_main([*argv, "--out", str(out)])
    return {**run, "compiled": compiled, "graphs": graphs["unique_graphs"] - before}


def test_smallest_run_writes_json_and_markdown(eager_run):
    assert eager_run["rc"] == 0
    data = eager_run["data"]
    assert {"machine", "settings", "results", "ratios", "wall_s"} <= data.keys()
    assert {"cpu", "torch_threads", "torch", "device", "load_avg_start", "load_avg_end"} <= data[
        "machine"
    ].keys()
    s = data["settings"]
    assert (s["batch"], s["robots"], s["torchrl_batch"], s["torchrl_robots"]) == (
        [1, 4],
        [2],
        [1, 4],
        2,
    )
    assert (s["repeats"], s["seconds"], s["envs"]) == (1, 0.01, ["moving_target", "box_pushing"])
    assert s["runs"] and s["quick"] and not s["compile"] and "--runs" in s["argv"]
    seen = Counter((r["impl"], r["env"], r["level"], r["B"], r["n"]) for r in data["results"])
    expected = set()
    for env in ("moving_target", "box_pushing"):
        for B in (1, 4):
            expected |= {(impl, env, lv, B, 2) for impl in ("package", "runs") for lv in LEVELS}
            expected.add(("torchrl", env, "env", B, 2))
    for B in (1, 4):
        expected |= {("raw_torch", "moving_target", lv, B, 2) for lv in LEVELS}
        expected.add(("careful", "moving_target", "train", B, 2))
    expected |= {("python", "moving_target", lv, 1, 2) for lv in LEVELS}
    assert set(seen) == expected and set(seen.values()) == {1}  # each measured exactly once
    for r in data["results"]:
        # The rates are what the one repetition's time says: B n agent-steps per iteration.
        (t,) = r["times_s"]
        assert r["iters"] >= 1 and t > 0 and r["peak_mem_mb"] > 0
        agent_steps = r["B"] * r["n"]
        assert r["agent_steps_per_s"] == pytest.approx(agent_steps * r["iters"] / t, rel=1e-12)
        assert r["ns_per_agent_step"] == pytest.approx(1e9 / r["agent_steps_per_s"], rel=1e-12)
        assert r["steps_per_s"] == pytest.approx(r["agent_steps_per_s"] / agent_steps, rel=1e-12)
    # What is printed is what is written: one progress line per measurement, then the report.
    stdout, md = eager_run["stdout"], eager_run["md"]
    assert stdout.count("agent-steps/s  ") == len(data["results"])
    assert md.rstrip("\n") in stdout
    assert f"wrote {eager_run['out'] / 'bench.json'} and {eager_run['out'] / 'bench.md'}" in stdout


def test_ratios_are_the_ratios_of_the_measured_rates(eager_run):
    data = eager_run["data"]
    rows = _by_key(data)
    package = [r for r in data["results"] if r["impl"] == "package"]
    assert [(r["env"], r["level"], r["B"], r["n"]) for r in data["ratios"]] == [
        (r["env"], r["level"], r["B"], r["n"]) for r in package
    ]
    for q in data["ratios"]:
        env, level, B, n = q["env"], q["level"], q["B"], q["n"]
        pkg = _rate(rows, "package", env, level, B, n)
        if env == "moving_target":  # the references exist for the moving target only
            raw = _rate(rows, "raw_torch", env, level, B, n)
            py = _rate(rows, "python", env, level, 1, n)  # one environment, whatever B
            assert q["vs_raw_torch"] == pytest.approx(pkg / raw, rel=1e-12)
            assert q["vs_python"] == pytest.approx(pkg / py, rel=1e-12)
            if level == "train":  # the careful reference is a whole step
                careful = _rate(rows, "careful", env, "train", B, n)
                assert q["vs_careful"] == pytest.approx(pkg / careful, rel=1e-12)
            else:
                assert q["vs_careful"] is None
        else:
            assert q["vs_raw_torch"] is None and q["vs_python"] is None
            assert q["vs_careful"] is None
        if level == "env":  # TorchRL's API is timed at the env level only
            tl = _rate(rows, "torchrl", env, "env", B, n)
            assert q["vs_torchrl_api"] == pytest.approx(pkg / tl, rel=1e-12)
        else:
            assert q["vs_torchrl_api"] is None


def test_tables_show_the_measured_numbers_and_their_ratios(eager_run):
    data = eager_run["data"]
    rows = _by_key(data)
    ratio = {(q["env"], q["level"], q["B"], q["n"]): q for q in data["ratios"]}
    tables = _tables(eager_run["md"])
    (title_b,) = [t for t in tables if t.startswith("Against reference (b)")]
    assert list(tables) == [
        "Package throughput (agent-steps/s, median)",
        CAREFUL_TITLE,
        "Against reference (a), raw batched torch (moving target)",
        title_b,
        "Cost per agent-step, ns, `train` (moving_target): rows B, columns n",
        "Cost per agent-step, ns, `train` (box_pushing): rows B, columns n",
        "Independent runs vs the shared learner (agent-steps/s)",
        "TorchRL public API vs the lean path (env only, agent-steps/s)",
    ]

    pkg = tables["Package throughput (agent-steps/s, median)"]
    assert [(r["env"], r["B"], r["n"]) for r in pkg] == [
        (env, str(B), "2") for env in ("moving_target", "box_pushing") for B in (1, 4)
    ]
    for r in pkg:
        key = (r["env"], int(r["B"]), int(r["n"]))
        for lv in LEVELS:
            assert r["env (2)" if lv == "env" else lv] == fmt_rate(
                _rate(rows, "package", key[0], lv, *key[1:])
            )
        train = rows[("package", key[0], "train", *key[1:])]
        assert r["ns/agent-step"] == f"{train['ns_per_agent_step']:,.0f}"  # the last level's
        assert r["peak MB"] == f"{train['peak_mem_mb']:.0f}"
        assert COMPILED not in r

    careful = tables[CAREFUL_TITLE]
    assert [r["B"] for r in careful] == ["1", "4"]
    for r in careful:
        B, n = int(r["B"]), int(r["n"])
        ref = _rate(rows, "careful", "moving_target", "train", B, n)
        assert r["careful agent-steps/s"] == fmt_rate(ref)
        expected = _rate(rows, "package", "moving_target", "train", B, n) / ref
        assert r["train"] == fmt_ratio(expected)
        assert COMPILED not in r

    raw = tables["Against reference (a), raw batched torch (moving target)"]
    assert [r["B"] for r in raw] == ["1", "4"]
    for r in raw:
        B, n = int(r["B"]), int(r["n"])
        assert r["raw train agent-steps/s"] == fmt_rate(
            _rate(rows, "raw_torch", "moving_target", "train", B, n)
        )
        for lv in LEVELS:
            expected = _rate(rows, "package", "moving_target", lv, B, n) / _rate(
                rows, "raw_torch", "moving_target", lv, B, n
            )
            assert (
                r[lv]
                == fmt_ratio(expected)
                == fmt_ratio(ratio[("moving_target", lv, B, n)]["vs_raw_torch"])
            )

    py = tables[title_b]
    assert [r["level"] for r in py] == list(LEVELS)
    for r in py:
        lv, n = r["level"], int(r["n"])
        python = _rate(rows, "python", "moving_target", lv, 1, n)
        assert r["python agent-steps/s"] == fmt_rate(python)
        for B in (1, 4):
            pkg_rate = _rate(rows, "package", "moving_target", lv, B, n)
            assert r[f"pkg B={B}"] == fmt_ratio(pkg_rate / python)
        assert r["raw B=1"] == fmt_ratio(
            _rate(rows, "raw_torch", "moving_target", lv, 1, n) / python
        )
    assert "B=1 is the like-for-like" in eager_run["md"]

    for env in ("moving_target", "box_pushing"):
        cost = tables[f"Cost per agent-step, ns, `train` ({env}): rows B, columns n"]
        for r in cost:
            B = int(r["B \\ n"])
            assert r["n=2"] == f"{rows[('package', env, 'train', B, 2)]['ns_per_agent_step']:,.0f}"

    runs = tables["Independent runs vs the shared learner (agent-steps/s)"]
    assert {(r["env"], r["level"], r["B"]) for r in runs} == {
        (env, "train", str(B)) for env in ("moving_target", "box_pushing") for B in (1, 4)
    }
    for r in runs:
        key = (r["env"], "train", int(r["B"]), int(r["n"]))
        shared, alone = _rate(rows, "package", *key), _rate(rows, "runs", *key)
        assert (r["shared"], r["runs"]) == (fmt_rate(shared), fmt_rate(alone))
        assert r["runs / shared"] == fmt_ratio(alone / shared)
        assert r["peak MB"] == f"{rows[('runs', *key)]['peak_mem_mb']:.0f}"

    torchrl = tables["TorchRL public API vs the lean path (env only, agent-steps/s)"]
    assert len(torchrl) == 4
    for r in torchrl:
        key = (r["env"], "env", int(r["B"]), int(r["n"]))
        lean, tl = _rate(rows, "package", *key), _rate(rows, "torchrl", *key)
        assert (r["step_tensors"], r["step_and_maybe_reset"]) == (fmt_rate(lean), fmt_rate(tl))
        assert r["lean / TorchRL"] == fmt_ratio(lean / tl)


def test_compiled_level_is_timed_once_with_its_ratio(compiled_run):
    assert compiled_run["rc"] == 0
    # Only the compiled Trainer's joint step is compiled, into one graph that the timed
    # repetitions reuse (no recompilation); the eager levels are not compiled.
    assert [fn.__name__ for fn in compiled_run["compiled"]] == ["joint_step"]
    assert compiled_run["graphs"] == 1
    data = compiled_run["data"]
    assert data["settings"]["compile"] and not data["settings"]["runs"]
    rows = _by_key(data)
    compiled = [r for r in data["results"] if r["level"] == COMPILED]
    assert [(r["impl"], r["env"], r["B"], r["n"]) for r in compiled] == [
        ("package", "moving_target", 400, 2)
    ]
    (c,) = compiled
    assert c["agent_steps_per_s"] == pytest.approx(800 * c["iters"] / c["times_s"][0], rel=1e-12)
    (q,) = [q for q in data["ratios"] if q["level"] == COMPILED]
    # The fused step does the work of `train`, so it is compared with the references' train.
    raw = _rate(rows, "raw_torch", "moving_target", "train", 400, 2)
    py = _rate(rows, "python", "moving_target", "train", 1, 2)
    careful = _rate(rows, "careful", "moving_target", "train", 400, 2)
    assert q["vs_raw_torch"] == pytest.approx(c["agent_steps_per_s"] / raw, rel=1e-12)
    assert q["vs_careful"] == pytest.approx(c["agent_steps_per_s"] / careful, rel=1e-12)
    assert q["vs_python"] == pytest.approx(c["agent_steps_per_s"] / py, rel=1e-12)
    assert q["vs_torchrl_api"] is None


def test_compiled_level_appears_in_the_tables(compiled_run):
    data, md = compiled_run["data"], compiled_run["md"]
    rows = _by_key(data)
    c = rows[("package", "moving_target", COMPILED, 400, 2)]
    (q,) = [q for q in data["ratios"] if q["level"] == COMPILED]
    assert "`compiled`: the same with compile=true" in md
    assert "| B | n | raw train agent-steps/s | env | act | train | compiled |" in md
    tables = _tables(md)
    (pkg,) = tables["Package throughput (agent-steps/s, median)"]
    assert pkg[COMPILED] == fmt_rate(c["agent_steps_per_s"])
    assert pkg["ns/agent-step"] == f"{c['ns_per_agent_step']:,.0f}"  # of the last level
    (raw,) = tables["Against reference (a), raw batched torch (moving target)"]
    assert raw[COMPILED] == fmt_ratio(q["vs_raw_torch"])
    (careful,) = tables[CAREFUL_TITLE]
    assert careful[COMPILED] == fmt_ratio(q["vs_careful"])
    (cost,) = tables["Cost per agent-step, ns, `compiled` (moving_target): rows B, columns n"]
    assert cost["n=2"] == f"{c['ns_per_agent_step']:,.0f}"
    assert "Independent runs" not in md  # no --runs


# ------------------------------------------------------------------ the neural step
@pytest.fixture(scope="module")
def neural_run(tmp_path_factory):
    """``--neural-only`` at the smallest size, every observation of ``NEURAL_ENV_OPTIONS``."""
    out = tmp_path_factory.mktemp("bench") / "neural"
    backward = torch.Tensor.backward
    argv = ["--neural-only", "--neural-batch", "64", "--neural-robots", "2", *TINY]
    run = _run_main([*argv, "--out", str(out)])
    return {**run, "backward_restored": torch.Tensor.backward is backward}


def test_neural_step_is_timed_past_learning_starts_with_its_breakdown(neural_run):
    assert neural_run["rc"] == 0 and neural_run["backward_restored"]
    data = neural_run["data"]
    s = data["settings"]
    assert s["neural"] and not s["tabular"]
    assert (s["neural_batch"], s["neural_robots"]) == ([64], [2])
    assert s["neural_obs"] == list(neural.NEURAL_ENV_OPTIONS)
    rows = data["results"]
    assert [(r["impl"], r["env"], r["level"], r["B"], r["n"], r["variant"]) for r in rows] == [
        (NEURAL, neural.NEURAL_ENV, "train", 64, 2, label) for label in neural.NEURAL_ENV_OPTIONS
    ]  # no tabular rows, no references
    assert data["ratios"] == []
    for r in rows:
        (t,) = r["times_s"]
        assert r["iters"] >= 1 and t > 0 and math.isfinite(r["agent_steps_per_s"])
        assert r["agent_steps_per_s"] == pytest.approx(64 * 2 * r["iters"] / t, rel=1e-12)
        assert r["env_options"] == neural.NEURAL_ENV_OPTIONS[r["variant"]]
        assert r["q"] == dataclasses.asdict(MLPQConfig())  # the default MLP
        # Filled past learning_starts first: every timed step took its gradient step.
        assert r["fill_steps"] == -(-r["learning_starts"] // 64)
        assert r["buffer_len"] >= r["learning_starts"] and r["grad_steps_per_step"] == 1
        b = r["breakdown"]
        assert [p["part"] for p in b["parts"]] == neural.part_names() and b["steps"] >= 1
        for p in b["parts"]:
            assert math.isfinite(p["s_per_step"]) and p["s_per_step"] >= 0, p
            if p["part"] != neural.OTHER:
                assert p["s_per_step"] > 0, p
        calls = {p["part"]: p["calls_per_step"] for p in b["parts"]}
        assert calls["env step"] == calls["action forward"] == calls["buffer extend"] == 1
        assert calls["buffer sample"] == calls["loss forward"] == calls["soft update"] == 1
        assert calls["optimizer step"] == 2  # zero_grad + step
        assert sum(p["s_per_step"] for p in b["parts"]) == pytest.approx(b["total_s"])
        assert sum(p["share"] for p in b["parts"]) == pytest.approx(1.0)


def test_neural_tables_show_the_measured_numbers(neural_run):
    data, md = neural_run["data"], neural_run["md"]
    tables = _tables(md)
    assert list(tables) == [
        "Neural training step (`q=mlp`, agent-steps/s, median)",
        "Where the neural step's time goes (ms per joint step)",
    ]
    rows = data["results"]
    table = tables["Neural training step (`q=mlp`, agent-steps/s, median)"]
    assert [(t["obs"], t["B"], t["n"]) for t in table] == [(r["variant"], "64", "2") for r in rows]
    for t, r in zip(table, rows, strict=True):
        assert t["agent-steps/s"] == fmt_rate(r["agent_steps_per_s"])
        assert t["ms/step"] == f"{1e3 / r['steps_per_s']:.2f}"
        assert (t["grad steps/step"], t["batch"]) == ("1", str(MLPQConfig().batch_size))
    parts = tables["Where the neural step's time goes (ms per joint step)"]
    assert [p["part"] for p in parts] == [
        *neural.part_names(),
        "instrumented step (sum)",
        "timed step (median, above)",
    ]
    for r in rows:
        column = f"{r['variant']} B=64 n=2 ms"
        for p in parts[:-2]:
            entry = neural.part(r["breakdown"], p["part"])
            assert p[column] == f"{1e3 * entry['s_per_step']:.3f}"
            assert p["share"] != "" and len(p) == 1 + 2 * len(rows)
        assert parts[-2][column] == f"{1e3 * r['breakdown']['total_s']:.3f}"
        assert parts[-1][column] == f"{1e3 / r['steps_per_s']:.3f}"


def test_timed_calls_leave_the_trainer_as_it_was():
    q = MLPQConfig(batch_size=8, learning_starts=8, buffer_size=64)
    trainer = Trainer(neural.neural_train_config(4, 2, "cpu", q=q))
    assert neural.fill_buffer(trainer) == 2
    owners = neural._owners(trainer)
    instances = {name: o for name, o in owners.items() if name != "tensor"}
    before = {name: set(vars(o)) for name, o in instances.items()}
    backward = torch.Tensor.backward
    b = neural.time_parts(trainer, 3, torch.device("cpu"))
    assert b["steps"] == 3 and neural.part(b, "loss backward")["calls_per_step"] == 1
    # The wrappers were instance attributes shadowing the methods, and are gone again.
    assert {name: set(vars(o)) for name, o in instances.items()} == before
    for name, o in instances.items():
        assert not {attr for _, owner, attr in neural.PARTS if owner == name} & vars(o).keys()
    assert torch.Tensor.backward is backward
    trainer.train_step()  # and it still trains


def test_options_fill_in_from_the_presets():
    quick = bench.parse_args(["--quick"])
    assert (quick.batch, quick.robots, quick.repeats, quick.seconds) == ([1, 1024], [2, 8], 3, 0.12)
    assert quick.envs == ["moving_target", "box_pushing"] and quick.torchrl_batch == [1, 1024]
    full = bench.parse_args([])
    assert (full.batch, full.robots, full.repeats, full.seconds) == (
        [1, 64, 1024, 16384],
        [2, 8, 32],
        3,
        0.5,
    )
    assert full.torchrl_batch == [1, 64, 1024] and not (full.compile or full.runs)
    mine = bench.parse_args(
        ["--quick", "--batch", "2048,4096", "--seconds", "2", "--envs", "box_pushing"]
    )
    assert (mine.batch, mine.seconds, mine.repeats, mine.envs) == (
        [2048, 4096],
        2.0,
        3,
        ["box_pushing"],
    )
    assert mine.torchrl_batch == [2048]  # none <= 1024: the smallest
    assert bench.parse_args(["--torchrl-batch", "8,16"]).torchrl_batch == [8, 16]
    for argv in ([], ["--quick"]):
        args = bench.parse_args(argv)
        assert not args.neural and args.tabular and not args.no_references
        assert (args.neural_batch, args.neural_robots) == ([1024], [8])  # the size
    both = bench.parse_args(["--neural", "--neural-obs", "index"])
    assert both.neural and both.tabular and not both.no_references and both.neural_obs == ["index"]
    only = bench.parse_args(["--neural-only", "--neural-batch", "64,128"])
    assert only.neural and not only.tabular and only.no_references
    assert only.neural_batch == [64, 128] and only.neural_obs == list(neural.NEURAL_ENV_OPTIONS)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--envs", "moving_target,maze"], "unknown env 'maze'"),
        (["--repeats", "0"], "--repeats must be >= 1"),
        (["--seconds", "0"], "--seconds > 0"),
        (["--neural-obs", "pixels"], "unknown --neural-obs 'pixels'"),
    ],
)
def test_bad_options_are_refused(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_:
        bench.parse_args(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert message in err
    if "unknown env" in message:  # the names come from the one registry, config.ENV_CONFIGS
        assert str(sorted(ENV_CONFIGS)) in err


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message without CUDA")
def test_cuda_without_cuda_is_refused_before_anything_runs(tmp_path, capsys):
    assert bench.main(["--device", "cuda", "--out", str(tmp_path)]) == 2
    assert "CUDA is not available" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


# ------------------------------------------------------------------ the harness
class FakeClock:
    """``time.perf_counter`` that only the step advances: every timing is exact."""

    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _measure(monkeypatch, cost, **kw):
    clock = FakeClock()
    monkeypatch.setattr(harness, "time", SimpleNamespace(perf_counter=clock))
    calls = []

    def step(i):
        calls.append(i)
        clock.now += cost(i)

    m = harness.measure(step, device=torch.device("cpu"), **kw)
    return m, calls


def test_measure_calibrates_one_repetition_to_the_target_duration(monkeypatch):
    unit = 2.0**-10  # exact in binary, so the fake times add up exactly
    m, calls = _measure(monkeypatch, lambda i: unit, seconds=0.25, repeats=3)
    assert calls == list(range(len(calls)))  # step(i) counts up through warm-up and timing
    assert m["iters"] == round(0.25 / unit)  # one repetition lasts ~seconds
    assert m["times_s"] == [0.25] * 3 and m["per_iter_s"] == unit
    timed = 3 * m["iters"]
    assert 2 <= len(calls) - timed < timed  # warm-up and calibration cost less than the timing


def test_measure_reports_the_median_repetition(monkeypatch):
    unit = 2.0**-10
    _, calls = _measure(monkeypatch, lambda i: unit, seconds=0.25, repeats=3)
    first_timed = len(calls) - 3 * round(0.25 / unit)
    # The same run with one slow call in the first timed repetition: an outlier, not the median.
    m, _ = _measure(
        monkeypatch,
        lambda i: unit + (1.0 if i == first_timed + 7 else 0.0),
        seconds=0.25,
        repeats=3,
    )
    assert m["times_s"] == [1.25, 0.25, 0.25]
    assert m["per_iter_s"] == statistics.median(m["times_s"]) / m["iters"] == unit


def test_record_turns_a_measurement_into_rates(capsys):
    results = []
    m = {"iters": 10, "times_s": [0.02, 0.01, 0.03], "per_iter_s": 0.002}
    row = harness.record(results, "package", "moving_target", "train", 4, 2, m, 12.5)
    assert results == [row]
    assert row["agent_steps_per_s"] == pytest.approx(4 * 2 / 0.002)  # 4000
    assert row["ns_per_agent_step"] == pytest.approx(250_000.0)
    assert row["steps_per_s"] == pytest.approx(500.0)
    assert (row["iters"], row["times_s"], row["peak_mem_mb"]) == (10, m["times_s"], 12.5)
    line = capsys.readouterr().out
    assert "4 k agent-steps/s" in line and "spread 100.0%" in line  # (0.03 - 0.01) / 0.02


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


def test_references_default_to_the_configuration_the_package_is_timed_with():
    cfg = harness.train_config("moving_target", 4, 2, "cpu")
    env, algo = cfg.env, cfg.algo
    # The references hard-code what these options select: relative observations, a moving
    # target, the uniform f = 1/n, frozen waiting robots, constant Boltzmann exploration.
    assert (env.observation, env.target_moves) == ("relative", True)
    assert (algo.name, algo.correlation, algo.waiting, algo.exploration) == (
        "dcm",
        "uniform",
        "frozen",
        "boltzmann",
    )
    assert algo.temperature_final is None and algo.beta is None and algo.init_q == 0.0
    package = make_env(env, n_robots=2, num_envs=4)
    raw, py = TorchMovingTarget(4, 2), PythonMovingTarget(2)
    for ref in (raw, py):
        assert (ref.G, ref.max_steps) == (env.grid_size, env.max_steps)
        assert (ref.alpha, ref.gamma, ref.temperature) == (algo.alpha, algo.gamma, algo.temperature)
        assert (ref.holding_state, ref.n_states) == (package.holding_state, package.n_states)
        assert ref.n_actions == package.n_actions
    assert not raw.q.any() and not any(py.q)  # tables start at init_q = 0
    assert (raw.step_reward, raw.bump_reward, raw.grab_reward) == (
        env.step_reward,
        env.bump_reward,
        env.grab_reward,
    )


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
    raw = TorchMovingTarget(B, n, seed=0)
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
    py = PythonMovingTarget(n, seed=0)
    _set_py(py, position, target, holding)
    _, w, r_py, _, term_py = py.env_step(list(action))
    assert r_py == reward and term_py == terminated and w == list(holding)


def test_references_truncate_and_reset():
    raw = TorchMovingTarget(4, 2, max_steps=10, seed=0)
    _set_raw(raw, [[0, 0], [9, 9]], [5, 5], [False, False], steps=9)
    raw.env_step(torch.zeros(4, 2, dtype=torch.int64))
    assert (raw.steps == 0).all()
    # A fresh spawn: nobody holds, nobody on the target.
    assert not raw.holding.any()
    assert not (raw.position == raw.target[:, None]).all(-1).any()
    py = PythonMovingTarget(2, max_steps=10, seed=0)
    _set_py(py, [[0, 0], [9, 9]], [5, 5], [False, False], steps=9)
    _, _, _, next_obs, terminated = py.env_step([0, 0])
    assert not terminated and HOLD not in next_obs  # truncated, not captured
    assert py.steps == 0 and not any(py.holding) and py.target not in py.position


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
    raw = TorchMovingTarget(B, n, seed=1)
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
    py = PythonMovingTarget(3, max_steps=50, seed=0)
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


class _TargetMoves(random.Random):
    """A ``random.Random`` whose draws of the target's move (``randrange(5)``) are given."""

    def __init__(self, move: int):
        super().__init__(0)
        self.move = move

    def randrange(self, *args):
        return self.move if args == (5,) else super().randrange(*args)


def _chase(position, target) -> int:
    """The move (up, down, left, right) that closes the larger offset to the target."""
    dr, dc = target[0] - position[0], target[1] - position[1]
    if abs(dr) >= abs(dc):
        return 0 if dr < 0 else 1
    return 2 if dc < 0 else 3


def _staged(k: int, move: int):
    """Every 25 steps a hand-made state for a rare rule: two robots grab at once (a capture),
    or the target's coming ``move`` lands it on a robot that bumps (+180 on top of -90).
    Returns ``(position, target, action)``, or None for a step of the free run."""
    if k % 25 == 12:
        return [[5, 4], [5, 6]], [5, 5], [3, 2]
    if k % 25 == 0 and move < 4:  # not "stay"
        robot, bump = ([0, 5], 0) if move >= 2 else ([5, 0], 2)  # up / left off the grid
        dr, dc = TorchMovingTarget.MOVES[move]
        return [robot, [9, 9]], [robot[0] - dr, robot[1] - dc], [bump, 0]
    return None


def test_python_reference_steps_exactly_like_the_raw_one():
    """Lockstep from the raw reference's states, with its target move: the same step.

    The robots mostly chase the target, so that grabs, captures and truncations are all
    frequent; staged steps add the rarest rules.
    """
    n, T = 2, 2000
    raw = TorchMovingTarget(1, n, max_steps=12, seed=2)
    py = PythonMovingTarget(n, max_steps=12, seed=0)
    rng = random.Random(1)
    events = Counter()
    for k in range(T):
        ahead = torch.Generator().set_state(raw.gen.get_state())  # raw draws its move first
        move = int(torch.randint(0, 5, (1,), generator=ahead))
        staged = _staged(k, move)
        if staged is not None:
            _set_raw(raw, staged[0], staged[1], [False, False], steps=int(raw.steps[0]))
        position, target = raw.position[0].tolist(), raw.target[0].tolist()
        _set_py(py, position, target, raw.holding[0].tolist(), steps=int(raw.steps[0]))
        py.rng = _TargetMoves(move)
        if staged is not None:
            action = staged[2]
        else:
            action = [
                _chase(p, target) if rng.random() < 0.35 else rng.randrange(4) for p in position
            ]
        obs, waiting, reward, next_obs, terminated = raw.env_step(torch.tensor([action]))
        assert py.env_step(action) == (
            obs[0].tolist(),
            waiting[0].tolist(),
            reward[0].tolist(),
            next_obs[0].tolist(),
            bool(terminated[0]),
        )
        done = bool(raw.steps[0] == 0)
        assert (py.steps == 0) == done  # both reset after a capture or after max_steps
        events.update(reward[0].tolist())
        events["double grab"] += sum(r in (90.0, 179.0) for r in reward[0].tolist()) >= 2
        events["capture"] += bool(terminated[0])
        events["truncation"] += done and not bool(terminated[0])
    # Every kind of step happened: moves, bumps, grabs (by a move, by the target's move onto a
    # bumped robot, two at once), holding, captures and truncations.
    kinds = (-1.0, -90.0, 0.0, 179.0, 90.0, "double grab", "capture", "truncation")
    assert all(events[k] >= 10 for k in kinds), events


def test_references_update_like_the_package_learner():
    """The DCM step of the package's learner and of each reference, on the same transitions:
    random joint steps from a random table, and every 10th step a staged capture (all but one
    robot hold, the last one grabs; at B > 1 in every env at once, so the entry is hit B times)."""
    gen = torch.Generator().manual_seed(3)
    for B, n, steps in ((256, 2, 30), (1, 3, 150)):
        trainer = Trainer(harness.train_config("moving_target", B, n, "cpu"))
        env, learner = trainer.env, trainer.learner
        table = learner.q_table.table.detach()  # [n, S, A], the learner's storage
        table.copy_(100 * torch.randn(table.shape, generator=gen))
        raw = TorchMovingTarget(B, n)
        raw.q.copy_(table.reshape(-1))
        py = PythonMovingTarget(n) if B == 1 else None
        if py is not None:
            py.q = table.reshape(-1).double().tolist()
        start, duplicates, frozen, captures = table.clone(), 0, 0, 0
        for k in range(steps):
            action = torch.randint(0, 4, (B, n), generator=gen)
            if k % 10 == 5:
                place(env, [[5, 5]] * (n - 1) + [[5, 4]], [5, 5], [True] * (n - 1) + [False])
                action[:, -1] = 3  # right, onto the target
            t = env.step_tensors(action)
            learner.update(t)
            x = (t.observation, t.waiting, t.action, t.reward, t.next_observation, t.terminated)
            raw.update(*x)
            torch.testing.assert_close(raw.q.view_as(table), table, rtol=1e-6, atol=1e-4)
            if py is not None:
                py.update(*(v[0].tolist() for v in x[:5]), bool(t.terminated[0]))
                expected = torch.tensor(py.q, dtype=torch.float64).view_as(table)
                torch.testing.assert_close(table.double(), expected, rtol=1e-5, atol=1e-3)
            entry = ((raw.row + t.observation) * 4 + t.action)[~t.waiting]  # updated entries
            duplicates += entry.numel() - entry.unique().numel()
            frozen, captures = frozen + int(t.waiting.sum()), captures + int(t.terminated.sum())
            env.reset_finished(t.terminated | t.truncated)
        assert not torch.equal(table, start)
        # What the rules are about happened: entries hit by several envs (their mean is taken),
        # frozen holders (not updated) and captures (no bootstrap).
        assert frozen > 0 and captures >= steps // 10 and (duplicates > B or B == 1)


def test_references_sample_from_the_boltzmann_distribution():
    q, T, draws = torch.tensor([0.0, 1.0, 2.0, 3.0]), 2.0, 20_000
    expected = torch.softmax(q / T, -1).tolist()
    s = 17  # an arbitrary state
    raw = TorchMovingTarget(draws, 1, temperature=T, seed=0)
    raw.q.view(-1, 4)[s] = q
    action = raw.act(torch.full((draws, 1), s))
    freq = torch.bincount(action.reshape(-1), minlength=4) / draws
    assert freq.tolist() == pytest.approx(expected, abs=0.015)
    py = PythonMovingTarget(1, temperature=T, seed=0)
    py.q[4 * s : 4 * s + 4] = q.tolist()
    counts = Counter(py.act([s])[0] for _ in range(draws))
    assert [counts[a] / draws for a in range(4)] == pytest.approx(expected, abs=0.015)


# ------------------------------------------------------------------ the careful reference
class _PackageDraws:
    """The careful reference's random quantities drawn from the package's own counter-based
    streams (the env's and the policy's keys and clocks), in the order the package draws them:
    the robots' uniforms (policy clock), the target's moves (env clock, then the clock moves
    on, as ``env.step_tensors`` does), the reset's start states (env clock)."""

    def __init__(self, env, policy):
        self.env_rng = CounterRNG(env.rng.keys.clone(), counter=0)
        self.policy_rng = CounterRNG(policy.rng.keys.clone(), counter=policy.rng.counter)
        self.n = env.n_robots

    def action_uniforms(self, out):
        out.copy_(self.policy_rng.uniform((self.n,), 0))  # [B, n], stream 0 as BoltzmannPolicy
        self.policy_rng.advance()

    def target_moves(self, out):
        out.copy_(self.env_rng.randint(5, (), MovingTargetEnv.STREAM_TARGET_MOVE))  # [B]
        self.env_rng.advance()

    def spawn(self, envs, cells, n):
        bits = self.env_rng.bits((n + 1,), MovingTargetEnv.STREAM_SPAWN)[envs]  # [k, n + 1]
        return (bits[:, 0] * cells) >> 32, (bits[:, 1:] * (cells - 1)) >> 32


@pytest.mark.parametrize("B, n", [(64, 4), (16, 8)])
def test_careful_reference_steps_exactly_like_the_package(B, n):
    """Driven by the package's random streams, the careful reference goes through the same
    states, actions, rewards, dones and Q tables as ``Trainer.train_step()`` (the default DCM
    learner), bit for bit, for 300 steps with short episodes (so that partial resets, captures
    and the mean over entries hit by several environments all happen)."""
    cfg = harness.train_config("moving_target", B, n, "cpu")
    cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, max_steps=25))
    trainer = Trainer(cfg)
    env, learner = trainer.env, trainer.learner
    draws = _PackageDraws(env, learner.policy)
    ref = CarefulMovingTarget(B, n, max_steps=25, draws=draws)
    draws.env_rng.counter = env.rng.counter  # the package's full reset moved its clock on
    G = env.grid_size
    table = learner.q_table.table.detach()  # [n, S, A]
    events = Counter()
    for _ in range(300):
        obs = ref.obs.clone()
        t = trainer.train_step()
        ref.train_step()
        assert torch.equal(obs.long(), t.observation)
        assert torch.equal(ref.action, t.action)
        assert torch.equal(ref.reward, t.reward)
        assert torch.equal(ref.terminated, t.terminated)
        assert torch.equal(ref.done, t.terminated | t.truncated)
        state = env.state  # after the partial reset
        assert torch.equal(
            ref.cell.long(), state["position"][..., 0] * G + state["position"][..., 1]
        )
        assert torch.equal(ref.target.long(), state["target"][:, 0] * G + state["target"][:, 1])
        assert torch.equal(ref.holding, state["waiting"])
        assert torch.equal(ref.steps.long(), state["step_count"])
        assert torch.equal(ref.obs.long(), env.observation()[0])
        assert torch.equal(ref.q.view_as(table), table)
        events["captures"] += int(t.terminated.sum())
        events["truncations"] += int(t.truncated.sum())
        events["holders"] += int(t.waiting.sum())
        entry = (t.observation * 4 + t.action + torch.arange(n) * ref.n_states * 4)[~t.waiting]
        events["duplicates"] += entry.numel() - entry.unique().numel()
    assert all(events[k] > 0 for k in ("captures", "truncations", "holders", "duplicates")), events


# ------------------------------------------------------------------ the sweep case
def test_sweep_case_times_the_grid_as_one_process_against_single_runs(tmp_path):
    """``--sweep-only``: the 90-run grid as one real train.py process and one of its jobs as its
    own process; the ratio is the extrapolated sequential time over the grid's, the runs land
    in run directories, and the report prints what was measured."""
    out = tmp_path / "sweep"
    argv = ["--sweep-only", "--sweep-steps", "20", "--sweep-sample", "1", "--out", str(out)]
    argv += ["--sweep-extra", "eval_interval=0 log_interval=10"]  # both sides; no evaluation
    run = _run_main(argv)
    assert run["rc"] == 0
    sweep = run["data"]["sweep"]
    assert sweep["runs"] == 90 and sweep["steps"] == 20 and len(sweep["sequential_wall_s"]) == 1
    assert sweep["extra"] == ["eval_interval=0", "log_interval=10"]
    assert "eval_interval=0 log_interval=10 grid.algo.alpha=" in sweep["grid_command"]
    assert all("eval_interval=0 log_interval=10" in job for job in sweep["sequential_sample"])
    assert sweep["sequential_estimate_s"] == pytest.approx(90 * sweep["sequential_wall_s"][0])
    assert sweep["speedup"] == pytest.approx(sweep["sequential_estimate_s"] / sweep["grid_wall_s"])
    assert sweep["grid_peak_rss_mb"] > 100 and sweep["sequential_peak_rss_mb"] > 100
    grid_runs = list((out / "sweep" / "grid").rglob("summary.json"))
    assert len(grid_runs) == 90  # every (point, seed) of the grid, a run directory each
    assert len(list((out / "sweep" / "sequential").rglob("summary.json"))) == 1
    assert "### A sweep as one batched run" in run["md"]
    assert f"**{sweep['speedup']:.1f}x**" in run["md"]
    assert run["data"]["results"] == []  # --sweep-only: nothing else timed


# ------------------------------------------------------------------ scripts/ab.py
def test_ab_refuses_a_path_that_is_not_a_checkout(tmp_path, capsys):
    """The interleaved A/B names the side whose path holds no package."""
    with pytest.raises(SystemExit):
        _load_script("ab").main(["--before", str(tmp_path), "--after", str(ROOT)])
    assert f"--before {str(tmp_path)!r} is not a checkout" in capsys.readouterr().err


def test_ab_measures_the_checkout_it_is_given(tmp_path):
    """A child that imports the package from elsewhere than its checkout stops, so a stale
    install cannot be timed in place of the code under test."""
    with pytest.raises(SystemExit, match="not the checkout"):
        _load_script("ab").measure(str(tmp_path))


def test_in_turns_times_careful_and_the_train_levels_round_after_round(tmp_path):
    """``--in-turns``: (c), eager and native in turns, each round's ratio to (c) as measured,
    and the table shows their median and range; nothing else is timed."""
    run = _run_main(["--in-turns", "--batch", "64", "--robots", "2", "--native",
                     "--repeats", "3", "--seconds", "0.02", "--out", str(tmp_path)])  # fmt: skip
    assert run["rc"] == 0 and run["data"]["results"] == []
    (row,) = run["data"]["in_turns"]
    rates = row["agent_steps_per_s"]
    assert set(rates) == {"careful", "train", "native"} and all(len(v) == 3 for v in rates.values())
    for level in ("train", "native"):
        expected = [x / c for x, c in zip(rates[level], rates["careful"], strict=True)]
        assert row["vs_careful"][level] == pytest.approx(expected)
    (cells,) = _tables(run["md"])[
        "Against the careful reference (c), timed in turns (moving target)"
    ]
    x = row["vs_careful"]["native"]
    assert cells["native"] == f"{fmt_ratio(statistics.median(x))} ({min(x):.2f}-{max(x):.2f})"
