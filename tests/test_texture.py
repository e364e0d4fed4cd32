"""Photo textures of the synthetic renderer (workers/synthetic/photo_texture.py) and scene specs handed to make_synthetic."""

from __future__ import annotations

import numpy as np
import pytest

from depfusion.service.synth import SynthError, make_synthetic
from depfusion.workers.synthetic.scenes import SyntheticSpec
from depfusion.storage import images
from depfusion.storage.synth import read_gt_info
from depfusion.workers import geometry
from depfusion.workers import synthetic as rd
from depfusion.workers.synthetic.photo_texture import PhotoMaterial, mip_pyramid, photo_albedo, sample_mirrored


def _smooth_photo(h=64, w=80, seed=0):
    """A random but smooth RGB 'photo' in [0.1, 0.9] (Gaussian-blurred noise)."""
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    a = ndimage.gaussian_filter(rng.random((h, w, 3)), (2.0, 2.0, 0), mode="wrap")
    a = (a - a.min()) / (a.max() - a.min())
    return 0.1 + 0.8 * a


def _stripes(period, h=32, w=96):
    """Vertical cosine stripes, ``period`` texels long; symmetric about both mirror seams when
    ``w`` is a multiple of half the period, so the mirrored repeat continues the same wave."""
    col = 0.5 + 0.4 * np.cos(2 * np.pi * (np.arange(w) + 0.5) / period)
    return np.repeat(np.repeat(col[None, :, None], h, axis=0), 3, axis=2)


def _ground():
    return rd.box((-20.0, -20.0, -0.5), (20.0, 20.0, 0.0))


def _down_camera(height, width=161, image_height=121, focal=200.0):
    """A camera at (0, 0, height) looking straight down (image x along world +x)."""
    C = np.array([0.0, 0.0, height])
    R = rd.look_at(C, (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0))
    K = np.array([[focal, 0, (width - 1) / 2], [0, focal, (image_height - 1) / 2], [0, 0, 1.0]])
    return K, R, C


def test_the_same_world_point_has_the_same_albedo_from_every_camera():
    photo = PhotoMaterial(_smooth_photo(), 0.01)
    sphere = rd.Sphere((0.0, 0.0, 0.5), 0.5)
    cams = rd.orbit_cameras((0.0, 0.0, 0.5), [(-90.0, 20.0, 3.0), (-50.0, 35.0, 3.5)], width=80, height=60)
    (K1, R1, C1), (K2, R2, C2) = cams
    depth1 = rd.depth_map([sphere], K1, R1, C1, 80, 60)
    ys, xs = np.nonzero(depth1 > 0)
    X = geometry.back_project(K1, R1, C1, np.column_stack([xs, ys]), depth1[ys, xs])
    # the same points found again from the second camera: cast its rays through their projections
    x2, _ = geometry.project(K2, R2, C2, X)
    d2 = np.column_stack([x2, np.ones(len(x2))]) @ (R2.T @ np.linalg.inv(K2)).T
    t2, hit = rd.cast([sphere], C2, d2)
    both = (hit == 0) & (np.linalg.norm(C2 + t2[:, None] * d2 - X, axis=1) < 1e-9)
    assert both.sum() > 200  # the part of the sphere both cameras see
    X2 = C2 + t2[both, None] * d2[both]
    n1, n2 = sphere.normal(X[both]), sphere.normal(X2)
    a1 = rd.albedo(X[both], np.zeros(both.sum(), int), [photo], normals=n1)
    a2 = rd.albedo(X2, np.zeros(both.sum(), int), [photo], normals=n2)
    assert np.max(np.abs(a1 - a2)) < 1e-6
    assert a1.std(axis=0).min() > 0.05  # and the texture is not flat there


