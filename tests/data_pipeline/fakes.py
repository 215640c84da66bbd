"""A tiny fake world and DVS simulator with the real modules' APIs.

They let the builder, reader and resume logic be tested in milliseconds and
independently of the renderer and simulator (which have their own tests).
The fake world: one bright rectangle (a "vehicle") sliding over a static
noise texture; its size scales with 1/FoV like a pinhole's focal length. The
fake simulator: per-frame threshold crossings at the frame times, with the
refractory rule applied per pixel.
"""

import dataclasses
import types

import numpy as np

from evdg.events.types import make_events


@dataclasses.dataclass
class Frame:
  gray: np.ndarray
  instance: np.ndarray
  depth: np.ndarray


@dataclasses.dataclass
class Scene:
  town: int
  route: int

  @classmethod
  def create(cls, town, route, weather=None, duration_s=25.0,
             ego_speed=(6.0, 13.0), parking=True):
    del weather, duration_s, ego_speed, parking
    return cls(town, route)


@dataclasses.dataclass
class Camera:
  width: int
  height: int
  fov_deg: float


def _box(scene, cam, t_s):
  s = 90.0 / cam.fov_deg
  w, h = 20 * s * cam.width / 160, 10 * s * cam.height / 90
  x = (10 + 40 * t_s + 7 * scene.route) % (cam.width - w)
  return np.array([[x, cam.height / 2, w, h]], np.float32)


class World:
  """Counts renders so tests can check the render-once-per-FoV reuse."""

  Scene = Scene
  Camera = Camera

  def __init__(self):
    self.renders = 0

  def render(self, scene, cam, t_s):
    self.renders += 1
    rng = np.random.default_rng(scene.town)
    g = rng.integers(40, 90, (cam.height, cam.width)).astype(np.uint8)
    inst = np.zeros(g.shape, np.int32)
    x, y, w, h = _box(scene, cam, t_s)[0].astype(int)
    g[y:y + h, x:x + w] = 200
    inst[y:y + h, x:x + w] = 1
    return Frame(g, inst, np.ones(g.shape, np.float32))

  def ground_truth(self, scene, cam, t_s, instance=None):
    del instance
    return dict(boxes=_box(scene, cam, t_s),
                labels=np.array([scene.route % 3], np.int32),
                track_ids=np.array([1], np.int32),
                visible_fraction=np.ones(1, np.float32))

  def filter_boxes(self, boxes, height, width):
    del height, width
    return (boxes[:, 2] >= 2) & (boxes[:, 3] >= 2)


class DVSSimulator:
  """Crossings counted per frame, stamped at the frame time."""

  def __init__(self, sensor, height, width):
    self.s = sensor
    self.shape = (height, width)

  def reset(self, log0, t0_us):
    del t0_us
    self.ref = np.asarray(log0, np.float64).copy()
    self.last = np.full(self.shape, -(1 << 40), np.int64)

  def step(self, logs, times_us):
    out = []
    for lg, t in zip(logs, times_us):
      d = lg - self.ref
      on = np.floor(np.maximum(d, 0) / self.s.pos_threshold)
      off = np.floor(np.maximum(-d, 0) / self.s.neg_threshold)
      self.ref += on * self.s.pos_threshold - off * self.s.neg_threshold
      fire = ((on + off) > 0) & (t - self.last >= self.s.refractory_us)
      self.last[fire] = t
      y, x = np.nonzero(fire)
      out.append(make_events(np.full(len(x), t), x, y, on[y, x] > 0))
    return np.concatenate(out)


def log_intensity(gray, eps):
  return np.log(eps + np.asarray(gray, np.float32) / 255.0)


simulator = types.SimpleNamespace(DVSSimulator=DVSSimulator,
                                  log_intensity=log_intensity)
