"""Per iteration and visibility label: how many pixels lie on the true surface (issue: visibility).

    python benchmarks/visibility_audit.py FUSED.zarr SCENE [--tau 0.005] [--json OUT]

For a store fused from a synthetic scene (``depfusion synth``; the scene
folder holds ``gt/depth`` and ``gt/cameras_true.json``), every main camera's
state of every committed iteration is compared with the truth: each pixel's
depth is back-projected with the iteration's (estimated) camera, projected
into the true camera and compared there with the true depth map. A pixel is
*correct* when that relative difference is below ``tau`` (default 0.5 % as in
``depfusion evaluate``). Printed per iteration and per stage state
(``visibility_discontinuity`` after 3.4, ``visibility`` after 3.6): the
pixels of each label, how many of them are correct, and how many hidden
pixels have a correct depth estimate (the depth they would get if shown:
the interpolated depth of 3.4.1, else the data depth), i.e. true surface the
visibility hid. The data depth of a pixel is the mean (3.8) of all its
correspondences' depths, hidden ones included: "hid.data" counts hidden
pixels whose data are correct, "worse" shown pixels whose data are correct
but not the fused depth, and of the pixels whose data are wrong (outliers of
the matcher), "bad.shown" are shown with a wrong depth, "bad.hid" hidden and
"bad.fixed" shown with a correct fused depth.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from depfusion.service.fusion import committed_history  # noqa: E402
from depfusion.service.state import cameras_at, pair_points, read_state  # noqa: E402
from depfusion.storage.store import open_store, state_path  # noqa: E402
from depfusion.storage.synth import read_cameras_true, read_gt_depth  # noqa: E402
from depfusion.workers.geometry import back_project, project  # noqa: E402
from depfusion.workers.initialise import mean_depth, project_points  # noqa: E402

LABELS = ("hidden", "interpolated", "data")


def true_relative_error(depth, cam, cam_true, gt):
    """|depth seen by the true camera - true depth| / true depth per pixel (nan where unknown)."""
    H, W = depth.shape
    yy, xx = np.mgrid[0:H, 0:W]
    ok = depth > 0
    err = np.full(depth.shape, np.nan)
    if not ok.any():
        return err
    X = back_project(cam.K, cam.R, cam.C, np.column_stack([xx[ok], yy[ok]]).astype(float), depth[ok].astype(float))
    x, lam = project(cam_true.K, cam_true.R, cam_true.C, X)
    u = np.rint(x[:, 0]).astype(int)
    v = np.rint(x[:, 1]).astype(int)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (lam > 0)
    g = np.zeros(len(u))
    g[inside] = gt[v[inside], u[inside]]
    good = inside & (g > 0)
    e = np.full(len(u), np.nan)
    e[good] = np.abs(lam[good] - g[good]) / g[good]
    err[ok] = e
    return err


def data_depth(store, k, camera, cam):
    """Mean depth (3.8) of every correspondence of ``camera``'s pairs at iteration ``k``, hidden ones included."""
    idx_all, depth_all = [], []
    for name in store.pair_names():
        if camera not in store.pair_cameras(name):
            continue
        X, _ = pair_points(store, k, name)
        idx, depth = project_points(cam.K, cam.R, cam.C, X, cam.width, cam.height)
        idx_all.append(idx[idx >= 0])
        depth_all.append(depth[idx >= 0])
    if not idx_all:
        return np.zeros((cam.height, cam.width))
    return mean_depth(np.concatenate(idx_all), np.concatenate(depth_all), (cam.height, cam.width))


def audit(store_path, scene, *, tau=0.005):
    store = open_store(store_path, "r")
    true_c = read_cameras_true(scene)
    history = committed_history(store)
    main = history[0]["plan"]["main_cameras"]
    rows = []
    for k in range(len(history)):
        cams = cameras_at(store, k)
        for state in ("visibility_discontinuity", "visibility"):
            if k == 0 and state == "visibility_discontinuity":
                continue
            tot = {lab: [0, 0] for lab in LABELS}
            hidden_correct = hidden_data_correct = shown_data_correct = 0
            outliers_shown = outliers_hidden = improved = 0
            surface = 0
            for c in main:
                if not store.exists(state_path(k, state, c)):
                    continue
                vis = read_state(store, k, c, state)
                depth_name = "depth_interpolated" if state == "visibility_discontinuity" else "depth"
                if not store.exists(state_path(k, depth_name, c)):
                    depth_name = "depth"
                depth = read_state(store, k, c, depth_name)
                cam = cams[c]
                cam_true = replace(cam, C=np.asarray(true_c[c], float))
                gt = read_gt_depth(scene, c)
                err = true_relative_error(depth, cam, cam_true, gt)
                correct = np.nan_to_num(err, nan=1.0) < tau
                surface += int((gt > 0).sum())
                for i, lab in enumerate(LABELS):
                    m = vis == i
                    tot[lab][0] += int(m.sum())
                    tot[lab][1] += int((m & correct).sum())
                hidden_correct += int(((vis == 0) & correct).sum())
                dd = data_depth(store, k, c, cam)
                data_ok = np.nan_to_num(true_relative_error(dd, cam, cam_true, gt), nan=1.0) < tau
                hidden_data_correct += int(((vis == 0) & data_ok).sum())
                shown_data_correct += int(((vis >= 1) & data_ok & ~correct).sum())
                wrong_data = (dd > 0) & ~data_ok & (gt > 0)
                outliers_shown += int(((vis >= 1) & wrong_data & ~correct).sum())
                outliers_hidden += int(((vis == 0) & wrong_data).sum())
                improved += int(((vis >= 1) & wrong_data & correct).sum())
            rows.append({"iteration": k, "state": state, "surface_pixels": surface,
                         **{f"{lab}": tot[lab][0] for lab in LABELS},
                         **{f"{lab}_correct": tot[lab][1] for lab in LABELS},
                         "shown_correct": tot["interpolated"][1] + tot["data"][1],
                         "hidden_with_correct_depth": hidden_correct,
                         "hidden_with_correct_data": hidden_data_correct,
                         "shown_wrong_with_correct_data": shown_data_correct,
                         "wrong_data_shown_wrong": outliers_shown, "wrong_data_hidden": outliers_hidden,
                         "wrong_data_fused_correct": improved})
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("store")
    ap.add_argument("scene")
    ap.add_argument("--tau", type=float, default=0.005)
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    rows = audit(a.store, a.scene, tau=a.tau)
    print(f"{'it':>3} {'state':<24} {'data':>9} {'(ok)':>9} {'interp':>9} {'(ok)':>9} {'hidden':>9} "
          f"{'hid.ok':>8} {'hid.data':>9} {'shown ok':>9} {'worse':>8} {'of surface':>10} {'bad.shown':>9} "
          f"{'bad.hid':>9} {'bad.fixed':>9}")
    for r in rows:
        print(f"{r['iteration']:>3} {r['state']:<24} {r['data']:>9,} {r['data_correct']:>9,} {r['interpolated']:>9,} "
              f"{r['interpolated_correct']:>9,} {r['hidden']:>9,} {r['hidden_with_correct_depth']:>8,} "
              f"{r['hidden_with_correct_data']:>9,} {r['shown_correct']:>9,} {r['shown_wrong_with_correct_data']:>8,} "
              f"{r['shown_correct'] / max(1, r['surface_pixels']):>10.3f} {r['wrong_data_shown_wrong']:>9,} "
              f"{r['wrong_data_hidden']:>9,} {r['wrong_data_fused_correct']:>9,}")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
