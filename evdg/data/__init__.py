"""Input: the mixture sampler and batches, the model input built in jit, and
augmentation.

`input_pipeline` draws [B, L] slots from a `Dataset` and collates padded
events, ready histograms or kept frames with their boxes; `model_input`
turns each into stacked histograms inside `jit`; `augment` flips and zooms
a sequence the same way for all its L steps.
"""
