"""Toy cameras and a 3-camera plane scene for the depth-system tests (thesis 3.5)."""

import numpy as np

from depfusion.storage.scene import Camera
from depfusion.workers import depth as ds
from depfusion.workers.geometry import back_project, project
from depfusion.workers.repair import pixel_index


def make_cam(cid, C, R=np.eye(3), f=40.0, W=40, H=30, cx=None, cy=None):
    cx = (W - 1) / 2 if cx is None else cx
    cy = (H - 1) / 2 if cy is None else cy
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    return Camera(cid, f"images/{cid}.png", W, H, K, np.asarray(R, float), np.asarray(C, float))


def look_at(C, target=np.zeros(3)):
    z = np.asarray(target, float) - np.asarray(C, float)
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    return np.vstack([x, np.cross(z, x), z])


def three_camera_blocks():
    """Blocks of a 3-camera plane scene grouped as the equations tasks group them."""
    Z, H, W = 5.0, 30, 40
    cams = [make_cam("a", [0, 0, 0]), make_cam("b", [0.5, 0, 0]), make_cam("c", [1.0, 0.1, 0])]
    S = make_cam("s", [0.3, -0.4, -0.5], R=look_at([0.3, -0.4, -0.5], [0, 0, 5]), f=30.0)
    rng = np.random.default_rng(3)
    vis = {}
    for k, c in enumerate(cams):
        v = np.zeros((H, W), np.uint8)
        v[3 + k:27, 3:37 - k] = 2
        v[10:14, 8:12] = 1  # some interpolated pixels
        vis[c.id] = v
    contrast = {c.id: rng.uniform(0, 1, (H, W)) for c in cams}
    groups = []
    for c, partners in ((cams[0], [(cams[1], True), (S, False)]), (cams[1], [(cams[2], True)]), (cams[2], [])):
        blocks = [ds.surface_equations(vis[c.id], contrast[c.id], camera=c.id)[0]]
        q = np.flatnonzero(vis[c.id].ravel() == 2)
        X = back_project(c.K, c.R, c.C, np.c_[q % W, q // W] + rng.uniform(-0.4, 0.4, (q.size, 2)),
                         Z + rng.normal(0, 0.01, q.size))
        for cj, main in partners:
            pi, pj = pixel_index(c, X), pixel_index(cj, X)
            xi, xj = project(c.K, c.R, c.C, X)[0], project(cj.K, cj.R, cj.C, X)[0]
            blocks.append(ds.projective_equations(c, cj, X, pi, pj, vis[c.id], vis[cj.id] if main else None,
                                                  j_is_main=main, subpixel_i=xi, subpixel_j=xj))
            blocks.append(ds.data_equations(c, X, pi, vis[c.id], subpixel=xi))
        groups.append((c, blocks))
    layout = ds.UnknownLayout.from_visibility([c.id for c in cams], [vis[c.id] for c in cams],
                                              [c.C for c in cams])
    return cams, vis, groups, layout
