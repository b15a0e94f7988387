"""Cluster layouts form one whole: every vertex covered, every group solid, the groups linked.

Two groups are linked when they share at least 3 vertices that are not
collinear, so that they are coupled rigidly, not hinged; the graph of links
over an object's groups must be connected, whatever the mesh and the
requested count, cell or overlap (``rest_shape._cluster_groups``). Layouts
that were linked before this guarantee stay exactly as they were.
"""

import functools
import itertools

import numpy as np
import pytest
import warp as wp

from shapematch_warp import Material, ModelBuilder, Solver
from shapematch_warp.builder import Clusters
from shapematch_warp.meshes import make_primitive
from shapematch_warp.rest_shape import _is_solid, rest_shape

wp.config.log_level = wp.LOG_WARNING

# The test's own collinearity threshold: the second eigenvalue of the shared
# vertices' scatter over the first (the layout's test, on matrix invariants,
# is stricter than 3.3e-7).
LINK_TOL = 1e-7

MESHES = {
    "box8": dict(kind="box", subdivisions=1),
    "bar98": dict(kind="box", extents=[3, 0.3, 0.3], subdivisions=4),
    "ico42": dict(kind="icosphere", subdivisions=1),
    "ico642": dict(kind="icosphere", subdivisions=3),
    "ico2562": dict(kind="icosphere", subdivisions=4),
    "ico10242": dict(kind="icosphere", subdivisions=5),
    "torus": dict(kind="torus"),
    "plate8": dict(kind="box", extents=[1, 1, 0.05]),
    "plate": dict(kind="box", extents=[1, 1, 0.05], subdivisions=[16, 16, 1]),
}


@functools.cache
def mesh(name):
    params = dict(MESHES[name])
    return make_primitive(params.pop("kind"), **params)


COUNTS = [c for n in (1, 2, 3, 5, 8, 16, 32, 64) for c in ((n, 1, 1), (n, n, 1), (n, n, n))]
CELLS = (0.02, 0.05, 0.1, 0.3)  # [m]
OVERLAPS = (0.0, 0.25, 0.5, 1.0)


def _slow(n, clusters):
    """True for the layouts of the matrix left to the slow run: many groups on large meshes."""
    c = clusters.count
    if c is None:  # cells of CELLS [m] on meshes about 1 m across
        return n > 100 and (
            clusters.cell < 0.1 or (n > 1000 and (clusters.cell < 0.3 or clusters.overlap == 1.0))
        )
    if n <= 100 or c[1] == c[2] == 1:
        return False
    if n <= 1000:
        return (max(c) > 16 and not (clusters.overlap == 0.5 and c == (64, 64, 1))) or (
            clusters.overlap == 1.0 and c[2] > 8
        )
    if n <= 3000:
        return max(c) > 8 or (clusters.overlap == 1.0 and c[2] > 1)
    return max(c) > 5 or (c[2] > 1 and max(c) > 3) or (clusters.overlap == 1.0 and c[1] > 1)


def _layouts(name, overlap, slow):
    """The cluster specs of the matrix for one mesh and overlap: the default run's, or the slow rest."""
    n = len(mesh(name).vertices)
    specs = [Clusters(count=c, overlap=overlap) for c in COUNTS] + [
        Clusters(cell=c, overlap=overlap) for c in CELLS
    ]
    return [s for s in specs if _slow(n, s) == slow]


def _sharing_pairs(groups):
    """Pairs (a, b) of groups that share at least one vertex."""
    gid = np.concatenate([np.full(len(g), k) for k, g in enumerate(groups)])
    vid = np.concatenate(groups)
    order = np.lexsort((gid, vid))
    gid, vid = gid[order], vid[order]
    pairs = []
    for s in range(1, len(vid)):
        same = np.flatnonzero(vid[s:] == vid[:-s])
        if not len(same):
            break
        pairs.append(np.stack([gid[same], gid[same + s]], axis=1))
    return np.unique(np.concatenate(pairs), axis=0) if pairs else np.zeros((0, 2), int)


def _linked(rest, a, b):
    shared = np.intersect1d(a, b)
    if len(shared) < 3:
        return False
    q = rest[shared] - rest[shared].mean(axis=0)
    lam = np.linalg.eigvalsh(q.T @ q)
    return bool(lam[1] > LINK_TOL * lam[2])


def link_components(rest, groups):
    """The number of connected components of the groups' link graph (union-find over sharing pairs)."""
    parent = list(range(len(groups)))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    components = len(groups)
    for a, b in _sharing_pairs(groups).tolist():
        ra, rb = find(a), find(b)
        if ra != rb and _linked(rest, groups[a], groups[b]):
            parent[max(ra, rb)] = min(ra, rb)
            components -= 1
    return components


