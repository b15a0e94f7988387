"""Independent NumPy float64 reference of the shape-matching substep.

Written from the equations of Müller, Heidelberger, Teschner and Gross,
"Meshless deformations based on shape matching" (SIGGRAPH 2005), as the
project specifies them, not from the Warp kernels: plain per-object loops,
``np.linalg.svd`` for the polar decomposition and ``np.linalg.pinv`` for the
rest moments. Nothing here imports ``shapematch_warp``; a scene is described
by :class:`ObjectSpec` records, which the tests turn into a ``ModelBuilder``
scene as well as into a :class:`RefModel`.

One substep of length h, per object (masses m, total M, rest offsets q from
the rest centre of mass):

- c = Σ m x / M; A_pq = Σ m (x - c) qᵀ (quadratic: Ã_pq = Σ m (x - c) q~ᵀ);
- R = rotation of the polar decomposition of A_pq (det R = +1);
- rigid: T = R; linear: A0 = A_pq A_qq⁻¹ and A* the map with det A* = 1
  nearest A0 in the rest-shape metric, argmin tr((A - A0) A_qq (A - A0)ᵀ)
  (A* = R for a rest shape without volume), T = β A* + (1 - β) R;
  quadratic: Ã the weighted least-squares
  fit x - c ≈ Ã (q~ - q̄~) at the current positions, with the linear terms
  fitted first (the quadratic coordinates made orthogonal to the linear ones,
  so that a rest shape on a quadric fits as [I 0 0]), its linear block
  moved by A* - A0 (else Ã = [R 0 0]), T = β Ã + (1 - β) [R 0 0];
- g = T q + c (or T (q~ - q̄~) + c, q̄~ the mass-weighted mean);
- v <- keep v + alpha (g - x) / h + h gravity, x <- x + h v;
- ground plane and pinned vertices (see :func:`step`).

With ``Material(fit="mueller2005")`` the paper's equations as printed:
linear A = A_pq A_qq⁻¹ normalised to A / cbrt(det A) (A = R where det A <=
0.01), quadratic Ã the least-squares fit on the uncentred q~ (linear terms
first), its linear block L replaced by L / cbrt(det L) (else [R 0 0]), and
g = T q~ + c. Clamped pins (``pin="clamp"``, the default) weigh in the sums
above with their mass times λ = 1000 max(M_free / M_pins, I_free / I_pins),
I the second moments about the pins' rest centre (the mass ratio alone for
a single pin); with ``pin="point"`` with their mass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

RIGID, LINEAR, QUADRATIC = "rigid", "linear", "quadratic"

# Relative eigenvalue cut-off of the rest-moment pseudo-inverses: a planar
# rest shape has A_qq of rank 2, the 8 corners of a box Ã_qq of rank 7; the
# missing modes are exactly zero up to round-off (~1e-16 relative).
PINV_RCOND = 1.0e-9
# Quadratic modes (after removing their regression on the linear
# coordinates) with a mass moment below this fraction of the largest linear
# moment are not fitted: small clusters have quadratic modes that barely
# exist, and fitting them amplifies round-off (the project's specification).
QUAD_MOMENT_FLOOR = 1.0e-2
# The mueller2005 fit normalises A by cbrt(det A) only above this determinant.
MUELLER_DET_MIN = 1.0e-2


# ---------------------------------------------------------------------------
# Geometry helpers


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix of a quaternion (x, y, z, w); normalised first."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


def rotation_matrix(rotation) -> np.ndarray:
    """3x3 rotation of None (identity), a 3x3 matrix or a quaternion (x, y, z, w)."""
    if rotation is None:
        return np.eye(3)
    r = np.asarray(rotation, dtype=np.float64)
    return r.copy() if r.shape == (3, 3) else quat_to_matrix(r)


def axis_angle(axis, angle: float) -> np.ndarray:
    """Rotation matrix of ``angle`` [rad] about ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Areas [m²] of the triangles ``faces`` [F, 3] of ``vertices`` [n, 3]."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def lumped_masses(vertices: np.ndarray, faces: np.ndarray | None, total: float) -> np.ndarray:
    """Area-lumped vertex masses [kg]: m_i = M (Σ_{t ∋ i} area_t / 3) / Σ area.

    A point set (no faces) gets equal masses.
    """
    n = len(vertices)
    if faces is None or len(faces) == 0:
        return np.full(n, total / n)
    share = np.zeros(n)
    areas = triangle_areas(vertices, faces)
    for tri, area in zip(np.asarray(faces), areas, strict=True):
        for i in tri:
            share[i] += area / 3.0
    return total * share / share.sum()


