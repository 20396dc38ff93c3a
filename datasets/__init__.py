"""Dataset layouts on disk: read, converted and written (numpy only; part of the default install).

- :mod:`datasets.layout`: the PointNetVLAD layout (read and write) and the raw scans beside it.
- :mod:`datasets.sets`: the benchmark's training tuples and test sets.
- :mod:`datasets.kitti`: the KITTI odometry reader and its conversion into the layout.
- :mod:`datasets.tables`: CSV tables and numbers, with errors that name file and line.
- :mod:`datasets.files`: folders written atomically.

Coordinates are east-north-up: ``x`` = easting, ``y`` = northing, ``z`` up, and a heading (yaw)
is the counter-clockwise angle from east, in radians.
"""
