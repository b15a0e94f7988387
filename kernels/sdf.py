"""Signed distance grids: the kernel that fills one, the Warp function that samples one,
and the closest point of a node's face (as barycentric weights).

Host side (grid layout, building, packing): :mod:`shapematch_warp.sdf`.

A grid holds float32 distances at the nodes ``origin + cell * (i, j, k)``,
flat index ``offset + i + nx * (j + ny * k)``; several grids share one flat
array through their offsets (see :func:`shapematch_warp.sdf.pack_grids`).
"""

import functools

import warp as wp

from .types import types_for

# Distance returned for a query outside the grid [m]: far beyond any contact
# threshold, so "outside the grid" reads as "no contact", yet finite in float32.
FAR = 1.0e30


# Own module: the sampling functions below are created per precision on first
# use, which would otherwise change this module's hash and recompile the
# builder (and vice versa).
@wp.kernel(enable_backward=False, module="unique")
def sdf_build_kernel(
    mesh: wp.uint64,
    indices: wp.array(dtype=wp.int32),
    origin: wp.vec3,
    cell: float,
    nx: int,
    ny: int,
    max_dist: float,
    first: int,
    distance: wp.array(dtype=wp.float32),
    face: wp.array(dtype=wp.vec3i),
):
    """Fills node ``tid`` of a grid: signed distance to the mesh and the vertices of its closest face.

    Args:
        mesh: ``wp.Mesh`` id of the surface, built with ``support_winding_number=True``.
        indices: triangle vertex indices, 3 per face.
        origin: position of node (0, 0, 0) [m].
        cell: node spacing [m].
        nx: nodes along x.
        ny: nodes along y.
        max_dist: search radius of the closest-point query [m]; larger than the grid diagonal.
        first: flat index of this launch's first node (CPU launches are split into chunks).
        distance: out, signed distance per node [m], negative inside; ``FAR`` if no face was found.
        face: out, the three vertex indices of the face closest to each node; -1s if none was found.
    """
    tid = first + wp.tid()
    i = tid % nx
    j = (tid // nx) % ny
    k = tid // (nx * ny)
    p = origin + cell * wp.vec3(float(i), float(j), float(k))

    d = float(FAR)
    closest = wp.vec3i(-1, -1, -1)
    # The winding number classifies inside/outside from the whole surface, so
    # a node is signed correctly even where the nearest feature is an edge or
    # vertex of a thin or badly shaped part, and it degrades gracefully on a
    # mesh with small holes.
    q = wp.mesh_query_point_sign_winding_number(mesh, p, max_dist)
    if q.result:
        d = wp.length(p - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
        if q.sign < 0.0:
            d = -d
        closest = wp.vec3i(indices[3 * q.face], indices[3 * q.face + 1], indices[3 * q.face + 2])
    distance[tid] = d
    face[tid] = closest


@functools.cache
def triangle_weights_func(scalar):
    """Returns ``triangle_weights(p, a, b, c) -> vec3``, the closest point of triangle abc to p.

    The point as barycentric weights of a, b and c: they are >= 0 and sum to
    1 (a point beyond an edge or a corner gets the edge's or the corner's).
    Ericson's Voronoi-region tests (Real-Time Collision Detection, 5.1.5).
    """
    vec3 = types_for(scalar).vec3
    zero = scalar(0.0)
    one = scalar(1.0)

    @wp.func
    def triangle_weights(p: vec3, a: vec3, b: vec3, c: vec3):
        # Voronoi regions of the corners, then of the edges, else the face.
        ab = b - a
        ac = c - a
        ap = p - a
        d1 = wp.dot(ab, ap)
        d2 = wp.dot(ac, ap)
        bp = p - b
        d3 = wp.dot(ab, bp)
        d4 = wp.dot(ac, bp)
        cp = p - c
        d5 = wp.dot(ab, cp)
        d6 = wp.dot(ac, cp)
        vc = d1 * d4 - d3 * d2
        vb = d5 * d2 - d1 * d6
        va = d3 * d6 - d5 * d4
        w = vec3(one, zero, zero)
        if d1 <= zero and d2 <= zero:
            w = vec3(one, zero, zero)
        elif d3 >= zero and d4 <= d3:
            w = vec3(zero, one, zero)
        elif d6 >= zero and d5 <= d6:
            w = vec3(zero, zero, one)
        elif vc <= zero and d1 >= zero and d3 <= zero:
            s = d1 / (d1 - d3)
            w = vec3(one - s, s, zero)
        elif vb <= zero and d2 >= zero and d6 <= zero:
            s = d2 / (d2 - d6)
            w = vec3(one - s, zero, s)
        elif va <= zero and (d4 - d3) >= zero and (d5 - d6) >= zero:
            s = (d4 - d3) / ((d4 - d3) + (d5 - d6))
            w = vec3(zero, one - s, s)
        else:
            den = va + vb + vc
            if den > zero:
                w = vec3(va / den, vb / den, vc / den)
        return w

    return triangle_weights


@functools.cache
def sdf_funcs(scalar):
    """Returns ``sample``, the trilinear lookup of a signed distance grid in precision ``scalar``.

    ``sample(distance, offset, origin, cell, dims, p) -> (phi, grad, node)``:

    - ``distance``: ``wp.array(dtype=wp.float32)``, the flat node distances [m]
      of one grid or of several packed ones;
    - ``offset`` (int): flat index of this grid's node (0, 0, 0);
    - ``origin`` (vec3) [m], ``cell`` (scalar) [m], ``dims`` (``wp.vec3i``, nodes per
      axis, each >= 2): the grid;
    - ``p`` (vec3) [m]: query point in the grid's (rest) frame.

    Returns ``phi`` (scalar) [m], the trilinear interpolant of the node
    distances at ``p``; ``grad`` (vec3) [1], the analytic gradient of that
    interpolant (exact for the interpolant, continuous in each cell, about unit
    length near the surface but not normalised); ``node`` (int), the flat index
    (offset included) of the grid node nearest to ``p``, into the same arrays
    as ``distance`` (e.g. the packed ``nearest``).

    A point outside the grid box (or with a NaN coordinate) gives
    ``phi = 1e30``, ``grad = 0`` and ``node = -1``: no contact.
    """
    vec3 = types_for(scalar).vec3

    @wp.func
    def sample(
        distance: wp.array(dtype=wp.float32),
        offset: int,
        origin: vec3,
        cell: scalar,
        dims: wp.vec3i,
        p: vec3,
    ):
        u = (p - origin) / cell
        nx = dims[0]
        ny = dims[1]
        nz = dims[2]
        phi = scalar(FAR)
        grad = vec3(scalar(0.0))
        node = -1
        # Written as "inside" tests so that a NaN coordinate counts as outside
        # instead of producing an out-of-range index.
        inside = u[0] >= scalar(0.0) and u[0] <= scalar(nx - 1)
        inside = inside and u[1] >= scalar(0.0) and u[1] <= scalar(ny - 1)
        inside = inside and u[2] >= scalar(0.0) and u[2] <= scalar(nz - 1)
        if inside:
            # u >= 0, so truncation is floor; the last cell also takes the upper face.
            i0 = wp.min(int(u[0]), nx - 2)
            j0 = wp.min(int(u[1]), ny - 2)
            k0 = wp.min(int(u[2]), nz - 2)
            tx = u[0] - scalar(i0)
            ty = u[1] - scalar(j0)
            tz = u[2] - scalar(k0)
            sy = nx
            sz = nx * ny
            b = offset + i0 + nx * (j0 + ny * k0)
            c000 = scalar(distance[b])
            c100 = scalar(distance[b + 1])
            c010 = scalar(distance[b + sy])
            c110 = scalar(distance[b + sy + 1])
            c001 = scalar(distance[b + sz])
            c101 = scalar(distance[b + sz + 1])
            c011 = scalar(distance[b + sz + sy])
            c111 = scalar(distance[b + sz + sy + 1])
            # Along x, then y, then z; the derivatives come from the same lerps.
            c00 = wp.lerp(c000, c100, tx)
            c10 = wp.lerp(c010, c110, tx)
            c01 = wp.lerp(c001, c101, tx)
            c11 = wp.lerp(c011, c111, tx)
            c0 = wp.lerp(c00, c10, ty)
            c1 = wp.lerp(c01, c11, ty)
            phi = wp.lerp(c0, c1, tz)
            dx = wp.lerp(wp.lerp(c100 - c000, c110 - c010, ty), wp.lerp(c101 - c001, c111 - c011, ty), tz)
            dy = wp.lerp(c10 - c00, c11 - c01, tz)
            dz = c1 - c0
            grad = vec3(dx, dy, dz) / cell
            ri = wp.min(int(u[0] + scalar(0.5)), nx - 1)
            rj = wp.min(int(u[1] + scalar(0.5)), ny - 1)
            rk = wp.min(int(u[2] + scalar(0.5)), nz - 1)
            node = offset + ri + nx * (rj + ny * rk)
        return phi, grad, node

    return sample