def closed_mesh_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume [m³] of a closed mesh by the divergence theorem (sum of tetrahedra)."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return float(np.sum(a * np.cross(b, c)) / 6.0)


def quad_coords(q: np.ndarray, size: float) -> np.ndarray:
    """q~ = [x, y, z, x²/L, y²/L, z²/L, xy/L, yz/L, zx/L] of offsets q [n, 3], L = ``size``."""
    x, y, z = q[:, 0], q[:, 1], q[:, 2]
    return np.column_stack(
        [x, y, z, x * x / size, y * y / size, z * z / size, x * y / size, y * z / size, z * x / size]
    )


def polar_rotation(a: np.ndarray) -> np.ndarray:
    """Proper rotation of the polar decomposition of a 3x3 matrix.

    R = U diag(1, 1, det(U Vᵀ)) Vᵀ from A = U Σ Vᵀ: the rotation closest to
    A (maximising tr(Rᵀ A)); for det A < 0 the direction of the smallest
    singular value is flipped, so that R is never a reflection.
    """
    u, _, vt = np.linalg.svd(a)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return u @ np.diag([1.0, 1.0, d]) @ vt


# ---------------------------------------------------------------------------
# Scene description and the reference model


@dataclass
class ObjectSpec:
    """One object of a test scene, as given to ``ModelBuilder.add_object``.

    Attributes:
        vertices: mesh vertices [m], [n, 3] (unscaled).
        faces: triangles [F, 3] or None (point set).
        material: a ``shapematch_warp.Material`` (read here through its
            attributes model, stiffness, alpha, beta, damping only).
        mass: total mass [kg], or None for ``density`` (or 1 kg).
        density: [kg/m³], times the closed mesh's volume.
        position: translation of the mesh origin [m].
        rotation: None, 3x3 matrix or quaternion (x, y, z, w).
        scale: uniform or per-axis scale, applied first.
        velocity: initial linear velocity [m/s].
        angular_velocity: initial angular velocity about the centre of mass [rad/s].
        pinned: indices of pinned vertices, or None.
        vertex_weights: relative vertex masses instead of area lumping, or None.
    """

    vertices: np.ndarray
    faces: np.ndarray | None
    material: Any
    mass: float | None = None
    density: float | None = None
    position: tuple = (0.0, 0.0, 0.0)
    rotation: Any = None
    scale: Any = 1.0
    velocity: tuple = (0.0, 0.0, 0.0)
    angular_velocity: tuple = (0.0, 0.0, 0.0)
    pinned: Any = None
    vertex_weights: np.ndarray | None = None
    pin: str = "clamp"

    def builder_kwargs(self) -> dict:
        """Keyword arguments of ``ModelBuilder.add_object`` after (vertices, faces, material)."""
        return {
            "mass": self.mass,
            "density": self.density,
            "position": self.position,
            "rotation": self.rotation,
            "scale": self.scale,
            "velocity": self.velocity,
            "angular_velocity": self.angular_velocity,
            "pinned": self.pinned,
            "pin": self.pin,
            "vertex_weights": self.vertex_weights,
        }