def check_layout(name, clusters):
    m = mesh(name)
    shape = rest_shape(m.vertices, m.faces, None, clusters)
    n = len(m.vertices)
    groups = [np.arange(n) if g.members is None else g.members for g in shape.groups]
    where = f"{name} {clusters}"
    assert np.bincount(np.concatenate(groups), minlength=n).min() >= 1, f"{where}: a vertex in no group"
    for g in groups:
        assert _is_solid(shape.rest, shape.weights, g), f"{where}: a group of {len(g)} vertices is not solid"
    assert link_components(shape.rest, groups) == 1, f"{where}: the groups do not form one whole"
    return groups


@pytest.mark.parametrize("overlap", OVERLAPS)
@pytest.mark.parametrize("name", list(MESHES))
def test_every_layout_is_one_solid_linked_whole(name, overlap):
    for clusters in _layouts(name, overlap, slow=False):
        check_layout(name, clusters)


@pytest.mark.slow
@pytest.mark.parametrize("overlap", OVERLAPS)
@pytest.mark.parametrize("name", [m for m in MESHES if len(mesh(m).vertices) > 100])
def test_every_large_layout_is_one_solid_linked_whole(name, overlap):
    for clusters in _layouts(name, overlap, slow=True):
        check_layout(name, clusters)


def test_bar_with_more_cells_than_vertex_layers_is_linked():
    # 8 cells along a bar of 5 vertex planes: the regions left after merging
    # the flat ones share no vertex; they now grow towards each other.
    groups = check_layout("bar98", Clusters(count=(8, 1, 1)))
    assert len(groups) == 2
    x = mesh("bar98").vertices[:, 0]
    shared = np.intersect1d(*groups)
    assert len(np.unique(x[shared])) == 2  # two whole planes: rigidly coupled


def test_pieces_and_point_sets_are_linked_too():
    # A mesh in two pieces far apart (no mesh edge joins them), and the same vertices without faces.
    box = mesh("bar98")
    v = np.concatenate([box.vertices, box.vertices + np.array([5.0, 1.0, 0.0])])
    f = np.concatenate([box.faces, box.faces + len(box.vertices)])
    for faces in (f, np.zeros((0, 3), np.int32)):
        for clusters in (Clusters(count=(16, 1, 1)), Clusters(count=(8, 4, 1), overlap=0.0)):
            shape = rest_shape(v, faces, None, clusters)
            groups = [g.members for g in shape.groups]
            assert len(groups) > 1
            assert link_components(shape.rest, groups) == 1, clusters


def _legacy_layout(rest, w, spec):
    """The layout before links were guaranteed: grid regions, flat ones merged into the nearest."""
    lo, hi = rest.min(axis=0), rest.max(axis=0)
    extent = hi - lo
    if spec.count is not None:
        counts = np.array(spec.count)
    else:
        counts = np.maximum(1, np.ceil(extent / spec.cell - 1e-9)).astype(int)
    width = np.where(extent > 0, extent / counts, 1.0)
    cell = np.clip(np.floor((rest - lo) / width).astype(int), 0, counts - 1)
    regions = []
    for idx in np.ndindex(*counts):
        idx = np.array(idx)
        a = lo + (idx - spec.overlap) * width
        b = lo + (idx + 1 + spec.overlap) * width
        inside = np.all((rest >= a - 1e-9 * width) & (rest <= b + 1e-9 * width), axis=1)
        inside |= np.all(cell == idx, axis=1)
        if inside.any():
            regions.append(np.flatnonzero(inside))
    while len(regions) > 1:
        bad = [k for k, m in enumerate(regions) if not _is_solid(rest, w, m)]
        if not bad:
            break
        k = bad[0]
        centers = np.array([rest[m].mean(axis=0) for m in regions])
        d = np.linalg.norm(centers - centers[k], axis=1)
        d[k] = np.inf
        j = int(np.argmin(d))
        regions[j] = np.union1d(regions[j], regions[k])
        del regions[k]
    return list({m.tobytes(): m for m in regions}.values())


# Counts up to 8 per axis, fewer than 512 cells: the old layout's loops are slow beyond.
LEGACY_COUNTS = [
    (n, k, j) for n in (1, 2, 3, 5, 8) for k, j in ((1, 1), (n, 1), (n, n), (2, 1)) if n * k * j < 512
]


def test_layouts_that_were_linked_stay_as_they_were():
    kept = grown = 0
    for name in ("box8", "bar98", "ico42", "ico642", "torus", "plate"):
        m = mesh(name)
        for c, overlap in itertools.product(LEGACY_COUNTS, (0.0, 0.5, 1.0)):
            clusters = Clusters(count=c, overlap=overlap)
            shape = rest_shape(m.vertices, m.faces, None, clusters)
            new = [np.arange(len(m.vertices)) if g.members is None else g.members for g in shape.groups]
            old = _legacy_layout(shape.rest, shape.weights, clusters)
            if link_components(shape.rest, old) == 1:
                kept += 1
                assert len(new) == len(old), (name, clusters)
                for a, b in zip(new, old, strict=True):
                    np.testing.assert_array_equal(a, b)
            else:
                grown += 1
                # Groups only grow: each old one is in a new one.
                for b in old:
                    assert any(np.isin(b, a).all() for a in new), (name, clusters)
    assert kept > 100 and grown > 10, (kept, grown)


