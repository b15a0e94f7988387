"""Imports a USD animation into Blender and checks what Blender makes of it.

Needs ``bpy`` (Blender as a Python module, 5.x), which is not a dependency of
the project; run it from its own environment, e.g.::

    python3.11 -m venv /tmp/bpyvenv && /tmp/bpyvenv/bin/pip install bpy
    /tmp/bpyvenv/bin/python tools/blender_check.py out/anim.usd \\
        --frames 0 10 --size 1 1 1 --displacement 0 0 1 --ignore Ground

For every imported mesh object it prints the world-space bounding-box size
and centre [m] at the first and last frame of the scene, whether the mesh is
animated (a Mesh Sequence Cache modifier reading the USD file), its parent,
its colour attributes, UV maps and whether the evaluated mesh carries the
file's velocities. It exits with status 1 if any check given on the command
line fails, 2 if the file cannot be imported.

Blender 5.0 does not take the frame rate from the file (the scene keeps its
own, 24 fps by default) but reads time code N at frame N, so frames are
right and only the playback speed needs setting by hand.
"""

from __future__ import annotations

import argparse
import sys

import bpy
from mathutils import Vector


def _world_bounds(obj, depsgraph) -> tuple[Vector, Vector]:
    """World-space (min, max) corners of the evaluated mesh [Blender units]."""
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        matrix = evaluated.matrix_world
        coords = [matrix @ v.co for v in mesh.vertices]
    finally:
        evaluated.to_mesh_clear()
    if not coords:
        return Vector((0.0, 0.0, 0.0)), Vector((0.0, 0.0, 0.0))
    low = Vector(tuple(min(c[i] for c in coords) for i in range(3)))
    high = Vector(tuple(max(c[i] for c in coords) for i in range(3)))
    return low, high


def _is_animated(obj) -> bool:
    # Blender's USD importer streams time-sampled points through this modifier.
    return any(m.type == "MESH_SEQUENCE_CACHE" for m in obj.modifiers)


def _velocity_attribute(obj, depsgraph) -> str | None:
    """Name of the velocity attribute Blender read from the file into the evaluated mesh, or None."""
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        return next((a.name for a in mesh.attributes if a.name in ("velocity", "velocities")), None)
    finally:
        evaluated.to_mesh_clear()


def _close(got: Vector, want: list[float], tolerance: float) -> bool:
    return all(abs(g - w) <= tolerance * max(1.0, abs(w)) for g, w in zip(got, want, strict=True))


def _fmt(v: Vector) -> str:
    return "(" + ", ".join(f"{x:.4f}" for x in v) + ")"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("usd", help="USD file to import")
    parser.add_argument("--frames", nargs=2, type=int, metavar=("START", "END"), help="expected frame range")
    parser.add_argument(
        "--size", nargs=3, type=float, metavar=("DX", "DY", "DZ"), help="expected size at the start [m]"
    )
    parser.add_argument(
        "--displacement",
        nargs=3,
        type=float,
        metavar=("DX", "DY", "DZ"),
        help="expected motion of the bounding-box centre from start to end [m]",
    )
    parser.add_argument("--tolerance", type=float, default=0.02, help="relative tolerance (default 0.02)")
    parser.add_argument(
        "--ignore", action="append", default=[], help="object name exempt from checks (repeatable)"
    )
    parser.add_argument("--colors", action="store_true", help="every mesh has a colour attribute")
    parser.add_argument("--uvs", action="store_true", help="every mesh has a UV map")
    parser.add_argument(
        "--velocities", action="store_true", help="every animated mesh carries the file's velocities"
    )
    parser.add_argument("--parented", action="store_true", help="every mesh has a parent object (its Xform)")
    args = parser.parse_args(argv)

    bpy.ops.wm.read_factory_settings(use_empty=True)
    try:
        result = bpy.ops.wm.usd_import(filepath=args.usd)
    except RuntimeError as error:
        print(f"import failed: {error}", file=sys.stderr)
        return 2
    if "FINISHED" not in result:
        print(f"import failed: {result}", file=sys.stderr)
        return 2

    scene = bpy.context.scene
    # Blender units to metres; the importer already applied metersPerUnit.
    to_m = scene.unit_settings.scale_length
    fps = scene.render.fps / scene.render.fps_base
    start, end = scene.frame_start, scene.frame_end
    # Blender 5.0's importer sets the frame range but not the frame rate; it
    # reads time code N at frame N whatever the rate, so only playback speed
    # differs from the file's framesPerSecond.
    print(f"scene: frames {start}..{end}, {fps:g} fps (Blender's own), 1 Blender unit = {to_m:g} m")

    failures = []
    if args.frames and [start, end] != args.frames:
        failures.append(f"frame range {start}..{end}, expected {args.frames[0]}..{args.frames[1]}")

    meshes = [obj for obj in scene.objects if obj.type == "MESH"]
    if not meshes:
        failures.append("no mesh objects imported")
    depsgraph = bpy.context.evaluated_depsgraph_get()
    bounds = {}
    for frame in (start, end):
        scene.frame_set(frame)
        for obj in meshes:
            low, high = _world_bounds(obj, depsgraph)
            bounds[obj.name, frame] = (low * to_m, high * to_m)

    for obj in meshes:
        animated = _is_animated(obj)
        size0 = bounds[obj.name, start][1] - bounds[obj.name, start][0]
        size1 = bounds[obj.name, end][1] - bounds[obj.name, end][0]
        centre0 = (bounds[obj.name, start][1] + bounds[obj.name, start][0]) / 2
        centre1 = (bounds[obj.name, end][1] + bounds[obj.name, end][0]) / 2
        scene.frame_set(start + 1 if end > start else start)
        velocity = _velocity_attribute(obj, depsgraph) if animated else None
        parent = obj.parent.name if obj.parent is not None else None
        colors = [a.name for a in obj.data.color_attributes]
        uvs = [u.name for u in obj.data.uv_layers]
        print(
            f"{obj.name}: animated={animated}, {len(obj.data.vertices)} vertices, "
            f"{len(obj.data.polygons)} faces, parent={parent}\n"
            f"  colours {colors}, UV maps {uvs}, velocity attribute {velocity}\n"
            f"  frame {start}: size {_fmt(size0)} m, centre {_fmt(centre0)} m\n"
            f"  frame {end}: size {_fmt(size1)} m, centre {_fmt(centre1)} m"
        )
        if obj.name in args.ignore:
            continue
        if args.colors and not colors:
            failures.append(f"{obj.name}: no colour attribute")
        if args.uvs and not uvs:
            failures.append(f"{obj.name}: no UV map")
        if args.velocities and animated and velocity is None:
            failures.append(f"{obj.name}: no velocities")
        if args.parented and parent is None:
            failures.append(f"{obj.name}: no parent")
        if args.size and not _close(size0, args.size, args.tolerance):
            failures.append(f"{obj.name}: size {_fmt(size0)} m at frame {start}, expected {args.size}")
        if args.displacement:
            if not animated:
                failures.append(f"{obj.name}: not animated")
            moved = centre1 - centre0
            if not _close(moved, args.displacement, args.tolerance):
                failures.append(f"{obj.name}: moved {_fmt(moved)} m, expected {args.displacement}")

    for failure in failures:
        print(f"FAIL: {failure}", file=sys.stderr)
    print("OK" if not failures else f"{len(failures)} check(s) failed")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
