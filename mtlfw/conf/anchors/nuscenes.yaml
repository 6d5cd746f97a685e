# mean box size and centre height (ego frame, z = 0 on the ground) per class: nuScenes' car and
# pedestrian means as the nuScenes detectors' anchors give them (PointPillars / SECOND configs), the
# centres lifted from the lidar frame by its mounting height (1.84 m); python -m mtlfw.stats data=nuscenes
# gives your split's (VEHICLE = vehicle.* also holds trucks and buses)
classes:
  VEHICLE: {size: [4.63, 1.97, 1.74], z: 0.89}
  PEDESTRIAN: {size: [0.73, 0.67, 1.77], z: 0.91}
