"""The vertex loops of the shape-match kernel as native loops that clang vectorises (CPU).

Warp's CPU code runs one object per thread as scalar code. These
``wp.func_native`` snippets do the kernel's vertex passes
(``kernels/shape_match.py``, where ``StepFeatures.lanes``) in
:data:`LANES` independent lanes (lane j takes vertices j, j + 8, ...),
which clang compiles to SIMD (:func:`lane_funcs`):

- the sums of a group (Σ m, Σ m q, Σ m d, Σ m d qᵀ with d = x - r, the
  quadratic blocks) and of an object (the bounce's moments Σ m v,
  Σ m d × v, Σ m d dᵀ): each lane sums in the compute precision and the
  lanes are added pairwise in a fixed order;
- the goal offsets g - x of a cluster, added into the vertices' goal sums
  (an object of few groups runs these two over its contiguous vertices
  with a group bit mask per vertex instead of gathering its members:
  ``MASK_GROUPS`` in ``kernels/shape_match.py``);
- the move: velocity keep v + (alpha/h) (g - x) + h g and position x + h v,
  stored where the vertex is predicted more than ``BOUNCE_MARGIN`` above
  the ground; nearer ones are left untouched and listed for the kernel's
  own vertex update (their bounce and the ground's response). An object
  whose sums show it cannot come that near this substep skips the test
  and the bounce's moments (``reach``).

Used in Müller's substep with at most the ground, without pins,
plasticity, static colliders, object contact or diagnostics
(:func:`~.shape_match.uses_lanes`). Arrays
must be contiguous (Warp's own allocations are).
"""

import functools
from typing import NamedTuple

import warp as wp

from .types import compute_scalar, types_for

# Vertices a native loop handles side by side (AVX-512: 8 float64 lanes).
LANES = 8

_CTYPE = {wp.float32: "float", wp.float64: "double"}

# Columns of a lane_sums row: Σ m, Σ m q (3), Σ m d (3), Σ m d qᵀ (9, row-major); then
# Σ m v (3), Σ m d × v (3), Σ m d dᵀ (6: xx xy xz yy yz zz); then Σ m d q²ᵀ and Σ m d q×ᵀ (9 each).
_FIT_TERMS = 16
_MOMENT_TERMS = 12
_QUAD_TERMS = 18
# Then the reach of an object's vertices: min (x - r)_z, max (x - r)_z, max |v|², max |q|².
_REACH = _FIT_TERMS + _MOMENT_TERMS + _QUAD_TERMS
SUM_COLUMNS = _REACH + 4


def _lane_loop(body: str, index: str = "k") -> str:
    # Runs ``body`` (which reads i and j) for k = start..end-1, 8 lanes wide, then the tail;
    # i = ``index`` (k, or a member list's entry k). Members of a group are distinct, so the
    # loop may assume its iterations independent.
    return f"""
    {{
    const int n_full = start + (end - start) / {LANES} * {LANES};
    for (int b = start; b < n_full; b += {LANES}) {{
        #pragma clang loop vectorize(assume_safety)
        for (int j = 0; j < {LANES}; ++j) {{
            const int k = b + j;
            const int i = {index};
            {body}
        }}
    }}
    for (int k = n_full; k < end; ++k) {{
        const int j = k - n_full;
        const int i = {index};
        {body}
    }}
    }}
"""


