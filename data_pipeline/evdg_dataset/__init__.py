"""TFDS builder of the procedural event dataset (array_record, no TensorFlow).

Importing this package registers the builder `evdg_dataset` with TFDS.
"""

from data_pipeline.evdg_dataset.evdg_dataset_builder import (
    BUILDER_NAME, EvdgConfig, EvdgDataset, builder_config_name)

__all__ = ["BUILDER_NAME", "EvdgConfig", "EvdgDataset", "builder_config_name"]