@dataclass
class RefObject:
    """Rest data of one object (float64).

    Attributes:
        model: ``"rigid"``, ``"linear"`` or ``"quadratic"``.
        q: rest offsets from the rest centre of mass [m], [n, 3].
        m: vertex masses [kg], [n].
        com: rest centre of mass in mesh coordinates (scaled) [m].
        size: RMS rest radius L = sqrt(Σ m |q|² / M) [m].
        aqq: Σ w (q - q̄)(q - q̄)ᵀ [kg m²], [3, 3]; aqq_inv its pseudo-inverse.
        beta, stiffness, alpha, damping: material parameters (stiffness or alpha is None).
        pinned: boolean mask of pinned vertices, [n].
        x0, v0: initial positions [m] and velocities [m/s], [n, 3].
        fit: ``"conservative"`` or ``"mueller2005"``.
        w: the fit weights [kg]: the masses, clamped pins' times their λ, [n].
        qbar: Σ w q / Σ w, the rest centre of the fit weights [m], [3].
    """

    model: str
    q: np.ndarray
    m: np.ndarray
    com: np.ndarray
    size: float
    aqq: np.ndarray
    aqq_inv: np.ndarray
    beta: float
    stiffness: float | None
    alpha: float | None
    damping: float
    pinned: np.ndarray
    x0: np.ndarray
    v0: np.ndarray
    fit: str = "conservative"
    w: np.ndarray | None = None
    qbar: np.ndarray | None = None

    @property
    def mass(self) -> float:
        """Total mass [kg]."""
        return float(self.m.sum())

    def step_alpha(self, h: float) -> float:
        """Per-substep alpha at substep length h: min(1, k h²) or the raw alpha."""
        return float(self.alpha) if self.alpha is not None else min(1.0, self.stiffness * h * h)