def test_symmetric_cameras_render_the_same_colour_at_the_same_point():
    photo = PhotoMaterial(_smooth_photo(seed=3), 0.004, projection="z")
    target = (0.3, -0.2, 0.0)
    w, h = 41, 31  # odd: the centre pixel's ray is the optical axis, which hits the target
    images_ = []
    for az in (-70.0, -110.0):  # mirror images about the plane x = 0.3: same depth, same incidence
        K, R, C = rd.orbit_cameras(target, [(az, 40.0, 4.0)], width=w, height=h)[0]
        images_.append(rd.render([_ground()], [photo], K, R, C, w, h, samples=1, noise_sigma=0.0))
    assert np.array_equal(images_[0][15, 20], images_[1][15, 20])
    assert images_[0].std() > 2.0


def test_the_mapping_scale_is_texel_world_units_per_photo_pixel():
    period, texel = 12.0, 0.005  # stripes every 12 texels: every 6 cm in the world
    mat = PhotoMaterial(_stripes(period), texel, projection="z")
    x = np.linspace(-0.3, 0.3, 101)
    P = np.column_stack([x, np.full_like(x, 0.07), np.zeros_like(x)])
    a = photo_albedo(P, mat)
    b = photo_albedo(P + [period * texel, 0.0, 0.0], mat)
    c = photo_albedo(P + [period * texel / 2, 0.0, 0.0], mat)
    assert np.max(np.abs(a - b)) < 2e-3  # bilinear sampling of a sine: a small interpolation error
    assert np.allclose(a - 0.5, -(c - 0.5), atol=2e-3)
    # in the rendered image: the stripe period is period * texel * focal / height pixels
    K, R, C = _down_camera(2.0)
    img = rd.render([_ground()], [mat], K, R, C, 161, 121, samples=2, noise_sigma=0.0, ambient=1.0)
    row = img[60, :, 0].astype(float) - img[60, :, 0].mean()
    spectrum = np.abs(np.fft.rfft(row * np.hanning(len(row))))
    expected = len(row) * 2.0 / (period * texel * K[0, 0])  # cycles per row
    assert abs(np.argmax(spectrum[1:]) + 1 - expected) <= 1.0


def test_mirrored_repeat_covers_any_extent_continuously():
    photo = _smooth_photo(16, 20)
    u = np.linspace(-50.0, 50.0, 20001)
    v = np.full_like(u, 7.3)
    s = sample_mirrored(photo, u, v)
    assert np.all(np.isfinite(s)) and s.min() >= photo.min() - 1e-12 and s.max() <= photo.max() + 1e-12
    step = np.abs(np.diff(s, axis=0)).max()
    assert step < 3 * np.abs(np.diff(photo, axis=1)).max() * (u[1] - u[0])  # no jump at the seams
    # the mirror period is twice the width
    assert np.allclose(sample_mirrored(photo, u + 40.0, v), s)
    far = photo_albedo(np.array([[1e4, -3e4, 0.0]]), PhotoMaterial(photo, 0.01, projection="z"))
    assert np.all((far >= 0) & (far <= 1))


def test_low_texture_photo_keeps_the_mean_and_reduces_the_contrast():
    photo = _smooth_photo(seed=5)
    K, R, C = _down_camera(2.0)
    full = rd.render([_ground()], [PhotoMaterial(photo, 0.004, projection="z")], K, R, C, 161, 121,
                     noise_sigma=0.0, ambient=1.0).astype(float)
    flat = rd.render([_ground()], [PhotoMaterial(photo, 0.004, projection="z", contrast=0.1)], K, R, C, 161, 121,
                     noise_sigma=0.0, ambient=1.0).astype(float)
    assert abs(flat.mean() - full.mean()) < 1.5
    assert flat.std() == pytest.approx(0.1 * full.std(), rel=0.2)
    assert flat.std() < 6.0  # a near-uniform surface: a few grey levels of texture


