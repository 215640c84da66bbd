"""An exported streaming detector: one window in, detections and state out.

`python -m evdg.export` writes a trained detector as one file that runs
without evdg's model code (no flax, no `evdg.models`): `export_model`
traces the streaming evaluation's own step (`evaluation.streaming.
make_eval_step`: histograms -> detector -> decode -> NMS -> the run's
score) for one window with the parameters baked in as constants, and
serialises it with `jax.export`; `load` reads it back with
`jax.export.deserialize` and NumPy only.

The file is a zip archive (stored, not compressed) of two members:

  model.jaxexport  `jax.export.Exported.serialize()` of the function
                   (histogram, reset, *state) -> (boxes, scores, labels,
                   valid, *new_state)
  meta.json        what a caller needs to feed it: the input size,
                   n_bins, clip, binning, window, classes, the state's
                   names, shapes and dtypes in order, the thresholds and
                   score, the evdg / jax versions and the checkpoint step

Inputs: `histogram` uint8 [1, 2 n_bins, H, W], the window's stacked
histogram in RVT's layout (channel p * n_bins + bin, OFF bins first,
oldest to newest, counts clipped at `clip`): exactly what
`evdg.events.histogram.stacked_histogram` returns for the window, with a
leading batch axis of one; `reset` bool [] (True: start from the zero
state, the first window of a stream); the state arrays in `meta.json`'s
order (LSTM: stage1.h, stage1.c, ..., stage4.c; S5: stage1.s5, ...).
Outputs: every NMS survivor of the K = min(1000, anchors) candidates,
packed to the front by decreasing objectness x class confidence: `boxes`
float32 [K, 4] x, y, w, h in pixels of the input frame (top-left corner
and size), `scores` float32 [K] (the run's `eval.score`), `labels` int32
[K], `valid` bool [K]; then the new state, same order as given.

On the CPU a window's detections and new state equal those of
`recording.predict_windows(..., seq_len=1)` for the same events to the
bit (tests/test_export.py): the same step, its constants kept from XLA's
folding (docs/export.md, "Exactness").
"""

from __future__ import annotations

import json
import os
import pathlib
import tempfile
import zipfile
from typing import Any, Mapping, Sequence

import jax
from jax import export as jax_export
import numpy as np

from evdg.core import boxes as boxes_lib
from evdg.core import errors

FORMAT = "evdg-export"
FORMAT_VERSION = 1
MODEL_MEMBER = "model.jaxexport"
META_MEMBER = "meta.json"
OUTPUTS = ("boxes", "scores", "labels", "valid")
# What `jax.export` lowers for without the device (multi-platform; all
# four lower, only the CPU is run by the tests).
PLATFORMS = ("cpu", "cuda", "rocm", "tpu")


# ---------------------------------------------------------------------------
# Writing (needs the model: `evdg.models` through the evaluation step).


def state_names(state) -> list[str]:
  """Names of a detector state's leaves in `jax.tree.leaves` order.

  Args:
    state: `model.initial_state(...)`: one entry per stage, an LSTM's
      (h, c) pair or an S5 state array.

  Returns:
    e.g. ['stage1.h', 'stage1.c', ..., 'stage4.c'] or ['stage1.s5', ...].
  """
  names = []
  for path, _ in jax.tree_util.tree_flatten_with_path(state)[0]:
    stage = f"stage{path[0].idx + 1}"
    names.append(f"{stage}.{'hc'[path[1].idx]}" if len(path) > 1
                 else f"{stage}.s5")
  return names


def streaming_function(model, variables, *, height: int, width: int,
                       data_cfg, eval_cfg):
  """The one-window function that is exported, and its argument specs.

  Args:
    model, variables: the trained detector (`recording.step_scaled_model`
      for another window length) and its `params` / `batch_stats`.
    height, width: the input size in pixels.
    data_cfg, eval_cfg: `config.data` (n_bins) and `config.eval`
      (conf_threshold, nms_threshold, score).

  Returns:
    (fn, specs, names): fn(histogram uint8 [1, 2 n_bins, H, W], reset bool
    [], *state) -> (boxes float32 [K, 4] xywh px, scores float32 [K],
    labels int32 [K], valid bool [K], *new_state), with the variables
    closed over (constants once traced); specs the ShapeDtypeStructs of its
    arguments; names the state leaves' names (`state_names`).
  """
  from evdg.evaluation import streaming  # pylint: disable=g-import-not-at-top
  step = streaming.eval_step_from_config(model, eval_cfg=eval_cfg,
                                         data_cfg=data_cfg, height=height,
                                         width=width)
  state = model.initial_state(1, height, width)
  leaves, treedef = jax.tree.flatten(state)
  channels = 2 * int(data_cfg.n_bins)

  def fn(histogram, reset, *flat_state):
    rnn = jax.tree.unflatten(treedef, flat_state)
    # [B=1, L=1, C, H, W]: the given-histograms path of the eval step.
    batch = {"histograms": histogram[None], "reset": reset[None]}
    # Unfolded constants: XLA's folding of parameter-only terms (on the
    # host, other rounding) would move scores by ulps from the live model.
    frozen = jax.lax.optimization_barrier(variables)
    dets, valid, new = step(frozen, rnn, batch)
    d = dets[0, 0]
    # Invalid rows are zeros, and stay so (w = x2 - x1 = 0).
    return (boxes_lib.xyxy_to_xywh(d[:, :4]), d[:, 5],
            d[:, 6].astype(np.int32), valid[0, 0],
            *jax.tree.leaves(new))

  specs = [jax.ShapeDtypeStruct((1, channels, height, width), np.uint8),
           jax.ShapeDtypeStruct((), np.bool_)]
  specs += [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in leaves]
  return fn, specs, state_names(state)


