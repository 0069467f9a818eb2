"""TensorBoard event files without a thread per file: one synchronous writer per run directory.

``torch.utils.tensorboard.SummaryWriter`` starts a background thread per event file, which is
fine for one run and not for a thousand independent runs in one process. This writer frames the
same ``Event`` protos as TensorBoard's ``RecordWriter`` does (length, data, each with its masked
CRC-32C); TensorBoard, and ``EventAccumulator``, read the files like any other. The checksum is
the ``crc32c`` package's (C, hardware-accelerated: 0.14 us for an 800-byte event, where
TensorBoard's pure-Python fallback without TensorFlow takes about 100 us, the whole cost of
logging a thousand runs); without that package, TensorBoard's.

Besides scalars and images a run writes, into its own event file, what TensorBoard's HPARAMS
tab reads: its hyper-parameters (:func:`run_hparams`, a session start at step 0), its final
numbers (:func:`final_metrics`, scalars ``final/...``) and, once it completes or fails, a
session end. No experiment summary is written: TensorBoard then builds the table from every
run's session start, so a sweep whose runs differ in any key (even keys only one algorithm has)
compares in one table. ``SummaryWriter.add_hparams`` instead writes each call into a new
sub-directory, which splits a run in two.
"""

from __future__ import annotations

import socket
import struct
import time
from pathlib import Path

from tensorboard.compat.proto import event_pb2, summary_pb2
from tensorboard.compat.tensorflow_stub.pywrap_tensorflow import masked_crc32c as _tb_masked_crc
from tensorboard.plugins.hparams import api_pb2, metadata, plugin_data_pb2
from torch.utils.tensorboard.summary import image, text

try:  # C CRC-32C; the same checksum as TensorBoard's pure-Python one (tested)
    from crc32c import crc32c as _crc32c
except ImportError:  # pragma: no cover - a platform without the crc32c wheel
    _crc32c = None


def masked_crc(data: bytes) -> int:
    """TFRecord's masked CRC-32C of ``data`` (what TensorBoard checks on reading)."""
    if _crc32c is None:
        return _tb_masked_crc(data)
    crc = _crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


#: Config keys that say how a run is run, not what is trained: left out of the HPARAMS table.
OPERATIONAL_KEYS = frozenset(
    {"progress", "exists", "on_divergence", "checkpoint_interval", "checkpoint_keep", "resume"}
)
#: The tag of the resolved config (TensorBoard's TEXT tab).
CONFIG_TAG = "config"


def run_hparams(config: dict) -> dict[str, float | int | bool | str]:
    """The hyper-parameters of a run as the HPARAMS tab shows them: the resolved config
    flattened to dotted keys (``algo.alpha``, ``env.grid_size``), without the
    :data:`OPERATIONAL_KEYS`. ``None`` is left out (TensorBoard shows an empty cell); a list
    becomes its string (``presets_applied``)."""
    flat: dict[str, float | int | bool | str] = {}

    def visit(prefix: str, node) -> None:
        for key, value in node.items():
            name = f"{prefix}{key}"
            if isinstance(value, dict):
                visit(f"{name}.", value)
            elif value is None or (not prefix and key in OPERATIONAL_KEYS):
                continue
            elif isinstance(value, (bool, int, float, str)):
                flat[name] = value
            elif isinstance(value, (list, tuple)):
                flat[name] = ", ".join(str(v) for v in value)
            else:
                flat[name] = str(value)

    visit("", config)
    return flat


def final_metrics(summary: dict) -> dict[str, float]:
    """The numbers a run ends with, as scalars ``final/<name>`` (the HPARAMS tab's metric
    columns; every other scalar tag is a column too, with its last value): the training rate
    over the last 10 % of the run, and when it was evaluated the greedy rate, its success rate
    and the greedy rate as a fraction of the reference policy's on the same start states."""
    key, final = summary["success_metric"], summary["final"]
    metrics = {}
    if final.get(key) is not None:
        metrics[f"final/train_{key}"] = final[key]
    greedy, reference = final.get(f"eval/{key}"), final.get(f"eval/reference_{key}")
    if greedy is not None:
        metrics[f"final/greedy_{key}"] = greedy
        if final.get("eval/success_rate") is not None:
            metrics["final/greedy_success_rate"] = final["eval/success_rate"]
        if reference:
            metrics["final/greedy_fraction_of_reference"] = greedy / reference
    return {name: float(value) for name, value in metrics.items()}


