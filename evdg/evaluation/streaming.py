"""Streaming recurrent evaluation: detections per frame, COCO per configuration.

For every sensor configuration, each sequence of the split is streamed
whole in chunks of L frames with the recurrent state carried (reset at the
sequence start), predictions are made at every label frame, and COCO
metrics are computed over all frames of the configuration
(`evdg.evaluation.coco`), after the evaluation protocol's box filter
(`evdg.evaluation.protocol`).

Detections as RVT evaluates them: the candidates above `eval.conf_threshold`
(the top `PRE_NMS_TOPK` by objectness x class confidence, a static cap for
XLA) go through class-aware NMS, and every survivor reaches COCO, which
scores at most `eval.max_detections` (COCO's maxDets, 100) per image, the
highest by the detection score it ranks by: `eval.score`, RVT's class
confidence ("class", the papers' protocol) or YOLOX's objectness x class
confidence ("obj_class"; `models.postprocess.detection_scores`).

The tables and result files built from these numbers are
`evdg.evaluation.results`; the command line is `python -m evdg.evaluate`.
"""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from evdg.core import boxes as boxes_lib
from evdg.core import sensors
from evdg.data import input_pipeline
from evdg.data import model_input
from evdg.evaluation import coco
from evdg.evaluation import protocol as eval_protocol
from evdg.events import histogram
from evdg.models import postprocess as post_lib
from evdg.models import yolox_head


def config_names(config, sensor_names: bool = True) -> list[str]:
  """The configurations an evaluation covers.

  For the sensor configurations, `eval.configs` ('all' or a list); for
  recordings (`sensor_names=False`), the sources of the training mixture
  (e.g. ['gen1']).
  """
  if not sensor_names:
    return list(sensors.parse_mixture(config.mixture,
                                      validate_names=False)[0])
  return sensors.parse_names(config.eval.configs)


# Candidates entering NMS per image (top by objectness x class confidence);
# at 180x320 (padded to 192x320) the detector has 1260 anchors, at 90x160
# (96x160) 315, so the cap only bites at larger inputs.
PRE_NMS_TOPK = 1000


def make_eval_step(model, *, height, width, n_bins, clip, binning,
                   conf_thre, nms_thre, pre_nms_topk=PRE_NMS_TOPK,
                   score="class"):
  """The jitted streaming step `(variables, rnn, batch) -> (dets, valid,
  rnn)`: histograms, the detector over the chunk, decoding, NMS.

  dets: float32 [L, B, K, 7] rows (x1, y1, x2, y2, obj, score, cls) in
  input pixels, every NMS survivor of the K = min(pre_nms_topk, anchors)
  candidates, by decreasing obj x cls_conf; column 5 is the detection
  score COCO ranks by (`score`, see `postprocess.detection_scores`: the
  class confidence for "class"); valid bool [L, B, K].
  """
  post_lib.check_score(score)  # before tracing
  grids, strides = (jnp.asarray(a) for a in model.anchor_grids(height,
                                                               width))

  def step(variables, rnn, batch):
    x = model_input.event_histograms(batch, height=height, width=width,
                                     n_bins=n_bins, clip=clip,
                                     binning=binning)
    x = jnp.swapaxes(x, 0, 1)
    seq_len, b = x.shape[:2]
    reset = model_input.reset_mask(batch["reset"], seq_len)
    raw, new_rnn = model.apply(variables, x, rnn, reset, train=False)
    dec = yolox_head.decode_outputs(raw.reshape((-1,) + raw.shape[2:]),
                                    grids, strides)
    # max_det = pre_nms_topk: no cap after NMS (COCO applies maxDets).
    dets, valid = post_lib.postprocess(dec, conf_thre, nms_thre,
                                       pre_nms_topk, pre_nms_topk)
    dets = dets.at[..., 5].set(post_lib.detection_scores(dets, score))
    shape = (seq_len, b) + dets.shape[1:]
    return dets.reshape(shape), valid.reshape(shape[:3]), new_rnn

  return jax.jit(step)


def eval_step_from_config(model, *, eval_cfg, data_cfg, height: int,
                          width: int):
  """`make_eval_step` with the histogram settings of `config.data` and the
  thresholds and score of `config.eval` (`score_of`)."""
  return make_eval_step(
      model, height=height, width=width, n_bins=data_cfg.n_bins,
      clip=data_cfg.clip, binning=data_cfg.binning,
      conf_thre=eval_cfg.conf_threshold, nms_thre=eval_cfg.nms_threshold,
      score=score_of(eval_cfg))


