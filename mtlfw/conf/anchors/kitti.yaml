# mean box size and centre height (ego frame, z = 0 on the road) per class of KITTI's training set,
# as OpenPCDet's KITTI anchors give them (velodyne z -1.78 and -0.6 raised by the sensor height, 1.73 m)
classes:
  VEHICLE: {size: [3.9, 1.6, 1.56], z: -0.05}
  PEDESTRIAN: {size: [0.8, 0.6, 1.73], z: 1.13}