def _sum_body(part: str, masked: bool = False) -> str:
    # One pass's lines: "fit" (Σ m, Σ m q, Σ m d, Σ m d qᵀ), "moments" (the bounce's),
    # "mass+moments" (those, then Σ m and Σ m d) or "quadratic". Masked: only the
    # vertices whose bit ``bit`` of K is set count (the others weigh 0).
    mass = "C(M[i]) * C((K[i] >> bit) & 1)" if masked else "C(M[i])"
    lines = [
        f"const C mi = {mass};",
        "const C d0 = C(X[3*i]) - r0, d1 = C(X[3*i+1]) - r1, d2 = C(X[3*i+2]) - r2;",
        "const C m0 = mi*d0, m1 = mi*d1, m2 = mi*d2;",
    ]
    if "moments" not in part:
        lines += ["const C q0 = C(Q[3*i]) - qc0, q1 = C(Q[3*i+1]) - qc1, q2 = C(Q[3*i+2]) - qc2;"]
    if part.startswith("fit"):
        lines += ["acc[0][j] += mi;"]
        lines += [f"acc[{1 + a}][j] += mi*q{a};" for a in range(3)]
        lines += [f"acc[{4 + a}][j] += m{a};" for a in range(3)]
        lines += [f"acc[{7 + 3 * a + b}][j] += m{a}*q{b};" for a in range(3) for b in range(3)]
        if part == "fit+reach":
            lines += [
                # All three components of v: a load of v_z alone is not vectorised.
                "const C v0 = C(Vv[3*i]), v1 = C(Vv[3*i+1]), v2 = C(Vv[3*i+2]);",
                "const C vv = v0*v0 + v1*v1 + v2*v2, qq = q0*q0 + q1*q1 + q2*q2;",
                "ext[0][j] = d2 < ext[0][j] ? d2 : ext[0][j];",
                "ext[1][j] = d2 > ext[1][j] ? d2 : ext[1][j];",
                "ext[2][j] = vv > ext[2][j] ? vv : ext[2][j];",
                "ext[3][j] = qq > ext[3][j] ? qq : ext[3][j];",
            ]
    elif "moments" in part:
        lines += ["const C v0 = C(Vv[3*i]), v1 = C(Vv[3*i+1]), v2 = C(Vv[3*i+2]);"]
        lines += [f"acc[{a}][j] += mi*v{a};" for a in range(3)]
        lines += [
            "acc[3][j] += m1*v2 - m2*v1;",
            "acc[4][j] += m2*v0 - m0*v2;",
            "acc[5][j] += m0*v1 - m1*v0;",
        ]
        pairs = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
        lines += [f"acc[{6 + n}][j] += m{a}*d{b};" for n, (a, b) in enumerate(pairs)]
        if "mass" in part:
            lines += ["acc[12][j] += mi;"] + [f"acc[{13 + a}][j] += m{a};" for a in range(3)]
    else:
        lines += [
            "const C s0 = s*q0*q0, s1 = s*q1*q1, s2 = s*q2*q2;",
            "const C x0 = s*q0*q1, x1 = s*q1*q2, x2 = s*q2*q0;",
        ]
        lines += [f"acc[{3 * a + b}][j] += m{a}*s{b};" for a in range(3) for b in range(3)]
        lines += [f"acc[{9 + 3 * a + b}][j] += m{a}*x{b};" for a in range(3) for b in range(3)]
    return "\n            ".join(lines)


def _reduce(count: int, first_column: int) -> str:
    # Lanes added pairwise in a fixed order, into out[first_column ...].
    return f"""
    for (int c = 0; c < {count}; ++c) {{
        const C* a = acc[c];
        out[{first_column} + c] = ((a[0] + a[1]) + (a[2] + a[3])) + ((a[4] + a[5]) + (a[6] + a[7]));
    }}
"""


def _sum_pass(part: str, count: int, first_column: int, index: str, masked: bool = False) -> str:
    # One pass over the vertices into its own lane accumulators, reduced into out[first_column ...].
    ext, ext_out = "", ""
    if part == "fit+reach":
        ext = f"""C ext[4][{LANES}];
    for (int j = 0; j < {LANES}; ++j) {{
        ext[0][j] = C(1e30); ext[1][j] = C(-1e30); ext[2][j] = C(0); ext[3][j] = C(0);
    }}"""
        ext_out = f"""
    C e[4] = {{ext[0][0], ext[1][0], ext[2][0], ext[3][0]}};
    for (int j = 1; j < {LANES}; ++j) {{
        e[0] = ext[0][j] < e[0] ? ext[0][j] : e[0]; e[1] = ext[1][j] > e[1] ? ext[1][j] : e[1];
        e[2] = ext[2][j] > e[2] ? ext[2][j] : e[2]; e[3] = ext[3][j] > e[3] ? ext[3][j] : e[3];
    }}
    for (int c = 0; c < 4; ++c) out[{_REACH} + c] = e[c];"""
    return f"""
    {{
    C acc[{count}][{LANES}] = {{}};
    {ext}
    {_lane_loop(_sum_body(part, masked), index)}
    {_reduce(count, first_column)}
    {ext_out}
    }}"""


