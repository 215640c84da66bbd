"""Training: the jitted step, the loop, and what a run keeps.

`step` builds the training step (histograms, augmentation, detector, YOLOX
loss, H2 regulariser, clipped Adam); `loop` drives it over a mixture of
sensor configurations with validation, checkpoints and metrics; `state`,
`checkpoint` and `checkpoint_packing` are what a run saves and restores;
`losses`, `optim`, `precision`, `sharding`, `runtime`, `metrics_log` and
`config_check` are the step's and the run's parts.
"""
