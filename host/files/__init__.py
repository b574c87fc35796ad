"""Plain-file entry points: the host pipelines on files a user already has (no recorded run needed).

- ``host.files.turntable``: a folder of turntable images + intrinsics + table angles;
- ``host.files.thermal``: one left/right/thermal triple + a calibration JSON;
- ``host.files.cloud_traits``: a point cloud from another scanner (.ply, .pcd, .xyz);
- ``host.files.cloud_io``: the readers behind it (float64, recorded offset);
- ``host.files.schemas``: JSON Schema validation of the calibration files and products
  (``docs/schemas/``).
"""