def check_platforms(platforms: Sequence[str]) -> tuple[str, ...]:
  """The platforms to lower for, validated (ValueError naming the bad)."""
  out = tuple(str(p).strip().lower() for p in platforms if str(p).strip())
  bad = [p for p in out if p not in PLATFORMS]
  if not out or bad or len(set(out)) != len(out):
    raise ValueError(f"platforms {list(platforms)}: give distinct names of "
                     f"{', '.join(PLATFORMS)}, e.g. cpu or cpu,cuda")
  return out


def export_model(model, variables, *, height: int, width: int, data_cfg,
                 eval_cfg, platforms: Sequence[str] = ("cpu",),
                 meta: Mapping[str, Any] | None = None
                 ) -> tuple[bytes, dict]:
  """Serialises the streaming detector for `platforms`.

  Args:
    model, variables, height, width, data_cfg, eval_cfg: as
      `streaming_function`.
    platforms: what to lower for (`check_platforms`); several make one
      multi-platform module that picks its code by the device it runs on.
    meta: extra entries for meta.json (window_us, classes, the checkpoint
      step, ...).

  Returns:
    (the `Exported`'s bytes, meta dict): both for `write`.
  """
  platforms = check_platforms(platforms)
  fn, specs, names = streaming_function(model, variables, height=height,
                                        width=width, data_cfg=data_cfg,
                                        eval_cfg=eval_cfg)
  exp = jax_export.export(jax.jit(fn), platforms=platforms)(*specs)
  import evdg  # pylint: disable=g-import-not-at-top
  info = {
      "format": FORMAT, "format_version": FORMAT_VERSION,
      "evdg_version": evdg.__version__, "jax_version": jax.__version__,
      "platforms": list(exp.platforms),
      "input": {"name": "histogram", "shape": list(specs[0].shape),
                "dtype": "uint8", "layout": "[1, 2 n_bins, H, W], channel "
                "p * n_bins + bin (OFF first, oldest to newest)",
                "height": int(height), "width": int(width),
                "n_bins": int(data_cfg.n_bins), "clip": int(data_cfg.clip),
                "binning": str(data_cfg.binning)},
      "state": [{"name": n, "shape": list(s.shape),
                 "dtype": np.dtype(s.dtype).name}
                for n, s in zip(names, specs[2:])],
      "outputs": [{"name": n, "shape": list(a.shape),
                   "dtype": np.dtype(a.dtype).name}
                  for n, a in zip(OUTPUTS, exp.out_avals)],
      "boxes": "xywh pixels of the input frame (top-left x, y, size)",
      "score": str(eval_cfg.get("score", "class")),
      "conf_threshold": float(eval_cfg.conf_threshold),
      "nms_threshold": float(eval_cfg.nms_threshold),
      "max_detections": int(exp.out_avals[0].shape[0]),
  }
  info.update(meta or {})
  return exp.serialize(), info


def write(path, blob: bytes, meta: Mapping[str, Any]) -> pathlib.Path:
  """Writes the archive to `path` whole or not at all (a temporary file
  in the same folder, renamed over it).

  Returns:
    The path written.
  """
  path = pathlib.Path(path)
  fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
  try:
    with os.fdopen(fd, "wb") as f, zipfile.ZipFile(f, "w") as z:
      z.writestr(META_MEMBER, json.dumps(meta, indent=1, sort_keys=True))
      z.writestr(MODEL_MEMBER, blob)
    os.replace(tmp, path)
  except BaseException:
    pathlib.Path(tmp).unlink(missing_ok=True)
    raise
  return path


# ---------------------------------------------------------------------------
# Reading: jax.export and NumPy only.


def _unreadable(path, why: str) -> errors.DataFileError:
  return errors.DataFileError(
      f"{path}: not a readable evdg export ({why}); write it again with "
      f"python -m evdg.export --workdir=W --out={path}")


