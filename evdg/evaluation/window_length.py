"""Evaluation at another window length (frequency generalisation).

A detector is trained on the windows of its dataset: length P, one per
label frame (the synthetic presets' `window_ms`, 50 ms at 20 Hz labels;
the records of a sequence tile its time line). `RewindowedSource` re-cuts
those records into windows of w ms; `python -m evdg.evaluate --window_ms`
streams them through the usual evaluation (`evdg.evaluation.streaming`), the
recurrent state carried from window to window. An S5 backbone runs with
`step_scale` multiplied by w / P (its discretisation step Δ is per window:
`scaled_model_config`); RVT's LSTMs have no time step and run as trained.

The protocol (w and P in microseconds; one must divide the other):

* w = P: the records unchanged; the evaluation is the default one, exactly.
* w < P (25 or 10 ms at P = 50 ms): the stream advances by w. The record
  [t - P, t) of label frame i becomes k = P / w consecutive windows
  [t - P + j w, t - P + (j + 1) w), j = 0 .. k - 1, cut from its events.
  The model runs on all of them; only the last, which ends at the label
  time t, is scored, with the record's boxes. The scored frames are the
  default evaluation's, one per label frame.
* w > P (100 ms at P = 50 ms): the stream still advances by w, so the
  windows do not overlap and one model step stays one window: the k = w /
  P records of label frames i - k + 1 .. i are concatenated into the
  window [t_{i-k+1} - P, t_i), for i = k - 1, 2k - 1, ...; the window is
  scored at label frame i. Only every k-th label frame is scored (a
  trailing group of fewer than k records is dropped), and the records
  must follow each other without gaps.

Scored frames keep the index of their label frame (`label_index`), so the
match records of two window lengths can be compared frame by frame.
Sources whose examples carry ready histograms (RVT's preprocessed data)
cannot be re-cut.
"""

from __future__ import annotations

import copy

import numpy as np

from evdg.core import errors
from evdg.models import detector


def record_window_us(source, config: str) -> int:
  """The window length P (us) of a configuration's records: that of the
  first frame of its first sequence (`RewindowedSource` checks the rest).

  Raises:
    ConfigError: the source supplies histograms, not events.
  """
  first = source.frame(config, source.sequences(config)[0], 0)
  if "events" not in first:
    raise errors.ConfigError(
        f"configuration {config!r} supplies ready histograms (e.g. RVT's "
        "preprocessed data), which cannot be re-cut to another window; "
        "--window_ms needs a source of events")
  return int(first["t_end_us"] - first["t_start_us"])


def scaled_model_config(model_config, window_us: float, trained_us: float):
  """The model block for windows of `window_us` on a model trained on
  `trained_us`: S5 backbones get `backbone.s5.step_scale` x window /
  trained; other backbones are returned unchanged. (Any common unit:
  `recording.step_scaled_model` passes the ratio over 1.)

  Returns:
    (model config, the S5 step_scale used or None).
  """
  if not detector.uses_s5(model_config):
    return model_config, None
  out = copy.deepcopy(model_config)
  scale = float(out.backbone.s5.step_scale) * window_us / trained_us
  with out.unlocked():
    out.backbone.s5.step_scale = scale
  return out, scale


