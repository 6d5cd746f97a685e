# nuScenes: root holds <version>/*.json, samples/LIDAR_TOP/ (and sweeps/, lidarseg/<version>/ with
# nuScenes-lidarseg). Boxes from sample_annotation; with lidarseg also FG/DA/GC/GH and sem (16 classes)
name: nuscenes
root: ${oc.env:MTLFW_NUSCENES_ROOT,null}  # data.root=... or MTLFW_NUSCENES_ROOT: where your nuScenes data is
version: v1.0-trainval  # or v1.0-mini, v1.0-test
train_split: train  # the official scene lists (v1.0-mini: its mini_train / mini_val), or a list of scene names
val_split: val
test_split: null
train_frames: null  # the first that many keyframes of each split (null: all)
val_frames: null
test_frames: null
# previous sweeps merged into each keyframe (moved by the ego poses), each point with its time lag
sweeps: 0
lidarseg: auto  # read lidarseg where the version has it; false: boxes only
class_map:
  VEHICLE: ["vehicle.*"]
  PEDESTRIAN: ["human.pedestrian.*"]
cache_dir: default  # derived frames cached here (default: ~/.cache/mtlfw/nuscenes; null: off)
# per-point semantic classes (+task=sem): nuScenes-lidarseg's 16
sem_classes: ${sem_classes:nuscenes}
point_features: 5  # x, y, z, intensity, time lag (s) behind the keyframe
batch_size: 2
num_workers: 0
voxel_size: [0.1, 0.1, 0.1]
point_cloud_range: [0.0, -40.0, -1.5, 70.4, 40.0, 4.0]
augment: {flip: 0.5, rotation: 0.3927, scaling: [0.95, 1.05]}
gt_sampling: null
min_box_points: 1
density: null
