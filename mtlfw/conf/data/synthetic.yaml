# the embedded synthetic LiDAR world (generated on first use, cached under ~/.cache/mtlfw)
name: synthetic
train_frames: 96  # distinct worlds (why 96: docs/results.md)
val_frames: 4
# held out from both, for reports that select on val (python -m mtlfw.evaluate split=test, the studies)
test_frames: 4
beams: 64
seed: 0
cache_dir: default
# per-point semantic classes (+task=sem): the data set's class list (mtlfw.data.semantic); null: none
sem_classes: ${sem_classes:synthetic}
point_features: 4  # per point: x, y, z, intensity (the backbone's input channels)
batch_size: 2
num_workers: 0
voxel_size: [0.2, 0.2, 0.2]
point_cloud_range: [0.0, -40.0, -1.5, 70.4, 40.0, 4.0]
augment: {flip: 0.5, rotation: 0.3927, scaling: [0.95, 1.05]}
# ground-truth sampling: objects of the training frames (those with >= min_points points) pasted
# into training frames, up to `sample` per class (OpenPCDet's SECOND); the database is built on
# first use and cached (python -m mtlfw.gt_database); null: off
gt_sampling: {sample: {VEHICLE: 15, PEDESTRIAN: 10}, min_points: 5, database: default, ground_radius: 2.0, ground_label: gh}
# boxes with fewer LiDAR points are dropped (not trained on, not scored: AV2, nuScenes and Waymo
# score only boxes with a point); 0 keeps all
min_box_points: 1
# evaluation frames (val, test) as a sparser sensor sees them: {beams: 16 (rings kept, every k-th by
# elevation), drop: 0.5 (share of points dropped at random)}; null: as recorded. Training frames are never thinned
density: null
