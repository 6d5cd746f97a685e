# python -m mtlfw.show data=kitti data.root=/data/kitti split=val index=0 out=kitti.png
defaults:
  - data: synthetic
  - override hydra/job_logging: stdout
  - _self_

split: train  # train, val or test
index: 0  # the frame's index in the split
extent: 60.0  # half-width of the picture in metres, around the ego vehicle
labels: []  # also derive these registered labels where the frame lacks them (e.g. a plugin's, or sem)
plugins: []
out: frame.png
# rerun: log frames index .. index + count - 1 to a Rerun recording (<out>.rrd, or rerun.connect: a
# running viewer) instead of the picture; pip install 'mtlfw[viewer]'
viewer: null
count: 1
rerun:
  out: null
  connect: null

hydra:
  job:
    chdir: false
  run:
    dir: .
  output_subdir: null
