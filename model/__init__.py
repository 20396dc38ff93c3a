"""RPR-Net: rotation-invariant LiDAR place recognition (scan I/O, preprocessing, network, encoder)."""

__version__ = "0.1.0"