def _sums_snippet(storage, scalar, parts: tuple, index: str, masked: bool = False) -> str:
    # Separate passes keep each one's accumulators in registers (the vertices stay in cache).
    passes = ""
    for fit in ("fit", "fit+reach"):
        if fit in parts:
            passes += _sum_pass(fit, _FIT_TERMS, 0, index, masked)
    if "moments" in parts:
        passes += _sum_pass("moments", _MOMENT_TERMS, _FIT_TERMS, index)
    if "mass+moments" in parts:
        # Σ m and Σ m d after the moments, in the first quadratic columns.
        passes += _sum_pass("mass+moments", _MOMENT_TERMS + 4, _FIT_TERMS, index)
    if "quadratic" in parts:
        quad = _sum_pass("quadratic", _QUAD_TERMS, _FIT_TERMS + _MOMENT_TERMS, index, masked)
        passes += f"if (is_quad) {quad}"
    if masked:
        source = """const int* __restrict__ K = reinterpret_cast<const int*>(mask.data);
    const int first = first_member;"""
    else:
        source = f"""const int* __restrict__ I = reinterpret_cast<const int*>(members.data);
    const int first = {index.replace("k", "start")};"""
    return f"""
    typedef {_CTYPE[storage]} S;
    typedef {_CTYPE[scalar]} C;
    const S* __restrict__ X = reinterpret_cast<const S*>(x.data);
    const S* __restrict__ Q = reinterpret_cast<const S*>(vertex_rest.data);
    const S* __restrict__ M = reinterpret_cast<const S*>(vertex_mass.data);
    const S* __restrict__ Vv = reinterpret_cast<const S*>(v.data);
    C* out = reinterpret_cast<C*>(reinterpret_cast<char*>(sums.data) + size_t(row) * sums.strides[0]);
    {source}
    const C r0 = C(X[3*first]), r1 = C(X[3*first+1]), r2 = C(X[3*first+2]);
    const C qc0 = qc[0], qc1 = qc[1], qc2 = qc[2];
    {passes}
    """


def _goal_offset(quad: bool) -> list[str]:
    # g - x of vertex i: (c - x) + T q~ (x0..x2 loaded).
    lines = ["const C q0 = C(Q[3*i]) - qc0, q1 = C(Q[3*i+1]) - qc1, q2 = C(Q[3*i+2]) - qc2;"]
    for a in range(3):
        lines.append(f"C g{a} = T[{a}][0]*q0 + T[{a}][1]*q1 + T[{a}][2]*q2;")
    if quad:
        lines += [
            "const C s0 = s*q0*q0, s1 = s*q1*q1, s2 = s*q2*q2;",
            "const C c0 = s*q0*q1, c1 = s*q1*q2, c2 = s*q2*q0;",
        ]
        for a in range(3):
            lines.append(
                f"g{a} += (TSq[{a}][0]*s0 + TSq[{a}][1]*s1 + TSq[{a}][2]*s2)"
                f" + (TXq[{a}][0]*c0 + TXq[{a}][1]*c1 + TXq[{a}][2]*c2);"
            )
    lines += [f"const C d{a} = (cc{a} - x{a}) + g{a};" for a in range(3)]
    return lines


_GOAL_MAP = """
    const S* __restrict__ Q = reinterpret_cast<const S*>(vertex_rest.data);
    C T[3][3], TSq[3][3], TXq[3][3];
    for (int a = 0; a < 3; ++a) for (int b = 0; b < 3; ++b) {
        T[a][b] = TL.data[a][b]; TSq[a][b] = TS.data[a][b]; TXq[a][b] = TX.data[a][b];
    }
    const C cc0 = c[0], cc1 = c[1], cc2 = c[2];
    const C qc0 = qc[0], qc1 = qc[1], qc2 = qc[2];
"""