def score_of(eval_cfg) -> str:
  """`eval.score` of a config: the detection score COCO ranks by; runs
  configured before the option existed were scored as RVT ("class")."""
  return str(eval_cfg.get("score", "class"))


def initial_state(model, variables, batch: int, height: int, width: int):
  """The zero recurrent state, placed as the step's outputs will be.

  A restored model's variables carry the sharding of the run's mesh, and
  the state the step returns inherits it; a state with another sharding
  would make the second chunk compile the step again (seconds on a CPU).
  Across processes (a sharding this host does not address whole) the
  state stays as it is made.
  """
  state = model.initial_state(batch, height, width)
  sharding = getattr(jax.tree.leaves(variables)[0], "sharding", None)
  if (sharding is not None and sharding.is_fully_replicated
      and sharding.is_fully_addressable):
    state = jax.device_put(state, sharding)
  return state


def run_chunk(eval_step, variables, rnn, frames, *, reset: bool,
              min_events: int):
  """One chunk of the streaming evaluation: a [B][L] grid of windows in,
  every NMS survivor per window out.

  Args:
    eval_step: `make_eval_step`'s function.
    variables, rnn: the model's variables and its recurrent state [B].
    frames: frames[b][l] dicts with `events` (EVENT_DTYPE, absolute us) or
      a ready `histogram` (`input_pipeline.collate`),
      `t_start_us`, `t_end_us`, `config`, `frame_index`, `boxes` and
      `labels` (what `input_pipeline.collate` reads; boxes may be empty).
    reset: start every row from a fresh state (the first chunk).
    min_events: the smallest event bucket (`data.min_events`).

  Returns:
    (dets, rnn): dets[b][l] = (boxes float32 [K, 4] xywh in input pixels,
    scores float32 [K] the detection scores (the step's `score`), labels
    int32 [K]), by decreasing objectness x class confidence; rnn the state
    after the chunk.
  """
  batch = input_pipeline.collate(
      frames, max_boxes=1, config_index={r[0]["config"]: 0 for r in frames},
      min_events=min_events)
  batch["reset"] = np.full((len(frames),), reset)
  # A source with ready histograms (RVT's preprocessed data) has no events.
  batch = {k: batch[k] for k in ("events", "histograms", "window_us",
                                 "reset") if k in batch}
  dets, valid, rnn = eval_step(variables, rnn, batch)
  dets, valid = np.asarray(dets), np.asarray(valid)
  out = [[None] * len(row) for row in frames]
  for b, row in enumerate(frames):
    for l in range(len(row)):
      d = dets[l, b][valid[l, b]]
      out[b][l] = (boxes_lib.xyxy_to_xywh(d[:, :4]), d[:, 5],
                   d[:, 6].astype(np.int32))
  return out, rnn


def with_histogram(frame: dict, data_cfg, height: int, width: int) -> dict:
  """A frame with events, its stacked histogram added (a new dict; the
  source's stays as it was): the step then gets ready histograms instead
  of events padded to `data.min_events`, which in a standing camera's
  windows of a few thousand events was most of the step's work. The same
  counts as the step's own histogram (`histogram.stacked_histogram_numpy`),
  so the same detections. Frames without events are returned as they are.
  """
  if "events" not in frame or "histogram" in frame:
    return frame
  return dict(frame, histogram=histogram.stacked_histogram_numpy(
      frame["events"], height, width, frame["t_start_us"], frame["t_end_us"],
      n_bins=data_cfg.n_bins, clip=data_cfg.clip, binning=data_cfg.binning))


