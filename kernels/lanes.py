"""The two vertex passes of a single-group object as native loops that clang vectorises (CPU).

Warp's CPU code runs one object per thread as scalar code. These
``wp.func_native`` snippets do the same passes over an object's contiguous
vertices in :data:`LANES` independent lanes (lane j takes vertices j, j + 8,
...), which clang compiles to SIMD; the shape-match kernel
(``kernels/shape_match.py``) calls them where ``StepFeatures.lanes``:

- :func:`lane_sums`: Σ m, Σ m q, Σ m d, Σ m d qᵀ (d = x - r, r the first
  vertex), the quadratic blocks Σ m d q²ᵀ and Σ m d q×ᵀ, and the bounce's
  moments Σ m v, Σ m d × v, Σ m d dᵀ; each lane sums in the compute
  precision and the lanes are added pairwise, in a fixed order;
- :func:`lane_move`: every vertex's goal offset d = (c - x) + T q~, velocity
  keep v + (alpha/h) d + h g and position x + h v, stored where the vertex
  is predicted more than ``BOUNCE_MARGIN`` above the ground; nearer ones are
  left as they were and flagged for the kernel's own vertex update.

Used for objects without pins or plasticity, in Müller's substep with no
collider but the ground. Arrays must be contiguous.
"""

import functools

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
SUM_COLUMNS = _FIT_TERMS + _MOMENT_TERMS + _QUAD_TERMS


def _lane_loop(body: str) -> str:
    # Runs ``body`` (which reads i and j) for every vertex, 8 lanes wide, then the tail.
    return f"""
    {{
    const int n_full = start + (end - start) / {LANES} * {LANES};
    for (int b = start; b < n_full; b += {LANES}) {{
        #pragma clang loop vectorize(enable)
        for (int j = 0; j < {LANES}; ++j) {{
            const int i = b + j;
            {body}
        }}
    }}
    for (int i = n_full; i < end; ++i) {{
        const int j = i - n_full;
        {body}
    }}
    }}
"""


def _sum_body(part: str) -> str:
    # One pass's lines: "fit" (Σ m, Σ m q, Σ m d, Σ m d qᵀ), "moments" or "quadratic".
    lines = [
        "const C mi = C(M[i]);",
        "const C d0 = C(X[3*i]) - r0, d1 = C(X[3*i+1]) - r1, d2 = C(X[3*i+2]) - r2;",
        "const C m0 = mi*d0, m1 = mi*d1, m2 = mi*d2;",
    ]
    if part != "moments":
        lines += ["const C q0 = C(Q[3*i]), q1 = C(Q[3*i+1]), q2 = C(Q[3*i+2]);"]
    if part == "fit":
        lines += ["acc[0][j] += mi;"]
        lines += [f"acc[{1 + a}][j] += mi*q{a};" for a in range(3)]
        lines += [f"acc[{4 + a}][j] += m{a};" for a in range(3)]
        lines += [f"acc[{7 + 3 * a + b}][j] += m{a}*q{b};" for a in range(3) for b in range(3)]
    elif part == "moments":
        lines += ["const C v0 = C(Vv[3*i]), v1 = C(Vv[3*i+1]), v2 = C(Vv[3*i+2]);"]
        lines += [f"acc[{a}][j] += mi*v{a};" for a in range(3)]
        lines += [
            "acc[3][j] += m1*v2 - m2*v1;",
            "acc[4][j] += m2*v0 - m0*v2;",
            "acc[5][j] += m0*v1 - m1*v0;",
        ]
        pairs = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
        lines += [f"acc[{6 + n}][j] += m{a}*d{b};" for n, (a, b) in enumerate(pairs)]
    else:
        lines += [
            "const C s0 = s*q0*q0, s1 = s*q1*q1, s2 = s*q2*q2;",
            "const C x0 = s*q0*q1, x1 = s*q1*q2, x2 = s*q2*q0;",
        ]
        lines += [f"acc[{3 * a + b}][j] += m{a}*s{b};" for a in range(3) for b in range(3)]
        lines += [f"acc[{9 + 3 * a + b}][j] += m{a}*x{b};" for a in range(3) for b in range(3)]
    return "\n            ".join(lines)