class ScalarWriter:
    """Writes scalars to ``<run_dir>/events.out.tfevents.<time>.<host>``; buffered until flush."""

    def __init__(self, run_dir: str | Path, purge_step: int | None = None):
        """``purge_step``: a run resumed from a checkpoint continues in a new file of the same
        directory; TensorBoard then drops the older files' points at steps ``>= purge_step``
        (what a killed run logged after its last checkpoint, and logs again now), as it does
        for ``SummaryWriter(purge_step=...)``: a ``SessionLog.START`` event at that step."""
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        name = f"events.out.tfevents.{time.time():.6f}.{socket.gethostname()}"
        self._file = open(run_dir / name, "wb")  # noqa: SIM115 (closed in close())
        self._write(event_pb2.Event(wall_time=time.time(), file_version="brain.Event:2"))
        if purge_step is not None:
            start = event_pb2.SessionLog(status=event_pb2.SessionLog.START)
            self._write(event_pb2.Event(wall_time=time.time(), step=purge_step, session_log=start))

    def _write(self, event: event_pb2.Event) -> None:
        data = event.SerializeToString()
        header = struct.pack("<Q", len(data))  # TFRecord: length, its CRC, data, its CRC
        crc = struct.pack("<I", masked_crc(header)), struct.pack("<I", masked_crc(data))
        self._file.write(header + crc[0] + data + crc[1])

    def add_scalars(self, values: dict[str, float], step: int) -> None:
        """The scalars of one step, as one event (a ``simple_value`` each, as
        ``SummaryWriter.add_scalar`` writes them; TensorBoard reads the same points). A window
        of a thousand runs is then a thousand events, not tens of thousands."""
        value = summary_pb2.Summary.Value
        summary = summary_pb2.Summary(
            value=[value(tag=tag, simple_value=float(v)) for tag, v in values.items()]
        )
        self._write(event_pb2.Event(wall_time=time.time(), step=int(step), summary=summary))

    def add_image(self, tag: str, picture, step: int) -> None:
        """An RGB image ``uint8 [H, W, 3]`` (a numpy array), PNG-encoded as TensorBoard's
        image tab reads it (``eval_render``); encoding it needs Pillow."""
        summary = image(tag, picture, dataformats="HWC")
        self._write(event_pb2.Event(wall_time=time.time(), step=int(step), summary=summary))

    def add_text(self, tag: str, markdown: str, step: int = 0) -> None:
        self._write(
            event_pb2.Event(wall_time=time.time(), step=int(step), summary=text(tag, markdown))
        )

    def add_config(self, config_yaml: str) -> None:
        """The resolved config, shown as a code block in the TEXT tab."""
        block = "\n".join("    " + line for line in config_yaml.rstrip().splitlines())
        self.add_text(CONFIG_TAG, block)

    def start_session(self, hparams: dict) -> None:
        """The HPARAMS tab's row of this run: its hyper-parameters (:func:`run_hparams`)."""
        start = plugin_data_pb2.SessionStartInfo(start_time_secs=time.time())
        for name, value in hparams.items():
            if isinstance(value, bool):  # before int: a bool is an int
                start.hparams[name].bool_value = value
            elif isinstance(value, (int, float)):
                start.hparams[name].number_value = value
            else:
                start.hparams[name].string_value = str(value)
        data = plugin_data_pb2.HParamsPluginData(session_start_info=start)
        self._write_hparams(metadata.SESSION_START_INFO_TAG, data, step=0)

    def end_session(self, step: int, completed: bool) -> None:
        """The session's end at ``step``: success for a completed run, failure for one that
        diverged or was stopped by an error. (An interrupted run, which may be resumed, leaves
        its session open: TensorBoard shows it as running.)"""
        status = api_pb2.STATUS_SUCCESS if completed else api_pb2.STATUS_FAILURE
        end = plugin_data_pb2.SessionEndInfo(status=status, end_time_secs=time.time())
        data = plugin_data_pb2.HParamsPluginData(session_end_info=end)
        self._write_hparams(metadata.SESSION_END_INFO_TAG, data, step)

    def _write_hparams(self, tag: str, data: plugin_data_pb2.HParamsPluginData, step: int):
        """The HPARAMS plugin's summary as its own ``summary.session_start_pb`` frames it,
        without that module's TensorFlow import."""
        value = summary_pb2.Summary.Value(
            tag=tag, metadata=metadata.create_summary_metadata(data), tensor=metadata.NULL_TENSOR
        )
        summary = summary_pb2.Summary(value=[value])
        self._write(event_pb2.Event(wall_time=time.time(), step=int(step), summary=summary))

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            self._file.close()
