"""The procedural driving world: towns, traffic, weather and a renderer.

Public API (used by the dataset builder):

  Scene.create(town, route, weather=None, duration_s=25.0) -> Scene
  Camera(width, height, fov_deg)  (.focal_px, .project(points_cam))
  render(scene, camera, t_s) -> Frame (gray uint8, instance int32, depth f32)
  render_many(scene, camera, times_s) -> list[Frame]   (faster, batched)
  ground_truth(scene, camera, t_s, instance=None) -> dict of labels
  filter_boxes(boxes, height, width) -> bool mask (the paper's box filter)

Fine classes: FINE_CLASSES = ("car", "bus", "truck") -> ids 0, 1, 2.
"""

from data_pipeline.world.camera import Camera
from data_pipeline.world import labels as ground_truth_lib
from data_pipeline.world.labels import filter_boxes
from data_pipeline.world.labels import ground_truth
from data_pipeline.world.labels import MIN_VISIBLE_FRACTION
from data_pipeline.world.renderer import Frame
from data_pipeline.world.renderer import render
from data_pipeline.world.renderer import render_many
from data_pipeline.world.scene import Scene
from data_pipeline.world.traffic import KIND_NAMES as FINE_CLASSES
from data_pipeline.world.weather import KINDS as WEATHER_KINDS
from data_pipeline.world.weather import make_weather
from data_pipeline.world.weather import Weather

__all__ = [
    "Camera", "filter_boxes", "FINE_CLASSES", "Frame", "ground_truth",
    "ground_truth_lib",
    "make_weather", "MIN_VISIBLE_FRACTION", "render", "render_many", "Scene",
    "Weather", "WEATHER_KINDS",
]