def _move_body(ground: bool, goal: str) -> str:
    # goal: "linear" / "quadratic" (the object's one goal map) or "summed" (d = G[i] / groups).
    # Every load first, every store last (the stores cannot then alias a later load).
    lines = [
        "const S sx0 = X[3*i], sx1 = X[3*i+1], sx2 = X[3*i+2];",
        "const S sv0 = Vv[3*i], sv1 = Vv[3*i+1], sv2 = Vv[3*i+2];",
        "const C x0 = C(sx0), x1 = C(sx1), x2 = C(sx2);",
    ]
    if goal == "summed":
        lines += ["const C wi = C(W[i]);"]
        lines += [f"const C d{a} = G[3*i+{a}] * wi;" for a in range(3)]
    else:
        lines += _goal_offset(goal == "quadratic")
    for a in range(3):
        lines.append(f"const C w{a} = (keep*C(sv{a}) + ah*d{a}) + hg{a};")
        lines.append(f"const C n{a} = x{a} + h*w{a};")
    if not ground:
        lines += [f"X[3*i+{a}] = S(n{a});" for a in range(3)]
        lines += [f"Vv[3*i+{a}] = S(w{a});" for a in range(3)]
        if goal == "summed":
            lines += [f"G[3*i+{a}] = C(0);" for a in range(3)]
        return "\n            ".join(lines)
    lines += [
        "const C zw = n2 + org_z;",
        "const C top = zw < C(0) ? -zw : zw;",
        "const bool near = zw - ground < margin*(C(1) + top);",
    ]
    lines += [f"X[3*i+{a}] = near ? sx{a} : S(n{a});" for a in range(3)]
    lines += [f"Vv[3*i+{a}] = near ? sv{a} : S(w{a});" for a in range(3)]
    if goal == "summed":
        lines += [f"G[3*i+{a}] = near ? G[3*i+{a}] : C(0);" for a in range(3)]
    lines += ["F[i] = near ? 1 : 0;"]
    return "\n            ".join(lines)


_COMPACT = """
    // The flags become the list of the near vertices, in place from near_list[start].
    int total = 0;
    for (int i = start; i < end; ++i) {
        const int near = F[i];
        F[start + total] = i;
        total += near;
    }
    return total;"""


def _move_snippet(storage, scalar, ground: bool, quadratic: bool, summed: bool) -> str:
    def loops_for(near_test):
        if summed:
            return _lane_loop(_move_body(near_test, "summed"))
        out = _lane_loop(_move_body(near_test, "linear"))
        if quadratic:
            out = f"if (is_quad) {{ {_lane_loop(_move_body(near_test, 'quadratic'))} }} else {{ {out} }}"
        return out

    free = f"{loops_for(False)} return 0;"
    if not ground:
        body = free
    elif summed:
        body = loops_for(True) + _COMPACT
    else:
        # reach false: no vertex can come near the ground this substep (read_sums_func's reach).
        body = f"if (reach) {{ {loops_for(True)} {_COMPACT} }} else {{ {free} }}"
    if summed:
        setup = """
    C* __restrict__ G = reinterpret_cast<C*>(goal_sum.data);
    const S* __restrict__ W = reinterpret_cast<const S*>(inv_groups.data);"""
    else:
        setup = _GOAL_MAP
    return f"""
    typedef {_CTYPE[storage]} S;
    typedef {_CTYPE[scalar]} C;
    S* __restrict__ X = reinterpret_cast<S*>(x.data);
    S* __restrict__ Vv = reinterpret_cast<S*>(v.data);
    int* __restrict__ F = reinterpret_cast<int*>(near_list.data);
    {setup}
    const C hg0 = hg[0], hg1 = hg[1], hg2 = hg[2];
    {body}
    """


def _goal_sum_snippet(storage, scalar, quadratic: bool, masked: bool = False) -> str:
    # Members' goal offsets added at their indices; masked: every vertex of the object,
    # times its bit ``bit`` of K.
    body = "const C x0 = C(X[3*i]), x1 = C(X[3*i+1]), x2 = C(X[3*i+2]);"
    weight = " * C((K[i] >> bit) & 1)" if masked else ""

    def loop(quad):
        lines = [body, *_goal_offset(quad)] + [f"G[3*i+{a}] += d{a}{weight};" for a in range(3)]
        return _lane_loop("\n            ".join(lines), "k" if masked else "I[k]")

    loops = loop(False)
    if quadratic:
        loops = f"if (is_quad) {{ {loop(True)} }} else {{ {loops} }}"
    source = "mask" if masked else "members"
    return f"""
    typedef {_CTYPE[storage]} S;
    typedef {_CTYPE[scalar]} C;
    const S* __restrict__ X = reinterpret_cast<const S*>(x.data);
    const int* __restrict__ {"K" if masked else "I"} = reinterpret_cast<const int*>({source}.data);
    C* __restrict__ G = reinterpret_cast<C*>(goal_sum.data);
    {_GOAL_MAP}
    {loops}
    """


