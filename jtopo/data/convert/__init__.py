"""Converters from public dataset layouts to route folders (see `jtopo.data.route`).

Every converter reads a dataset in its own published layout and writes a route folder whose
`poses.csv` holds SE(2) poses in metres: the 6-DoF camera poses are projected onto the ground
plane the way the paper treats FLOC ("drop z, keep yaw").

* KITTI odometry: `sequences/XX/image_0|image_2/*.png`, `sequences/XX/calib.txt`,
  `poses/XX.txt` (and `times.txt` if present), or a flat clip folder. `map_run` is one
  sequence (a frame range), `query_run` optionally another (or the same).
* TUM RGB-D: `<seq>/rgb.txt`, `depth.txt`, `groundtruth.txt`, `rgb/`, `depth/`; one
  traversal a sequence folder.
* Cambridge Landmarks: `<scene>/dataset_train.txt`, `dataset_test.txt`,
  `seqN/frameNNNNN.png`; `map_run` from train, `query_run` from test.
* FLOC-like: `<root>/<run>/nodes.csv` (`image,timestamp_s,x,y,z,qw,qx,qy,qz`) plus the
  images; one traversal a run folder.

Projections. KITTI poses are camera-to-world with the camera looking along +z and y down:
`(x, y, yaw) = (t_z, t_x, atan2(R02, R22))` (`geometry.se3_to_se2(T, "kitti")`). TUM,
Cambridge and FLOC give camera poses in a world whose up axis is z (TUM, FLOC) or arbitrary
(Cambridge's structure-from-motion frame): camera poses are turned into a body frame (x
forward along the optical axis, z up), the world is optionally levelled so that the mean body
up axis is +z, and `(t_x, t_y, atan2(R10, R00))` is kept (`geometry.se3_to_se2(T, "z_up")`).
"""

from jtopo.data.convert.cambridge import CAMBRIDGE_FIELDS, convert_cambridge, read_cambridge_split
from jtopo.data.convert.common import camera_to_body, level_world
from jtopo.data.convert.floc import FLOC_HEADER, convert_floc, read_floc_nodes
from jtopo.data.convert.kitti import (KITTI_HZ, KittiSequence, convert_kitti,
                                      find_kitti_sequence, read_kitti_calib)
from jtopo.data.convert.tum import (TUM_DEPTH_PER_M, TUM_INTRINSICS, TUM_MAX_DIFF_S, associate,
                                    convert_tum)

__all__ = [
    "CAMBRIDGE_FIELDS", "convert_cambridge", "read_cambridge_split",
    "camera_to_body", "level_world",
    "FLOC_HEADER", "convert_floc", "read_floc_nodes",
    "KITTI_HZ", "KittiSequence", "convert_kitti", "find_kitti_sequence", "read_kitti_calib",
    "TUM_DEPTH_PER_M", "TUM_INTRINSICS", "TUM_MAX_DIFF_S", "associate", "convert_tum",
]
