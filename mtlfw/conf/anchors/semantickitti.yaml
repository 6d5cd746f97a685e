# SemanticKITTI has no boxes (its scans are KITTI's odometry drives): the KITTI anchors, for a detection head trained on a mix
# (OpenPCDet's KITTI means: velodyne z -1.78 and -0.6 raised by the sensor height, 1.73 m)
classes:
  VEHICLE: {size: [3.9, 1.6, 1.56], z: -0.05}
  PEDESTRIAN: {size: [0.8, 0.6, 1.73], z: 1.13}
