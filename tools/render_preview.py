"""Renders one frame of a shapematch USD file to a PNG, for a quick look without a DCC tool.

    python -m tools.render_preview three_shapes.usd --frame 60 -o preview.png

Needs matplotlib (``pip install -e ".[tools]"``). Flat-shaded triangles,
depth-sorted, without the ground plane: a preview, not a renderer.
"""

import argparse
import sys

import numpy as np
from pxr import Usd, UsdGeom


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("usd")
    p.add_argument("--frame", type=float, default=None, help="time code (default: the last)")
    p.add_argument("-o", "--out", default="preview.png")
    p.add_argument("--elev", type=float, default=25.0)
    p.add_argument("--azim", type=float, default=-60.0)
    args = p.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    stage = Usd.Stage.Open(args.usd)
    t = stage.GetEndTimeCode() if args.frame is None else args.frame
    tris, colors = [], []
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    palette = plt.get_cmap("tab10")
    # The ground is one big quad, which a per-polygon depth sort cannot place
    # against the objects on it: left out.
    meshes = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh) and p.GetName() != "Ground"]
    for k, prim in enumerate(meshes):
        mesh = UsdGeom.Mesh(prim)
        pts = np.asarray(mesh.GetPointsAttr().Get(t), dtype=np.float64)
        counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get())
        flat = np.asarray(mesh.GetFaceVertexIndicesAttr().Get())
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        # Polygons as triangle fans.
        idx = np.array(
            [
                (flat[s], flat[s + j], flat[s + j + 1])
                for s, c in zip(starts, counts, strict=True)
                for j in range(1, c - 1)
            ]
        )
        tri = pts[idx]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-30
        shade = 0.35 + 0.65 * np.clip(n @ light, 0.0, 1.0)
        base = (
            np.array([0.75, 0.75, 0.75])
            if mesh.GetPointsAttr().GetNumTimeSamples() == 0
            else np.array(palette(k % 10)[:3])
        )
        tris.append(tri)
        colors.append(shade[:, None] * base)
    tri = np.concatenate(tris)
    col = np.concatenate(colors)
    fig = plt.figure(figsize=(8, 6), dpi=120)
    ax = fig.add_subplot(projection="3d")
    ax.view_init(args.elev, args.azim)
    ax.add_collection3d(Poly3DCollection(tri, facecolors=col, edgecolors="none"))
    moving = np.concatenate([m for m, c in zip(tris, colors, strict=True)]).reshape(-1, 3)
    lo, hi = np.percentile(moving, 1, axis=0), np.percentile(moving, 99, axis=0)
    c, r = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(max(lo[2] - 0.1 * r, c[2] - r), max(lo[2] - 0.1 * r, c[2] - r) + 2 * r)
    ax.set_axis_off()
    ax.set_title(f"{args.usd}  t = {t:g}")
    fig.savefig(args.out, bbox_inches="tight")
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
