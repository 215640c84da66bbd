"""Applications: trained detectors put to work on sensors and recordings.

Sensitivity maps over a grid of sensor settings, switching settings
mid-stream, a closed-loop event-rate controller, detection on a recorded
file, and drawing events and boxes as frames and videos.
"""
