"""The paper's CARLA recordings: collection (needs `carla`) and conversion.

Two steps, so that only the first needs a simulator:

1. `collect(...)` drives CARLA (the optional `carla` client package, imported
   lazily): an ego vehicle on autopilot in synchronous mode with one
   `sensor.camera.dvs` per sensor configuration (attributes from
   `evdg.core.sensors.PAPER_CONFIGS` under the DVS blueprint's names) and, per
   distinct field of view, RGB + depth + instance-segmentation cameras at the
   label rate (20 Hz) from which the boxes are taken. It writes a raw
   recording folder:

     meta.json             town, route, size, tick, label period, the DVS
                           attributes per configuration
     dvs_<config>.bin      CARLA's 13-byte DVS records as received
                           (x u16, y u16, t i64 ns, pol bool)
     labels_fov<F>.npz     label_times_ns [F], boxes float32 [B, 4] (x, y, w,
                           h px), fine_classes int32 [B], instance_ids int32
                           [B], box_offsets int64 [F + 1]
     rgb_fov<F>/           optional RGB frames (`save_rgb=True`), .npy

2. `convert_recording(rec_dir)` (pure NumPy, tested without CARLA) turns it
   into schema examples per configuration: events of the 50 ms window
   [t - 50 ms, t) ending at each label time t, vehicle boxes merged into one
   class (car, bus, truck -> vehicle, `schema.FINE_TO_MERGED`), filtered by
   the paper's rule (side < 20 or diagonal < 60 px removed at 720 x 1280,
   scaled with the height).

Times: CARLA game time in ns; the recording's origin (`t_origin_ns`, the
first tick) is subtracted before the conversion to us (t_us = t_ns // 1000,
sub-us dropped).

Deviations / unknowns (docs/events.md): the paper's tick rate, weather list,
towns and routes are not published; `tick_s` defaults to 5 ms (200 Hz DVS
temporal resolution), labels every 10 ticks. CARLA redraws the threshold
noise sigma per pixel per frame, while evdg's simulator uses a fixed pattern;
the paper's configurations have sigma = 0, so they agree.
"""

from __future__ import annotations

import json
import pathlib
from typing import Any, Mapping, Optional, Sequence
import zipfile

import numpy as np

from data_pipeline import schema
from evdg.core import boxes as boxes_lib
from evdg.core import errors
from evdg.core import sensors
from evdg.events import io as evio

WINDOW_US = 50_000
# CARLA >= 0.9.14 semantic tags of the paper's vehicle classes -> index into
# `schema.FINE_CLASSES` (car, bus, truck). Older CARLA versions use one tag
# (10, "Vehicles"); pass `tag_to_fine={10: 0}` there.
CARLA_TAG_TO_FINE: dict[int, int] = {14: 0, 16: 1, 15: 2}


# ---------------------------------------------------------------------------
# Pure pieces (no CARLA needed).


def dvs_blueprint_attributes(cfg: sensors.SensorConfig | str, width: int,
                             height: int) -> dict[str, str]:
  """The `sensor.camera.dvs` blueprint attributes for a configuration.

  Args:
    cfg: a `SensorConfig` or a paper config name.
    width, height: image size in pixels.

  Returns:
    attribute name -> string value, as `blueprint.set_attribute` wants.
  """
  c = sensors.get(cfg)
  return {
      "positive_threshold": repr(float(c.pos_threshold)),
      "negative_threshold": repr(float(c.neg_threshold)),
      "sigma_positive_threshold": repr(float(c.sigma_pos)),
      "sigma_negative_threshold": repr(float(c.sigma_neg)),
      "refractory_period_ns": str(c.refractory_ns),
      "use_log": "true",
      "log_eps": repr(float(c.log_eps)),
      "fov": repr(float(c.fov_deg)),
      "image_size_x": str(int(width)),
      "image_size_y": str(int(height)),
  }


