"""Box geometry: boxes are (x, y, z_center, length, width, height, yaw) in the ego frame.

Points in boxes, box-frame coordinates, BEV corners, rotated BEV / 3D IoU and rotated NMS.
Data sets, heads and metrics depend on this package; it depends on nothing but torch.
"""

from mtlfw.geometry.boxes import (
    box_corners_bev,
    box_local_coords,
    points_in_boxes,
    points_to_box_frame,
)
from mtlfw.geometry.iou import box_iou_3d, box_iou_bev, box_iou_bev_paired, nms_rotated

__all__ = [
    "box_corners_bev",
    "box_iou_3d",
    "box_iou_bev",
    "box_iou_bev_paired",
    "box_local_coords",
    "nms_rotated",
    "points_in_boxes",
    "points_to_box_frame",
]
