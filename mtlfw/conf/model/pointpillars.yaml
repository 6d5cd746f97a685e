# PointPillars-style: pillar PointNet + scatter + 2D backbone (detection only)
backbone:
  name: pointpillars
  point_cloud_range: ${data.point_cloud_range}
  pillar_size: [0.2, 0.2]  # 400 x 352 pillars on the front view: divisible by the stride 8
  in_channels: ${data.point_features}