class RewindowedSource:
  """A `FrameSource` whose frames are windows of `window_us` cut from
  another source's records (module docstring). Frames that are not scored
  carry `scored=False` and no boxes."""

  def __init__(self, source, window_us: int):
    """Args:
      source: a FrameSource of event records (one per label frame).
      window_us: the evaluation window w in microseconds (> 0).
    """
    if window_us <= 0:
      raise errors.ConfigError(f"window of {window_us} us must be > 0")
    self._source, self.window_us = source, int(window_us)
    self._period: dict[str, int] = {}
    self._cache: dict[tuple, dict] = {}

  def period_us(self, config: str) -> int:
    """P, the records' window, checked against w (one divides the other)."""
    if config not in self._period:
      p, w = record_window_us(self._source, config), self.window_us
      if (p % w if w <= p else w % p):
        raise errors.ConfigError(
            f"a {w / 1000:g} ms window does not tile the {p / 1000:g} ms "
            f"records of {config!r}: one must divide the other")
      self._period[config] = p
    return self._period[config]

  def _ratio(self, config: str) -> int:
    p, w = self.period_us(config), self.window_us
    return p // w if w <= p else w // p

  def sequences(self, config):
    return self._source.sequences(config)

  def num_frames(self, config, sequence_id):
    n, k = self._source.num_frames(config, sequence_id), self._ratio(config)
    return n * k if self.window_us <= self.period_us(config) else n // k

  def _record(self, config, sequence_id, i) -> dict:
    """Record i, checked to have the period's length; a few are cached
    (w < P reads each record k times in a row)."""
    key = (config, sequence_id, i)
    if key not in self._cache:
      if len(self._cache) >= 16:
        self._cache.pop(next(iter(self._cache)))
      r = self._source.frame(config, sequence_id, i)
      if r["t_end_us"] - r["t_start_us"] != self.period_us(config):
        raise errors.ConfigError(
            f"{sequence_id} frame {i}: a {r['t_end_us'] - r['t_start_us']} "
            f"us window where the sequence's records are "
            f"{self.period_us(config)} us; windows cannot be re-cut")
      self._cache[key] = r
    return self._cache[key]

  def frame(self, config, sequence_id, index) -> dict:
    """Window `index` of a sequence: a schema example with the window's
    events, `scored` and `label_index` (the label frame it ends at)."""
    k, w = self._ratio(config), self.window_us
    if w <= self.period_us(config):
      i, j = divmod(index, k)
      rec = self._record(config, sequence_id, i)
      start = rec["t_start_us"] + j * w
      ev = rec["events"]
      lo, hi = np.searchsorted(ev["t"], [start, start + w], side="left")
      events, scored = ev[lo:hi], j == k - 1
    else:
      first = index * k
      recs = [self._record(config, sequence_id, first + j) for j in range(k)]
      for a, b in zip(recs, recs[1:]):
        if b["t_start_us"] != a["t_end_us"]:
          raise errors.ConfigError(
              f"{sequence_id}: the record ending at {a['t_end_us']} us is "
              f"followed by one starting at {b['t_start_us']} us; a "
              f"{w / 1000:g} ms window needs records without gaps")
      rec, i = recs[-1], first + k - 1
      start = recs[0]["t_start_us"]
      events, scored = np.concatenate([r["events"] for r in recs]), True
    out = dict(rec, events=events, t_start_us=start, t_end_us=start + w,
               frame_index=int(index), label_index=int(i), scored=scored)
    if not scored:  # no ground truth between label times
      out.update({f: rec[f][:0] for f in ("boxes", "labels", "track_ids",
                                          "fine_labels") if f in rec})
    return out


def rewindow(source, names, model_config, window_ms: int):
  """Everything an evaluation at `window_ms` changes: the source re-cut,
  the model block rescaled, and what the results record about it.

  Args:
    source: the split's FrameSource (event records).
    names: the configurations evaluated (the first one's records give the
      trained window P: the dataset's, the same for all of them).
    model_config: the trained model block.
    window_ms: the evaluation window w in milliseconds.

  Returns:
    (RewindowedSource, model config, meta): meta has `window_ms`,
    `trained_window_ms` and `step_scale` (None for RVT backbones).
  """
  windowed = RewindowedSource(source, int(window_ms) * 1000)
  trained_us = windowed.period_us(names[0])
  model_config, scale = scaled_model_config(model_config,
                                            windowed.window_us, trained_us)
  return windowed, model_config, {
      "window_ms": int(window_ms), "trained_window_ms": trained_us / 1000,
      "step_scale": scale}
