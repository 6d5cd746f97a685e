# mean box size and centre height (ego frame, z = 0 on the road) per class of KITTI's training set,
# as SECOND's KITTI anchors give them (centres at velodyne z -1.0 for cars and -0.6 for pedestrians,
# raised by the sensor height, 1.73 m); python -m mtlfw.stats data=kitti gives your split's
classes:
  VEHICLE: {size: [3.9, 1.6, 1.56], z: 0.73}
  PEDESTRIAN: {size: [0.8, 0.6, 1.73], z: 1.13}
