# Argoverse 2 sensor logs: root holds sensor/<split>/<log_id>/ (or point it at one log folder)
name: av2
root: ${oc.env:MTLFW_AV2_ROOT,null}  # data.root=... or MTLFW_AV2_ROOT: where your logs are
train_split: val
val_split: val
# the first that many sweeps of each split (null: all)
train_frames: null
val_frames: null
test_frames: null
# a held-out test split (the studies select on val, report on test); null: none
test_split: null
# sweeps with their derived labels are cached here (default: ~/.cache/mtlfw/av2; null: off)
cache_dir: default
sem_classes: null  # no per-point semantic classes (+task=sem needs a data set that has them)
point_features: 4  # per point: x, y, z, intensity (the backbone's input channels)
batch_size: 2
num_workers: 0
voxel_size: [0.1, 0.1, 0.1]
point_cloud_range: [0.0, -40.0, -1.5, 70.4, 40.0, 4.0]
augment: {flip: 0.5, rotation: 0.3927, scaling: [0.95, 1.05]}
# ground-truth sampling (python -m mtlfw.gt_database): null, or {sample: {VEHICLE: 15, PEDESTRIAN: 10},
# min_points: 5, database: default}; pasted into training frames only
gt_sampling: null
# boxes with fewer LiDAR points are dropped (not trained on, not scored: AV2, nuScenes and Waymo
# score only boxes with a point); 0 keeps all
min_box_points: 1
# evaluation frames (val, test) as a sparser sensor sees them: {beams: 32, drop: 0.5} (rings from laser_number); null: as recorded
density: null
