"""Dataset statistics: events per window, boxes per frame, box sizes per FoV.

  python -m data_pipeline.stats --preset=small --configs=all --split=train
  python -m data_pipeline.stats --preset=smoke --json=/tmp/stats.json
  python -m data_pipeline.stats --preset=small --checksum   # data identity
  python -m data_pipeline.stats --preset=small --checksum --per_split

A configuration built with a subset of the splits (`generate --splits`) is
checked on the splits it has; the ones it lacks are named on stderr.

These are the quantities behind the paper's premise: a lower contrast
threshold gives more events, a longer refractory period fewer, and a wider
field of view smaller objects (f = W / (2 tan(FoV/2)) shrinks).
"""

from __future__ import annotations

import hashlib
import json
import sys
from typing import Any, Callable, Iterable, Sequence

from absl import flags
import numpy as np

from data_pipeline import layout
from data_pipeline import presets as presets_lib
from data_pipeline import reader as reader_lib
from data_pipeline import schema
from evdg.core import command_line as cli
from evdg.core import sensors as sensors_lib
from evdg.evaluation import diagnostics

_QUANTILES = (0.1, 0.25, 0.5, 0.75, 0.9)


def _summary(x: np.ndarray) -> dict[str, float]:
  x = np.asarray(x, np.float64)
  if x.size == 0:
    return {"n": 0}
  q = np.quantile(x, _QUANTILES)
  return {"n": int(x.size), "mean": float(x.mean()),
          **{f"p{int(100 * a)}": float(v) for a, v in zip(_QUANTILES, q)}}


def example_stats(examples: Iterable[dict[str, Any]]) -> dict[str, Any]:
  """Statistics of a stream of schema examples (one configuration).

  Args:
    examples: schema example dicts.

  Returns:
    dict with `events_per_window` and `boxes_per_frame` summaries (n, mean,
    p10..p90), `on_fraction` (float, ON events / all events), and
    `box_size_px` (summary of sqrt(w*h) in pixels), `box_height_px`,
    `events_per_box`, the shares of boxes with < 10 events and cut by the
    border, and `box_saliency` (`saliency`; NaN without boxes and events).
  """
  n_ev, n_on, n_box, size, height, in_box, at_edge = [], 0, [], [], [], [], []
  sal = np.zeros(4)  # events in boxes, events, box pixels, pixels
  for ex in examples:
    ev = ex["events"]
    n_ev.append(len(ev))
    n_on += int(np.count_nonzero(ev["p"]))
    b = ex["boxes"]
    n_box.append(len(b))
    size.append(np.sqrt(b[:, 2] * b[:, 3]))
    height.append(b[:, 3])
    in_box.append(diagnostics.events_in_boxes(ev["x"], ev["y"], b))
    w, h = ex["width"], ex["height"]
    if len(b) and len(ev):
      sal += saliency_counts(ev["x"], ev["y"], b, h, w)
    at_edge.append((b[:, 0] <= 0.5) | (b[:, 1] <= 0.5)
                   | (b[:, 0] + b[:, 2] >= w - 0.5)
                   | (b[:, 1] + b[:, 3] >= h - 0.5))
  total = int(np.sum(n_ev))
  cat = lambda xs: np.concatenate(xs) if xs else np.zeros((0,))
  ib, edge = cat(in_box), cat(at_edge).astype(bool)
  return {"events_per_window": _summary(n_ev),
          "on_fraction": (n_on / total) if total else float("nan"),
          "boxes_per_frame": _summary(n_box),
          "box_size_px": _summary(cat(size)),
          "box_height_px": _summary(cat(height)),
          "events_per_box": _summary(ib),
          "share_boxes_lt10_events": (float(np.mean(ib < 10)) if ib.size
                                      else float("nan")),
          "share_boxes_at_border": (float(np.mean(edge)) if edge.size
                                    else float("nan")),
          "box_saliency": saliency(sal)}


def saliency_counts(x: np.ndarray, y: np.ndarray, boxes: np.ndarray,
                    height: int, width: int) -> np.ndarray:
  """One window's counts for `saliency`.

  Args:
    x, y: int [N] event pixel coordinates of the window.
    boxes: float [M, 4] (x, y, w, h) pixels; a pixel (u, v) is inside when
      x0 <= u < x0 + w and y0 <= v < y0 + h (`diagnostics.events_in_boxes`).
    height, width: the frame size in pixels.

  Returns:
    float64 [4]: events inside the union of the boxes, all events, pixels
    of the union, all pixels.
  """
  inside = np.zeros((height, width), bool)
  for x0, y0, bw, bh in np.asarray(boxes, np.float64).reshape(-1, 4):
    u0, u1 = (int(np.clip(np.ceil(v), 0, width)) for v in (x0, x0 + bw))
    v0, v1 = (int(np.clip(np.ceil(v), 0, height)) for v in (y0, y0 + bh))
    inside[v0:v1, u0:u1] = True
  hit = inside[np.asarray(y, np.int64), np.asarray(x, np.int64)]
  return np.array([hit.sum(), hit.size, inside.sum(), inside.size],
                  np.float64)


