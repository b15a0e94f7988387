"""A scene gets only the code it needs: features it does not use are compiled out.

The Solver picks a step-kernel variant from the model's flags (ground, pins,
clusters, plasticity, quadratic objects). These tests read the C++ that Warp
generated for the variant (from the kernel cache, next to the compiled
binary) and check that a feature-free scene's kernel contains none of the
feature code, while a scene that uses every feature has all of it (so that a
change in Warp's code generation fails here instead of passing vacuously).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import warp as wp

from shapematch_warp import Material, ModelBuilder, Solver
from shapematch_warp.builder import Clusters, Plasticity
from shapematch_warp.meshes import make_primitive

BOX = make_primitive("box", extents=[0.6, 0.4, 0.3], subdivisions=[3, 2, 2])

# Generated-code signatures of each feature, with Python comments stripped
# (Warp copies every source line, `if wp.static(f.ground):` included, into
# `//` comments). Kernel arguments are always declared; what matters is
# whether the body reads them or calls the feature's functions.
FEATURE_CODE = {
    "ground": [r"ground_response_func__locals__ground_\d+\("],
    "colliders": [r"collider_distance_func__locals__distance_\d+\("],
    "collisions": [r"wp::array_store\(var_object_lower\b"],
    "pins": [r"wp::address\(var_vertex_pinned\b"],
    "clusters": [r"wp::address\(var_group_members\b", r"wp::address\(var_vertex_goal_sum\b"],
    # (not wp::inverse: the volume-preserving fit's fast path inverts a 3x3 too)
    "plasticity": [r"quad_lift_\d+\(", r"wp::address\(var_group_plastic_out\b"],
    "quadratic": [r"squares_\d+\(", r"cross_terms_\d+\("],
    "diagnostics": [r"wp::array_store\(var_diag_\w+"],
    "sleep": [r"wp::address\(var_asleep_in\b"],
}


def substep_source(solver) -> str:
    """The generated C++ of every kernel a substep of ``solver`` launches."""
    return "".join(kernel_source(k) for k in solver.substep_kernels)


def kernel_source(kernel) -> str:
    """The C++ source Warp generated for ``kernel``'s module, without comments."""
    module = kernel.module
    wp.load_module(module, device="cpu")
    text = None
    for ex in module.execs.values():
        binary = getattr(ex, "binary_path", None)
        if binary:
            sources = sorted(Path(binary).parent.glob("*.cpp"))
            if sources:
                text = sources[0].read_text()
                break
    if text is None:
        # Not in the cache (e.g. a cache that keeps binaries only): generate it.
        text = module._run_codegen(module.resolve_options(wp.config), True)[0]
    return re.sub(r"//[^\n]*", "", text)


def present(source: str) -> dict[str, list[str]]:
    """Per feature, the signatures of FEATURE_CODE found in ``source``."""
    return {f: [p for p in pats if re.search(p, source)] for f, pats in FEATURE_CODE.items()}


def _solver(builder: ModelBuilder, **kwargs) -> Solver:
    return Solver(builder.finalize(device="cpu", precision="float32"), 1.0 / 480, threads=1, **kwargs)


@pytest.fixture(scope="module")
def bare_source():
    b = ModelBuilder()
    b.add_object(BOX.vertices, BOX.faces, Material("linear"))
    b.add_object(BOX.vertices, BOX.faces, Material("rigid"), position=(2.0, 0.0, 0.0))
    solver = _solver(b)
    f = solver.features
    assert not (f.ground or f.pins or f.clusters or f.plasticity or f.quadratic or f.diagnostics)
    assert not (f.colliders or f.collisions or f.sleep)
    yield substep_source(solver)
    solver.close()


@pytest.fixture(scope="module")
def full_source():
    b = ModelBuilder()
    b.set_ground()
    b.add_plane((0.0, 0.0, -1.0), (0.0, 0.3, 1.0))
    b.set_collisions()
    b.set_sleep()
    top = np.flatnonzero(BOX.vertices[:, 2] > 0.149)
    b.add_object(
        BOX.vertices,
        BOX.faces,
        Material("quadratic"),
        pinned=top,
        clusters=Clusters(count=(2, 1, 1)),
        plasticity=Plasticity(),
    )
    solver = _solver(b, diagnostics=True)
    f = solver.features
    assert f.ground and f.pins and f.clusters and f.plasticity and f.quadratic and f.diagnostics
    assert f.colliders and f.collisions and f.sleep
    yield substep_source(solver)
    solver.close()


def test_feature_free_kernel_has_no_feature_code(bare_source):
    """No ground or collider response, contact outputs, pins, cluster loop, plastic update,
    quadratic terms, diagnostics or sleep."""
    found = {f: p for f, p in present(bare_source).items() if p}
    assert not found, f"feature code in the feature-free kernel: {found}"


def test_full_feature_kernel_has_all_feature_code(full_source):
    """Every signature is found where every feature is on: the patterns still match Warp's codegen."""
    missing = {
        f: sorted(set(pats) - set(p))
        for (f, pats), p in zip(FEATURE_CODE.items(), present(full_source).values(), strict=True)
        if set(p) != set(pats)
    }
    assert not missing, f"feature code not found in the full-feature kernel: {missing}"


@pytest.mark.parametrize(
    "feature", ["ground", "colliders", "collisions", "pins", "clusters", "plasticity", "sleep"]
)
def test_one_feature_brings_only_its_code(feature):
    """A scene with one feature gets that feature's code and no other's."""
    b = ModelBuilder()
    if feature == "ground":
        b.set_ground()
    if feature == "colliders":
        b.add_sphere_collider((0.0, 0.0, -2.0), 1.0)
    if feature == "collisions":
        b.set_collisions()
    if feature == "sleep":
        b.set_sleep()
    kwargs = {
        "pins": {"pinned": [0]},
        "clusters": {"clusters": Clusters(count=(2, 1, 1))},
        "plasticity": {"plasticity": Plasticity()},
    }.get(feature, {})
    b.add_object(BOX.vertices, BOX.faces, Material("linear"), **kwargs)
    solver = _solver(b)
    try:
        found = {f: p for f, p in present(substep_source(solver)).items() if p}
    finally:
        solver.close()
    assert set(found) == {feature}, f"{feature} scene: feature code found {found}"
