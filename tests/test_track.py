"""jaxpose.track and jaxpose.data.video: the synthetic video's trajectories and ground truth
(float64 numpy references), tracking with fit_pose + depth against known poses, re-detection
when the score drops, the slot merge against a brute-force reference, finite state with invalid
slots, the CLI (poses, video, errors).

The tracker runs with configs/tiny's nets at flax's init, where MARN's heads give the exact
identity update: the tracking tests measure the step's own logic and fit_pose, not a network
(the refinement code is tests/test_pipeline.py's). One tracker setting serves every test, so it
compiles once.
"""

import json
import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from conftest import all_finite, cli_error

from jaxpose import metrics
from jaxpose.config import load_config, override
from jaxpose.data import video as video_mod
from jaxpose.data.bop import BopDataset
from jaxpose.decode import Detections
from jaxpose.pipeline import PoseModel
from jaxpose.track import (
    TrackState,
    init_state,
    main,
    make_tracker,
    merge_detections,
    read_depth,
    tracking_score,
)

VIDEO = video_mod.VideoConfig(
    num_frames=6,
    num_objects=2,
    seed=3,
    height=96,
    width=128,
    depth_range_m=(0.35, 0.45),
    rot_deg_per_frame=3.0,
    shift_px_per_frame=1.0,
    depth_amplitude_m=0.004,
)


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    """The tiny video: (dataset root, BopDataset, frames, depth (F, H, W) m, obj_id, R, t)."""
    root = tmp_path_factory.mktemp("video") / "video"
    scene = video_mod.ensure_video(root, VIDEO, progress=False)
    ds = BopDataset(root, split="test")
    cams = json.loads((scene / "scene_camera.json").read_text())
    frames = np.stack([ds[i].rgb for i in range(len(ds))])
    depth = np.stack(
        [
            read_depth(scene / "depth" / f"{i:06d}.png", cams[str(i)]["depth_scale"])
            for i in range(len(ds))
        ]
    )
    R = np.stack([ds[i].instances.R for i in range(len(ds))])
    t = np.stack([ds[i].instances.t for i in range(len(ds))])
    return root, ds, frames, depth, ds[0].instances.obj_id, R, t


@pytest.fixture(scope="module")
def tracker(tiny_objects):
    cfg = override(load_config("configs/tiny"), **{"pipeline.max_detections": 2})
    model = PoseModel(cfg=cfg, num_classes=tiny_objects.num_classes)
    variables = model.init(jax.random.key(0, impl="rbg"))
    camera = {"K": VIDEO.K, "height": VIDEO.height, "width": VIDEO.width}
    track = make_tracker(variables, tiny_objects, camera, cfg, iterations=1, fit_steps=20)
    return cfg, track