def saliency(counts: np.ndarray) -> float:
  """How much denser the events are on the labelled vehicles than around.

  Args:
    counts: float [4], `saliency_counts` summed over windows with boxes.

  Returns:
    (events in boxes / events) / (box pixels / pixels): 1 when a box holds
    no more events per pixel than the rest of the frame, NaN without events
    or box pixels.
  """
  e_in, e_all, p_in, p_all = (float(c) for c in counts)
  if e_all == 0 or p_in == 0:
    return float("nan")
  return (e_in / e_all) / (p_in / p_all)


def matched_box_scale(examples_a: Iterable[dict[str, Any]],
                      examples_b: Iterable[dict[str, Any]],
                      margin_px: float = 1.0) -> np.ndarray:
  """Size ratios of the same vehicles seen through two configurations.

  Both cameras share the optical centre and orientation, so a pinhole's
  image at focal length f_b is the one at f_a scaled by f_b / f_a about the
  principal point: a vehicle's box width (and height) scales by exactly that
  ratio, unless the box is cut by the image border.

  Args:
    examples_a, examples_b: schema examples of the same sequences (matched by
      town, route and frame index) under two configurations.
    margin_px: boxes closer than this to the border are left out (clipped).

  Returns:
    float64 [K]: w_b / w_a for every (frame, track id) labelled in both.
  """
  def key_boxes(exs):
    out = {}
    for ex in exs:
      h, w = ex["height"], ex["width"]
      for (x, y, bw, bh), tid in zip(ex["boxes"], ex["track_ids"]):
        inside = (x >= margin_px and y >= margin_px
                  and x + bw <= w - margin_px and y + bh <= h - margin_px)
        if inside and tid >= 0:
          out[(ex["town"], ex["route"], ex["frame_index"], int(tid))] = bw
    return out

  a, b = key_boxes(examples_a), key_boxes(examples_b)
  common = sorted(set(a) & set(b))
  return np.array([b[k] / a[k] for k in common], np.float64)


def _stderr(line: str) -> None:
  print(line, file=sys.stderr)


def _built_splits(preset: str, name: str, data_dir: str | None,
                  log: Callable[[str], object]) -> tuple[str, ...]:
  """The splits (preset, name) is built with; says which are missing.

  Raises:
    reader.DatasetNotBuiltError: it is not built at all (the message has
      the build command).
  """
  root = data_dir or layout.default_data_dir()
  have = layout.built_splits(preset, name, root)
  if not have:  # the reader's error, with the command that builds it
    reader_lib.open_split(preset, name, presets_lib.SPLITS[0], data_dir)
  lacking = [s for s in presets_lib.SPLITS if s not in have]
  if lacking:
    log(f"{preset}/{name}: built without {', '.join(lacking)} "
        f"(generate --splits): skipped, digest over "
        f"{', '.join(have)} only")
  return have