def _sum_pass(part: str, count: int, first_column: int) -> str:
    # One pass over the vertices into its own lane accumulators, reduced into out[first_column ...].
    return f"""
    {{
    C acc[{count}][{LANES}] = {{}};
    {_lane_loop(_sum_body(part))}
    {_reduce(count, first_column)}
    }}"""


def _reduce(count: int, first_column: int) -> str:
    # Lanes added pairwise in a fixed order, into out[first_column ...].
    return f"""
    for (int k = 0; k < {count}; ++k) {{
        const C* a = acc[k];
        out[{first_column} + k] = ((a[0] + a[1]) + (a[2] + a[3])) + ((a[4] + a[5]) + (a[6] + a[7]));
    }}
"""


def _sums_snippet(storage, scalar, moments: bool, quadratic: bool) -> str:
    # Separate passes keep each one's accumulators in registers (the vertices stay in cache).
    k_mom = _FIT_TERMS
    k_quad = k_mom + _MOMENT_TERMS
    passes = _sum_pass("fit", k_mom, 0)
    if moments:
        passes += _sum_pass("moments", _MOMENT_TERMS, k_mom)
    if quadratic:
        passes += f"if (is_quad) {_sum_pass('quadratic', _QUAD_TERMS, k_quad)}"
    return f"""
    typedef {_CTYPE[storage]} S;
    typedef {_CTYPE[scalar]} C;
    const S* X = reinterpret_cast<const S*>(x.data);
    const S* Q = reinterpret_cast<const S*>(vertex_rest.data);
    const S* M = reinterpret_cast<const S*>(vertex_mass.data);
    const S* Vv = reinterpret_cast<const S*>(v.data);
    C* out = reinterpret_cast<C*>(reinterpret_cast<char*>(sums.data) + size_t(row) * sums.strides[0]);
    const C r0 = C(X[3*start]), r1 = C(X[3*start+1]), r2 = C(X[3*start+2]);
    {passes}
    """


def _move_body(ground: bool, quad: bool) -> str:
    # Every load first, every store last (the stores cannot then alias a later load).
    lines = [
        "const S sx0 = X[3*i], sx1 = X[3*i+1], sx2 = X[3*i+2];",
        "const S sv0 = Vv[3*i], sv1 = Vv[3*i+1], sv2 = Vv[3*i+2];",
        "const C x0 = C(sx0), x1 = C(sx1), x2 = C(sx2);",
        "const C q0 = C(Q[3*i]), q1 = C(Q[3*i+1]), q2 = C(Q[3*i+2]);",
    ]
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
    for a in range(3):
        lines.append(f"const C d{a} = (cc{a} - x{a}) + g{a};")
        lines.append(f"const C w{a} = (keep*C(sv{a}) + ah*d{a}) + hg{a};")
        lines.append(f"const C n{a} = x{a} + h*w{a};")
    if ground:
        lines += [
            "const C zw = n2 + org_z;",
            "const C top = zw < C(0) ? -zw : zw;",
            "const bool near = zw - ground < margin*(C(1) + top);",
        ]
    else:
        lines.append("const bool near = false;")
    for a in range(3):
        lines.append(f"X[3*i+{a}] = near ? sx{a} : S(n{a});")
    for a in range(3):
        lines.append(f"Vv[3*i+{a}] = near ? sv{a} : S(w{a});")
    lines += ["F[i] = near ? 1 : 0;", "count[j] += near ? 1 : 0;"]
    return "\n            ".join(lines)


def _move_snippet(storage, scalar, ground: bool, quadratic: bool) -> str:
    loops = _lane_loop(_move_body(ground, False))
    if quadratic:
        loops = f"if (is_quad) {{ {_lane_loop(_move_body(ground, True))} }} else {{ {loops} }}"
    return f"""
    typedef {_CTYPE[storage]} S;
    typedef {_CTYPE[scalar]} C;
    S* __restrict__ X = reinterpret_cast<S*>(x.data);
    S* __restrict__ Vv = reinterpret_cast<S*>(v.data);
    const S* __restrict__ Q = reinterpret_cast<const S*>(vertex_rest.data);
    unsigned char* __restrict__ F = reinterpret_cast<unsigned char*>(near_flag.data);
    C T[3][3], TSq[3][3], TXq[3][3];
    for (int a = 0; a < 3; ++a) for (int b = 0; b < 3; ++b) {{
        T[a][b] = TL.data[a][b]; TSq[a][b] = TS.data[a][b]; TXq[a][b] = TX.data[a][b];
    }}
    const C cc0 = c[0], cc1 = c[1], cc2 = c[2];
    const C hg0 = hg[0], hg1 = hg[1], hg2 = hg[2];
    int count[{LANES}] = {{}};
    {loops}
    int total = 0;
    for (int j = 0; j < {LANES}; ++j) total += count[j];
    return total;
    """


