# python -m mtlfw.predict ckpt=path/to.ckpt [out_dir=...] [max_frames=8] [draw=true]
# python -m mtlfw.predict ckpt=path/to.ckpt input=path/to/scans [scan.z_offset=1.73]
defaults:
  - data: synthetic
  - _self_
ckpt: ???
plugins: []
out_dir: null  # default: <ckpt dir>/predictions
max_frames: 8  # at most that many frames or scans (null: all)
# a folder of scan files (or one file): .bin, .npy, .feather, .pcd, in the ego frame (z = 0 on the
# road), predicted instead of the data set's frames (data= and split are then not read)
input: null
scan:
  bin_columns: 4  # float32 values per point of a .bin (KITTI 4; a nuScenes .pcd.bin is read as 5)
  intensity_scale: null  # multiplies the file's intensity onto [0, 1]; null: the format's own (AV2, nuScenes 1/255)
  z_offset: 0.0  # metres added to z: 1.73 for KITTI velodyne scans (the sensor above the road)
# the frames predicted: val, or test (the data set's test split; KITTI: data.test_split=testing, its
# unlabelled frames)
split: val
draw: true
# rerun: also log every frame to a Rerun recording (pip install 'mtlfw[viewer]'): the points coloured
# by each head, the boxes, the ego pose on the frame timeline; `rerun <file>.rrd` opens it
viewer: null
rerun:
  out: null  # the .rrd file (default: <out_dir>/predictions.rrd)
  connect: null  # or stream to a running viewer at this address (rerun+http://127.0.0.1:9876/proxy)
# fp32, bf16 (autocast to bfloat16; outputs stay fp32) or auto: bf16 where the bf16 sparse
# kernels run on AMX or AVX512-BF16 (as training's default), else fp32
precision: auto
hydra:
  job:
    chdir: false
  run:
    dir: ${hydra:runtime.cwd}/outputs/predict/${now:%Y-%m-%d}/${now:%H-%M-%S}
  output_subdir: null
