"""Data for training, evaluation, tests and the demo.

- :mod:`model.data.layout`: the PointNetVLAD on-disk layout (read and write), raw query scans.
- :mod:`model.data.sets`: the benchmark's training tuples and test sets.
- :mod:`model.data.kitti`: the KITTI odometry reader and its conversion into the layout.
- :mod:`model.data.synth`: a seeded simulated town (:mod:`town`, :mod:`trajectory`, :mod:`lidar`).
- :mod:`model.data.plot`: a PNG map of a simulated town.
- :mod:`model.data.cli`: the ``rpr-data`` command.

Coordinates everywhere in this package are east-north-up: ``x`` = easting, ``y`` = northing,
``z`` up, and a heading (yaw) is the counter-clockwise angle from east, in radians.
"""
