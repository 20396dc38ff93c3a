"""A seeded simulated town and its LiDAR drives (extra ``rpr[sim]``).

- :mod:`sim.town`: streets, buildings, trees and poles as meshes; :mod:`sim.kinds`: kinds of
  town (classic, downtown, suburb, campus, industrial).
- :mod:`sim.trajectory`: routes and drives through the town.
- :mod:`sim.lidar`: a ray-cast LiDAR (trimesh + Embree); :mod:`sim.sensors`: sensor profiles
  (VLP-16, HDL-32E, HDL-64E, OS1-128, OS0-64, a Livox-like rosette).
- :mod:`sim.synth`: whole datasets in the benchmark layout (``rpr-data synth``).
- :mod:`sim.plot`: a PNG map of a simulated town.
- :mod:`sim.cli`: the ``rpr-data`` command (synth, and the dataset conversions of :mod:`datasets`).

Coordinates are east-north-up: ``x`` = easting, ``y`` = northing, ``z`` up, and a heading (yaw)
is the counter-clockwise angle from east, in radians.
"""
