"""`depfusion export --simplify`: triangles kept, seconds, and the distance of the original
vertices to the simplified surface, per ratio (one JSON line per setting).

    python benchmarks/export_simplify.py out/demo/templeRing.glb

The input is a GLB from `depfusion export --format glb` (one mesh per camera);
needs trimesh (the test extra).
"""
import json
import sys
import time

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from depfusion.workers.simplify import simplify_mesh

def surface_distance(points, V, F, k=32):
    """Exact point-to-triangle distance over the k triangles with the nearest centroids (upper bound)."""
    tri = V[F]
    tree = cKDTree(tri.mean(axis=1))
    k = min(k, len(F))
    _, cand = tree.query(points, k=k)
    cand = cand.reshape(len(points), k)
    best = np.full(len(points), np.inf)
    for j in range(k):
        cp = trimesh.triangles.closest_point(tri[cand[:, j]], points)
        best = np.minimum(best, np.linalg.norm(cp - points, axis=1))
    return best

path = sys.argv[1]
scene = trimesh.load(path, process=False)
parts = {n: (m.vertices.astype(np.float64), m.faces.astype(np.int64), np.asarray(m.visual.vertex_attributes["color"])[:, :3].astype(np.uint8)) for n, m in scene.geometry.items()}
edge = np.concatenate([np.linalg.norm(V[F[:, [1, 2, 0]]] - V[F], axis=2).ravel() for V, F, _ in parts.values()])
print("parts", len(parts), "triangles", sum(len(F) for _, F, _ in parts.values()), "median edge", np.median(edge))
rng = np.random.default_rng(0)
rows = []
for ratio in (0.5, 0.25, 0.1):
    for pb in (False, True):
        nF, secs, d_all, cerr = 0, [], [], []
        for name, (V, F, C) in parts.items():
            t = time.perf_counter(); P, T, CC = simplify_mesh(V, F, C, ratio=ratio, preserve_border=pb); secs.append(time.perf_counter() - t)
            nF += len(T)
            sample = rng.choice(len(V), size=min(len(V), 20000), replace=False)
            d_all.append(surface_distance(V[sample], P, T))
            # colour error: original colour vs colour of the nearest simplified vertex
            _, nn = cKDTree(P).query(V[sample])
            cerr.append(np.abs(C[sample].astype(int) - CC[nn].astype(int)).mean(axis=1))
        d = np.concatenate(d_all); me = np.median(edge); ce = np.concatenate(cerr)
        row = dict(ratio=ratio, preserve_border=pb, triangles=nF, seconds=sum(secs), mean=d.mean(), p90=np.percentile(d, 90), max=d.max(),
                   mean_edges=d.mean() / me, p90_edges=np.percentile(d, 90) / me, colour_mae=ce.mean())
        rows.append(row); print(json.dumps(row))
