"""The report of ``scripts/bench.py``: number formats, the markdown tables and the machine line.

:func:`format_report` turns the data that the CLI writes to ``bench.json`` (``machine``,
``settings``, ``results``, ``ratios``, ``wall_s``) into the tables it prints and writes to
``bench.md``. It only reads that data: everything it shows is measured by
:mod:`dcm_torchrl.benchmark.harness`, or a ratio of two such measurements.
"""

from __future__ import annotations

import datetime
import os
import platform
import statistics
from pathlib import Path

import torch

from dcm_torchrl.benchmark import COMPILED, LEVELS, NATIVE, NEURAL, TRAIN_LEVELS


def fmt_rate(x: float | None) -> str:
    """A rate to three significant digits with a k / M / G suffix; ``-`` for none."""
    if x is None:
        return "-"
    for scale, unit in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if x >= scale:
            return f"{x / scale:.3g} {unit}"
    return f"{x:.3g}"


def fmt_ratio(x: float | None) -> str:
    """A ratio as ``1.23x`` (``1,234x`` from 100 on); ``-`` for none."""
    if x is None:
        return "-"
    return f"{x:.3g}x" if x < 100 else f"{x:,.0f}x"


def _table(header: list[str], rows: list[list[str]], align: str) -> str:
    lines = ["| " + " | ".join(header) + " |"]
    lines.append("|" + "|".join("---:" if a == "r" else "---" for a in align) + "|")
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def machine_info(device: torch.device) -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import tensordict
    import torchrl

    info = {
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "python": platform.python_version(),
        "device": str(device),
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "load_avg_start": list(os.getloadavg()),
    }
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    return info


