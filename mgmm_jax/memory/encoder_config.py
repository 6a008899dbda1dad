"""The encoders' settings, apart from their Flax modules (`encoder.py`): a memory bundle is
read and planned with (`bundle.load_memory`, `retrieval`) without importing Flax, which
only the encoder's forward pass and training need."""

from __future__ import annotations

import dataclasses

KINDS = ("shared", "stacked", "probes")


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """Attributes:
        kind: "shared" or "stacked" (image encoders, `encoder.py`), or "probes" (each pair's
            MLP of the occupancy at its probe points, `probes.py`: no image, no Flax).
        latent: D, size of each pair's latent space.
        channels: conv channels of the trunk.
        proj: width of the shared projection (shared kind).
        hidden: width of each pair's head (shared and probes kinds; 16 keeps a 240-pair
            bundle under 5 MB: 0.62 M head parameters in float16 for shared).
        probes: probe points per pair (probes kind).
        levels: the window radii, in fine pixels, read at each probe (probes kind).
    """

    kind: str = "shared"
    latent: int = 30
    channels: tuple = (8, 16, 32)
    proj: int = 128
    hidden: int = 16
    probes: int = 128
    levels: tuple = (1, 3)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"EncoderConfig: kind {self.kind!r}, expected one of {KINDS}")
