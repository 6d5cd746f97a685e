"""mtlfw: plugin-based multi-task LiDAR perception."""

__version__ = "0.1.0"