def dataset_stats(preset: str, configs: Sequence[str], split: str,
                  data_dir: str | None = None,
                  log: Callable[[str], object] = _stderr) -> dict[str, Any]:
  """Statistics of built (preset, config, split)s.

  A configuration built without `split` (`generate --splits`) is skipped,
  and `log` says so.

  Returns:
    {"configs": {name: example_stats + sensor parameters},
     "fov": {fov_deg: box statistics of the first configuration at that FoV
             (boxes depend on the FoV only)},
     "skipped": [configurations built without `split`]}.

  Raises:
    reader.DatasetNotBuiltError: a configuration is not built at all.
  """
  out = {"preset": preset, "split": split, "configs": {}, "fov": {},
         "skipped": []}
  names = sensors_lib.parse_names(configs)
  for name in names:
    # (Raises, with the build command, for one that is not built at all.)
    if split not in _built_splits(preset, name, data_dir, lambda _: None):
      log(f"{preset}/{name}: built without the {split} split (generate "
          "--splits); skipped")
      out["skipped"].append(name)
      continue
    ds = reader_lib.open_split(preset, name, split, data_dir)
    st = example_stats(ds[i] for i in range(len(ds)))
    sc = sensors_lib.get(name)
    st["sensor"] = {"pos_threshold": sc.pos_threshold,
                    "neg_threshold": sc.neg_threshold,
                    "refractory_us": sc.refractory_us, "fov_deg": sc.fov_deg}
    out["configs"][name] = st
    key = f"{sc.fov_deg:g}"
    if key not in out["fov"]:
      out["fov"][key] = {k: st[k] for k in ("boxes_per_frame", "box_size_px",
                                            "box_height_px")}
      out["fov"][key]["config"] = name
  if not out["configs"]:  # the reader's error, with the build command
    reader_lib.open_split(preset, names[0], split, data_dir)
  # Same vehicles, other FoV: measured box scale vs the pinhole's f ratio,
  # relative to the first configuration's FoV.
  fovs = list(out["fov"].items())
  if fovs:
    ref_key, ref = fovs[0]
    ref_ds = reader_lib.open_split(preset, ref["config"], split, data_dir)
    ref_ex = [ref_ds[i] for i in range(len(ref_ds))]
    for key, st in fovs[1:]:
      ds = reader_lib.open_split(preset, st["config"], split, data_dir)
      r = matched_box_scale(ref_ex, (ds[i] for i in range(len(ds))))
      w = ref_ex[0]["width"] if ref_ex else 1
      f = lambda deg: sensors_lib.get(  # focal length of that FoV
          st["config"]).replace(fov_deg=float(deg)).focal_px(w)
      st["scale_vs_" + ref_key] = {
          "matched": int(r.size),
          "median": float(np.median(r)) if r.size else float("nan"),
          "pinhole": f(key) / f(ref_key)}
  return out


def example_digest(ex: dict[str, Any], h) -> None:
  """Feeds one example into a hashlib object in a canonical byte form.

  The digest covers what training and evaluation read: the scalar fields
  (in schema order), the events (t, x, y, p as little-endian EVENT_DTYPE
  bytes), boxes (float32), labels, track ids and fine labels -- decoded
  values, so it does not depend on how the record container lays out bytes.
  """
  for k in schema.SCALAR_FIELDS:
    h.update(f"{k}={ex[k]};".encode())
  ev = ex["events"]
  h.update(np.ascontiguousarray(ev.astype(ev.dtype.newbyteorder("<")))
           .tobytes())
  for k, dt in (("boxes", "<f4"), ("labels", "<i4"), ("track_ids", "<i4"),
                ("fine_labels", "<i4")):
    a = np.ascontiguousarray(np.asarray(ex[k]).astype(dt))
    h.update(f"{k}{a.shape};".encode())
    h.update(a.tobytes())


def _checksums(preset, configs, data_dir, log):
  """({config: digest over its built splits}, {config: {split: digest}}),
  one read of every record."""
  whole, per_split = {}, {}
  for name in sensors_lib.parse_names(configs):
    h, per_split[name] = hashlib.sha256(), {}
    for split in _built_splits(preset, name, data_dir, log):
      ds = reader_lib.open_split(preset, name, split, data_dir)
      hs = hashlib.sha256()
      for x in (h, hs):
        x.update(f"[{split}:{len(ds)}]".encode())
      for i in range(len(ds)):
        ex = ds[i]
        example_digest(ex, h)
        example_digest(ex, hs)
      per_split[name][split] = hs.hexdigest()
    whole[name] = h.hexdigest()
  return whole, per_split


def dataset_checksums(preset: str, configs: Sequence[str],
                      data_dir: str | None = None,
                      log: Callable[[str], object] = _stderr
                      ) -> dict[str, str]:
  """SHA-256 of every split of each built configuration, in record order.

  Two builds train and evaluate on the same data iff their checksums agree.
  A configuration built with fewer splits (`generate --splits`) is digested
  over the splits it has (so it differs from a full build's digest; compare
  `split_checksums` instead), and `log` says which it lacks.

  Returns:
    {config name: hex digest over its train, validation and test splits}.

  Raises:
    reader.DatasetNotBuiltError: a configuration is not built at all.
  """
  return _checksums(preset, configs, data_dir, log)[0]


def split_checksums(preset: str, configs: Sequence[str],
                    data_dir: str | None = None,
                    log: Callable[[str], object] = _stderr
                    ) -> dict[str, dict[str, str]]:
  """SHA-256 of each built split of each configuration, in record order.

  A split has the same digest whichever other splits its configuration
  was built with. Splits a configuration was built without are left out
  (`log` says so).

  Returns:
    {config name: {split: hex digest}}, splits in train, validation, test
    order.
  """
  return _checksums(preset, configs, data_dir, log)[1]


