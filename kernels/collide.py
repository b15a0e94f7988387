"""Object-object contact: a broad phase over object bounds, a narrow phase in rest frames.

After the substep kernel has moved every vertex (and written each object's
bounds and frame, see ``StepFeatures.collisions``):

1. a ``wp.Bvh`` over the objects' bounds, refitted once per substep, finds
   the objects whose bounds overlap (cost grows with the touching pairs, not
   with the square of the object count);
2. :func:`collide_kernel`, one thread per object A: for each overlapping
   object B, every vertex of A inside B's bounds is mapped into B's rest
   frame, p_r = F_B⁻¹ (p - c_B) (F_B: B's linear goal map this substep, its
   rotation with the fitted stretch), and looked up in the signed distance grid of
   B's rest mesh (``kernels/sdf.py``). Closer than ``thickness`` (or inside),
   vertex i of A and the rest vertex j of B nearest to the contact form a
   pair: both are pushed apart along B's normal and their relative normal
   velocity is reflected with the restitution (Coulomb friction on the
   tangential part), weighted by inverse masses, so that the pair's momentum
   is conserved. A first pass counts each vertex's pairs, and each pair is
   scaled by 1 / max(count) of its vertices. Each pair's corrections go to
   buffers of the launching thread, so CPU shards never write the same memory;
3. :func:`apply_kernel`, one thread per vertex: its corrections are
   applied, then the ground and static colliders again (a collision push
   must not end below the ground).

B's shape is taken as its rest shape under its linear fit: its
deformation beyond that (bending, local dents) is ignored, which is the
price of a lookup that costs the same whatever the penetration depth.
"""

import functools

import warp as wp

from .contact import collider_struct, ground_response_func, static_contacts_func, store_above_func
from .sdf import sdf_funcs
from .types import types_for


