"""Issue 14: what a run writes for TensorBoard beyond its scalars - the HPARAMS tab (its
hyper-parameters, final numbers and status, in its own event file) and its resolved config as
text - read back by TensorBoard's own HPARAMS plugin, as ``tensorboard --logdir`` serves it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers import train_py_in_process

from dcm_torchrl.logging import final_metrics, run_hparams

TINY = [
    "robots=2",
    "env.grid_size=5",
    "num_envs=4",
    "total_steps=400",
    "log_interval=200",
    "eval_interval=400",
    "eval_steps=100",
    "eval_envs=2",
    "progress=false",
]


def hparams_plugin(logdir: Path):
    """``post(route, body)``: the JSON TensorBoard's HPARAMS plugin answers for ``logdir``."""
    from tensorboard.backend.event_processing import data_provider, plugin_event_multiplexer
    from tensorboard.plugins import base_plugin
    from tensorboard.plugins.hparams.hparams_plugin import HParamsPlugin
    from werkzeug.test import Client

    multiplexer = plugin_event_multiplexer.EventMultiplexer()
    multiplexer.AddRunsFromDirectory(str(logdir))
    multiplexer.Reload()
    provider = data_provider.MultiplexerDataProvider(multiplexer, str(logdir))
    context = base_plugin.TBContext(
        logdir=str(logdir), multiplexer=multiplexer, data_provider=provider
    )
    apps = HParamsPlugin(context).get_plugin_apps()

    def post(route: str, body: dict) -> dict:
        response = Client(apps[route]).post(route, json=body)
        assert response.status_code == 200, response.get_data(as_text=True)
        return json.loads(response.get_data(as_text=True))

    return post