def read(path) -> tuple[dict, bytes]:
  """(meta, serialised Exported) of an archive `write` made.

  Raises:
    DataFileError: a missing, truncated or foreign file, naming it and
      the fix.
  """
  path = pathlib.Path(path)
  if not path.is_file():
    raise errors.DataFileError(
        f"{path}: no such file; export a workdir first: python -m "
        f"evdg.export --workdir=W --out={path}")
  try:
    with zipfile.ZipFile(path) as z:
      meta = json.loads(z.read(META_MEMBER))
      blob = z.read(MODEL_MEMBER)
  except (zipfile.BadZipFile, KeyError, ValueError, OSError, EOFError) as e:
    raise _unreadable(path, errors.brief(e)) from None
  if not isinstance(meta, dict) or meta.get("format") != FORMAT:
    raise _unreadable(path, f"{META_MEMBER} is not an {FORMAT} header")
  if int(meta.get("format_version", -1)) > FORMAT_VERSION:
    raise errors.DataFileError(
        f"{path}: format version {meta['format_version']} is newer than "
        f"this evdg reads ({FORMAT_VERSION}); update evdg or export again")
  return meta, blob


class ExportedDetector:
  """A loaded export: `initial_state()`, then `det, state = model(h, state,
  reset)` window after window.

  Attributes:
    meta: the archive's meta.json (input size, n_bins, window_us, classes,
      the state's order, thresholds, versions).
    exported: the deserialised `jax.export.Exported`.
  """

  def __init__(self, path, meta: dict, exported):
    self.path = pathlib.Path(path)
    self.meta = meta
    self.exported = exported
    self.input_shape = tuple(meta["input"]["shape"])
    self._state = [(tuple(s["shape"]), np.dtype(s["dtype"]))
                   for s in meta["state"]]
    # One compiled call, cached by jit (Exported.call retraces otherwise).
    self._call = jax.jit(exported.call)
    self._device = jax.devices()[0]

  def initial_state(self) -> list[np.ndarray]:
    """The zero recurrent state, arrays in `meta['state']`'s order."""
    return [np.zeros(shape, dtype) for shape, dtype in self._state]

  def __call__(self, histogram, state: Sequence[Any], reset: bool = False
               ) -> tuple[dict, list]:
    """Runs one window.

    Args:
      histogram: uint8 [1, 2 n_bins, H, W] (or without the leading 1): the
        window's stacked histogram (`meta['input']`).
      state: the previous call's state, or `initial_state()`.
      reset: start from the zero state (the first window of a stream).

    Returns:
      (detections, state): detections {boxes float32 [N, 4] xywh pixels,
      scores float32 [N], labels int32 [N]}, the N NMS survivors by
      decreasing objectness x class confidence; state the new state (jax
      arrays, `meta['state']`'s order), to pass to the next call.

    Raises:
      ValueError: a histogram or state of another shape or dtype.
    """
    h = np.asarray(histogram)
    if h.ndim == len(self.input_shape) - 1:
      h = h[None]
    if h.shape != self.input_shape or h.dtype != np.uint8:
      raise ValueError(f"histogram must be uint8 {list(self.input_shape)} "
                       f"(meta input), got {h.dtype} {list(h.shape)}")
    if len(state) != len(self._state):
      raise ValueError(f"state must be {len(self._state)} arrays "
                       f"(meta state), got {len(state)}")
    for k, (a, (shape, dtype)) in enumerate(zip(state, self._state)):
      if tuple(a.shape) != shape or np.dtype(a.dtype) != dtype:
        raise ValueError(f"state[{k}] ({self.meta['state'][k]['name']}) "
                         f"must be {dtype.name} {list(shape)}, got "
                         f"{np.dtype(a.dtype).name} {list(a.shape)}")
    # Committed to the device, as the calls return it: a NumPy state would
    # make the second call compile again.
    state = jax.device_put(list(state), self._device)
    out = self._call(h, np.bool_(reset), *state)
    boxes, scores, labels, valid = (np.asarray(a) for a in out[:4])
    n = int(valid.sum())  # the survivors are packed to the front
    det = {"boxes": boxes[:n], "scores": scores[:n], "labels": labels[:n]}
    return det, list(out[4:])


def load(path) -> ExportedDetector:
  """Reads an export (`python -m evdg.export`) for running.

  Raises:
    DataFileError: the file is missing, damaged or not an export, or was
      exported for other platforms than this process runs on.
  """
  meta, blob = read(path)
  try:
    exp = jax_export.deserialize(bytearray(blob))
  except Exception as e:  # pylint: disable=broad-except
    # flatbuffers raises whatever a damaged buffer trips over.
    raise _unreadable(path, f"{MODEL_MEMBER}: {errors.brief(e)}") from None
  here = jax.default_backend()
  # jax says "gpu" for the device, jax.export "cuda" / "rocm".
  names = {"gpu": ("cuda", "rocm")}.get(here, (here,))
  if not set(names) & set(exp.platforms):
    raise errors.DataFileError(
        f"{path}: exported for {', '.join(exp.platforms)}, this process "
        f"runs on {names[0]}; export again with --platforms={names[0]} "
        f"(or {','.join(exp.platforms)},{names[0]})")
  return ExportedDetector(path, meta, exp)


def read_meta(path) -> dict:
  """meta.json of an export, without deserialising the model."""
  return read(path)[0]