# ---------------------------------------------------------------------------
# Dynamics: hanging from one end and dropped on the ground, 3 s at 60 fps x 8 substeps.

H = 1.0 / 480.0
FRAMES, SUBSTEPS = 180, 8
# Stiff enough [1/s²] that an object held together stays well under the
# limit (a layout of many small clusters is soft); one that falls apart
# stretches without bound at any stiffness.
STIFFNESS = 2.0e5
STRETCH_LIMIT = 1.5

DEFAULT_CASES = (
    [("bar98", (n, 1, 1)) for n in (1, 2, 3, 5, 8, 16, 32)]
    + [("ico642", (n, n, n)) for n in (2, 4, 8)]
    + [("plate", (n, n, 1)) for n in (8, 16)]
)
SLOW_CASES = (
    [("bar98", (n, 1, 1)) for n in (64,)]
    + [("bar98", (n, n, n)) for n in (2, 4)]
    + [("torus", (n, n, 1)) for n in (4, 8)]
    + [("torus", (n, n, n)) for n in (4,)]
    + [("ico2562", (n, n, n)) for n in (4, 8)]
)


def _edges(m):
    e = np.concatenate([m.faces[:, [0, 1]], m.faces[:, [1, 2]], m.faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def worst_stretch(cases, model_name, overlap=0.5):
    """Largest edge length over rest length of each case, hanging and dropped, over 3 s; and the bars' ends.

    Hanging: the vertices within 10% of the x extent of the -x end are
    pinned (clamped). Dropped: its lowest vertex 0.3 m above the ground.
    Every mesh edge counts.
    """
    b = ModelBuilder()
    b.set_ground(0.0, 0.2, 0.5)
    objects = []
    for mode, (name, count) in itertools.product(("hang", "drop"), cases):
        m = mesh(name)
        v = m.vertices
        x = v[:, 0]
        pinned = x <= x.min() + 0.1 * np.ptp(x) if mode == "hang" else np.zeros(len(v), bool)
        b.add_object(
            v, m.faces, Material(model=model_name, stiffness=STIFFNESS, beta=0.5, damping=2.0),
            position=(4.0 * len(objects), 0.0, 10.0 if mode == "hang" else 0.3 - v[:, 2].min()),
            pinned=np.flatnonzero(pinned) if mode == "hang" else None,
            clusters=Clusters(count=count, overlap=overlap),
        )  # fmt: skip
        e = _edges(m)
        objects.append((mode, name, count, e, np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)))
    model = b.finalize("cpu", "float32")
    state, solver, contacts = model.state(), Solver(model, H), model.contacts()
    starts = model.host_object_vertex_start
    worst = np.ones(len(objects))
    for _ in range(FRAMES):
        solver.advance(state, SUBSTEPS, contacts)
        x = state.positions()
        for k, (*_, e, rest_length) in enumerate(objects):
            xk = x[starts[k] : starts[k + 1]]
            stretch = np.linalg.norm(xk[e[:, 0]] - xk[e[:, 1]], axis=1) / rest_length
            worst[k] = max(worst[k], stretch.max())
    x = state.positions()
    ends = {}
    for k, (mode, name, count, *_) in enumerate(objects):
        if mode == "hang" and name == "bar98":
            v = mesh(name).vertices
            ends[count] = 10.0 - x[starts[k] : starts[k + 1]][v[:, 0] == v[:, 0].max(), 2].mean()
    return [(mode, name, count, s) for (mode, name, count, *_), s in zip(objects, worst, strict=True)], ends


def _assert_held_together(results):
    over = [(mode, name, count, round(s, 3)) for mode, name, count, s in results if s > STRETCH_LIMIT]
    assert not over, over


@pytest.mark.parametrize("model_name", ["linear", "quadratic"])
def test_hanging_and_dropped_layouts_hold_together(model_name):
    results, ends = worst_stretch(DEFAULT_CASES, model_name)
    _assert_held_together(results)
    # The 3 m bar of 5 vertex planes in 8 cells fell apart (its free end
    # 9.7 m down after 3 s); held together and clamped it sags by millimetres.
    assert ends[(8, 1, 1)] < 0.05 * 3.0, ends


@pytest.mark.slow
@pytest.mark.parametrize("overlap", [0.0, 1.0])
@pytest.mark.parametrize("model_name", ["linear", "quadratic"])
def test_more_hanging_and_dropped_layouts_hold_together(model_name, overlap):
    results, _ = worst_stretch(SLOW_CASES + DEFAULT_CASES[:7], model_name, overlap)
    _assert_held_together(results)
