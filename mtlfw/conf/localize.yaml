# python -m mtlfw.localize [ckpt=path/to.ckpt] [data=av2] [noise.translation=1.0 noise.yaw=3]
defaults:
  - data: synthetic
  - _self_
ckpt: null  # a checkpoint with fg and da heads: its predictions are the second label source
plugins: []
threshold: 0.5  # predicted FG / DA: probability at least this
precision: auto  # the network's: fp32, bf16 or auto (as evaluate)
# the scans fed to registration: points in this range (ego frame); null: the checkpoint's
# point_cloud_range, or the full range [-70.4, 70.4] x [-70.4, 70.4] x [-1.5, 4.0] without one
scan_range: null
trajectories: 8
seed: 0  # of the initial-guess noise
# synthetic drives: per trajectory a world (first_seed + k), mapped in session 0 along the right
# lane; localized in session 1 (other parked cars, traffic, pedestrians) in the right lane
# (even k, from x = drive.start) or the left lane (odd k, from x = -drive.start)
synthetic:
  first_seed: 5000
  world: {facade_rows: 0.5}  # over data.world: half the road sides are repetitive facades
  map_drive: {num_frames: 30, speed: 8.0, dt: 0.5, start: -60.0}
  drive: {num_frames: 20, speed: 8.0, dt: 0.5, start: -50.0, weave: 0.8, t0: 30.0}
map:
  voxel: 0.2  # the map's downsampling (m), as the paper's
  max_range: 70.0  # points within this BEV distance of the sensor go into the map (m)
registration:
  method: vgicp  # vgicp, gicp, plane_icp or icp (small_gicp)
  voxel: 1.0  # VGICP voxels (m), as NDT's in the paper
  downsample: 0.25  # the scan's voxel-grid downsampling (m)
  max_correspondence: 1.0
  iterations: 30
  neighbours: 10
  threads: 2
# Gaussian perturbation of every initial guess: std of x and y (m) and of yaw (degrees)
noise: {translation: 0.0, yaw: 0.0}
success: {max_translation: 3.0, max_rotation: 4.0}  # a trajectory fails past either RMSE (m, degrees)
out_dir: null  # default: the run directory
hydra:
  job:
    chdir: false
  run:
    dir: ${hydra:runtime.cwd}/outputs/localize/${now:%Y-%m-%d}/${now:%H-%M-%S}
  output_subdir: null
