"""File formats other tools read: TUM / KITTI trajectories, COLMAP text models, OpenCV and ROS camera YAML."""