def test_prefiltering_removes_aliasing_of_a_fine_pattern():
    checker = np.indices((64, 64)).sum(axis=0) % 2 * 0.8 + 0.1  # one-texel checker, mean 0.5
    mat = PhotoMaterial(checker, 0.001, projection="z")
    rng = np.random.default_rng(1)
    P = np.column_stack([rng.uniform(-1, 1, 500), rng.uniform(-1, 1, 500), np.zeros(500)])
    sharp = photo_albedo(P, mat)
    blurred = photo_albedo(P, mat, footprint=np.full(500, 0.016))  # 16 texels per sample
    assert sharp[:, 0].std() > 0.1
    assert np.max(np.abs(blurred - 0.5)) < 0.02
    levels = mip_pyramid(checker[:, :, None].repeat(3, axis=2))
    assert [lv.shape[0] for lv in levels] == [64, 32, 16, 8, 4]
    assert all(abs(lv.mean() - 0.5) < 1e-12 for lv in levels)
    # seen from far away the rendered plane is grey, not a moire
    K, R, C = _down_camera(20.0)
    img = rd.render([_ground()], [mat], K, R, C, 161, 121, noise_sigma=0.0, ambient=1.0)
    assert img.std() < 3.0


def test_triplanar_takes_one_plane_on_axis_aligned_faces():
    photo = _smooth_photo(seed=7)
    tri = PhotoMaterial(photo, 0.01)
    rng = np.random.default_rng(2)
    P = rng.uniform(-1, 1, (300, 3))
    for axis, name in enumerate("xyz"):
        n = np.zeros((300, 3))
        n[:, axis] = rng.choice([-1.0, 1.0], 300)
        planar = photo_albedo(P, PhotoMaterial(photo, 0.01, projection=name))
        assert np.allclose(photo_albedo(P, tri, normals=n), planar)
    with pytest.raises(ValueError, match="normals"):
        photo_albedo(P, tri)


def test_photo_material_refuses_bad_values():
    with pytest.raises(ValueError, match="photo"):
        PhotoMaterial(np.full((4, 4, 3), 1.5), 0.01)
    with pytest.raises(ValueError, match="texel"):
        PhotoMaterial(np.full((4, 4), 0.5), 0.0)
    with pytest.raises(ValueError, match="projection"):
        PhotoMaterial(np.full((4, 4), 0.5), 0.01, projection="w")


def _spec(**kw):
    mats = (PhotoMaterial(_smooth_photo(seed=9), 0.01), rd.Material((0.6, 0.5, 0.4)))
    prims = (rd.box((-2.0, -2.0, -0.1), (2.0, 2.0, 0.0), material=0), rd.Sphere((0.0, 0.0, 0.4), 0.4, material=1))
    views = ((-120.0, 25.0, 4.0), (-90.0, 25.0, 4.0), (-60.0, 40.0, 4.5))
    return SyntheticSpec("testspec", prims, mats, (0.0, 0.0, 0.3), 4.0, 30.0, background=(0.6, 0.7, 0.8),
                         views=views, match_dark_threshold=0.0, description="a test spec", **kw)


def test_make_synthetic_takes_a_spec_with_its_own_cameras(tmp_path):
    spec = _spec()
    scene = make_synthetic(spec, tmp_path / "s", width=64, height=48, match=False)
    assert [c.id for c in scene.cameras] == ["cam00", "cam01", "cam02"]
    expected = rd.orbit_cameras(spec.target, spec.views, width=64, height=48)
    for cam, (K, R, C) in zip(scene.cameras, expected):
        assert np.allclose(cam.C, C) and np.allclose(cam.R, R) and np.allclose(cam.K, K)
    info = read_gt_info(scene.root)
    assert info["name"] == "testspec" and info["description"] == "a test spec"
    img = images.read_image(scene.root / "images" / "cam00.png")
    assert img[0, 0].tolist() != [0, 0, 0]  # the sky is not black
    with pytest.raises(SynthError, match="num_cameras"):
        make_synthetic(spec, tmp_path / "t", width=64, height=48, num_cameras=5, match=False)
