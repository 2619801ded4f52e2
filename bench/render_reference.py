"""Open3D and trimesh+embreex on the mesh and rays `rhpipe bench render` wrote.

Usage: render_reference.py DIR   (DIR holds mesh.obj, rays.npy [N,6], rhpipe_ids.npy [N])
Prints one line per tool: name, seconds (best of 3), Mrays/s, and the number of rays whose
first-hit triangle id differs from rhpipe's.
"""
import sys
import time

import numpy as np
import open3d as o3d
import trimesh

d = sys.argv[1]
rays = np.load(f"{d}/rays.npy")
ours = np.load(f"{d}/rhpipe_ids.npy")
mesh = trimesh.load(f"{d}/mesh.obj", process=False)


def best(f, n=3):
    times = []
    out = None
    for _ in range(n):
        t = time.perf_counter()
        out = f()
        times.append(time.perf_counter() - t)
    return min(times), out


scene = o3d.t.geometry.RaycastingScene()
scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)), o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
t, result = best(lambda: scene.cast_rays(o3d.core.Tensor(rays)))
ids = result["primitive_ids"].numpy().astype(np.int64)
ids[ids == 4294967295] = -1
print(f"{'Open3D 0.20 RaycastingScene.cast_rays':<40} {t:>10.4f} {len(rays) / t / 1e6:>10.1f}   ids differing from rhpipe: {int((ids != ours).sum())}")

from trimesh.ray.ray_pyembree import RayMeshIntersector

intersector = RayMeshIntersector(mesh)
t, tri = best(lambda: intersector.intersects_first(rays[:, :3], rays[:, 3:]))
tri = np.asarray(tri, dtype=np.int64)
print(f"{'trimesh 5.2 + embreex intersects_first':<40} {t:>10.4f} {len(rays) / t / 1e6:>10.1f}   ids differing from rhpipe: {int((tri != ours).sum())}")