def predict_split(model, variables, source, config_name: str, *, eval_cfg,
                  data_cfg, height: int, width: int, eval_step=None,
                  with_events: bool = False, host_histograms: bool = True):
  """Streams every sequence of one configuration; returns per-frame GT and
  detections in a stable order (sequence id, frame index).

  `host_histograms`: the frames' histograms are made on the host
  (`with_histogram`; False: the step makes them from the padded events,
  the same counts; kept for benchmarks). Every frame of the source is a
  step of the recurrent model; a frame
  marked `scored=False` (a window that does not end at a label time, from
  `evdg.evaluation.window_length`) is run but not returned, and `label_index`,
  where a frame has it, is the label frame it is scored as.

  Returns:
    (frames, eval_step): frames is a list of dicts with `sequence_id`,
    `frame_index`, `t_end_us`, `gt_boxes` [M, 4] xywh, `gt_labels` [M],
    `det_boxes` [K, 4] xywh, `det_scores` [K] (the `eval.score`),
    `det_labels` [K]; with `with_events` also the frame's `events`
    (EVENT_DTYPE) and `t_start_us` (what a prediction video draws).
  """
  if eval_step is None:
    eval_step = eval_step_from_config(model, eval_cfg=eval_cfg,
                                      data_cfg=data_cfg, height=height,
                                      width=width)
  seq_len, slots = eval_cfg.seq_len, eval_cfg.batch_size
  seqs = list(source.sequences(config_name))
  out = []
  for g in range(0, len(seqs), slots):
    group = seqs[g:g + slots]
    lengths = [source.num_frames(config_name, s) for s in group]
    rnn = initial_state(model, variables, slots, height, width)
    n_chunks = math.ceil(max(lengths) / seq_len)
    for c in range(n_chunks):
      # Each frame is read (decoded) once per chunk: rows past the group's
      # end repeat its first sequence, and a shorter sequence repeats its
      # last frame; the same decoded frames give the GT below.
      loaded = {}
      frames = []
      for b in range(slots):
        s, n = (group[b], lengths[b]) if b < len(group) else (group[0],
                                                               lengths[0])
        row = []
        for l in range(seq_len):
          i = min(c * seq_len + l, n - 1)
          if (s, i) not in loaded:
            f = source.frame(config_name, s, i)
            loaded[s, i] = (with_histogram(f, data_cfg, height, width)
                            if host_histograms else f)
          row.append(loaded[s, i])
        frames.append(row)
      dets, rnn = run_chunk(eval_step, variables, rnn, frames,
                            reset=c == 0, min_events=data_cfg.min_events)
      for b, s in enumerate(group):
        for l in range(seq_len):
          i = c * seq_len + l
          if i >= lengths[b]:
            continue  # padding past the end of a shorter sequence
          f = loaded[s, i]
          if not f.get("scored", True):
            continue  # a window between label times (evdg.evaluation.window_length)
          d_boxes, d_scores, d_labels = dets[b][l]
          out.append({
              "sequence_id": s, "frame_index": f.get("label_index", i),
              "t_end_us": f["t_end_us"],
              "gt_boxes": f["boxes"], "gt_labels": f["labels"],
              "det_boxes": d_boxes, "det_scores": d_scores,
              "det_labels": d_labels})
          if with_events:
            out[-1].update(events=f["events"], t_start_us=f["t_start_us"])
  return out, eval_step


def predict_sequence(model, variables, source, config_name: str,
                     position: int, *, eval_cfg, data_cfg, height: int,
                     width: int) -> list[dict]:
  """`predict_split` of one sequence (its position in the split), each
  frame also with its `events` (EVENT_DTYPE) and `t_start_us`: what a
  prediction video shows (`evdg.applications.video`).

  Raises:
    ValueError: no sequence at `position`.
  """
  sub = input_pipeline.SubsetSource(source, [position])
  frames, _ = predict_split(model, variables, sub, config_name,
                            eval_cfg=eval_cfg, data_cfg=data_cfg,
                            height=height, width=width, with_events=True)
  return frames


