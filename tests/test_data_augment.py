"""Augmentation: re-projected model points land on the augmented masks; colour and paste ops."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxpose.data import augment, objects
from jaxpose.data.bop import Instances, Sample

H, W = 120, 160
# LINEMOD's camera scaled to 120 x 160, with fx != fy to exercise the exact (affine) warp.
K = np.array([[143.1, 0.0, 81.3], [0.0, 150.4, 60.5], [0.0, 0.0, 1.0]], np.float32)


def _surface_points(obj, n=4000, seed=0):
    rng = np.random.default_rng(seed)
    v = obj.vertices_mm.astype(np.float64) / 1000
    tri = v[obj.faces]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    f = rng.choice(len(tri), n, p=area / area.sum())
    a, b = rng.random((2, n, 1))
    flip = a + b > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    return tri[f, 0] + a * (tri[f, 1] - tri[f, 0]) + b * (tri[f, 2] - tri[f, 0])


def _project(K, R, t, x):
    p = (x @ R.T.astype(np.float64) + t) @ K.T.astype(np.float64)
    return p[:, :2] / p[:, 2:]


def _splat(uv):
    m = np.zeros((H, W), np.uint8)
    ij = np.round(uv).astype(int)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < W) & (ij[:, 1] >= 0) & (ij[:, 1] < H)
    m[ij[ok, 1], ij[ok, 0]] = 1
    return cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)) > 0


@pytest.fixture(scope="module")
def scene():
    """Two objects (duck and hammer) side by side; masks are splats of their surface points;
    the image is smooth noise so bilinear resampling barely changes colours."""
    objs = {o.name: o for o in objects.builtin_objects()}
    pts = [_surface_points(objs["duck"]), _surface_points(objs["hammer"], seed=1)]
    R = Rotation.from_euler("xyz", [[20, 30, 10], [-40, 10, 60]], degrees=True).as_matrix()
    t = np.array([[-0.1, 0.0, 0.9], [0.12, 0.03, 1.1]])
    masks = np.stack([_splat(_project(K, R[k], t[k], pts[k])) for k in range(2)])
    rng = np.random.default_rng(3)
    small = rng.integers(0, 256, (8, 10, 3)).astype(np.uint8)
    rgb = cv2.resize(small, (W, H), interpolation=cv2.INTER_CUBIC)
    inst = Instances(
        obj_id=np.array([4, 5], np.int32),
        R=R.astype(np.float32),
        t=t.astype(np.float32),
        mask_visib=masks,
        visib_fract=np.array([1.0, 0.9], np.float32),
        bbox_visib=augment.bbox_from_masks(masks),
        gt_idx=np.array([0, 1], np.int32),
    )
    return Sample(0, 0, rgb, K.copy(), inst), pts


def _on_mask_fraction(sample, pts, R=None, t=None, K_=None, tolerance_px=0):
    """Fraction of each object's model points that project into its visible mask (grown by
    tolerance_px: nearest-neighbour resampling moves mask edges by up to half a pixel)."""
    inst = sample.instances
    out = []
    for k in range(len(inst)):
        mask = inst.mask_visib[k]
        if tolerance_px:
            size = 2 * tolerance_px + 1
            mask = cv2.dilate(mask.view(np.uint8), np.ones((size, size), np.uint8)) > 0
        uv = _project(sample.K if K_ is None else K_, inst.R[k] if R is None else R[k],
                      inst.t[k] if t is None else t[k], pts[k])  # fmt: skip
        ij = np.round(uv).astype(int)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < W) & (ij[:, 1] >= 0) & (ij[:, 1] < H)
        hit = np.zeros(len(uv), bool)
        hit[ok] = mask[ij[ok, 1], ij[ok, 0]]
        out.append(hit[ok].mean() if ok.any() else 1.0)
    return np.array(out)


@pytest.mark.parametrize("angle, shift", [(25.0, (0.0, 0.0)), (-40.0, (12.0, -7.0)),
                                          (0.0, (-15.5, 9.25)), (170.0, (3.0, 4.0))])  # fmt: skip
def test_inplane_transform_reprojection(scene, angle, shift):
    sample, pts = scene
    np.testing.assert_array_less(0.999, _on_mask_fraction(sample, pts))  # the fixture holds
    out = augment.inplane_transform(sample, angle, shift)
    assert _on_mask_fraction(out, pts).min() > 0.95
    assert _on_mask_fraction(out, pts, tolerance_px=1).min() > 0.999
    # K changes only by the shift; R' = Rz R, t' = Rz t.
    np.testing.assert_allclose(out.K[:2, 2], K[:2, 2] + shift, atol=1e-5)
    np.testing.assert_allclose(out.K[:2, :2], K[:2, :2])
    a = np.radians(angle)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    np.testing.assert_allclose(out.instances.R, Rz @ sample.instances.R, atol=1e-6)
    # The pixels moved with the object: colours at the new projections match the old ones.
    for k in range(2):
        uv0 = _project(sample.K, sample.instances.R[k], sample.instances.t[k], pts[k])
        uv1 = _project(out.K, out.instances.R[k], out.instances.t[k], pts[k])
        ok = np.all((uv1 > 1) & (uv1 < [W - 2, H - 2]) & (uv0 > 1) & (uv0 < [W - 2, H - 2]), 1)
        c0 = sample.rgb[np.round(uv0[ok, 1]).astype(int), np.round(uv0[ok, 0]).astype(int)]
        c1 = out.rgb[np.round(uv1[ok, 1]).astype(int), np.round(uv1[ok, 0]).astype(int)]
        assert np.abs(c0.astype(float) - c1).mean() < 6.0
    if angle != 0:
        # Negative control: the inverse rotation (a sign error) misses the masks.
        bad_R = Rz.T @ sample.instances.R
        bad_t = sample.instances.t @ Rz
        assert _on_mask_fraction(out, pts, bad_R, bad_t).max() < 0.7


def test_visib_fract_and_bbox_follow_the_masks(scene):
    sample, _ = scene
    out = augment.inplane_transform(sample, 0.0, (W * 0.6, 0.0))  # objects pushed off the right
    old = sample.instances.mask_visib.sum((1, 2))
    new = out.instances.mask_visib.sum((1, 2))
    np.testing.assert_allclose(out.instances.visib_fract, sample.instances.visib_fract * new / old,
                               rtol=1e-6)  # fmt: skip
    np.testing.assert_array_equal(out.instances.bbox_visib,
                                  augment.bbox_from_masks(out.instances.mask_visib))  # fmt: skip
    assert new[1] == 0 and list(out.instances.bbox_visib[1]) == [-1, -1, -1, -1]


def test_background_replacement(scene):
    sample, _ = scene
    bg = augment.procedural_background(np.random.default_rng(0), H, W)
    assert bg.shape == (H, W, 3) and bg.dtype == np.uint8 and bg.std() > 5
    fg = sample.instances.mask_visib.any(0)
    out = augment.replace_background(sample.rgb, fg, bg)
    np.testing.assert_array_equal(out[fg], sample.rgb[fg])
    np.testing.assert_array_equal(out[~fg], bg[~fg])


def test_background_folder(tmp_path):
    img = np.zeros((50, 80, 3), np.uint8)
    img[..., 2] = 255  # BGR red on disk
    cv2.imwrite(str(tmp_path / "a.png"), img)
    src = augment.BackgroundSource(tmp_path)
    out = src(np.random.default_rng(0), 30, 40)
    assert out.shape == (30, 40, 3)
    np.testing.assert_array_equal(out[..., 0], 255)  # RGB red
    with pytest.raises(FileNotFoundError, match="holds no images"):
        augment.BackgroundSource(_empty(tmp_path))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        augment.BackgroundSource(tmp_path / "missing")


def _empty(tmp_path):
    d = tmp_path / "empty"
    d.mkdir()
    return d


def test_jitter_hsv():
    rgb = np.zeros((4, 4, 3), np.uint8)
    rgb[..., 0] = 200  # red
    same = augment.jitter_hsv(rgb, 0.0, 1.0, 1.0)
    assert np.abs(same.astype(int) - rgb).max() <= 1
    green = augment.jitter_hsv(rgb, 1 / 3, 1.0, 1.0)
    np.testing.assert_allclose(green[0, 0], [0, 200, 0], atol=1)
    dark = augment.jitter_hsv(rgb, 0.0, 1.0, 0.5)
    np.testing.assert_allclose(dark[0, 0], [100, 0, 0], atol=1)
    grey = augment.jitter_hsv(rgb, 0.0, 0.0, 1.0)
    np.testing.assert_allclose(grey[0, 0], [200, 200, 200], atol=1)


def test_paste_occluders_updates_visible_masks(scene):
    sample, _ = scene
    x, y, bw, bh = sample.instances.bbox_visib[0]
    patch = np.full((bh, bw // 2, 3), 7, np.uint8)
    alpha = np.ones((bh, bw // 2), bool)
    out = augment.paste_occluders(sample, [(patch, alpha, (int(x), int(y)))])
    covered = np.zeros((H, W), bool)
    covered[y : y + bh, x : x + bw // 2] = True
    np.testing.assert_array_equal(out.rgb[covered], 7)
    np.testing.assert_array_equal(out.instances.mask_visib[0],
                                  sample.instances.mask_visib[0] & ~covered)  # fmt: skip
    ratio = out.instances.mask_visib[0].sum() / sample.instances.mask_visib[0].sum()
    assert 0 < ratio < 0.9
    assert out.instances.visib_fract[0] == pytest.approx(sample.instances.visib_fract[0] * ratio)
    # A patch hanging over the image border is clipped, not an error.
    out = augment.paste_occluders(sample, [(patch, alpha, (W - 3, -5))])
    assert np.all(out.rgb[: bh - 5, W - 3 :] == 7)


def test_augmenter_is_consistent_and_deterministic(scene):
    sample, pts = scene

    class OtherImages:  # a "dataset" whose samples provide object crops
        def __len__(self):
            return 1

        def __getitem__(self, i):
            return sample

    kw = dict(rotation_deg=45, geometric_prob=1.0, background_prob=1.0, occluder_prob=1.0)
    aug = augment.Augmenter(**kw)
    aug_occ = augment.Augmenter(occlusion_paste=True, **kw)
    for seed in range(6):
        out = aug(np.random.default_rng(seed), sample, OtherImages())
        assert out.rgb.shape == sample.rgb.shape and out.rgb.dtype == np.uint8
        assert _on_mask_fraction(out, pts).min() > 0.95
        assert _on_mask_fraction(out, pts, tolerance_px=1).min() > 0.999
        # Occluders draw their random numbers last: same geometry, visible masks only shrink.
        occ = aug_occ(np.random.default_rng(seed), sample, OtherImages())
        np.testing.assert_array_equal(occ.instances.R, out.instances.R)
        np.testing.assert_array_equal(occ.K, out.K)
        m0, m1 = out.instances.mask_visib, occ.instances.mask_visib
        assert not np.any(m1 & ~m0)
        assert m1.sum() < m0.sum()
        again = aug_occ(np.random.default_rng(seed), sample, OtherImages())
        np.testing.assert_array_equal(occ.rgb, again.rgb)
        np.testing.assert_array_equal(occ.instances.mask_visib, again.instances.mask_visib)
    # The input sample is never modified in place.
    np.testing.assert_array_equal(_on_mask_fraction(sample, pts) > 0.999, True)
    assert augment.Augmenter(geometric_prob=0.0, background_prob=0.0, hue=0.0, saturation=1.0,
                             exposure=1.0)(np.random.default_rng(0), sample).rgb.tolist() == (
        augment.jitter_hsv(sample.rgb, 0.0, 1.0, 1.0).tolist()
    )  # fmt: skip


def test_random_shape_occluder():
    rgb, alpha = augment.random_shape_occluder(np.random.default_rng(0), 32)
    assert rgb.shape == (32, 32, 3) and alpha.shape == (32, 32)
    assert 0.1 < alpha.mean() < 0.9
