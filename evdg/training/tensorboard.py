"""Training curves for TensorBoard, written without TensorFlow.

`ScalarWriter` puts every scalar a run logs (losses, learning rate,
gradient norms, validation AP per configuration, throughput) into
`<workdir>/tensorboard/` as TensorBoard event files, beside
`metrics.jsonl`, through tensorboardX (a maintained writer that needs only
protobuf). `tensorboard --logdir workdirs` then shows every run.
`read_scalars` reads such files back (tests, scripts) without TensorBoard.
"""

from __future__ import annotations

import glob
import math
import os
import struct
from typing import Any, Mapping

from evdg.core import storage

DIRNAME = "tensorboard"


class ScalarWriter:
  """Scalars of one run, one event file per process-0 writer.

  Args:
    workdir: the run's workdir; the files go to `<workdir>/tensorboard/`.
  """

  def __init__(self, workdir: str | os.PathLike):
    import tensorboardX  # pylint: disable=g-import-not-at-top
    self.directory = os.path.join(os.fspath(workdir), DIRNAME)
    self._writer = tensorboardX.SummaryWriter(self.directory,
                                              flush_secs=30)

  def write(self, step: int, metrics: Mapping[str, Any]) -> None:
    """Adds the finite numeric entries of `metrics` at `step`."""
    try:
      for tag, value in metrics.items():
        if isinstance(value, (int, float)) and not isinstance(value, bool):
          if math.isfinite(value):
            self._writer.add_scalar(tag, float(value), int(step))
    except OSError as e:
      self._fail(e)

  def flush(self) -> None:
    try:
      self._writer.flush()
    except OSError as e:
      self._fail(e)

  def close(self) -> None:
    try:
      self._writer.close()
    except OSError as e:
      self._fail(e)

  def _fail(self, e: OSError):
    reason = storage.disk_fault(e)
    if reason is None:
      raise e
    raise storage.storage_error(
        "writing TensorBoard events", self.directory, reason,
        "free space, or pass --config.log.tensorboard=False") from None


def read_scalars(directory: str | os.PathLike
                 ) -> dict[str, list[tuple[int, float]]]:
  """{tag: [(step, value), ...]} of every event file in `directory`, in
  file and write order (TFRecord framing; a truncated last record, as a
  killed writer leaves, is ignored)."""
  from tensorboardX.proto import event_pb2  # pylint: disable=g-import-not-at-top
  out: dict[str, list[tuple[int, float]]] = {}
  for path in sorted(glob.glob(os.path.join(os.fspath(directory),
                                            "events.out.tfevents.*"))):
    with open(path, "rb") as f:
      data = f.read()
    pos = 0
    while pos + 12 <= len(data):
      (length,) = struct.unpack_from("<Q", data, pos)
      start, end = pos + 12, pos + 12 + length
      if end + 4 > len(data):
        break
      event = event_pb2.Event.FromString(data[start:end])
      for v in event.summary.value:
        out.setdefault(v.tag, []).append((int(event.step),
                                          float(v.simple_value)))
      pos = end + 4
  return out
