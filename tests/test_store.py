"""The zarr v3 store: ingest round trip, layout checks, atomic ingest, steps and commits."""

from __future__ import annotations

import importlib.util
import json
import multiprocessing
import sys
import types

import numpy as np
import pytest
import zarr

import depfusion.workers.geometry
from depfusion.service.ingest import ingest
from depfusion.storage import store as st
from depfusion.storage.copying import copy_store
from depfusion.storage.errors import InputError
from depfusion.storage.images import read_image, write_image
from depfusion.storage.scene import Camera, Pair, Scene, write_matches, write_scene
from depfusion.workers.geometry import project

F = 64.0
W, H = 48, 32
K = np.array([[F, 0.0, 15.5], [0.0, F, 11.5], [0.0, 0.0, 1.0]])
I3 = np.eye(3)
BASE_B = np.array([1.0, 0.5, 0.0])  # camera b: translated, so xj = xi - F*BASE_B[:2]/Z exactly
BASE_C = np.array([2.0, 0.0, 0.0])  # camera c: rectified partner of a (H1 = H2 = I)


def _fake_disparity_to_matches(disparity, H1, H2, *, shape1=None, shape2=None):
    """Stand-in for depfusion.workers.matching.stereo.disparity_to_matches: xj = xi - d in rectified coordinates."""
    h, w = disparity.shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    ok = np.isfinite(disparity) & (disparity > 0)
    xr = np.stack([x[ok], y[ok], np.ones(ok.sum())], axis=1)
    xrj = xr.copy()
    xrj[:, 0] -= disparity[ok]
    xi = xr @ np.linalg.inv(H1).T
    xj = xrj @ np.linalg.inv(H2).T
    xi, xj = xi[:, :2] / xi[:, 2:], xj[:, :2] / xj[:, 2:]
    keep = np.ones(len(xi), bool)
    for pts, shape in ((xi, shape1), (xj, shape2)):
        if shape is not None:
            keep &= np.all(pts >= -0.5, axis=1) & (pts[:, 0] <= shape[1] - 0.5) & (pts[:, 1] <= shape[0] - 0.5)
    return xi[keep], xj[keep]


@pytest.fixture
def stereo(monkeypatch):
    """The real disparity_to_matches if it exists yet, else a fake installed in sys.modules."""
    if importlib.util.find_spec("depfusion.workers.matching.stereo") is None:
        fake = types.ModuleType("depfusion.workers.matching.stereo")
        fake.disparity_to_matches = _fake_disparity_to_matches
        monkeypatch.setitem(sys.modules, "depfusion.workers.matching.stereo", fake)
    from depfusion.workers.matching.stereo import disparity_to_matches

    return disparity_to_matches