@functools.cache
def collide_kernel(storage, compute, pins: bool, counting: bool, shards: int):
    """Returns a narrow-phase kernel; launch with dim = objects of a shard.

    Two passes find the same pairs: the ``counting`` one counts each vertex's
    pairs n; the other moves each vertex by the mean of its pairs' pushes
    (1 / n_i), and scales each pair's impulse by 1 / max(n_i, n_j) on both
    of its vertices, so that every impulse stays equal and opposite
    (momentum is kept exactly) and none is applied many times over.

    A pair is active while closer than ``thickness`` (then pushed apart and,
    moving in faster than the bounce speed, reflected with the restitution)
    or, speculatively, while its approach speed would close the remaining
    gap within the next substep (then only slowed to the speed that keeps
    the gap): fast objects do not tunnel or sink deep before they meet.
    """
    st = types_for(storage)
    local = storage == wp.float32  # positions relative to each object's origin (State.origin)
    t = types_for(compute)
    scalar = compute
    vec3, mat33 = t.vec3, t.mat33
    sample = sdf_funcs(scalar)

    @wp.kernel(enable_backward=False, module="unique")
    def collide_objects(
        # Model:
        object_vertex_start: wp.array(dtype=wp.int32),
        object_grid: wp.array(dtype=wp.int32),
        grid_origin: wp.array(dtype=st.vec3),
        grid_cell: wp.array(dtype=st.scalar),
        grid_dims: wp.array(dtype=wp.vec3i),
        grid_offset: wp.array(dtype=wp.int32),
        grid_distance: wp.array(dtype=wp.float32),
        grid_nearest: wp.array(dtype=wp.int32),
        object_mass: wp.array(dtype=st.scalar),
        vertex_mass: wp.array(dtype=st.scalar),
        vertex_pinned: wp.array(dtype=wp.uint8),
        thickness: scalar,
        restitution: scalar,
        friction: scalar,
        # Step:
        object_offset: int,
        h: scalar,
        bounce_speed: scalar,
        bvh: wp.uint64,
        # State in:
        x: wp.array(dtype=st.vec3),
        v: wp.array(dtype=st.vec3),
        origin: wp.array(dtype=wp.vec3d),
        object_lower: wp.array(dtype=wp.vec3f),
        object_upper: wp.array(dtype=wp.vec3f),
        object_center: wp.array(dtype=st.vec3),
        object_frame: wp.array(dtype=st.mat33),
        shard: int,
        # Out (this shard's rows of the buffers; counts: read all rows):
        dx: wp.array2d(dtype=vec3),
        dv: wp.array2d(dtype=vec3),
        count: wp.array2d(dtype=scalar),
        object_dx: wp.array2d(dtype=vec3),
        object_dv: wp.array2d(dtype=vec3),
        object_count: wp.array2d(dtype=scalar),
    ):
        a = wp.tid() + object_offset
        a0 = object_vertex_start[a]
        a1 = object_vertex_start[a + 1]
        pad = wp.vec3f(wp.float32(thickness))
        query = wp.bvh_query_aabb(bvh, object_lower[a] - pad, object_upper[a] + pad)
        b = int(0)
        while wp.bvh_query_next(query, b):
            if b != a:
                lo = vec3(object_lower[b]) - vec3(thickness)
                hi = vec3(object_upper[b]) + vec3(thickness)
                # Positions relative to b's centre, from each object's origin.
                c = vec3(object_center[b])
                oa = vec3(scalar(0.0))
                if wp.static(local):
                    oa = vec3(origin[a])
                    c = c + vec3(origin[b])
                F = mat33(object_frame[b])
                F_inv = wp.inverse(F)
                F_inv_t = wp.transpose(F_inv)
                g = object_grid[b]
                b0 = object_vertex_start[b]
                for i in range(a0, a1):
                    p = vec3(x[i]) + oa
                    if p[0] >= lo[0] and p[1] >= lo[1] and p[2] >= lo[2]:
                        if p[0] <= hi[0] and p[1] <= hi[1] and p[2] <= hi[2]:
                            phi, grad, node = sample(
                                grid_distance, grid_offset[g], vec3(grid_origin[g]), scalar(grid_cell[g]),
                                grid_dims[g], F_inv * (p - c),
                            )  # fmt: skip
                            # Back to the world: the normal is F⁻ᵀ ∇φ, and the
                            # distance scales by the stretch along it.
                            gw = F_inv_t * grad
                            glen = wp.length(gw)
                            if glen > scalar(0.0):
                                phi = phi * wp.length(grad) / glen
                            n = gw / wp.max(glen, scalar(1.0e-30))
                            # Speculative: a pair also counts while its approach
                            # speed would close the gap within the next substep.
                            active = phi < thickness + h * wp.max(scalar(0.0), -wp.dot(vec3(v[i]), n))
                            if glen > scalar(0.0) and (phi < thickness or active):
                                j = b0 + grid_nearest[node]
                                vrel = vec3(v[i]) - vec3(v[j])
                                vn = wp.dot(vrel, n)
                                wi = scalar(1.0) / scalar(vertex_mass[i])
                                wj = scalar(1.0) / scalar(vertex_mass[j])
                                if wp.static(pins):
                                    if vertex_pinned[i] != wp.uint8(0):
                                        wi = scalar(0.0)
                                    if vertex_pinned[j] != wp.uint8(0):
                                        wj = scalar(0.0)
                                wsum = wi + wj
                                gap = phi - thickness
                                # Approach speed that keeps the gap >= 0 through the next substep.
                                allowed = wp.max(scalar(0.0), gap) / h
                                if phi >= thickness and vn >= -allowed:
                                    wsum = scalar(0.0)  # separating or slow enough: nothing to do
                                if wp.static(counting):
                                    if wsum > scalar(0.0):
                                        wp.atomic_add(count, shard, i, scalar(1.0))
                                        wp.atomic_add(count, shard, j, scalar(1.0))
                                        wp.atomic_add(object_count, shard, a, scalar(1.0))
                                        wp.atomic_add(object_count, shard, b, scalar(1.0))
                                    wsum = scalar(0.0)
                                if wsum > scalar(0.0):
                                    wi = wi / wsum
                                    wj = wj / wsum
                                    ni = scalar(0.0)
                                    nj = scalar(0.0)
                                    for k in range(wp.static(shards)):
                                        ni += count[k, i]
                                        nj += count[k, j]
                                    ni = wp.max(ni, scalar(1.0))
                                    nj = wp.max(nj, scalar(1.0))
                                    na = scalar(0.0)
                                    nb = scalar(0.0)
                                    for k in range(wp.static(shards)):
                                        na += object_count[k, a]
                                        nb += object_count[k, b]
                                    depth = wp.max(scalar(0.0), -gap)
                                    dvn = scalar(0.0)
                                    if vn < -allowed:
                                        # Would close the gap within the substep: a
                                        # bounce if fast, else stopped at the gap.
                                        dvn = -allowed - vn
                                        if -vn > bounce_speed:
                                            dvn = -(scalar(1.0) + restitution) * vn
                                    # Coulomb: the normal change (velocity and
                                    # push-out) bounds the tangential one.
                                    vt = vrel - vn * n
                                    lt = wp.length(vt)
                                    dvt = vec3(scalar(0.0))
                                    if lt > scalar(0.0):
                                        dvt = -vt * wp.min(scalar(1.0), friction * (dvn + depth / h) / lt)
                                    # The contact vertices are pushed apart (the
                                    # mean of each vertex's pushes), and the two
                                    # objects exchange the impulse and the push
                                    # as wholes, weighted by the objects' masses:
                                    # a vertex is too light to stop its object,
                                    # and the next substep's fit would carry it
                                    # back in. Each pair is scaled by 1/max of
                                    # its objects' pair counts on both sides, so
                                    # momentum is kept exactly.
                                    dxp = depth * n + h * dvt
                                    wp.atomic_add(dx, shard, i, (wi / ni) * dxp)
                                    wp.atomic_add(dx, shard, j, -(wj / nj) * dxp)
                                    ma = scalar(object_mass[a])
                                    mb = scalar(object_mass[b])
                                    wa = mb / (ma + mb)
                                    wb = ma / (ma + mb)
                                    share = scalar(1.0) / wp.max(scalar(1.0), wp.max(na, nb))
                                    dvp = share * (dvn * n + dvt)
                                    wp.atomic_add(object_dv, shard, a, wa * dvp)
                                    wp.atomic_add(object_dv, shard, b, -wb * dvp)
                                    wp.atomic_add(object_dx, shard, a, (wa * share) * dxp)
                                    wp.atomic_add(object_dx, shard, b, -(wb * share) * dxp)

    return collide_objects