@dataclass
class RefModel:
    """A batch of :class:`RefObject` with flat vertex arrays (CSR offsets ``start``)."""

    objects: list[RefObject]
    gravity: np.ndarray
    ground: tuple[float, float, float] | None  # (height, restitution, friction)
    start: np.ndarray = field(init=False)

    def __post_init__(self):
        counts = [len(o.q) for o in self.objects]
        self.start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    @property
    def object_count(self) -> int:
        """Number of objects."""
        return len(self.objects)

    def slice(self, k: int) -> slice:
        """Vertex range of object k in the flat arrays."""
        return slice(int(self.start[k]), int(self.start[k + 1]))

    def initial_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Flat initial positions [m] and velocities [m/s], [V, 3]."""
        return np.concatenate([o.x0 for o in self.objects]), np.concatenate([o.v0 for o in self.objects])

    def bounce_speed(self, h: float) -> float:
        """Normal speed [m/s] at or below which a ground contact does not bounce: 2 |g| h."""
        return 2.0 * float(np.linalg.norm(self.gravity)) * h


def _pinv(a: np.ndarray) -> np.ndarray:
    return np.linalg.pinv(a, rcond=PINV_RCOND, hermitian=True)


def ref_object(spec: ObjectSpec) -> RefObject:
    """Rest data and initial state of one object, from its spec."""
    mat = spec.material
    scale = np.broadcast_to(np.asarray(spec.scale, dtype=np.float64), (3,))
    verts = np.asarray(spec.vertices, dtype=np.float64) * scale
    faces = None if spec.faces is None else np.asarray(spec.faces)
    if spec.density is not None:
        total = spec.density * closed_mesh_volume(verts, faces)
    else:
        total = 1.0 if spec.mass is None else float(spec.mass)
    if spec.vertex_weights is not None:
        w = np.asarray(spec.vertex_weights, dtype=np.float64)
        m = total * w / w.sum()
    else:
        m = lumped_masses(verts, faces, total)
    com = m @ verts / total
    q = verts - com
    size = math.sqrt(float(m @ np.sum(q * q, axis=1)) / total)
    quad_coords(q, size)
    pinned = np.zeros(len(q), dtype=bool)
    if spec.pinned is not None:
        pinned[np.asarray(spec.pinned, dtype=np.int64)] = True
    w, qbar = m, np.zeros(3)
    if spec.pin == "clamp" and pinned.any() and not pinned.all():
        qp = m[pinned] @ q[pinned] / m[pinned].sum()
        second = m * np.sum((q - qp) ** 2, axis=1)
        lam = m[~pinned].sum() / m[pinned].sum()
        if second[pinned].sum() > 1e-12 * second.sum():
            lam = max(lam, second[~pinned].sum() / second[pinned].sum())
        w = np.where(pinned, m * 1000.0 * max(lam, 1.0), m)
        qbar = w @ q / w.sum()
    qw = q - qbar
    rot = rotation_matrix(spec.rotation)
    rq = q @ rot.T
    x0 = np.asarray(spec.position, dtype=np.float64) + rot @ com + rq
    v0 = np.asarray(spec.velocity, dtype=np.float64) + np.cross(np.asarray(spec.angular_velocity, float), rq)
    return RefObject(
        model=mat.model,
        q=q,
        m=m,
        com=com,
        size=size,
        aqq=np.einsum("i,ij,ik->jk", w, qw, qw),
        aqq_inv=_pinv(np.einsum("i,ij,ik->jk", w, qw, qw)),
        beta=float(mat.beta),
        stiffness=None if mat.stiffness is None else float(mat.stiffness),
        alpha=None if mat.alpha is None else float(mat.alpha),
        damping=float(mat.damping),
        pinned=pinned,
        x0=x0,
        v0=v0,
        fit=getattr(mat, "fit", "conservative"),
        w=w,
        qbar=qbar,
    )


def ref_model(specs: list[ObjectSpec], gravity=(0.0, 0.0, -9.81), ground=None) -> RefModel:
    """The reference batch of ``specs``; ``ground`` is None or (height, restitution, friction)."""
    return RefModel([ref_object(s) for s in specs], np.asarray(gravity, dtype=np.float64), ground)


# ---------------------------------------------------------------------------
# The substep


@dataclass
class StepResult:
    """Intermediate and final results of one reference substep.

    Attributes:
        centroid: [O, 3] centres of mass [m].
        apq: [O, 3, 9] A_pq in the 3x3 block (rigid, linear) or Ã_pq (quadratic).
        rotation: [O, 3, 3] polar rotations.
        transform: [O, 3, 9] goal maps (3x3 block, zero elsewhere, for rigid and linear).
        goal: [V, 3] goal positions [m].
        x, v: [V, 3] positions [m] and velocities [m/s] after the substep.
    """

    centroid: np.ndarray
    apq: np.ndarray
    rotation: np.ndarray
    transform: np.ndarray
    goal: np.ndarray
    x: np.ndarray
    v: np.ndarray


def goal_map(obj: RefObject, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Centroid, A_pq (3x9), R and T (3x9) of one object at positions x [n, 3]."""
    w, q = obj.w, obj.q - obj.qbar
    # The centroid and the offsets from it in extended precision (80-bit on
    # x86): otherwise the reference's own rounding of c, eps |c|, would be in
    # every offset of an object far from the origin.
    xl = x.astype(np.longdouble)
    cl = w.astype(np.longdouble) @ xl / np.longdouble(w.sum())
    c, d = cl.astype(np.float64), (xl - cl).astype(np.float64)
    apq = np.zeros((3, 9))
    transform = np.zeros((3, 9))
    apq3 = np.einsum("i,ij,ik->jk", w, d, q)
    rot = polar_rotation(apq3)
    paper = obj.fit == "mueller2005"
    if obj.model == RIGID:
        apq[:, :3] = apq3
        transform[:, :3] = rot
    elif obj.model == LINEAR:
        apq[:, :3] = apq3
        a0 = apq3 @ obj.aqq_inv
        if paper:
            det = np.linalg.det(a0)
            a = a0 / np.cbrt(det) if det > MUELLER_DET_MIN else rot
        else:
            a = nearest_volume_preserving(a0, obj.aqq)
            a = rot if a is None else a
        transform[:, :3] = obj.beta * a + (1.0 - obj.beta) * rot
    elif obj.model == QUADRATIC:
        qt = quad_coords(obj.q, obj.size)
        apq = np.einsum("i,ij,ik->jk", w, d, qt)
        rot9 = np.zeros((3, 9))
        rot9[:, :3] = rot
        if paper:
            a = quadratic_fit(d, qt, w)
            det = np.linalg.det(a[:, :3])
            if det > MUELLER_DET_MIN:
                a[:, :3] /= np.cbrt(det)
            else:
                a = rot9.copy()
        else:
            a = quadratic_fit(d, qt - w @ qt / w.sum(), w)
            a0 = apq3 @ obj.aqq_inv
            a_star = nearest_volume_preserving(a0, obj.aqq)
            if a_star is not None:
                a[:, :3] += a_star - a0
            else:
                a = rot9.copy()
        transform = obj.beta * a + (1.0 - obj.beta) * rot9
    else:
        raise ValueError(f"unknown model {obj.model!r}")
    return c, apq, rot, transform


