"""Evaluation: streaming a trained detector over whole sequences and scoring
it.

`streaming` runs the recurrent detector chunk by chunk with its state
carried and hands detections to COCO (`coco`, `matches`); `protocol` holds
the paper's box filters; `window_length` re-cuts records to another window;
`results` turns per-configuration AP into Score_k and Tables 2/3;
`diagnostics` breaks AP down by box size and event count.
"""
