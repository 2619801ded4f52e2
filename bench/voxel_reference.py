"""Open3D's voxelizer on the mesh `rhpipe bench voxelize` wrote, and its agreement with
rhpipe's exact voxel set. Usage: voxel_reference.py DIR (mesh.obj, rhpipe_voxels.npy).

TRELLIS calls VoxelGrid.create_from_triangle_mesh_within_bounds(mesh, voxel_size=1/64,
min_bound=(-0.5,)*3, max_bound=(0.5,)*3); voxel (i, j, k) has linear index i + 64 j + 4096 k.
"""
import sys
import time

import numpy as np
import open3d as o3d

d = sys.argv[1]
ours = set(np.load(f"{d}/rhpipe_voxels.npy").tolist())
mesh = o3d.io.read_triangle_mesh(f"{d}/mesh.obj")
times = []
for _ in range(3):
    t = time.perf_counter()
    grid = o3d.geometry.VoxelGrid.create_from_triangle_mesh_within_bounds(mesh, voxel_size=1 / 64, min_bound=np.array([-0.5] * 3), max_bound=np.array([0.5] * 3))
    times.append(time.perf_counter() - t)
idx = np.array([v.grid_index for v in grid.get_voxels()], dtype=np.int64)
theirs = set((idx[:, 0] + 64 * idx[:, 1] + 4096 * idx[:, 2]).tolist())
both = len(ours & theirs)
print(f"{'Open3D 0.20 create_from_triangle_mesh_within_bounds':<58} {min(times):>10.4f}")
print(f"agreement with Open3D: {both} voxels in both, {len(ours - theirs)} only rhpipe, {len(theirs - ours)} only Open3D, Jaccard {both / len(ours | theirs):.4f}")
