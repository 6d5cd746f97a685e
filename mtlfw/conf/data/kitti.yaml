# KITTI 3D object detection: root holds training/{velodyne,label_2,calib} (and optionally ImageSets/,
# training/image_2, testing/). FG and IP from the boxes; DA, GC and GH are not in KITTI (skipped)
name: kitti
root: ${oc.env:MTLFW_KITTI_ROOT,null}  # data.root=... or MTLFW_KITTI_ROOT: where your KITTI data is
# ImageSets/<split>.txt; without ImageSets: every fifth frame by id (id % 5 == 4) is val, the rest train
train_split: train
val_split: val
test_split: null  # a held-out labelled split (ImageSets/test.txt); "testing": the unlabelled frames
train_frames: null  # the first that many frames of each split (null: all)
val_frames: null
test_frames: null
sensor_height: 1.73  # metres from the road up to the velodyne: the ego frame's z = 0 is the road
class_map:
  VEHICLE: [Car, Van, Truck]
  PEDESTRIAN: [Pedestrian, Person_sitting]
cache_dir: default  # derived frames cached here (default: ~/.cache/mtlfw/kitti; null: off)
sem_classes: null  # no per-point semantic classes (+task=sem needs a data set that has them)
point_features: 4  # per point: x, y, z, intensity (the backbone's input channels)
batch_size: 2
num_workers: 0
voxel_size: [0.1, 0.1, 0.1]
point_cloud_range: [0.0, -40.0, -1.5, 70.4, 40.0, 4.0]
augment: {flip: 0.5, rotation: 0.3927, scaling: [0.95, 1.05]}
gt_sampling: null  # {sample: {VEHICLE: 15, PEDESTRIAN: 10}, min_points: 5, database: default}
min_box_points: 1  # boxes with fewer LiDAR points are not trained on or scored; 0 keeps all
density: null  # evaluation frames as a sparser sensor sees them: {beams: ..., drop: ...}
