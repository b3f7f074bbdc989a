"""The model: camera and lidar branches, fuser, transformer head, checkpoint loading, CPU kernels."""