def format_table(stats: dict[str, Any]) -> str:
  """Human-readable tables of `dataset_stats`' output."""
  lines = [f"preset {stats['preset']}, split {stats['split']}",
           f"{'config':>6} {'C+':>5} {'C-':>5} {'T_r ms':>7} {'FoV':>5} "
           f"{'ev/win mean':>12} {'p50':>9} {'p90':>9} {'ON %':>6} "
           f"{'box/frame':>9} {'ev/box p50':>10} {'<10 ev %':>8} "
           f"{'border %':>8} {'saliency':>8}"]
  for name, st in stats["configs"].items():
    s, e = st["sensor"], st["events_per_window"]
    lines.append(
        f"{name:>6} {s['pos_threshold']:5.2f} {s['neg_threshold']:5.2f} "
        f"{s['refractory_us'] / 1000:7.2f} {s['fov_deg']:5.0f} "
        f"{e.get('mean', 0):12.1f} {e.get('p50', 0):9.0f} "
        f"{e.get('p90', 0):9.0f} {100 * st['on_fraction']:6.1f} "
        f"{st['boxes_per_frame'].get('mean', 0):9.2f} "
        f"{st['events_per_box'].get('p50', 0):10.0f} "
        f"{100 * st['share_boxes_lt10_events']:8.1f} "
        f"{100 * st['share_boxes_at_border']:8.1f} "
        f"{st['box_saliency']:8.2f}")
  lines.append("")
  lines.append(f"{'FoV':>5} {'boxes':>6} {'sqrt(wh) p10':>13} {'p50':>7} "
               f"{'p90':>7} {'height p50':>11}")
  for fov, st in sorted(stats["fov"].items(), key=lambda kv: float(kv[0])):
    b, hh = st["box_size_px"], st["box_height_px"]
    line = (f"{float(fov):5.0f} {b['n']:6d} {b.get('p10', 0):13.1f} "
            f"{b.get('p50', 0):7.1f} {b.get('p90', 0):7.1f} "
            f"{hh.get('p50', 0):11.1f}")
    for k, v in st.items():
      if k.startswith("scale_vs_"):
        line += (f"   same vehicles vs FoV {k[9:]}: x{v['median']:.3f} "
                 f"(pinhole x{v['pinhole']:.3f}, {v['matched']} matched)")
    lines.append(line)
  return "\n".join(lines)


FLAGS = flags.FlagValues()
flags.DEFINE_string("preset", "small", "size preset", flag_values=FLAGS)
flags.DEFINE_string("configs", "all", "'all' or a comma-separated list",
                    flag_values=FLAGS)
cli.define_split(FLAGS, "train")
cli.define_data_dir(FLAGS)
flags.DEFINE_string("json", None, "also write the stats here",
                    flag_values=FLAGS)
flags.DEFINE_bool("checksum", False,
                  "print the SHA-256 of each built configuration (all "
                  "splits it is built with) instead of the statistics",
                  flag_values=FLAGS)
flags.DEFINE_bool("per_split", False,
                  "with --checksum: one SHA-256 per built split (the same "
                  "whichever other splits a configuration was built with)",
                  flag_values=FLAGS)


def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point; `argv` without the program name."""
  prog = "python -m data_pipeline.stats"
  rest = cli.parse(FLAGS, argv, prog=prog, doc=__doc__)
  if rest:
    cli.usage_error(prog, f"unexpected arguments: {rest}")
  f = FLAGS
  if f.checksum:
    try:
      whole, per_split = _checksums(f.preset, f.configs, f.data_dir, _stderr)
    except (ValueError, reader_lib.DatasetNotBuiltError) as e:
      cli.usage_error(prog, str(e))
    sums = per_split if f.per_split else whole
    for name, digest in whole.items():
      if not f.per_split:
        print(f"{f.preset}/{name}  sha256 {digest}")
        continue
      for split, d in per_split[name].items():
        print(f"{f.preset}/{name}/{split}  sha256 {d}")
    if f.json:
      with open(f.json, "w") as out:
        json.dump(sums, out, indent=1)
    return 0
  try:
    st = dataset_stats(f.preset, f.configs, f.split, f.data_dir)
  except (ValueError, reader_lib.DatasetNotBuiltError) as e:
    cli.usage_error(prog, str(e))
  print(format_table(st))
  if f.json:
    with open(f.json, "w") as out:
      json.dump(st, out, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
