# SemanticKITTI: root holds sequences/<NN>/{velodyne,labels} (and optionally poses.txt, calib.txt).
# FG, DA, GC from the semantic classes, GH from the scan's ground points; no boxes (OD, IP skipped)
name: semantickitti
root: ${oc.env:MTLFW_SEMANTICKITTI_ROOT,null}  # data.root=... or MTLFW_SEMANTICKITTI_ROOT
train_split: train  # sequences 00-07, 09, 10 (or a list: [00, 01])
val_split: val  # sequence 08
test_split: null  # test: sequences 11-21, unlabelled
train_frames: null  # the first that many scans of each split (null: all)
val_frames: null
test_frames: null
sensor_height: 1.73  # metres from the road up to the velodyne: the ego frame's z = 0 is the road
cache_dir: default  # derived frames cached here (default: ~/.cache/mtlfw/semantickitti; null: off)
# per-point semantic classes (+task=sem): the data set's class list (mtlfw.data.semantic); null: none
sem_classes: ${sem_classes:semantickitti}
point_features: 4  # per point: x, y, z, intensity (the backbone's input channels)
batch_size: 2
num_workers: 0
voxel_size: [0.1, 0.1, 0.1]
point_cloud_range: [0.0, -40.0, -1.5, 70.4, 40.0, 4.0]
augment: {flip: 0.5, rotation: 0.3927, scaling: [0.95, 1.05]}
gt_sampling: null
min_box_points: 1
density: null
