"""Motion memory: experiences of every ordered goal pair of a cell, their hallucinated
variants, per-pair encoders trained with a triplet loss, retrieval and bundles.

Sits above `planning/` (experiences are made with the planners) and below `planners.py`.

Modules: `dataset` (cells, pairs, experience shards), `experiences` (making them),
`raster` (scene -> occupancy image), `augment` (hallucinated variants), `encoder` (Flax),
`training` (triplet loss, step, centroids), `retrieval` (`Memory.predict`), `bundle`
(`load_memory` / `save_memory`), `metrics` (held-out quality).
"""