def nearest_volume_preserving(a0: np.ndarray, aqq: np.ndarray) -> np.ndarray | None:
    """argmin over det A = 1 of tr((A - a0) aqq (A - a0)ᵀ); None if aqq has no volume (rank < 3).

    With F = aqq^½ and B = A F it is the Frobenius-nearest B to B0 = a0 F with
    det B = det F: B = U diag(s') Vᵀ for the SVD of B0 (signs chosen so that
    det(U Vᵀ) = +1), where every stationary point has s'ᵢ (s'ᵢ - sᵢ) = mu. They
    are found by scanning t = s'₃ (the smallest) over a fine logarithmic grid
    for sign changes of log det - 0, each refined by bisection; the one
    nearest B0 is returned.
    """
    lam, vec = np.linalg.eigh(aqq)
    if not lam[-1] > 0 or lam[0] <= PINV_RCOND * lam[-1]:
        return None
    f = (vec * np.sqrt(lam)) @ vec.T
    # Scaled so that the target determinant is 1.
    k = np.cbrt(np.linalg.det(f))
    u, s, vt = np.linalg.svd(a0 @ f / k)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        u[:, -1], s[-1] = -u[:, -1], -s[-1]

    def values(t):
        mu = t * (t - s[2])
        return np.array([0.5 * (s[0] + np.sqrt(np.maximum(s[0] ** 2 + 4 * mu, 0.0))),
                         0.5 * (s[1] + np.sqrt(np.maximum(s[1] ** 2 + 4 * mu, 0.0))), t])  # fmt: skip

    def g(t):
        return np.log(values(t)).sum(axis=0)

    grid = np.geomspace(1e-12, 1e6 * max(1.0, abs(s).max()), 4001)
    gs = g(grid)
    best = None
    for i in np.flatnonzero(np.sign(gs[:-1]) != np.sign(gs[1:])):
        lo, hi = grid[i], grid[i + 1]
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if (g(mid) > 0) == (gs[i] > 0) else (lo, mid)
        sp = values(0.5 * (lo + hi))
        if best is None or np.sum((sp - s) ** 2) < np.sum((best - s) ** 2):
            best = sp
    return (u * best) @ vt @ np.linalg.inv(f) * k


