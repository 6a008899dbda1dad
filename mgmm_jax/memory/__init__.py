"""Motion memory: experiences of every ordered goal pair of a cell, their hallucinated
variants, per-pair encoders trained with a triplet loss, retrieval and bundles.

Sits above `planning/` (experiences are made with the planners) and below `planners.py`.
"""