@functools.cache
def lane_funcs(storage, accumulate64: bool, ground: bool, quadratic: bool):
    """Returns ``(lane_sums, lane_move)`` for one storage precision, with or without the ground.

    ``quadratic``: the batch has quadratic objects (their code is compiled out otherwise).

    - ``lane_sums(row, start, end, is_quad, s, x, v, vertex_rest,
      vertex_mass, sums)`` writes an object's sums over vertices start..end
      into ``sums[row]`` (:data:`SUM_COLUMNS` columns, unpacked by
      :func:`read_sums_func`); with the ground, the bounce's moments; the
      quadratic blocks where ``is_quad``;
    - ``lane_move(start, end, is_quad, s, c, TL, TS, TX, keep, ah, hg, h,
      org_z, ground, margin, x, v, vertex_rest, near_flag) -> count`` moves
      every vertex not near the ground and returns how many are (flagged 1 in
      ``near_flag``, untouched).
    """
    scalar = compute_scalar(storage, accumulate64)
    st, t = types_for(storage), types_for(scalar)
    vec3, mat33 = t.vec3, t.mat33

    @wp.func_native(_sums_snippet(storage, scalar, ground, quadratic))
    def lane_sums(
        row: int,
        start: int,
        end: int,
        is_quad: bool,
        s: scalar,
        x: wp.array(dtype=st.vec3),
        v: wp.array(dtype=st.vec3),
        vertex_rest: wp.array(dtype=st.vec3),
        vertex_mass: wp.array(dtype=st.scalar),
        sums: wp.array2d(dtype=scalar),
    ): ...

    @wp.func_native(_move_snippet(storage, scalar, ground, quadratic))
    def lane_move(
        start: int,
        end: int,
        is_quad: bool,
        s: scalar,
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
        near_flag: wp.array(dtype=wp.uint8),
    ) -> int: ...

    return lane_sums, lane_move


@functools.cache
def read_sums_func(scalar, moments: bool, quadratic: bool):
    """Returns ``read_sums(sums, row, is_quad) -> (sum_m, sum_mq, sum_md, apq, apq_sq, apq_x, mv, mdv, mdd)``.

    Terms :func:`lane_funcs` did not sum (the moments without ``moments``,
    the quadratic blocks of a non-quadratic object) are zero.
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
    def read_sums(sums: wp.array2d(dtype=scalar), o: int, is_quad: bool):
        zero = vec3(scalar(0.0))
        mv = zero
        mdv = zero
        mdd = mat33(scalar(0.0))
        if wp.static(moments):
            mv = vec_at(sums, o, k_mom)
            mdv = vec_at(sums, o, k_mom + 3)
            k = k_mom + 6
            d00, d01, d02 = sums[o, k], sums[o, k + 1], sums[o, k + 2]
            d11, d12, d22 = sums[o, k + 3], sums[o, k + 4], sums[o, k + 5]
            mdd = mat33(d00, d01, d02, d01, d11, d12, d02, d12, d22)
        apq_sq = mat33(scalar(0.0))
        apq_x = mat33(scalar(0.0))
        if wp.static(quadratic):
            if is_quad:
                apq_sq = mat_at(sums, o, k_quad)
                apq_x = mat_at(sums, o, k_quad + 9)
        sum_mq = vec_at(sums, o, 1)
        sum_md = vec_at(sums, o, 4)
        return sums[o, 0], sum_mq, sum_md, mat_at(sums, o, 7), apq_sq, apq_x, mv, mdv, mdd

    return read_sums
