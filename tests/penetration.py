"""Exact penetration depths of points in a deformed closed mesh (test helper, Warp on the CPU)."""

import numpy as np
import warp as wp


@wp.kernel(enable_backward=False)
def _depth_kernel(
    mesh: wp.uint64, points: wp.array(dtype=wp.vec3), max_dist: float, depth: wp.array(dtype=float)
):
    i = wp.tid()
    p = points[i]
    q = wp.mesh_query_point_sign_winding_number(mesh, p, max_dist)
    d = 0.0
    if q.result and q.sign < 0.0:
        d = wp.length(p - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
    depth[i] = d


def penetration_depths(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Depth [m] of each point inside the closed mesh (vertices, faces); 0 outside."""
    mesh = wp.Mesh(
        points=wp.array(np.asarray(vertices, np.float32), dtype=wp.vec3, device="cpu"),
        indices=wp.array(np.asarray(faces, np.int32).ravel(), dtype=wp.int32, device="cpu"),
        support_winding_number=True,
    )
    pts = wp.array(np.asarray(points, np.float32), dtype=wp.vec3, device="cpu")
    out = wp.zeros(len(points), dtype=float, device="cpu")
    wp.launch(_depth_kernel, dim=len(points), inputs=[mesh.id, pts, 1.0e6, out], device="cpu")
    return out.numpy().astype(np.float64)