def session_events(run_dir: Path) -> list[str]:
    """The HPARAMS plugin's events in all of a run directory's event files, in order:
    ``"start"``, ``"end:<status>"``."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
    from tensorboard.plugins.hparams import api_pb2, metadata

    found = []
    for path in sorted(run_dir.glob("events.out.tfevents.*")):
        for event in EventFileLoader(str(path)).Load():
            for value in event.summary.value:
                if value.tag == metadata.SESSION_START_INFO_TAG:
                    found.append("start")
                elif value.tag == metadata.SESSION_END_INFO_TAG:
                    data = metadata.parse_session_end_info_plugin_data(
                        value.metadata.plugin_data.content
                    )
                    found.append(f"end:{api_pb2.Status.Name(data.status)}")
    return found


def test_run_hparams_flattens_the_config_without_operational_keys():
    config = {
        "algo": {"name": "dcm", "alpha": 0.9, "beta": None, "compile": False},
        "robots": 8,
        "compile": True,
        "progress": False,
        "resume": None,
        "checkpoint_interval": 10000,
        "presets_applied": ["task/moving_target", "preset/paper"],
    }
    assert run_hparams(config) == {
        "algo.name": "dcm",
        "algo.alpha": 0.9,
        "algo.compile": False,  # only top-level keys are operational
        "robots": 8,
        "compile": True,
        "presets_applied": "task/moving_target, preset/paper",
    }


def test_final_metrics_are_the_summary_numbers():
    summary = {
        "success_metric": "tasks_per_1000_steps",
        "final": {
            "tasks_per_1000_steps": 4.0,
            "eval/tasks_per_1000_steps": 3.0,
            "eval/success_rate": 0.5,
            "eval/reference_tasks_per_1000_steps": 6.0,
        },
    }
    assert final_metrics(summary) == {
        "final/train_tasks_per_1000_steps": 4.0,
        "final/greedy_tasks_per_1000_steps": 3.0,
        "final/greedy_success_rate": 0.5,
        "final/greedy_fraction_of_reference": 0.5,
    }
    summary["final"] = {"tasks_per_1000_steps": 4.0}  # eval_interval=0: no greedy numbers
    assert final_metrics(summary) == {"final/train_tasks_per_1000_steps": 4.0}


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """A real ``python train.py -m algo=dcm,iql`` sweep (in this process); its directory."""
    root = tmp_path_factory.mktemp("sweep")
    with pytest.MonkeyPatch.context() as monkeypatch:
        train_py_in_process(monkeypatch)("-m", "algo=dcm,iql", *TINY, f"hydra.sweep.dir={root}")
    return root


def test_a_sweep_compares_in_the_hparams_tab(sweep):
    post = hparams_plugin(sweep)
    experiment = post("/experiment", {"experimentName": ""})
    infos = {h["name"]: h for h in experiment["hparamInfos"]}
    assert sorted(infos["algo.name"]["domainDiscrete"]) == ["dcm", "iql"]
    assert infos["algo.name"]["differs"] and not infos["algo.alpha"]["differs"]
    assert infos["algo.alpha"]["type"] == "DATA_TYPE_FLOAT64"
    assert infos["compile"]["type"] == "DATA_TYPE_BOOL"
    assert {"env.grid_size", "robots", "seed", "total_steps"} <= set(infos)
    assert not {"progress", "exists", "resume"} & set(infos)
    metrics = {m["name"]["tag"] for m in experiment["metricInfos"]}
    final = {
        "final/train_captures_per_1000_steps",
        "final/greedy_captures_per_1000_steps",
        "final/greedy_success_rate",
        "final/greedy_fraction_of_reference",
    }
    assert final <= metrics and "train/captures_per_1000_steps" in metrics

    groups = post(
        "/session_groups",
        {
            "experimentName": "",
            "allowedStatuses": ["STATUS_UNKNOWN", "STATUS_SUCCESS", "STATUS_FAILURE"],
            "colParams": [{"hparam": "algo.name"}]
            + [{"metric": {"tag": tag, "group": ""}} for tag in sorted(final)],
            "startIndex": 0,
            "sliceSize": 10,
        },
    )["sessionGroups"]
    assert sorted(g["hparams"]["algo.name"] for g in groups) == ["dcm", "iql"]
    for group in groups:
        (session,) = group["sessions"]
        assert session["status"] == "STATUS_SUCCESS"
        summary = json.loads((sweep / session["name"] / "summary.json").read_text())
        shown = {m["name"]["tag"]: m["value"] for m in group["metricValues"]}
        assert {k: v for k, v in shown.items() if k in final} == pytest.approx(
            final_metrics(summary)
        )
        assert shown["final/greedy_captures_per_1000_steps"] == pytest.approx(
            summary["final"]["eval/captures_per_1000_steps"]
        )


def test_the_resolved_config_is_in_the_text_tab(sweep):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (run_dir,) = [p.parent for p in sweep.glob("**/iql/**/summary.json")]
    accumulator = EventAccumulator(str(run_dir), size_guidance={"tensors": 0})
    accumulator.Reload()
    (event,) = accumulator.Tensors("config/text_summary")
    shown = event.tensor_proto.string_val[0].decode()
    written = (run_dir / "config.yaml").read_text()
    assert [line.removeprefix("    ") for line in shown.splitlines()] == written.splitlines()
    assert session_events(run_dir) == ["start", "end:STATUS_SUCCESS"]


def test_the_event_checksum_is_tensorboards():
    """The writer's CRC (the crc32c package, in C) is TensorBoard's masked CRC-32C, so the
    files read back (every other test here reads them with TensorBoard itself)."""
    import random

    from tensorboard.compat.tensorflow_stub.pywrap_tensorflow import masked_crc32c

    from dcm_torchrl import logging as event_log

    assert event_log._crc32c is not None  # the fast path is installed (a dependency)
    rng = random.Random(0)
    for size in (0, 1, 7, 8, 100, 1000):
        data = bytes(rng.randrange(256) for _ in range(size))
        assert event_log.masked_crc(data) == masked_crc32c(data)
