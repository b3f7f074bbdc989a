"""Lidar branch: hard voxelization and the sparse 3-D encoder as gather + matmul."""