def format_report(data: dict) -> str:
    m, s = data["machine"], data["settings"]
    res = data["results"]
    get = {(r["impl"], r["env"], r["level"], r["B"], r["n"]): r for r in res}
    rat = {(r["env"], r["level"], r["B"], r["n"]): r for r in data["ratios"]}
    load = " / ".join(f"{x:.2f}" for x in m["load_avg_start"])
    load_end = " / ".join(f"{x:.2f}" for x in m.get("load_avg_end", m["load_avg_start"]))
    gpu = f" ({m['gpu']})" if "gpu" in m else ""
    out = [
        f"Machine: {m['cpu']}, {m['cpu_count']} CPUs, torch {m['torch']} with "
        f"{m['torch_threads']} threads, torchrl {m['torchrl']}, tensordict {m['tensordict']}, "
        f"Python {m['python']}; device {m['device']}{gpu}; {m['date']}.",
        f"Load average (1/5/15 min) at start {load}, at end {load_end}. "
        f"Median of {s['repeats']} repetitions of ~{s['seconds']} s each; "
        f"the whole run took {data['wall_s']:.0f} s.",
    ]
    busy = max([r["load_1min"] for r in res], default=m["load_avg_start"][0])
    if m["load_avg_start"][0] > 0.5 or busy > m["torch_threads"] + 0.5:
        out.append(
            "**Measured under load**: other work was running (1-min load "
            f"{m['load_avg_start'][0]:.2f} at start, up to {busy:.2f} during the run, which "
            f"itself adds up to {m['torch_threads']}); treat the numbers as pessimistic and noisy."
        )
    out.append("")
    pkg = [r for r in res if r["impl"] == "package" and r["level"] == "train"]
    levels = LEVELS + tuple(lv for lv in TRAIN_LEVELS[1:] if any(r["level"] == lv for r in res))

    rows = []
    for r in pkg:
        k = (r["env"], r["B"], r["n"])
        cells = [get.get(("package", k[0], lv, k[1], k[2])) for lv in levels]
        last = [c for c in cells if c][-1]
        rows.append(
            [
                r["env"],
                str(r["B"]),
                str(r["n"]),
                *(fmt_rate(c["agent_steps_per_s"]) if c else "-" for c in cells),
                f"{last['ns_per_agent_step']:,.0f}",
                f"{last['peak_mem_mb']:.0f}",
            ]
        )
    if rows:  # none with --neural-only
        out += [
            "### Package throughput (agent-steps/s, median)",
            "",
            "`env`: step_tensors + reset_finished, random actions; `act`: + Q lookup and "
            "Boltzmann; `train`: Trainer.train_step()"
            + ("; `compiled`: the same with compile=true" if COMPILED in levels else "")
            + ("; `native`: the same with native=true" if NATIVE in levels else "")
            + ". ns/agent-step is of the last level.",
            "",
            _table(
                ["env", "B", "n", *levels, "ns/agent-step", "peak MB"],
                rows,
                "lrr" + "r" * (len(levels) + 2),
            ),
            "",
        ]

    def against(impl: str, ratio_key: str, shown_levels) -> list[list[str]]:
        """Per moving-target package row: B, n, the reference's train rate, ratios per level."""
        rows = []
        for r in pkg:
            ref = get.get((impl, "moving_target", "train", r["B"], r["n"]))
            if r["env"] != "moving_target" or ref is None:
                continue
            key = ("moving_target", r["B"], r["n"])
            ratios = [rat.get((key[0], lv, *key[1:]), {}).get(ratio_key) for lv in shown_levels]
            rows.append(
                [str(r["B"]), str(r["n"]), fmt_rate(ref["agent_steps_per_s"])]
                + [fmt_ratio(x) for x in ratios]
            )
        return rows

    shown = [lv for lv in TRAIN_LEVELS if lv in levels]
    careful_rows = against("careful", "vs_careful", shown)
    if careful_rows:
        out += [
            "### Against the careful reference (c), eager torch written for speed (moving target)",
            "",
            "The yardstick of docs/performance.md: the same rules and update with flat int32 state,"
            " lookup tables, preallocated buffers and one draw per random quantity (equal to the"
            " package step by step, tests/test_bench.py). Package `train` (`compiled`, `native`) "
            "throughput / its throughput at the same B and n (> 1: the package is faster).",
            "",
            _table(
                ["B", "n", "careful agent-steps/s", *shown],
                careful_rows,
                "rrr" + "r" * len(shown),
            ),
            "",
        ]

    raw_rows = against("raw_torch", "vs_raw_torch", levels)
    if raw_rows:
        out += [
            "### Against reference (a), raw batched torch (moving target)",
            "",
            "Package throughput / reference throughput at the same B and n, per level "
            "(> 1: the package is faster); `compiled` and `native` are compared with the raw `train`.",
            "",
            _table(
                ["B", "n", "raw train agent-steps/s", *levels],
                raw_rows,
                "rrr" + "r" * len(levels),
            ),
            "",
        ]

    py_rows = []
    pkg_mt = sorted({r["B"] for r in pkg if r["env"] == "moving_target"})
    for lv in LEVELS:
        for n in s["robots"]:
            py = get.get(("python", "moving_target", lv, 1, n))
            if py is None:
                continue
            cells = [lv, str(n), fmt_rate(py["agent_steps_per_s"])]
            for B in pkg_mt:
                cells.append(fmt_ratio(rat.get(("moving_target", lv, B, n), {}).get("vs_python")))
            raw1 = get.get(("raw_torch", "moving_target", lv, min(pkg_mt), n)) if pkg_mt else None
            cells.append(
                fmt_ratio(raw1["agent_steps_per_s"] / py["agent_steps_per_s"]) if raw1 else "-"
            )
            py_rows.append(cells)
    if py_rows:
        b0 = min(pkg_mt) if pkg_mt else "-"
        like = (
            "B=1 is the like-for-like single-environment comparison, larger B show what "
            "batching buys"
            if b0 == 1
            else "no B=1 was measured"
        )
        out += [
            "### Against reference (b), plain Python, one environment (moving target)",
            "",
            "Package throughput at B environments / the Python loop's (> 1: the package is "
            f"faster); {like}. Last column: raw torch at B={b0} / Python.",
            "",
            _table(
                [
                    "level",
                    "n",
                    "python agent-steps/s",
                    *(f"pkg B={B}" for B in pkg_mt),
                    f"raw B={b0}",
                ],
                py_rows,
                "lrr" + "r" * (len(pkg_mt) + 1),
            ),
            "",
        ]

    for env_name in s["envs"]:
        Bs = sorted({r["B"] for r in pkg if r["env"] == env_name})
        ns = sorted({r["n"] for r in pkg if r["env"] == env_name})
        if not Bs:
            continue
        for level in [lv for lv in TRAIN_LEVELS if lv in levels]:
            rows = []
            for B in Bs:
                cells = [str(B)]
                for n in ns:
                    r = get.get(("package", env_name, level, B, n))
                    cells.append(f"{r['ns_per_agent_step']:,.0f}" if r else "-")
                rows.append(cells)
            out += [
                f"### Cost per agent-step, ns, `{level}` ({env_name}): rows B, columns n",
                "",
                "Flat along a row means the cost is linear in n; falling down a column is the "
                "per-step overhead being amortised over more environments.",
                "",
                _table(["B \\ n", *(f"n={n}" for n in ns)], rows, "r" * (len(ns) + 1)),
                "",
            ]

    run_rows = []
    for r in res:
        if r["impl"] != "runs" or r["level"] not in TRAIN_LEVELS:
            continue
        shared = get.get(("package", r["env"], r["level"], r["B"], r["n"]))
        run_rows.append(
            [
                r["env"],
                r["level"],
                str(r["B"]),
                str(r["n"]),
                fmt_rate(shared["agent_steps_per_s"]) if shared else "-",
                fmt_rate(r["agent_steps_per_s"]),
                fmt_ratio(r["agent_steps_per_s"] / shared["agent_steps_per_s"]) if shared else "-",
                f"{r['peak_mem_mb']:.0f}",
            ]
        )
    if run_rows:
        out += [
            "### Independent runs vs the shared learner (agent-steps/s)",
            "",
            "`runs`: B independent runs of one environment each (`runs=B num_envs=1`, "
            "B tables); `shared`: B environments feeding one table (`num_envs=B`).",
            "",
            _table(
                ["env", "level", "B", "n", "shared", "runs", "runs / shared", "peak MB"],
                run_rows,
                "llrrrrrr",
            ),
            "",
        ]

    tl_rows = []
    for r in res:
        if r["impl"] != "torchrl":
            continue
        lean = get.get(("package", r["env"], "env", r["B"], r["n"]))
        tl_rows.append(
            [
                r["env"],
                str(r["B"]),
                str(r["n"]),
                fmt_rate(lean["agent_steps_per_s"]) if lean else "-",
                fmt_rate(r["agent_steps_per_s"]),
                fmt_ratio(lean["agent_steps_per_s"] / r["agent_steps_per_s"]) if lean else "-",
            ]
        )
    if tl_rows:
        out += [
            "### TorchRL public API vs the lean path (env only, agent-steps/s)",
            "",
            _table(
                ["env", "B", "n", "step_tensors", "step_and_maybe_reset", "lean / TorchRL"],
                tl_rows,
                "lrrrrr",
            ),
            "",
        ]
    out += _neural_tables(res)
    out += _in_turns_table(data.get("in_turns") or [])
    if data.get("sweep"):
        from dcm_torchrl.benchmark.sweep import sweep_table

        out += sweep_table(data["sweep"])
    return "\n".join(out)