class LaneFuncs(NamedTuple):
    """The native loops of :func:`lane_funcs` (Warp functions)."""

    object_sums: object
    group_sums: object
    object_moments: object
    moments: object
    goal_sums: object
    masked_group_sums: object
    masked_goal_sums: object
    move: object
    move_summed: object


@functools.cache
def lane_funcs(storage, accumulate64: bool, ground: bool, quadratic: bool) -> LaneFuncs:
    """Returns the native loops of one storage precision, with or without the ground.

    ``quadratic``: the batch has quadratic objects (their code is compiled out
    otherwise). A row of ``sums`` has :data:`SUM_COLUMNS` columns, unpacked by
    :func:`read_sums_func`.

    - ``object_sums(row, start, end, is_quad, s, x, v, vertex_rest,
      vertex_mass, members, qc, sums)``: an object's fit sums over its
      vertices start..end into ``sums[row]``, the quadratic blocks where
      ``is_quad``, with the ground the extremes ``reach`` reads;
    - ``moments(row, start, end, ...)``: the bounce's moments of that object;
    - ``group_sums(row, start, end, is_quad, s, ...)``: the same over
      ``members[start:end]`` of a cluster with rest centre ``qc``, without
      the moments;
    - ``object_moments(row, start, end, is_quad, s, ...)``: the moments
      alone, then Σ m and Σ m d (a clustered object's bounce;
      :func:`read_sums_func`'s ``read_mass_moments``);
    - ``goal_sums(start, end, is_quad, s, qc, c, TL, TS, TX, x, vertex_rest,
      members, goal_sum)``: adds g - x of the cluster's goal map to
      ``goal_sum`` at each member;
    - ``masked_group_sums(row, start, end, first_member, bit, ...)`` and
      ``masked_goal_sums(start, end, bit, ...)``: the same two over an
      object's contiguous vertices start..end, a vertex counting where bit
      ``bit`` of its ``mask`` is set (its groups among the object's first 32;
      no gathers or scatters);
    - ``move(start, end, reach, is_quad, s, qc, c, TL, TS, TX, keep, ah, hg,
      h, org_z, ground, margin, x, v, vertex_rest, near_list) -> count``
      moves every vertex start..end not near the ground towards its goal and
      returns how many are near (untouched; their indices in
      ``near_list[start:start + count]``); without ``reach`` none is;
    - ``move_summed(start, end, keep, ah, hg, h, org_z, ground, margin, x,
      v, goal_sum, inv_groups, near_list) -> count``: the same towards the
      mean of a clustered vertex's goals (``goal_sum`` zeroed where moved).
    """
    scalar = compute_scalar(storage, accumulate64)
    st, t = types_for(storage), types_for(scalar)
    vec3, mat33 = t.vec3, t.mat33
    object_parts = ("fit+reach" if ground else "fit",) + (("quadratic",) if quadratic else ())
    sums_snippets = (
        _sums_snippet(storage, scalar, object_parts, "k"),
        _sums_snippet(storage, scalar, ("fit", "quadratic") if quadratic else ("fit",), "I[k]"),
        _sums_snippet(storage, scalar, ("mass+moments",), "k"),
        _sums_snippet(storage, scalar, ("moments",), "k"),
    )
    sums_funcs = []
    for snippet in sums_snippets:

        @wp.func_native(snippet)
        def sums_func(
            row: int,
            start: int,
            end: int,
            is_quad: bool,
            s: scalar,
            x: wp.array(dtype=st.vec3),
            v: wp.array(dtype=st.vec3),
            vertex_rest: wp.array(dtype=st.vec3),
            vertex_mass: wp.array(dtype=st.scalar),
            members: wp.array(dtype=wp.int32),
            qc: vec3,
            sums: wp.array2d(dtype=scalar),
        ): ...

        sums_funcs.append(sums_func)

    @wp.func_native(_goal_sum_snippet(storage, scalar, quadratic))
    def goal_sums(
        start: int,
        end: int,
        is_quad: bool,
        s: scalar,
        qc: vec3,
        c: vec3,
        TL: mat33,
        TS: mat33,
        TX: mat33,
        x: wp.array(dtype=st.vec3),
        vertex_rest: wp.array(dtype=st.vec3),
        members: wp.array(dtype=wp.int32),
        goal_sum: wp.array(dtype=vec3),
    ): ...

    @wp.func_native(_move_snippet(storage, scalar, ground, quadratic, False))
    def move(
        start: int,
        end: int,
        reach: bool,
        is_quad: bool,
        s: scalar,
        qc: vec3,
        c: vec3,
        TL: mat33,
        TS: mat33,
        TX: mat33,
        keep: scalar,
        ah: scalar,
        hg: vec3,
        h: scalar,
        org_z: scalar,
        ground: scalar,
        margin: scalar,
        x: wp.array(dtype=st.vec3),
        v: wp.array(dtype=st.vec3),
        vertex_rest: wp.array(dtype=st.vec3),
        near_list: wp.array(dtype=wp.int32),
    ) -> int: ...

    @wp.func_native(_move_snippet(storage, scalar, ground, quadratic, True))
    def move_summed(
        start: int,
        end: int,
        keep: scalar,
        ah: scalar,
        hg: vec3,
        h: scalar,
        org_z: scalar,
        ground: scalar,
        margin: scalar,
        x: wp.array(dtype=st.vec3),
        v: wp.array(dtype=st.vec3),
        goal_sum: wp.array(dtype=vec3),
        inv_groups: wp.array(dtype=st.scalar),
        near_list: wp.array(dtype=wp.int32),
    ) -> int: ...

    group_parts = ("fit", "quadratic") if quadratic else ("fit",)

    @wp.func_native(_sums_snippet(storage, scalar, group_parts, "k", masked=True))
    def masked_group_sums(
        row: int,
        start: int,
        end: int,
        first_member: int,
        bit: int,
        is_quad: bool,
        s: scalar,
        x: wp.array(dtype=st.vec3),
        v: wp.array(dtype=st.vec3),
        vertex_rest: wp.array(dtype=st.vec3),
        vertex_mass: wp.array(dtype=st.scalar),
        mask: wp.array(dtype=wp.int32),
        qc: vec3,
        sums: wp.array2d(dtype=scalar),
    ): ...

    @wp.func_native(_goal_sum_snippet(storage, scalar, quadratic, masked=True))
    def masked_goal_sums(
        start: int,
        end: int,
        bit: int,
        is_quad: bool,
        s: scalar,
        qc: vec3,
        c: vec3,
        TL: mat33,
        TS: mat33,
        TX: mat33,
        x: wp.array(dtype=st.vec3),
        vertex_rest: wp.array(dtype=st.vec3),
        mask: wp.array(dtype=wp.int32),
        goal_sum: wp.array(dtype=vec3),
    ): ...

    object_sums, group_sums, object_moments, moments = sums_funcs
    return LaneFuncs(
        object_sums, group_sums, object_moments, moments, goal_sums, masked_group_sums, masked_goal_sums,
        move, move_summed,
    )  # fmt: skip


