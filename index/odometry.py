"""LiDAR odometry for drives recorded without poses: KISS-ICP (``rpr[odometry]``).

KISS-ICP (Vizzo et al., RA-L 2023) registers each scan to a local voxel map with point-to-point
ICP and an adaptive threshold; it needs no tuning beyond the sensor's range, which is why it
is the default here. Poses come out in the frame of the first scan. Motion within a scan is
not compensated (per-point times differ between drivers, and a 10 Hz scan at city speed
moves ~1 m); a sweep's distortion shows as part of the odometry's error.
"""

from __future__ import annotations

import numpy as np

from datasets.errors import DatasetError

EXTRA = "rpr[odometry]"


class Odometry:
    """Feed scans in time order; :meth:`add` returns each one's 4 x 4 pose in the first scan's frame."""

    def __init__(self, max_range: float = 100.0, min_range: float = 1.0, voxel_size: float | None = None):
        try:
            from kiss_icp.config import KISSConfig
            from kiss_icp.kiss_icp import KissICP
        except ImportError:
            raise DatasetError("this drive has no poses (no odometry topic, no /tf), so they are computed with "
                               f"KISS-ICP, which is not installed: pip install '{EXTRA}' (or name a pose topic "
                               "with --poses)") from None
        config = KISSConfig()
        config.data.max_range = float(max_range)
        config.data.min_range = float(min_range)
        config.data.deskew = False
        config.mapping.voxel_size = float(voxel_size or max(max_range / 100.0, 0.5))
        self._icp = KissICP(config)
        self._none = np.zeros(0)

    def add(self, xyz: np.ndarray) -> np.ndarray:
        self._icp.register_frame(np.asarray(xyz, np.float64), self._none)
        return self._icp.last_pose.copy()