def _in_turns_table(rows: list[dict]) -> list[str]:
    """``--in-turns``: each level's throughput ratio to (c), median and range over rounds."""
    if not rows:
        return []
    levels = [lv for lv in TRAIN_LEVELS if any(lv in r["vs_careful"] for r in rows)]
    table = []
    for r in rows:
        careful = statistics.median(r["agent_steps_per_s"]["careful"])
        cells = [str(r["B"]), str(r["n"]), fmt_rate(careful)]
        for lv in levels:
            x = r["vs_careful"].get(lv)
            cells.append(
                f"{fmt_ratio(statistics.median(x))} ({min(x):.2f}-{max(x):.2f})" if x else "-"
            )
        table.append(cells)
    rounds = len(rows[0]["agent_steps_per_s"]["careful"])
    return [
        "### Against the careful reference (c), timed in turns (moving target)",
        "",
        f"{rounds} rounds; each round times (c) and every level once, so that a ratio compares "
        "steps under the same load. Median ratio (> 1: the package is faster) and, in "
        "brackets, its range over the rounds; (c) is its median throughput.",
        "",
        _table(["B", "n", "careful agent-steps/s", *levels], table, "rrr" + "r" * len(levels)),
        "",
    ]


#: The columns of the neural step's table.
NEURAL_HEADER = "env | obs | B | n | agent-steps/s | ms/step | grad steps/step | batch | peak MB"


def _neural_tables(res: list[dict]) -> list[str]:
    """The neural step's throughput and where its time goes (``--neural``), if measured."""
    rows = [r for r in res if r["impl"] == NEURAL]
    if not rows:
        return []
    out = [
        "### Neural training step (`q=mlp`, agent-steps/s, median)",
        "",
        "Trainer.train_step() with the default MLP (`MLPQConfig()`), DCM, Boltzmann, the "
        "replay buffer past `learning_starts`: every step stores B transitions and takes "
        "`updates_per_step` Adam steps on minibatches of `batch_size`.",
        "",
        _table(
            NEURAL_HEADER.split(" | "),
            [
                [
                    r["env"],
                    r["variant"],
                    str(r["B"]),
                    str(r["n"]),
                    fmt_rate(r["agent_steps_per_s"]),
                    f"{1e3 / r['steps_per_s']:.2f}",
                    f"{r['grad_steps_per_step']:.3g}",
                    str(r["q"]["batch_size"]),
                    f"{r['peak_mem_mb']:.0f}",
                ]
                for r in rows
            ],
            "llrrrrrrr",
        ),
        "",
    ]
    parts = list(dict.fromkeys(p["part"] for r in rows for p in r["breakdown"]["parts"]))
    header, cells = ["part"], [[p] for p in parts]
    total_timed = ["timed step (median, above)"]
    total_inst = ["instrumented step (sum)"]
    for r in rows:
        header += [f"{r['variant']} B={r['B']} n={r['n']} ms", "share"]
        b = r["breakdown"]
        mine = {p["part"]: p for p in b["parts"]}
        for p, line in zip(parts, cells, strict=True):
            v = mine.get(p)
            line += [f"{1e3 * v['s_per_step']:.3f}", f"{100 * v['share']:.1f}%"] if v else ["-"] * 2
        total_inst += [f"{1e3 * b['total_s']:.3f}", "100%"]
        total_timed += [f"{1e3 / r['steps_per_s']:.3f}", ""]
    out += [
        "### Where the neural step's time goes (ms per joint step)",
        "",
        "A timer around each real call of the step (its own time, without the timed calls "
        "inside it), over as many further steps as one timed repetition; `other` is the rest "
        "(the learner's Transition -> TensorDict, Python glue). Share: of the instrumented "
        "step.",
        "",
        _table(header, [*cells, total_inst, total_timed], "l" + "r" * (2 * len(rows))),
        "",
    ]
    return out