@functools.cache
def apply_kernel(storage, compute, shards: int, ground: bool, colliders: bool):
    """Returns the kernel applying the shards' contact buffers; launch with dim = vertices of a shard."""
    st = types_for(storage)
    local = storage == wp.float32  # positions relative to each object's origin (State.origin)
    t = types_for(compute)
    scalar = compute
    vec3 = t.vec3
    ground_response = ground_response_func(scalar)
    static_contacts = static_contacts_func(scalar, storage)
    store_above = store_above_func(scalar, storage)
    Colliders = collider_struct(storage)

    @wp.kernel(enable_backward=False, module="unique")
    def apply_contacts(
        # Model:
        ground_height: scalar,
        ground_restitution: scalar,
        ground_friction: scalar,
        static_colliders: Colliders,
        # Step:
        vertex_offset: int,
        h: scalar,
        bounce_speed: scalar,
        vertex_object: wp.array(dtype=wp.int32),
        # Buffers of every shard, [shards, V] (read, then cleared) and [shards, O] (read):
        dx: wp.array2d(dtype=vec3),
        dv: wp.array2d(dtype=vec3),
        count: wp.array2d(dtype=scalar),
        object_dx: wp.array2d(dtype=vec3),
        object_dv: wp.array2d(dtype=vec3),
        # State in/out:
        x: wp.array(dtype=st.vec3),
        v: wp.array(dtype=st.vec3),
        origin: wp.array(dtype=wp.vec3d),
    ):
        i = wp.tid() + vertex_offset
        o = vertex_object[i]
        sdx = vec3(scalar(0.0))
        sdv = vec3(scalar(0.0))
        n = scalar(0.0)
        for k in range(wp.static(shards)):
            sdx += dx[k, i] + object_dx[k, o]
            sdv += dv[k, i] + object_dv[k, o]
            n += count[k, i]
        if n > scalar(0.0) or wp.length_sq(sdx) + wp.length_sq(sdv) > scalar(0.0):
            for k in range(wp.static(shards)):
                dx[k, i] = vec3(scalar(0.0))
                dv[k, i] = vec3(scalar(0.0))
                count[k, i] = scalar(0.0)
            # The pairs were scaled by their vertices' pair counts (see
            # collide_kernel): the sums are about the means.
            xn = vec3(x[i]) + sdx
            vn = vec3(v[i]) + sdv
            # Static contacts in world coordinates (see the step kernel).
            xw = xn
            if wp.static(local):
                xw = xn + vec3(origin[o])
            xo = xw
            if wp.static(ground):
                xo, vn = ground_response(
                    xo, vn, ground_height, ground_restitution, ground_friction, bounce_speed, h
                )
            if wp.static(colliders):
                xo, vn = static_contacts(xo, vn, static_colliders, bounce_speed, h)
            if wp.static(local):
                xn = xn + (xo - xw)
            else:
                xn = xo
            if wp.static(local and ground):
                x[i] = store_above(xn, vec3(origin[o]), ground_height)
            else:
                x[i] = st.vec3(xn)
            v[i] = st.vec3(vn)

    return apply_contacts