def frame_metrics(frames, *, height, width, num_classes, protocol,
                  skip_empty_frames=True, engine="pycocotools",
                  max_dets=coco.MAX_DETS, return_matches=False):
  """COCO metrics of predicted frames under an evaluation protocol.

  The protocol's box filter (and initial skip) applies to GT and
  detections alike. With `skip_empty_frames`, frames whose filtered GT is
  empty are not evaluated (RVT/Prophesee: timestamps without GT are not
  COCO images).

  Args:
    frames: `predict_split` output.
    max_dets: detections per image COCO scores (the top by class
      confidence; `eval.max_detections`).
    return_matches: also return the evaluation's per-image match records.

  Returns:
    {AP, AP50, ...} as `evdg.evaluation.coco.coco_metrics`; with
    `return_matches`, (metrics, records): records an
    `evdg.evaluation.matches.MatchRecords` over the evaluated frames, each image
    tagged with its `sequence_id` and `frame_index` (None with engine='faster';
    engines: `evdg.evaluation.coco`).
  """
  gt, det, seqs, idx = [], [], [], []
  for f in frames:
    gk = eval_protocol.filter_boxes(f["gt_boxes"], f["t_end_us"], protocol)
    if skip_empty_frames and not gk.any():
      continue
    dk = eval_protocol.filter_boxes(f["det_boxes"], f["t_end_us"], protocol)
    gt.append((f["gt_boxes"][gk], f["gt_labels"][gk]))
    det.append((f["det_boxes"][dk], f["det_scores"][dk], f["det_labels"][dk]))
    seqs.append(f.get("sequence_id", ""))
    idx.append(int(f.get("frame_index", len(idx))))
  metrics, records = coco.coco_metrics_and_matches(
      gt, det, height, width, num_classes, engine=engine, sequence_ids=seqs,
      frame_indices=idx, max_dets=max_dets)
  return (metrics, records) if return_matches else metrics


def config_metrics(frames, *, eval_cfg, height: int, width: int,
                   num_classes: int, return_matches: bool = False):
  """`frame_metrics` of one configuration's predicted frames as the
  evaluation scores them: the box filter of `eval_cfg.protocol` at
  height x width (pixels), `eval_cfg.skip_empty_frames`, `eval_cfg.engine`
  and `eval_cfg.max_detections` per image.

  Args:
    frames: `predict_split` output.
    return_matches: also return the per-image match records.

  Returns:
    {AP, AP50, ...} (fractions in [0, 1], None where undefined); with
    `return_matches`, (metrics, records) as `frame_metrics`.
  """
  protocol = eval_protocol.get_protocol(eval_cfg.protocol, height=height,
                                        width=width)
  return frame_metrics(
      frames, height=height, width=width, num_classes=num_classes,
      protocol=protocol, skip_empty_frames=eval_cfg.skip_empty_frames,
      engine=eval_cfg.engine,
      max_dets=eval_cfg.get("max_detections", coco.MAX_DETS),
      return_matches=return_matches)


class ConfigResults(dict):
  """{configuration: metrics}, as `evaluate_configs` returns it, with the
  evaluation's match records beside the numbers.

  A plain dict for every existing use (JSON, comparisons); `matches` holds
  {configuration: MatchRecords or None} and is what `write_results` saves.
  """

  def __init__(self, *args, matches=None, **kwargs):
    super().__init__(*args, **kwargs)
    self.matches = dict(matches or {})
    # What the evaluation cost: wall seconds streaming the model and
    # scoring, and the frames streamed (every configuration's).
    self.predict_s = self.score_s = 0.0
    self.frames = 0

  @property
  def frames_per_s(self) -> float:
    """Frames streamed per wall second, model and scoring together."""
    total = self.predict_s + self.score_s
    return self.frames / total if total > 0 else 0.0


def evaluate_configs(model, variables, source, config_names, *, eval_cfg,
                     data_cfg, height, width, num_classes,
                     log=print, host_histograms: bool = True
                     ) -> dict[str, dict[str, float | None]]:
  """Metrics per configuration (streamed prediction + COCO;
  `host_histograms` as `predict_split`).

  Returns:
    A `ConfigResults`: {configuration: {AP, AP50, ...}}, with the per-image
    match records of each configuration in `.matches` (saved by
    `write_results`; extracting them costs well under 1 % of the COCO
    evaluation).
  """
  results, step = ConfigResults(), None
  for name in config_names:
    t0 = time.perf_counter()
    frames, step = predict_split(model, variables, source, name,
                                 eval_cfg=eval_cfg, data_cfg=data_cfg,
                                 height=height, width=width, eval_step=step,
                                 host_histograms=host_histograms)
    t1 = time.perf_counter()
    results[name], results.matches[name] = config_metrics(
        frames, eval_cfg=eval_cfg, height=height, width=width,
        num_classes=num_classes, return_matches=True)
    results.predict_s += t1 - t0
    results.score_s += time.perf_counter() - t1
    results.frames += len(frames)
    ap = results[name]["AP"]
    log(f"  {sensors.DISPLAY_NAMES.get(name, name):>7}: AP "
        f"{'n/a' if ap is None else f'{ap:.4f}'}")
  return results
