"""A stand-in for the `carla` client, enough for `carla_collect.collect`.

Synchronous world ticks; DVS sensors send a message every other tick (CARLA
sends one only when there are events), the label cameras every tick. The
instance-segmentation camera shows one vehicle (CARLA tag 14, car) whose
box moves one pixel to the right per tick; the DVS events sit on its edge.
"""

import numpy as np

from evdg.events import io as evio

VEHICLE_TAG = 14


class Location:
  def __init__(self, x=0.0, y=0.0, z=0.0):
    self.x, self.y, self.z = x, y, z


class Transform:
  def __init__(self, location=None):
    self.location = location


class _Blueprint:
  def __init__(self, name):
    self.name, self.attributes = name, {}

  def set_attribute(self, key, value):
    self.attributes[key] = value


class _Library:
  def find(self, name):
    return _Blueprint(name)


class _Msg:
  def __init__(self, frame, raw_data):
    self.frame, self.raw_data = frame, raw_data


class _Actor:
  def __init__(self, world, bp):
    self.world, self.bp, self.callback = world, bp, None
    self.destroyed = False

  def set_autopilot(self, on, port):
    del on, port

  def listen(self, callback):
    self.callback = callback

  def stop(self):
    self.callback = None

  def destroy(self):
    self.destroyed = True

  def send(self, frame, t_ns):
    if self.callback is None:
      return
    a = self.bp.attributes
    w, h = int(a.get("image_size_x", 8)), int(a.get("image_size_y", 8))
    kind = self.bp.name.rsplit(".", 1)[-1]
    x0 = 2 + frame
    if kind == "dvs":
      if frame % 2:
        return  # no events this tick: no message
      n = 5
      ev = np.zeros(n, evio.CARLA_DVS_DTYPE)
      ev["x"] = np.clip(x0, 0, w - 1)
      ev["y"] = np.arange(n) % h
      ev["t"] = t_ns - 1000 * np.arange(n)[::-1]
      ev["pol"] = True
      self.callback(_Msg(frame, ev.tobytes()))
      return
    img = np.zeros((h, w, 4), np.uint8)
    if kind == "instance_segmentation":
      img[2:6, x0:x0 + 12, 2] = VEHICLE_TAG  # R: semantic tag
      img[2:6, x0:x0 + 12, 1] = 7  # G: instance id 7
    elif kind == "depth":
      img[..., 2] = 255  # R: 255 / (2^24 - 1) * 1000 m, near
    self.callback(_Msg(frame, img.tobytes()))


class _Timestamp:
  def __init__(self, seconds):
    self.elapsed_seconds = seconds


class _Snapshot:
  def __init__(self, seconds):
    self.timestamp = _Timestamp(seconds)


class _Settings:
  synchronous_mode = False
  fixed_delta_seconds = None


class _Map:
  def get_spawn_points(self):
    return [Transform(Location(float(i))) for i in range(3)]


class World:
  def __init__(self):
    self.settings, self.actors, self.frame = _Settings(), [], 0
    self.elapsed = 10.0

  def get_settings(self):
    s = _Settings()
    s.synchronous_mode = self.settings.synchronous_mode
    s.fixed_delta_seconds = self.settings.fixed_delta_seconds
    return s

  def apply_settings(self, settings):
    self.settings = settings

  def get_blueprint_library(self):
    return _Library()

  def get_map(self):
    return _Map()

  def spawn_actor(self, bp, transform, attach_to=None):
    del transform, attach_to
    actor = _Actor(self, bp)
    self.actors.append(actor)
    return actor

  def tick(self):
    self.frame += 1
    self.elapsed += self.settings.fixed_delta_seconds
    t_ns = int(round(self.elapsed * 1e9))
    for a in self.actors:
      a.send(self.frame, t_ns)
    return self.frame

  def get_snapshot(self):
    return _Snapshot(self.elapsed)


class _TrafficManager:
  def set_synchronous_mode(self, on):
    self.sync = on

  def set_random_device_seed(self, seed):
    self.seed = seed

  def get_port(self):
    return 8000


class Client:
  worlds = []

  def __init__(self, host, port):
    del host, port

  def set_timeout(self, seconds):
    del seconds

  def load_world(self, name):
    del name
    world = World()
    Client.worlds.append(world)
    return world

  def get_trafficmanager(self):
    return _TrafficManager()
