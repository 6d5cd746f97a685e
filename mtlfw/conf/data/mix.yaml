# Several data sets in one run: each set's frames carry exactly the labels that set gives, each head
# trains and is scored only where its labels exist; validation metrics per set (val/<set>/<task>/...)
# and val/score over all. A set: its data set (name, default the key), its share of the training
# draws (weight) and any key of that data set's own config (root, train_frames, class_map, ...):
#   data=mix data.sets.kitti.root=/data/kitti '+data.sets.semantickitti={root: /data/sk, weight: 0.5}'
name: mix
sets:
  synthetic: {weight: 1.0, train_frames: 96, val_frames: 4, test_frames: 0}
# the run's box classes: every set's class_map names its classes onto these
classes: [VEHICLE, PEDESTRIAN]
# +task=sem: the semantic class list (a set with another list gives no sem), e.g. ${sem_classes:semantickitti}
sem_classes: null
seed: 0
# the pipeline and grid, one for every set
point_features: 4  # per point: x, y, z, intensity (a mix: the most of its sets; sets with fewer get zeros)
batch_size: 2
num_workers: 0
voxel_size: [0.1, 0.1, 0.1]
point_cloud_range: [0.0, -40.0, -1.5, 70.4, 40.0, 4.0]
augment: {flip: 0.5, rotation: 0.3927, scaling: [0.95, 1.05]}
gt_sampling: null  # over the mixed training set: {sample: {VEHICLE: 15, PEDESTRIAN: 10}, min_points: 5}
min_box_points: 1
density: null