@functools.cache
def read_sums_func(scalar, quadratic: bool):
    """Returns ``(read_sums, read_moments, read_mass_moments, reach)``: readers of a row of sums.

    - ``read_sums(sums, row, is_quad) -> (sum_m, sum_mq, sum_md, apq, apq_sq,
      apq_x)``, the quadratic blocks zero for a non-quadratic object;
    - ``read_moments(sums, row) -> (mv, mdv, mdd)``: the bounce's moments;
    - ``read_mass_moments(sums, row) -> (m, md, mv, mdv, mdd)``: a row of
      ``object_moments``;
    - ``reach(sums, row, r, c, TL, TS, TX, s, is_quad, keep, ah, hg, h, org_z,
      ground, margin) -> bool``: False where the object's sums with the
      ground show that no vertex can be predicted within ``margin`` (per m of
      height) of the ground this substep: its lowest vertex, moved down by
      its fastest speed and the largest pull its goal map can give
      (|T q~| <= |T|_F |q~|), stays above it. ``move`` then skips the test.
    """
    t = types_for(scalar)
    vec3, mat33 = t.vec3, t.mat33
    k_mom = _FIT_TERMS
    k_quad = k_mom + _MOMENT_TERMS

    @wp.func
    def mat_at(sums: wp.array2d(dtype=scalar), o: int, k: int) -> mat33:
        return mat33(
            sums[o, k], sums[o, k + 1], sums[o, k + 2], sums[o, k + 3], sums[o, k + 4], sums[o, k + 5],
            sums[o, k + 6], sums[o, k + 7], sums[o, k + 8],
        )  # fmt: skip

    @wp.func
    def vec_at(sums: wp.array2d(dtype=scalar), o: int, k: int) -> vec3:
        return vec3(sums[o, k], sums[o, k + 1], sums[o, k + 2])

    @wp.func
    def read_moments(sums: wp.array2d(dtype=scalar), o: int):
        k = k_mom + 6
        d00, d01, d02 = sums[o, k], sums[o, k + 1], sums[o, k + 2]
        d11, d12, d22 = sums[o, k + 3], sums[o, k + 4], sums[o, k + 5]
        mdd = mat33(d00, d01, d02, d01, d11, d12, d02, d12, d22)
        return vec_at(sums, o, k_mom), vec_at(sums, o, k_mom + 3), mdd

    @wp.func
    def read_sums(sums: wp.array2d(dtype=scalar), o: int, is_quad: bool):
        apq_sq = mat33(scalar(0.0))
        apq_x = mat33(scalar(0.0))
        if wp.static(quadratic):
            if is_quad:
                apq_sq = mat_at(sums, o, k_quad)
                apq_x = mat_at(sums, o, k_quad + 9)
        sum_mq = vec_at(sums, o, 1)
        sum_md = vec_at(sums, o, 4)
        return sums[o, 0], sum_mq, sum_md, mat_at(sums, o, 7), apq_sq, apq_x

    @wp.func
    def read_mass_moments(sums: wp.array2d(dtype=scalar), o: int):
        mv, mdv, mdd = read_moments(sums, o)
        return sums[o, k_quad], vec_at(sums, o, k_quad + 1), mv, mdv, mdd

    @wp.func
    def frobenius(a: mat33) -> scalar:
        return wp.sqrt(wp.ddot(a, a))

    @wp.func
    def reach(
        sums: wp.array2d(dtype=scalar),
        o: int,
        r: vec3,
        c: vec3,
        TL: mat33,
        TS: mat33,
        TX: mat33,
        s: scalar,
        is_quad: bool,
        keep: scalar,
        ah: scalar,
        hg: vec3,
        h: scalar,
        org_z: scalar,
        ground: scalar,
        margin: scalar,
    ) -> bool:
        z_lo = r[2] + sums[o, _REACH]
        z_hi = r[2] + sums[o, _REACH + 1]
        q_sq = sums[o, _REACH + 3]
        pull = frobenius(TL) * wp.sqrt(q_sq)
        if wp.static(quadratic):
            if is_quad:
                pull += (frobenius(TS) + frobenius(TX)) * s * q_sq
        # Every predicted height x_z + h (keep v_z + ah d_z + h g_z) is above this,
        # with v_z >= -|v| and d_z = (c - x)_z + (T q~)_z >= c_z - z_hi - pull.
        low = z_lo + h * ((ah * ((c[2] - z_hi) - pull) - keep * wp.sqrt(sums[o, _REACH + 2])) + hg[2]) + org_z
        # Not near for any z >= low: (1 - margin)(z - ground) > margin (1 + |ground|) suffices
        # (twice that here).
        slack = scalar(2.0) * margin * (scalar(1.0) + wp.abs(ground))
        return (scalar(1.0) - margin) * (low - ground) <= slack

    return read_sums, read_moments, read_mass_moments, reach