def _scene(root, *, disparity=False, seed=0) -> Scene:
    """Cameras a, b (and c with disparity), random PNG images, exact dyadic matches a-b."""
    rng = np.random.default_rng(seed)
    cams = [Camera("a", "images/a.png", W, H, K, I3, np.zeros(3)), Camera("b", "images/b.png", W, H, K, I3, BASE_B)]
    if disparity:
        cams.append(Camera("c", "images/c.png", W, H, K, I3, BASE_C))
    for cam in cams:
        write_image(root / cam.image, rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    n = 40
    xi = np.stack([rng.integers(16, W, n) + 0.5 * rng.integers(0, 2, n), rng.integers(8, H, n).astype(float)], 1)
    Z = rng.choice([4.0, 8.0, 16.0], n)
    xj = xi - F * BASE_B[:2] / Z[:, None]
    write_matches(root, "pairs/a-b.npz", xi, xj)
    pairs = [Pair(("a", "b"), matches="pairs/a-b.npz")]
    if disparity:
        np.save(root / "disp_a_c.npy", np.full((H, W), 16.0, np.float32))  # Z = F * 2 / 16 = 8
        pairs.append(Pair(("a", "c"), disparity="disp_a_c.npy", H1=I3, H2=I3))
    scene = Scene(root, tuple(cams), tuple(pairs), main_cameras=("a",), bounds=np.array([[-5.0, -5, 1], [5, 5, 20]]),
                  extra={"credit": "synthetic"})
    write_scene(scene)
    return scene


@pytest.fixture
def scene(tmp_path):
    return _scene(tmp_path / "scene")


@pytest.fixture
def store_path(tmp_path, scene):
    return ingest(scene.root, tmp_path / "out.zarr")


def test_round_trip(scene, store_path):
    s = st.open_store(store_path)
    assert s.camera_ids == ("a", "b")
    assert s.main_cameras == ("a",)
    np.testing.assert_array_equal(s.bounds, scene.bounds)
    assert s.info["scene_format"] == "depfusion-scene/1"
    assert s.info["scene_extra"] == {"credit": "synthetic"}
    for got, want in zip(s.cameras(), scene.cameras):
        assert (got.id, got.image, got.width, got.height) == (want.id, f"images/{want.id}", W, H)
        np.testing.assert_array_equal(got.K, want.K)
        np.testing.assert_array_equal(got.R, want.R)
        np.testing.assert_array_equal(got.C, want.C)
        img = s.read_image(want.id)
        assert img.dtype == np.uint8 and img.shape == (H, W, 3)
        assert img.tobytes() == read_image(scene.path(want.image)).tobytes()
    assert s.pair_names() == ("a-b",)
    cams, xi, xj, X = s.read_pair("a-b")
    assert cams == ("a", "b")
    with np.load(scene.path("pairs/a-b.npz")) as npz:
        np.testing.assert_array_equal(xi, npz["xi"])
        np.testing.assert_array_equal(xj, npz["xj"])
    assert xi.dtype == xj.dtype == np.float32 and X.dtype == np.float64 and X.shape == (40, 3)
    ca, cb = s.cameras()
    for cam, x in ((ca, xi), (cb, xj)):
        px, depth = project(cam.K, cam.R, cam.C, X)
        assert np.all(depth > 0)
        np.testing.assert_allclose(px, x, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(zarr.open_group(store_path, mode="r")["pairs/a-b/cameras"][...], [0, 1])
    record = s.committed("ingest")
    assert record["metadata"]["n_matches"] == {"a-b": 40}
    assert "images/a" in record["arrays"]
    assert list(s.steps()) == ["ingest"]
    (ma, mb), mi, mj = s.read_matches("a-b")  # the parts of read_pair, each alone
    assert (ma, mb) == cams and np.array_equal(mi, xi) and np.array_equal(mj, xj)
    np.testing.assert_array_equal(s.read_points("a-b"), X)
    with pytest.raises(KeyError):
        s.read_pair("b-a")
    with pytest.raises(KeyError, match="no pair 'b-a'"):
        s.read_points("b-a")


def test_disparity_pair_becomes_matches(tmp_path, stereo):
    scene = _scene(tmp_path / "scene", disparity=True)
    s = st.open_store(ingest(scene.root, tmp_path / "out.zarr"))
    assert s.pair_names() == ("a-b", "a-c")
    cams, xi, xj, X = s.read_pair("a-c")
    want_i, want_j = stereo(np.full((H, W), 16.0, np.float32), I3, I3, shape1=(H, W), shape2=(H, W))
    assert cams == ("a", "c") and xi.dtype == xj.dtype == np.float32
    assert len(xi) == H * (W - 16)  # matches leaving image c (x - 16 < -0.5) are dropped
    np.testing.assert_array_equal(xi, want_i.astype(np.float32))
    np.testing.assert_array_equal(xj, want_j.astype(np.float32))
    np.testing.assert_allclose(xi[:, 0] - xj[:, 0], 16.0)
    np.testing.assert_allclose(xi[:, 1], xj[:, 1])
    np.testing.assert_allclose(X[:, 2], F * 2.0 / 16.0, rtol=1e-9)  # z-depth from the disparity
    assert zarr.open_group(s.path, mode="r")["pairs/a-c"].attrs["from"] == "disparity"


def test_every_array_has_dimension_names(store_path):
    root = zarr.open_group(store_path, mode="r")
    arrays = [(name, node) for name, node in root.members(max_depth=None) if isinstance(node, zarr.Array)]
    assert len(arrays) == 4 + 2 + 4
    for name, arr in arrays:
        dims = arr.metadata.dimension_names
        assert dims is not None and len(dims) == arr.ndim and all(isinstance(d, str) for d in dims), name
    meta = json.loads((store_path / "images" / "a" / "zarr.json").read_text())
    assert meta["dimension_names"] == ["y", "x", "channel"] and meta["zarr_format"] == 3
    assert root["cameras/K"].metadata.dimension_names == ("camera", "row", "col")
    assert root["cameras/C"].metadata.dimension_names == ("camera", "xyz")
    assert root["pairs/a-b/xi"].metadata.dimension_names == ("match", "xy")
    assert root["pairs/a-b/X"].metadata.dimension_names == ("match", "xyz")
    assert root["cameras/size"].dtype == np.int32
    assert sorted(root["state"].keys()) == []


def test_arrays_are_one_chunk_each_and_floats_lz4(store_path):
    """Every array of a small store is one chunk (tasks read and write them whole); floating-point
    arrays use Blosc LZ4 with shuffle, the others zarr's default codec; a large map is tiled."""
    root = zarr.open_group(store_path, mode="r")
    for name, arr in root.members(max_depth=None):
        if isinstance(arr, zarr.Array):
            assert arr.chunks == arr.shape or arr.size == 0, name
            codecs = [type(c).__name__ for c in arr.compressors]
            assert codecs == (["BloscCodec"] if arr.dtype.kind == "f" else ["ZstdCodec"]), (name, codecs)
    s = st.open_store(store_path, mode="r+")
    big = np.zeros((st.IMAGE_CHUNK + 1, 3), np.float32)
    s.write_array("state/it000/a/big", big, dims=("y", "x"))
    assert s.open_array("state/it000/a/big").chunks == (st.IMAGE_CHUNK, 3)
    blosc = s.open_array("state/it000/a/big").compressors[0]
    assert blosc.cname.value == "lz4" and blosc.shuffle.value == "shuffle"


def test_layout_version_mismatch(store_path):
    meta_file = store_path / "zarr.json"
    meta = json.loads(meta_file.read_text())
    meta["attributes"]["depfusion"]["layout"] = 2
    meta_file.write_text(json.dumps(meta))
    with pytest.raises(st.StoreError) as exc:
        st.open_store(store_path)
    msg = str(exc.value)
    assert str(store_path) in msg and "depfusion.layout" in msg and "2" in msg
    with pytest.raises(InputError, match="depfusion.layout"):
        st.open_input(store_path)


def test_not_a_store(tmp_path):
    with pytest.raises(st.StoreError, match="zarr.json"):
        st.open_store(tmp_path)
    zarr.open_group(tmp_path / "plain.zarr", mode="w", attributes={"other": 1})
    with pytest.raises(st.StoreError) as exc:
        st.open_store(tmp_path / "plain.zarr")
    assert str(tmp_path / "plain.zarr") in str(exc.value) and "depfusion" in str(exc.value)
    zarr.create_array(tmp_path / "arr.zarr", shape=(2,), dtype="f4")
    with pytest.raises(st.StoreError, match="group"):
        st.open_store(tmp_path / "arr.zarr")


def test_failed_ingest_leaves_nothing(tmp_path, scene, monkeypatch):
    def boom(*args, **kwargs):
        raise RuntimeError("triangulation failed")

    monkeypatch.setattr(depfusion.workers.geometry, "triangulate", boom)
    before = sorted(p.name for p in tmp_path.iterdir())
    with pytest.raises(RuntimeError, match="triangulation failed"):
        ingest(scene.root, tmp_path / "out.zarr")
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_failed_overwrite_keeps_old_store(tmp_path, scene, store_path, monkeypatch):
    created = st.open_store(store_path).info["created"]
    monkeypatch.setattr(depfusion.workers.geometry, "triangulate", lambda *a, **k: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        ingest(scene.root, store_path, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.zarr", "scene"]
    s = st.open_store(store_path)
    assert s.info["created"] == created and s.read_pair("a-b")[3].shape == (40, 3)


def test_overwrite_semantics(tmp_path, store_path):
    other = _scene(tmp_path / "other", seed=1)
    with pytest.raises(st.StoreError, match="--overwrite"):
        ingest(other.root, store_path)
    old_image = st.open_store(store_path).read_image("a")
    ingest(other.root, store_path, overwrite=True)
    new = st.open_store(store_path)
    assert new.read_image("a").tobytes() == read_image(other.path("images/a.png")).tobytes()
    assert new.read_image("a").tobytes() != old_image.tobytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other", "out.zarr", "scene"]
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "notes.txt").write_text("keep me")
    with pytest.raises(st.StoreError, match="not a depfusion store"):
        ingest(other.root, precious, overwrite=True)
    assert (precious / "notes.txt").read_text() == "keep me"
    empty = tmp_path / "empty.zarr"
    empty.mkdir()
    st.open_store(ingest(other.root, empty, overwrite=True))


def test_steps_write_commit_rerun(store_path):
    s = st.open_store(store_path, mode="r+")
    depth = np.arange(H * W, dtype=np.float32).reshape(H, W)
    path = st.state_path(0, "depth", "a")
    assert path == "state/it000/a/depth"
    s.write_array(path, depth, dims=("y", "x"), step="it000.a.depth")
    assert s.committed("it000.a.depth") is None
    with pytest.raises(KeyError, match="not committed"):
        s.read_array(path, step="it000.a.depth")
    with pytest.raises(ValueError, match="does not exist"):
        s.commit("it000.a.depth", {"x": 1}, arrays=[path, "state/it000/a/visibility"])
    rec = s.commit("it000.a.depth", {"iterations": 1}, arrays=[path])
    assert s.committed("it000.a.depth") == rec and rec["metadata"] == {"iterations": 1}
    np.testing.assert_array_equal(s.read_array(path, step="it000.a.depth"), depth)
    arr = s.open_array(path)
    assert arr.metadata.dimension_names == ("y", "x") and arr.chunks == (H, W) and arr.dtype == np.float32
    # re-running a committed step: uncommitted while rewriting, then committed again
    s.write_array(path, depth + 1, dims=("y", "x"), step="it000.a.depth")
    assert s.committed("it000.a.depth") is None
    s.commit("it000.a.depth", {"iterations": 2}, arrays=[path])
    np.testing.assert_array_equal(st.open_store(store_path).read_array(path, step="it000.a.depth"), depth + 1)
    s.write_array("state/it000/centres", np.zeros((2, 3)), dims=("camera", "xyz"))
    assert set(s.steps()) == {"ingest", "it000.a.depth"}
    assert [p.name for p in (store_path / "_staging").iterdir()] == ["zarr.json"]  # nothing left staged
    with pytest.raises(ValueError, match="group"):
        s.write_array("state/it000", depth, dims=("y", "x"))
    with pytest.raises(ValueError, match="dims"):
        s.write_array("state/it000/a/bad", depth, dims=("y",))
    with pytest.raises(ValueError, match="reserved"):
        s.write_array("commits/x", depth, dims=("y", "x"))
    with pytest.raises(ValueError, match="step_name"):
        s.commit("it000/a", {})
    with pytest.raises(ValueError, match="JSON"):
        s.commit("it000.b", {"bad": object()})
    with pytest.raises(ValueError, match="read-only"):
        st.open_store(store_path).write_array("state/x", depth, dims=("y", "x"))


def _commit_worker(path, index, n_steps):
    s = st.open_store(path, mode="r+")
    for k in range(n_steps):
        arr = s.write_array(st.state_path(0, f"depth{k}", f"cam{index}"), np.full((8, 8), index * 100 + k, np.float32),
                            dims=("y", "x"))
        s.commit(f"it000.cam{index}.depth{k}", {"worker": index, "k": k}, arrays=[arr])


def test_concurrent_commits_all_survive(store_path):
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_commit_worker, args=(str(store_path), i, 8)) for i in range(4)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0, 0, 0, 0]
    s = st.open_store(store_path)
    steps = s.steps()
    assert set(steps) == {"ingest"} | {f"it000.cam{i}.depth{k}" for i in range(4) for k in range(8)}
    for i in range(4):
        for k in range(8):
            assert steps[f"it000.cam{i}.depth{k}"]["metadata"] == {"worker": i, "k": k}
            np.testing.assert_array_equal(s.read_array(f"state/it000/cam{i}/depth{k}"), np.full((8, 8), i * 100 + k))
    assert sorted(zarr.open_group(store_path, mode="r")["state/it000"].group_keys()) == [f"cam{i}" for i in range(4)]


def test_open_input(scene, store_path, tmp_path):
    kind, obj = st.open_input(scene.root)
    assert kind == "scene" and obj.camera_ids == ("a", "b")
    kind, obj = st.open_input(store_path)
    assert kind == "store" and isinstance(obj, st.Store) and obj.camera_ids == ("a", "b")
    for bad in (tmp_path / "missing", tmp_path / "scene" / "images"):
        with pytest.raises(InputError) as exc:
            st.open_input(bad)
        assert str(bad) in str(exc.value)