def _angle_deg(R_a, R_b):
    c = (np.trace(R_a @ np.swapaxes(R_b, -1, -2), axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def test_video_trajectories_are_smooth_and_deterministic(video, tmp_path):
    root, ds, frames, depth, obj_id, R, t = video
    assert frames.shape == (6, 96, 128, 3) and len(set(obj_id.tolist())) == 2
    # constant angular velocity: the same relative rotation between every two frames
    rel = R[1:] @ np.swapaxes(R[:-1], -1, -2)
    np.testing.assert_allclose(rel, np.broadcast_to(rel[:1], rel.shape), atol=2e-5)
    step = _angle_deg(R[1:], R[:-1])
    assert np.all(step <= VIDEO.rot_deg_per_frame + 1e-3) and np.all(step >= 0.5 * 3.0 - 1e-3)
    # the projected centre moves at most shift_px_per_frame (+ rounding of the mm files)
    K = VIDEO.K.astype(np.float64)
    c = t @ K.T
    c = c[..., :2] / c[..., 2:]
    speed = np.linalg.norm(np.diff(c, axis=0), axis=-1)
    assert speed.max() <= VIDEO.shift_px_per_frame * 1.01 and speed.max() > 0.3
    assert np.abs(np.diff(t[..., 2], axis=0)).max() <= VIDEO.depth_amplitude_m * 2 * math.pi / 6
    # same seed, same video
    again = video_mod.ensure_video(tmp_path / "again", VIDEO, progress=False)
    a = cv2.imread(str(again / "rgb" / "000004.png"))
    np.testing.assert_array_equal(a[..., ::-1], frames[4])
    with pytest.raises(ValueError, match="another video"):
        video_mod.ensure_video(tmp_path / "again", video_mod.VideoConfig(num_frames=3))


def test_video_ground_truth_reprojects(video):
    """Model vertices projected with the written poses (float64 numpy) land on the written masks
    and at the written depths."""
    root, ds, frames, depth, obj_id, R, t = video
    K = VIDEO.K.astype(np.float64)
    scene = root / "test" / "000000"
    for f in (0, 5):
        for g, o in enumerate(obj_id):
            v = trimesh.load(root / "models" / f"obj_{int(o):06d}.ply", process=False).vertices
            x = np.asarray(v, np.float64) / 1000.0 @ R[f, g].T + t[f, g]
            uv = x @ K.T
            uv = uv[:, :2] / uv[:, 2:]
            mask = cv2.imread(str(scene / "mask" / f"{f:06d}_{g:06d}.png"), 0) > 0
            ys, xs = np.nonzero(mask)
            # the silhouette covers the pixel centres inside the projected model: its extent
            # is the projected vertices' (within a pixel) and no pixel lies outside their hull
            lo, hi = uv.min(0), uv.max(0)
            box = np.array([xs.min(), ys.min(), xs.max(), ys.max()], np.float64)
            assert np.all(box[:2] >= lo - 0.5) and np.all(box[2:] <= hi + 0.5), (box, lo, hi)
            np.testing.assert_allclose(box, np.concatenate([lo, hi]), atol=1.5)
            hull = cv2.convexHull(uv.astype(np.float32))
            inside = [
                cv2.pointPolygonTest(hull, (float(x), float(y)), True)
                for x, y in zip(xs, ys, strict=True)
            ]
            assert min(inside) > -0.75
            # the nearest surface along the ray through the mask's pixels is the model's: the
            # depth image there lies within the model's depth range at this pose
            vis = cv2.imread(str(scene / "mask_visib" / f"{f:06d}_{g:06d}.png"), 0) > 0
            d = depth[f][vis]
            assert np.all(d >= x[:, 2].min() - 1e-3) and np.all(d <= x[:, 2].max() + 1e-3)


def test_tracking_with_depth_fit_follows_ground_truth(video, tracker, tiny_objects):
    root, ds, frames, depth, obj_id, R, t = video
    cfg, track = tracker
    idx = np.array([ds.obj_index(int(o)) for o in obj_id])
    state = init_state(2, idx, R[0], t[0])
    points = np.asarray(tiny_objects.meshes.points, np.float64)
    diam = np.asarray(tiny_objects.meshes.diameter, np.float64)[idx]
    held = []
    for f in range(len(frames)):
        state, out = track(state, frames[f], depth[f])
        assert not bool(out.redetected)  # good tracks: no PPN
        assert np.all(np.asarray(out.valid)) and np.all(np.asarray(out.obj_idx) == idx)
        assert np.all(np.asarray(out.score) > 0.6), np.asarray(out.score)
        for g in range(2):
            err = metrics.add(out.R[g], out.t[g], R[f, g], t[f, g], points[idx[g]])
            assert err < 0.03 * diam[g], (f, g, err / diam[g])
        held.append(
            [metrics.add(R[0, g], t[0, g], R[f, g], t[f, g], points[idx[g]]) for g in range(2)]
        )
    assert np.all(np.asarray(held[-1]) > 0.05 * diam)  # the objects moved away from frame 0
    assert int(state.frame) == len(frames)


def test_redetection_when_the_score_drops(video, tracker):
    root, ds, frames, depth, obj_id, R, t = video
    cfg, track = tracker
    idx = np.array([ds.obj_index(int(o)) for o in obj_id])
    # empty state: the first step detects
    state, out = track(init_state(2), frames[0], depth[0])
    assert bool(out.redetected)
    # a track put beside its object (off by about a diameter) scores low: the next step
    # re-detects; so it does after a track left the image (off by 1 m)
    for shift_m, lost in ((0.05, False), (1.0, True)):
        t_off = t[0].copy()
        t_off[0] += [shift_m, 0.0, 0.0]
        state, out = track(init_state(2, idx, R[0], t_off), frames[0], depth[0])
        assert not bool(out.redetected) and bool(state.needs_detect)
        assert (
            bool(out.valid[0]) != lost and float(out.score[0]) < 0.3 and float(out.score[1]) > 0.6
        )
        state, out = track(state, frames[1], depth[1])
        assert bool(out.redetected)
    # good tracks with threshold 0 never re-detect
    state = init_state(2, idx, R[0], t[0])
    for f in range(3):
        state, out = track(state, frames[f], depth[f])
        assert not bool(out.redetected)


def test_tracking_score_separates_true_and_wrong_poses(video, tiny_objects):
    """At the true pose most of the silhouette agrees (depth and colour scores); 50 % farther
    along the same ray, where the silhouette still lies on the object, the depth score sees
    none of it."""
    root, ds, frames, depth, obj_id, R, t = video
    idx = jnp.asarray([ds.obj_index(int(o)) for o in obj_id], jnp.int32)
    img = jnp.asarray(frames[2], jnp.float32) / 255.0
    K = jnp.asarray(VIDEO.K)
    R2, t2 = jnp.asarray(R[2], jnp.float32), jnp.asarray(t[2], jnp.float32)
    score = jax.jit(tracking_score)
    at_gt = score(tiny_objects, img, K, R2, t2, idx, jnp.asarray(depth[2]))
    off = score(tiny_objects, img, K, R2, t2 * 1.5, idx, jnp.asarray(depth[2]))
    assert np.all(np.asarray(at_gt) > 0.7) and np.all(np.asarray(off) < 0.05)
    color = score(tiny_objects, img, K, R2, t2, idx, None)
    assert np.all(np.asarray(color) > 0.6)
    assert np.all((np.asarray(color) >= 0) & (np.asarray(color) <= 1))


def _detections(cls, valid, z):
    d = len(cls)
    R = np.tile(np.eye(3, dtype=np.float32), (d, 1, 1))
    t = np.stack([np.zeros(d), np.zeros(d), np.asarray(z, np.float64)], 1).astype(np.float32)
    zeros = lambda *s: jnp.zeros((1, d, *s), jnp.float32)
    return Detections(
        class_idx=jnp.asarray([cls], jnp.int32),
        cell_ij=jnp.zeros((1, d, 2), jnp.int32),
        quat=zeros(4),
        R=jnp.asarray(R[None]),
        center_px=zeros(2),
        t_z_m=jnp.asarray([z]),
        t=jnp.asarray(t[None]),
        box_xyxy=zeros(4),
        score=jnp.ones((1, d)),
        valid=jnp.asarray([valid]),
    )


def _merge_reference(obj, valid, score, det_cls, det_valid, threshold):
    """The merge rule of merge_detections, slot by slot in plain Python."""
    obj, valid, src = list(obj), list(valid), [None] * len(obj)
    taken = set()
    for s in range(len(obj)):
        if valid[s] and score[s] < threshold:
            for j, (c, ok) in enumerate(zip(det_cls, det_valid, strict=True)):
                if ok and c == obj[s]:
                    src[s] = j
                    taken.add(j)
                    break
    held = {obj[s] for s in range(len(obj)) if valid[s]}
    cand, seen = [], set()
    for j, (c, ok) in enumerate(zip(det_cls, det_valid, strict=True)):
        if ok and c not in held and c not in seen:
            cand.append(j)
            seen.add(c)
    for s in range(len(obj)):
        if not valid[s] and cand:
            src[s] = cand.pop(0)
            obj[s], valid[s] = det_cls[src[s]], True
    return obj, valid, src


@pytest.mark.parametrize(
    "obj, valid, score, det_cls, det_valid",
    [
        ([0, 1, 0, 0], [True, True, False, False], [0.9, 0.1], [1, 2, 2, 0], [1, 1, 1, 1]),
        ([3, 1, 0, 2], [True, False, True, False], [0.2, 0, 0.2, 0], [4, 3, 5, 0], [1, 1, 0, 1]),
        ([0, 0, 0, 0], [False] * 4, [0] * 4, [2, 1, 2, 6], [1, 1, 1, 0]),
    ],
)
def test_merge_detections_matches_reference(obj, valid, score, det_cls, det_valid):
    score = (list(score) + [0.0] * 4)[:4]
    state = init_state(4)
    state = state.replace(
        obj_idx=jnp.asarray(obj, jnp.int32),
        valid=jnp.asarray(valid),
        score=jnp.asarray(score, jnp.float32),
    )
    z = [1.0 + 0.1 * j for j in range(4)]
    det = _detections(det_cls, [bool(v) for v in det_valid], z)
    R, t, o, v = jax.jit(merge_detections, static_argnums=2)(state, det, 0.5)
    ref_obj, ref_valid, src = _merge_reference(
        obj, valid, score, det_cls, [bool(v) for v in det_valid], 0.5
    )
    assert np.asarray(o).tolist() == ref_obj and np.asarray(v).tolist() == ref_valid
    for s in range(4):
        want = z[src[s]] if src[s] is not None else float(state.t[s, 2])
        assert float(t[s, 2]) == pytest.approx(want)


def test_state_stays_finite_with_invalid_slots(video, tracker):
    root, ds, frames, depth, obj_id, R, t = video
    cfg, track = tracker
    idx = np.array([ds.obj_index(int(o)) for o in obj_id])
    R0 = R[0].copy()
    R0[1] = np.nan  # a broken pose: the slot starts invalid
    state = init_state(2, idx, R0, t[0])
    assert np.asarray(state.valid).tolist() == [True, False] and all_finite(state)
    bad = frames[1].astype(np.float32) / 255.0
    bad[:10] = np.nan  # a damaged frame
    for frame in (frames[1], bad):
        state, out = track(state, frame, depth[1])
        assert isinstance(state, TrackState) and all_finite(state) and all_finite(out)
        assert bool(out.valid[0]) and not bool(out.valid[1]) and float(out.score[1]) == 0.0
    # a pose behind the camera is invalid from the start
    t_behind = t[0].copy()
    t_behind[0, 2] = -0.5
    assert not bool(init_state(2, idx, R[0], t_behind).valid[0])


def test_tracker_input_errors(tracker, video):
    root, ds, frames, depth, obj_id, R, t = video
    cfg, track = tracker
    with pytest.raises(ValueError, match="depth"):
        track(init_state(2), frames[0])
    with pytest.raises(ValueError, match="frame"):
        track(init_state(2), frames[0][:50], depth[0][:50])
    with pytest.raises(ValueError, match="slots"):
        track(init_state(3), frames[0], depth[0])
    with pytest.raises(ValueError, match="3 poses for 2 slots"):
        init_state(2, [0, 1, 2], np.tile(np.eye(3), (3, 1, 1)), np.ones((3, 3)))
    with pytest.raises(ValueError, match="together"):
        init_state(2, [0], None, None)


def test_cli_writes_poses_and_video(video, tiny_run, tmp_path, capsys):
    root, ds, frames, depth, obj_id, R, t = video
    out = tmp_path / "track"
    summary = main(
        [
            "--checkpoint",
            str(tiny_run),
            "--frames",
            str(root / "test" / "000000"),
            "--out",
            str(out),
            "--init-gt",
            "--iterations",
            "1",
            "--max-frames",
            "3",
            "--strip",
            "2",
        ]
    )
    poses = json.loads((out / "poses.json").read_text())
    assert len(poses["per_frame"]) == 3 and poses["init_gt"] and poses["depth"]
    first = poses["per_frame"][0]["poses"]
    assert {p["obj_id"] for p in first} == set(obj_id.tolist())
    assert all("add_s_correct" in p and len(p["t_m"]) == 3 for p in first)
    cap = cv2.VideoCapture(str(out / "overlay.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 3
    strip = cv2.imread(str(out / "strip.png"))
    assert strip.shape[1] == 2 * VIDEO.width
    assert not poses["per_frame"][0]["redetected"]  # --init-gt: the first frame refines
    assert summary["redetections"] == sum(r["redetected"] for r in poses["per_frame"])
    assert "wrote" in capsys.readouterr().out


def test_cli_errors_name_the_input(tiny_run, tmp_path, capsys):
    run = lambda *argv: cli_error(
        capsys, main, ["--checkpoint", str(tiny_run), "--out", str(tmp_path / "o"), *argv]
    )
    err = run("--frames", str(tmp_path / "nope"))
    assert "--frames" in err and "nope" in err
    plain = tmp_path / "plain"
    plain.mkdir()
    cv2.imwrite(str(plain / "a.png"), np.zeros((8, 8, 3), np.uint8))
    assert "--camera is needed" in run("--frames", str(plain))
    assert "K.json" in run("--frames", str(plain), "--camera", str(tmp_path / "K.json"))