def decode_carla_depth(bgra: np.ndarray) -> np.ndarray:
  """CARLA depth camera raw BGRA uint8 [H, W, 4] -> depth float32 [H, W] m.

  CARLA encodes depth as (R + 256 G + 65536 B) / (2^24 - 1) * 1000 m.
  """
  b = np.asarray(bgra)
  if b.ndim != 3 or b.shape[-1] != 4 or b.dtype != np.uint8:
    raise ValueError(f"depth image must be uint8 [H, W, 4], got {b.dtype} "
                     f"{b.shape}")
  v = (b[..., 2].astype(np.float64) + 256.0 * b[..., 1]
       + 65536.0 * b[..., 0])
  return (v / (2 ** 24 - 1) * 1000.0).astype(np.float32)


def boxes_from_instance_seg(seg_bgra: np.ndarray,
                            depth_m: Optional[np.ndarray] = None, *,
                            tag_to_fine: Mapping[int, int] = CARLA_TAG_TO_FINE,
                            min_pixels: int = 10,
                            max_depth_m: Optional[float] = None):
  """Visible-pixel boxes of the vehicles in an instance-segmentation image.

  CARLA's `sensor.camera.instance_segmentation` stores the semantic tag in
  R and the instance id in G + 256 B. A box is the extent of an instance's
  *visible* pixels, so occlusion is handled by the renderer; `depth_m`
  optionally drops instances whose median depth exceeds `max_depth_m`.

  Args:
    seg_bgra: uint8 [H, W, 4] raw image (BGRA).
    depth_m: optional float [H, W] depth in metres (`decode_carla_depth`).
    tag_to_fine: semantic tag -> fine class index.
    min_pixels: instances with fewer visible pixels are dropped.
    max_depth_m: optional depth limit (needs `depth_m`).

  Returns:
    (boxes float32 [M, 4] x, y, w, h px with w = x_max - x_min + 1,
     fine int32 [M], instance_ids int32 [M]), sorted by instance id.
  """
  s = np.asarray(seg_bgra)
  if s.ndim != 3 or s.shape[-1] != 4 or s.dtype != np.uint8:
    raise ValueError(f"segmentation image must be uint8 [H, W, 4], got "
                     f"{s.dtype} {s.shape}")
  if max_depth_m is not None and depth_m is None:
    raise ValueError("max_depth_m needs depth_m")
  tag = s[..., 2].astype(np.int64)
  inst = s[..., 1].astype(np.int64) + 256 * s[..., 0].astype(np.int64)
  lut = np.full(256, -1, np.int64)
  for t, f in tag_to_fine.items():
    lut[int(t)] = int(f)
  fine = lut[tag]
  sel = (fine >= 0) & (inst > 0)
  ys, xs = np.nonzero(sel)
  ids, fines = inst[ys, xs], fine[ys, xs]
  # Key by (instance, class) so an id shared across tags stays separate.
  key = ids * 256 + fines
  uniq, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
  m = uniq.size
  x0 = np.full(m, np.iinfo(np.int64).max)
  y0 = np.full(m, np.iinfo(np.int64).max)
  x1 = np.full(m, -1)
  y1 = np.full(m, -1)
  np.minimum.at(x0, inv, xs)
  np.minimum.at(y0, inv, ys)
  np.maximum.at(x1, inv, xs)
  np.maximum.at(y1, inv, ys)
  keep = counts >= min_pixels
  if max_depth_m is not None:
    d = np.asarray(depth_m)[ys, xs]
    med = np.array([np.median(d[inv == k]) for k in range(m)])
    keep &= med <= max_depth_m
  boxes = np.stack([x0, y0, x1 - x0 + 1, y1 - y0 + 1], -1)[keep]
  return (boxes.astype(np.float32).reshape(-1, 4),
          (uniq[keep] % 256).astype(np.int32),
          (uniq[keep] // 256).astype(np.int32))


def records_to_examples(dvs_raw, label_times_ns: np.ndarray,
                        frame_boxes: Sequence[tuple[np.ndarray, np.ndarray,
                                                    np.ndarray]], *,
                        config: str, town: int, route: int, width: int,
                        height: int, t_origin_ns: int = 0,
                        window_us: int = WINDOW_US,
                        merge_classes: bool = True,
                        filter_boxes: bool = True,
                        sequence_id: Optional[str] = None,
                        source: Optional[str] = None
                        ) -> list[dict[str, Any]]:
  """Raw CARLA DVS records + per-label-frame boxes -> schema examples.

  Args:
    dvs_raw: bytes of concatenated 13-byte records (or a CARLA_DVS_DTYPE
      array), in arrival order.
    label_times_ns: int64 [F] label times (CARLA game time, ns).
    frame_boxes: F tuples (boxes float [M, 4] xywh px, fine classes int [M],
      instance ids int [M]).
    config: sensor configuration name.
    town, route: indices for the schema.
    width, height: sensor size (coordinates are checked).
    t_origin_ns: subtracted from every time before the ns -> us conversion.
    window_us: window length; the window of label time t is
      [t - window_us, t).
    merge_classes: car/bus/truck -> one 'vehicle' class (the paper).
    filter_boxes: apply the paper's size filter (`evdg.core.boxes.paper_mask`).
    sequence_id: default "carla/town{town}/route{route}/{config}".
    source: what error messages call the records (the `.bin` file); default
      "DVS records of {config}".

  Returns:
    One validated example per label frame, in the given order.

  Raises:
    DataFileError: malformed records, times before the origin, coordinates
      outside the size (naming `source` and the byte offset).
    ValueError: mismatched label inputs.
  """
  source = source or f"DVS records of {config}"
  if isinstance(dvs_raw, np.ndarray) and dvs_raw.dtype == evio.CARLA_DVS_DTYPE:
    rec = dvs_raw.reshape(-1).copy()
  else:
    buf = memoryview(dvs_raw).cast("B")
    if len(buf) % evio.CARLA_DVS_DTYPE.itemsize:
      # Let the decoder raise its error with the byte offset.
      evio.decode_carla_dvs(buf, source=source)
    rec = np.frombuffer(buf, evio.CARLA_DVS_DTYPE).copy()
  rec["t"] -= np.int64(t_origin_ns)
  ev = evio.decode_carla_dvs(rec, width=width, height=height, source=source)
  # CARLA sorts within a frame; messages across frames arrive in order but a
  # stable global sort makes the order a property of the data, not of the
  # transport.
  ev = ev[np.argsort(ev["t"], kind="stable")]
  label_times_ns = np.asarray(label_times_ns, np.int64).reshape(-1)
  if len(frame_boxes) != label_times_ns.size:
    raise ValueError(f"{label_times_ns.size} label times but "
                     f"{len(frame_boxes)} box sets")
  rel = label_times_ns - np.int64(t_origin_ns)
  if np.any(rel < 0):
    raise ValueError("label times before t_origin_ns")
  label_us = rel // 1000
  seq_id = sequence_id or f"carla/town{town}/route{route}/{config}"
  ends = np.searchsorted(ev["t"], label_us, "left")
  starts = np.searchsorted(ev["t"], label_us - window_us, "left")
  out = []
  for k, (t, (bx, fine, inst)) in enumerate(zip(label_us, frame_boxes)):
    bx = np.asarray(bx, np.float32).reshape(-1, 4)
    fine = np.asarray(fine, np.int32).reshape(-1)
    inst = np.asarray(inst, np.int32).reshape(-1)
    if merge_classes:
      lab = np.asarray([schema.FINE_TO_MERGED[int(f)] for f in fine],
                       np.int32)
    else:
      lab = fine
    if filter_boxes:
      keep = boxes_lib.paper_mask(bx, height)
      bx, lab, inst, fine = bx[keep], lab[keep], inst[keep], fine[keep]
    out.append(schema.make_example(
        events=ev[starts[k]:ends[k]], boxes=bx, labels=lab, track_ids=inst,
        fine_labels=fine,
        config=config, town=int(town), route=int(route), sequence_id=seq_id,
        frame_index=k, t_start_us=int(t) - window_us, t_end_us=int(t),
        height=int(height), width=int(width)))
  return out


# ---------------------------------------------------------------------------
# Raw recording folders.


def _fov_key(fov: float) -> str:
  return f"{float(fov):g}"


def write_label_file(path, label_times_ns, frame_boxes) -> None:
  """Writes one `labels_fov<F>.npz` (see the module docstring)."""
  offs = np.cumsum([0] + [len(np.asarray(b[1]).reshape(-1))
                          for b in frame_boxes]).astype(np.int64)
  def cat(i, dtype, shape):
    parts = [np.asarray(b[i], dtype).reshape(shape) for b in frame_boxes]
    return np.concatenate(parts) if parts else np.zeros((0,) + shape[1:],
                                                        dtype)
  np.savez(path, label_times_ns=np.asarray(label_times_ns, np.int64),
           boxes=cat(0, np.float32, (-1, 4)), fine_classes=cat(1, np.int32,
                                                               (-1,)),
           instance_ids=cat(2, np.int32, (-1,)), box_offsets=offs)


_FIX = ("the recording is incomplete or damaged: record it again "
        "(carla_collect.collect)")


def read_label_file(path):
  """Inverse of `write_label_file`: (label_times_ns [F], F box tuples).

  Raises:
    DataFileError: a missing, unreadable or inconsistent file, named.
  """
  try:
    with np.load(path, allow_pickle=False) as z:
      t, b, f, i, o = (z[k] for k in ("label_times_ns", "boxes",
                                      "fine_classes", "instance_ids",
                                      "box_offsets"))
  except FileNotFoundError:
    raise errors.DataFileError(f"{path}: missing; {_FIX}") from None
  except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
    raise errors.DataFileError(
        f"{path}: unreadable label file ({errors.brief(e)}); {_FIX}") from e
  if o.shape != (t.size + 1,) or (o.size and (
      o[0] != 0 or np.any(np.diff(o) < 0) or o[-1] != len(b)
      or len(f) != len(b) or len(i) != len(b))):
    raise errors.DataFileError(
        f"{path}: box_offsets (shape {o.shape}) do not index the "
        f"{len(b)} boxes of {t.size} label times; {_FIX}")
  return t, [(b[o[k]:o[k + 1]], f[o[k]:o[k + 1]], i[o[k]:o[k + 1]])
             for k in range(t.size)]


def write_meta(rec_dir, *, town: int, route: int, width: int, height: int,
               configs: Sequence[str], tick_s: float, label_period_s: float,
               t_origin_ns: int, town_name: str = "") -> None:
  """Writes `meta.json` of a recording folder."""
  meta = dict(town=int(town), town_name=town_name, route=int(route),
              width=int(width), height=int(height), tick_s=float(tick_s),
              label_period_s=float(label_period_s),
              t_origin_ns=int(t_origin_ns),
              configs={c: dvs_blueprint_attributes(c, width, height)
                       for c in configs})
  pathlib.Path(rec_dir, "meta.json").write_text(json.dumps(meta, indent=1))


def convert_recording(rec_dir, configs: Optional[Sequence[str]] = None,
                      **kwargs) -> dict[str, list[dict[str, Any]]]:
  """A raw recording folder -> {config: examples}.

  Args:
    rec_dir: folder written by `collect` (or by tests).
    configs: subset of the recorded configurations (default all).
    **kwargs: passed to `records_to_examples` (window_us, merge_classes,
      filter_boxes).

  Returns:
    config name -> list of examples (one per label frame).
  """
  rec_dir = pathlib.Path(rec_dir)
  meta_path = rec_dir / "meta.json"
  try:
    meta = json.loads(meta_path.read_text())
  except FileNotFoundError:
    raise errors.DataFileError(f"{meta_path}: missing; {_FIX}") from None
  except (OSError, ValueError) as e:
    raise errors.DataFileError(
        f"{meta_path}: unreadable ({errors.brief(e)}); {_FIX}") from e
  missing = [k for k in ("configs", "town", "route", "width", "height",
                         "t_origin_ns") if k not in meta]
  if missing:
    raise errors.DataFileError(f"{meta_path}: lacks {missing}; {_FIX}")
  names = list(meta["configs"]) if configs is None else list(configs)
  out = {}
  for name in names:
    if name not in meta["configs"]:
      raise ValueError(f"{rec_dir}: configuration {name!r} not recorded")
    fov = float(meta["configs"][name]["fov"])
    t, boxes = read_label_file(rec_dir / f"labels_fov{_fov_key(fov)}.npz")
    bin_path = rec_dir / f"dvs_{name}.bin"
    try:
      raw = bin_path.read_bytes()
    except FileNotFoundError:
      raise errors.DataFileError(f"{bin_path}: missing; {_FIX}") from None
    out[name] = records_to_examples(
        raw, t, boxes, config=name, town=meta["town"], route=meta["route"],
        width=meta["width"], height=meta["height"],
        t_origin_ns=meta["t_origin_ns"], source=str(bin_path), **kwargs)
  return out


# ---------------------------------------------------------------------------
# Collection with CARLA.


def _import_carla():
  try:
    import carla  # pylint: disable=g-import-not-at-top
  except ImportError as e:
    raise ImportError(
        "data_pipeline.carla_collect.collect needs the CARLA Python client "
        "(`pip install carla==<your server version>`) and a running CARLA "
        "server; the conversion functions work without it") from e
  return carla


def collect(rec_dir, *, town_name: str = "Town01", town: int = 0,
            route: int = 0, configs: Sequence[str] = sensors.ALL_CONFIGS,
            width: int = 1280, height: int = 720, num_labels: int = 500,
            tick_s: float = 0.005, label_every: int = 10,
            host: str = "localhost", port: int = 2000, seed: int = 0,
            vehicle: str = "vehicle.tesla.model3",
            camera_xyz: tuple[float, float, float] = (1.5, 0.0, 2.0),
            save_rgb: bool = False, timeout_s: float = 30.0) -> pathlib.Path:
  """Records one route with a DVS camera per configuration (needs CARLA).

  Synchronous mode with `fixed_delta_seconds = tick_s`; the DVS cameras tick
  every world step (their temporal resolution), the RGB/depth/segmentation
  cameras (one set per distinct FoV) render every step and are kept every
  `label_every` steps (20 Hz by default). The route is the spawn point
  `route` of the town's map; the ego vehicle drives on the traffic manager's
  autopilot.

  Args:
    rec_dir: output folder (created).
    town_name: CARLA map, e.g. "Town01"; town: its index in the schema.
    route: spawn-point index (and schema route index).
    configs: sensor configuration names.
    width, height: image size in pixels.
    num_labels: label frames to record (500 = 25 s at 20 Hz).
    tick_s: world step in seconds.
    label_every: world steps per label frame.
    host, port: CARLA server.
    seed: traffic manager seed.
    vehicle: ego blueprint id.
    camera_xyz: camera position on the ego vehicle (m, UE axes).
    save_rgb: also store the RGB frames.
    timeout_s: client and sensor-queue timeout.

  Returns:
    The recording folder (see the module docstring).
  """
  carla = _import_carla()
  rec_dir = pathlib.Path(rec_dir)
  rec_dir.mkdir(parents=True, exist_ok=True)
  configs = [sensors.get(c).name for c in configs]
  fovs = sorted({sensors.get(c).fov_deg for c in configs})
  client = carla.Client(host, port)
  client.set_timeout(timeout_s)
  world = client.load_world(town_name)
  original = world.get_settings()
  settings = world.get_settings()
  settings.synchronous_mode = True
  settings.fixed_delta_seconds = tick_s
  world.apply_settings(settings)
  tm = client.get_trafficmanager()
  tm.set_synchronous_mode(True)
  tm.set_random_device_seed(seed)
  rig = _Rig(world, rec_dir, width, height, timeout_s)
  try:
    spawns = world.get_map().get_spawn_points()
    ego = rig.spawn(rig.lib.find(vehicle), spawns[route % len(spawns)])
    ego.set_autopilot(True, tm.get_port())
    tf = carla.Transform(carla.Location(*camera_xyz))
    for c in configs:
      rig.add_dvs(c, tf, ego)
    for fov in fovs:
      rig.add_label_cameras(fov, tf, ego)
    labels = {fov: ([], []) for fov in fovs}
    t_origin_ns = None
    step = 0
    while len(labels[fovs[0]][0]) < num_labels:
      frame = world.tick()
      snap = world.get_snapshot()
      t_ns = int(round(snap.timestamp.elapsed_seconds * 1e9))
      if t_origin_ns is None:
        t_origin_ns = t_ns
      rig.drain_dvs(frame)
      # Label cameras send every tick (a `sensor_tick` would drift against
      # the world step through float accumulation); keep the label steps.
      is_label = step > 0 and step % label_every == 0
      for fov in fovs:
        imgs = rig.label_images(fov, frame, keep=is_label)
        if is_label:
          rig.record_label(labels[fov], fov, t_ns, imgs, save_rgb)
      step += 1
    for fov in fovs:
      write_label_file(rec_dir / f"labels_fov{_fov_key(fov)}.npz",
                       labels[fov][0], labels[fov][1])
    write_meta(rec_dir, town=town, route=route, width=width, height=height,
               configs=configs, tick_s=tick_s,
               label_period_s=tick_s * label_every, t_origin_ns=t_origin_ns,
               town_name=town_name)
  finally:
    rig.close()
    world.apply_settings(original)
    tm.set_synchronous_mode(False)
  return rec_dir


_LABEL_KINDS = ("rgb", "depth", "instance_segmentation")


class _Rig:
  """The sensors of one recording: spawned actors, their message queues and
  the DVS record files."""

  def __init__(self, world, rec_dir, width, height, timeout_s):
    self.world, self.rec_dir = world, rec_dir
    self.width, self.height, self.timeout_s = width, height, timeout_s
    self.lib = world.get_blueprint_library()
    self.actors, self.files, self.dvs_q, self.label_q = [], {}, {}, {}

  def spawn(self, bp, transform, attach_to=None):
    actor = (self.world.spawn_actor(bp, transform) if attach_to is None else
             self.world.spawn_actor(bp, transform, attach_to=attach_to))
    self.actors.append(actor)
    return actor

  def _listen(self, bp, transform, ego):
    import queue  # pylint: disable=g-import-not-at-top
    q = queue.Queue()
    self.spawn(bp, transform, ego).listen(q.put)
    return q

  def add_dvs(self, config, transform, ego):
    """One `sensor.camera.dvs` with the configuration's attributes."""
    bp = self.lib.find("sensor.camera.dvs")
    for k, v in dvs_blueprint_attributes(config, self.width,
                                         self.height).items():
      bp.set_attribute(k, v)
    self.dvs_q[config] = self._listen(bp, transform, ego)
    self.files[config] = open(self.rec_dir / f"dvs_{config}.bin", "wb")

  def add_label_cameras(self, fov, transform, ego):
    """RGB, depth and instance-segmentation cameras at one FoV."""
    for kind in _LABEL_KINDS:
      bp = self.lib.find(f"sensor.camera.{kind}")
      bp.set_attribute("image_size_x", str(self.width))
      bp.set_attribute("image_size_y", str(self.height))
      bp.set_attribute("fov", repr(float(fov)))
      self.label_q[(fov, kind)] = self._listen(bp, transform, ego)

  def drain_dvs(self, frame):
    """Appends the DVS messages that arrived up to `frame` to their files.

    DVS cameras send a message only for frames with events: drain what has
    arrived without blocking on a message that may never come.
    """
    import queue  # pylint: disable=g-import-not-at-top
    for c, q in self.dvs_q.items():
      while True:
        try:
          msg = q.get(timeout=0.05)
        except queue.Empty:
          break
        self.files[c].write(bytes(msg.raw_data))
        if msg.frame >= frame:
          break

  def label_images(self, fov, frame, keep):
    """Waits for the label cameras' images of `frame`; with `keep`, returns
    them as uint8 [H, W, 4] BGRA per kind (else {})."""
    imgs = {}
    for kind in _LABEL_KINDS:
      q = self.label_q[(fov, kind)]
      while True:
        msg = q.get(timeout=self.timeout_s)
        if msg.frame >= frame:
          break
      if keep:
        imgs[kind] = np.frombuffer(msg.raw_data, np.uint8).reshape(
            self.height, self.width, 4)
    return imgs

  def record_label(self, labels, fov, t_ns, imgs, save_rgb):
    """Adds one label frame (time, boxes) to `labels`; optionally its RGB."""
    depth = decode_carla_depth(imgs["depth"])
    labels[0].append(t_ns)
    labels[1].append(boxes_from_instance_seg(imgs["instance_segmentation"],
                                             depth))
    if save_rgb:
      d = self.rec_dir / f"rgb_fov{_fov_key(fov)}"
      d.mkdir(exist_ok=True)
      np.save(d / f"{len(labels[0]) - 1:05d}.npy", imgs["rgb"][..., 2::-1])

  def close(self):
    for f in self.files.values():
      f.close()
    for a in reversed(self.actors):
      if hasattr(a, "stop"):
        a.stop()
      a.destroy()