def quadratic_fit(d: np.ndarray, qc: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Weighted least squares d ≈ Ã qc [3, 9], linear terms first.

    The quadratic columns of the design matrix are replaced by their
    residuals after regression on the linear columns; the two blocks are
    then fitted separately (minimum norm within each), and the result is
    mapped back to the original coordinates.
    """
    sw = np.sqrt(m)[:, None]
    lin, quad = qc[:, :3] * sw, qc[:, 3:] * sw
    b = np.linalg.lstsq(lin, quad, rcond=PINV_RCOND)[0]  # quad ≈ lin @ b
    resid = quad - lin @ b
    dw = d * sw
    a_lin = np.linalg.lstsq(lin, dw, rcond=PINV_RCOND)[0].T
    # Singular values of the weighted design are square roots of the moments.
    u, sv, vt = np.linalg.svd(resid, full_matrices=False)
    floor = math.sqrt(QUAD_MOMENT_FLOOR) * np.linalg.svd(lin, compute_uv=False)[0]
    floor = max(floor, PINV_RCOND * sv[0])
    inv = np.where(sv > floor, 1.0 / np.where(sv > floor, sv, 1.0), 0.0)
    a_quad = ((vt.T * inv) @ (u.T @ dw)).T
    return np.concatenate([a_lin - a_quad @ b.T, a_quad], axis=1)


def goals(obj: RefObject, c: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Goal positions g = T (q - q̄) + c; quadratic: T (q~ - q̄~) + c, or for mueller2005 with uncentred
    quadratic terms, [n, 3]."""
    if obj.model == QUADRATIC:
        qt = quad_coords(obj.q, obj.size)
        if obj.fit == "mueller2005":
            qt[:, :3] -= obj.qbar
            return qt @ transform.T + c
        return (qt - obj.w @ qt / obj.w.sum()) @ transform.T + c
    return (obj.q - obj.qbar) @ transform[:, :3].T + c


def inertia_about(m: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Inertia tensor Σ m (|r|² E - r rᵀ) [kg m²] of point masses ``m`` at offsets ``r`` from a point."""
    return (
        m[:, None, None] * ((r * r).sum(axis=1)[:, None, None] * np.eye(3) - r[:, :, None] * r[:, None, :])
    ).sum(axis=0)


def vertex_bounce_speeds(
    obj: RefObject, x: np.ndarray, v: np.ndarray, keep: float, bounce_speed: float
) -> np.ndarray:
    """Per vertex: ``bounce_speed`` where the object's rigid motion there is faster, else inf (no bounce).

    The rigid motion is the object's at the start of the substep, keep (V + W x (x - c)): c its centre
    of mass, V its velocity, W = I⁻¹ L (I about c, regularised by 1e-6 of its trace).
    """
    m = obj.m
    c = m @ x / m.sum()
    V = m @ v / m.sum()
    r = x - c
    L = (m[:, None] * np.cross(r, v - V)).sum(axis=0)
    inertia = inertia_about(m, r)
    inertia += 1.0e-6 * np.trace(inertia) * np.eye(3)
    W = np.linalg.solve(inertia, L)
    rigid = np.linalg.norm(keep * (V + np.cross(W, r)), axis=1)
    return np.where(rigid > bounce_speed, bounce_speed, np.inf)


def ground_response(
    x: np.ndarray, v: np.ndarray, ground: tuple[float, float, float], bounce_speed, h: float
) -> tuple[np.ndarray, np.ndarray]:
    """Ground plane z = height after the update, vertex by vertex.

    Below the plane (depth d = height - z > 0): pushed up to the plane. The
    tangential velocity loses up to friction x d / h (Coulomb: the push is a
    normal velocity change of d / h), never reversing, and the position
    follows the change: x += h (v_t' - v_t). Moving into the plane (v_z < 0):
    the normal velocity is reflected with restitution e, or zeroed when
    |v_z| <= bounce speed (a scalar, or one per vertex, see :func:`vertex_bounce_speeds`).
    """
    height, restitution, friction = ground
    x, v = x.copy(), v.copy()
    bounce_speed = np.broadcast_to(bounce_speed, len(x))
    for i in range(len(x)):
        depth = height - x[i, 2]
        if depth <= 0.0:
            continue
        vt = v[i, :2].copy()
        lt = math.hypot(vt[0], vt[1])
        vt_new = vt * max(0.0, 1.0 - friction * depth / (h * lt)) if lt > 0.0 else np.zeros(2)
        x[i, :2] += h * (vt_new - vt)
        x[i, 2] = height
        vz = v[i, 2]
        if vz < 0.0:
            vz = -restitution * vz if -vz > bounce_speed[i] else 0.0
        v[i] = (vt_new[0], vt_new[1], vz)
    return x, v


def step(ref: RefModel, x: np.ndarray, v: np.ndarray, h: float) -> StepResult:
    """One substep of length h [s] of the whole batch from flat x, v [V, 3]."""
    x = np.asarray(x, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    n_obj = ref.object_count
    out = StepResult(
        centroid=np.zeros((n_obj, 3)),
        apq=np.zeros((n_obj, 3, 9)),
        rotation=np.zeros((n_obj, 3, 3)),
        transform=np.zeros((n_obj, 3, 9)),
        goal=np.zeros_like(x),
        x=x.copy(),
        v=v.copy(),
    )
    for k, obj in enumerate(ref.objects):
        sl = ref.slice(k)
        xk, vk = x[sl], v[sl]
        c, apq, rot, transform = goal_map(obj, xk)
        g = goals(obj, c, transform)
        alpha = obj.step_alpha(h)
        keep = math.exp(-obj.damping * h)
        vn = keep * vk + alpha * (g - xk) / h + h * ref.gravity
        xn = xk + h * vn
        if ref.ground is not None:
            xn, vn = ground_response(
                xn, vn, ref.ground, vertex_bounce_speeds(obj, xk, vk, keep, ref.bounce_speed(h)), h
            )
        xn[obj.pinned] = xk[obj.pinned]
        vn[obj.pinned] = 0.0
        out.centroid[k], out.apq[k], out.rotation[k], out.transform[k] = c, apq, rot, transform
        out.goal[sl], out.x[sl], out.v[sl] = g, xn, vn
    return out


def trajectory(
    ref: RefModel, x: np.ndarray, v: np.ndarray, h: float, n: int
) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities after n substeps of length h [s] from x, v."""
    for _ in range(n):
        r = step(ref, x, v, h)
        x, v = r.x, r.v
    return x, v
