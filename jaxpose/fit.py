"""Test-time pose fitting through the differentiable renderer: `fit_pose`.

    obs = Observation(image=rgb, mask=instance_masks)          # (H, W, 3), (N, H, W)
    fit = fit_pose(objects, obj_idx, R0, t0, K, obs, steps=50, weights={"mask": 1, "rgb": 1})
    fit.R, fit.t                                               # (N, 3, 3), (N, 3) metres

Gradient descent (Adam) on a render-and-compare loss, for N instances at once (one batched
render per step), in a `lax.scan` of a static number of steps: pure, works under jit and vmap.

Parameterisation. Each instance has 6 free numbers x = (x_rot, x_trans), zero at the start:
  R = exp(rot_unit_rad * x_rot) R0        (an so(3) increment applied on the left, in the camera
                                           frame, as the MARN update: the object turns about its
                                           own origin)
  d = trans_unit_frac * diameter * x_trans (a camera-frame increment, metres)
  t = (z / z0) (t0 + (d_x, d_y, 0)),  z = max(z0 + d_z, min_t_z_m),  z0 = t0_z
i.e. d_x, d_y shift the object in the plane of its initial depth and d_z moves it along the
ray through it (to first order t = t0 + d). Along the ray the silhouette only scales, which
images constrain much less than a sideways shift; with plain t = t0 + d that weak direction
mixes into x and z, and on tests/test_fit.py's scenes (50 steps) the mean depth error was
1.4-2x larger: 3.3 -> 2.4 % of the diameter with the mask term, 2.3 -> 1.2 % with mask + raw
RGB (the worst instances did not improve). One unit of x is 0.1 rad (5.7 deg) or 10 %
of the object's diameter by default: a rotation and a translation error that change the render
about as much, which lets one learning rate serve both. Adam moves each coordinate by about
`learning_rate` units per step at first; the rate decays (cosine) to a tenth over the steps.

The crop. Everything is compared in one crop_size x crop_size window (`crops.object_window`)
centred on the object at the *initial* pose, `zoom` x its projected box wide (2 by default, room
for an initial error of about half the object), cut once from the observation. The window stays
put while the pose moves, so every iterate is scored by the same loss and the best can be picked.

The loss of one instance (each term optional, weighted by `weights`; a term whose weight is
the Python number 0 is not computed):
  "mask": sum (m_r - m_o)^2 / sum (m_r^2 + m_o^2) between the render's antialiased coverage m_r
    and the observed mask m_o (e.g. a segmenter's): 1 - Dice for hard masks, in [0, 1], zero
    only where the two agree (a soft IoU, sum m_r m_o / sum (m_r + m_o - m_r m_o), is not
    smallest there for blurred masks: fits drifted up to 6 deg from the truth). Averaged over a
    blur pyramid (`blur_px`, Gaussian sigmas in crop pixels: the blurred levels give gradients
    when the silhouettes barely overlap, the sharp level the precision).
  "rgb": Charbonnier distance sqrt(d^2 + 0.01^2) - 0.01 between the render (black background)
    and the observed image multiplied by the observed mask, so the scene's background never
    counts; averaged over the union of both masks, over the same pyramid. Without an observed
    mask the observed image is masked by the render's (hard, no-gradient) mask instead. With
    `rgb_normalize` (default) both are divided by their brightness, x / (mean_c x + 0.05),
    first: Lambertian shading under white light scales a pixel's three channels alike, so the
    scene's unknown lighting cancels while hue and saturation remain (the built-in synthetic
    test set is lit at random: from the "small" starts of bench/fit_pose.py, 50 steps at
    learning rate 0.1, mask + raw RGB took ADD(-S) from 70 % to 64 %, mask + normalised
    colour to 82 %; the mask alone reaches 88 % there). The render is shaded with
    `light_dir_cam`, `ambient`, `diffuse` (see `renderers.render`).
  "depth": Charbonnier distance (in diameters) between rendered and observed depth, averaged
    where both are valid (rendered surface, observed depth > 0), sharp level only.
Occluded parts are not modelled: an occluder's pixels count as a mismatch.

Result: the best iterate (lowest loss among the initial pose, the pose after each step and the
final pose; so the loss of the returned pose never exceeds the initial one), every loss, and a
validity mask. Under jit nothing raises and every output is finite: non-finite inputs or
gradients become "no move", and `valid` says which instances were fitted.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from jaxpose import crops, geometry
from jaxpose.flow import bilinear_sample
from jaxpose.objects import ObjectSet
from renderers import render

__all__ = [
    "FitResult",
    "Observation",
    "TERMS",
    "crop_observation",
    "fit_pose",
    "normalize_brightness",
]

TERMS = ("mask", "rgb", "depth")
_CHARB_EPS = 0.01
_BRIGHTNESS_EPS = 0.05  # below this level (the black background) colours fade to 0


@struct.dataclass
class Observation:
    """What the pose is fitted to, in the camera of K (image size H x W).

    image (N, H, W, 3) or (H, W, 3) shared by all instances, float [0, 1] (uint8 is scaled);
    mask (N, H, W) bool or float [0, 1], each instance's visible silhouette, or None;
    depth (N, H, W) or (H, W) metres, 0 where unknown, or None.
    """

    image: jax.Array
    mask: jax.Array | None = None
    depth: jax.Array | None = None


@struct.dataclass
class FitResult:
    """`fit_pose`'s output, N instances, T = steps.

    R (N, 3, 3), t (N, 3) metres: the best iterate; losses (N, T + 1) float32: the loss at the
    initial pose (index 0) and after each step; best_step (N,) int32 index of the returned pose
    in `losses`; valid (N,) bool: the initial pose was finite and in front of the camera, the
    observed mask (when the mask or rgb term uses it) covers some of the crop, and the result
    is finite. Invalid instances hold finite placeholders.
    """

    R: jax.Array
    t: jax.Array
    losses: jax.Array
    best_step: jax.Array
    valid: jax.Array


def _fail(msg: str) -> None:
    raise ValueError(f"fit_pose: {msg}")


def _check_shape(name: str, x: Any, shapes: Sequence[tuple[int, ...]]) -> None:
    s = tuple(np.shape(x))
    if s not in [tuple(e) for e in shapes]:
        want = " or ".join(str(tuple(e)) for e in shapes)
        _fail(f"{name} must have shape {want}, got {s}")


def _check_weights(weights: Mapping[str, Any] | None, obs: Observation) -> dict[str, Any]:
    """Weights by term: Python numbers (checked; 0 drops the term) or traced scalars (kept)."""
    weights = {"mask": 1.0} if weights is None else dict(weights)
    for k, w in weights.items():
        if k not in TERMS:
            _fail(f"weights has an unknown term {k!r}; choose from {TERMS}")
        if isinstance(w, jax.core.Tracer):
            if jnp.shape(w) != ():
                _fail(f"weights[{k!r}] must be a scalar, got shape {jnp.shape(w)}")
        elif not (np.ndim(w) == 0 and np.isfinite(w) and w >= 0):
            _fail(f"weights[{k!r}] must be a finite number >= 0, got {w!r}")
    used = {k: w for k, w in weights.items() if isinstance(w, jax.core.Tracer) or w > 0}
    if not used:
        _fail(f"weights must give some term a weight > 0, got {weights}")
    for term in ("mask", "depth"):
        if term in used and getattr(obs, term) is None:
            _fail(f"weights[{term!r}] = {weights[term]} but observation.{term} is None")
    return used


def _gaussian_matrix(size: int, sigma: float) -> np.ndarray:
    """(size, size) 1D Gaussian blur with zero padding (rows sum to 1 away from the edges)."""
    if sigma <= 0:
        return np.eye(size, dtype=np.float32)
    r = int(np.ceil(4 * sigma))
    norm = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2).sum()
    d = np.arange(size)[:, None] - np.arange(size)[None, :]
    g = np.where(np.abs(d) <= r, np.exp(-0.5 * (d / sigma) ** 2), 0.0) / norm
    return g.astype(np.float32)


def _blur(x: jax.Array, g: np.ndarray) -> jax.Array:
    """Separable blur of (N, S, S, C) by the (S, S) matrix g along both spatial axes."""
    return jnp.einsum("ij,njkc,lk->nilc", g, x, g)


def _charbonnier(d: jax.Array) -> jax.Array:
    return jnp.sqrt(d * d + _CHARB_EPS**2) - _CHARB_EPS


def normalize_brightness(rgb: jax.Array) -> jax.Array:
    """rgb / (its mean over channels + 0.05): the colour without the (white) shading's level."""
    return rgb / (jnp.mean(rgb, axis=-1, keepdims=True) + _BRIGHTNESS_EPS)


def _sample(x: jax.Array, coords: jax.Array) -> jax.Array:
    """x (N, H, W, C) or shared (H, W, C) at coords (N, S, S, 2) -> (N, S, S, C), zeros outside."""
    if x.ndim == 3:  # one image for all instances: one gather, no copy of the image per instance
        n, s_h, s_w, _ = coords.shape
        out = bilinear_sample(x[None], coords.reshape(1, n * s_h, s_w, 2), padding="zeros")
        return out.reshape(n, s_h, s_w, x.shape[-1])
    return bilinear_sample(x, coords, padding="zeros")


def crop_observation(obs: Observation, coords: jax.Array) -> dict[str, jax.Array]:
    """The observation at the window's sample positions, crop-sized (N, S, S, ...)."""
    image = obs.image
    if image.dtype == jnp.uint8:
        image = image.astype(jnp.float32) / 255.0
    image = jnp.nan_to_num(image.astype(jnp.float32))
    out = {"rgb": _sample(image, coords)}
    if obs.mask is not None:
        mask = jnp.nan_to_num(obs.mask.astype(jnp.float32))
        out["mask"] = _sample(mask[..., None], coords)[..., 0]
    if obs.depth is not None:
        depth = jnp.nan_to_num(obs.depth.astype(jnp.float32), posinf=0.0, neginf=0.0)
        known = (depth > 0).astype(jnp.float32)
        both = _sample(jnp.stack([depth * known, known], axis=-1), coords)
        # bilinear mixing with unknown (0) pixels would invent depths: keep fully known samples
        ok = both[..., 1] > 0.999
        out["depth"] = jnp.where(ok, both[..., 0] / jnp.where(ok, both[..., 1], 1.0), 0.0)
        out["depth_ok"] = ok
    return out


def _instance_losses(
    rendered: Any,
    obs: dict[str, jax.Array],
    weights: dict[str, Any],
    blurs: list[np.ndarray],
    diameter_m: jax.Array,
    rgb_normalize: bool,
) -> jax.Array:
    """(N,) weighted loss of each instance (module docstring)."""
    n = rendered.mask.shape[0]
    total = jnp.zeros((n,), jnp.float32)
    m_r = rendered.mask[..., None]
    if "mask" in obs:
        m_o = obs["mask"][..., None]
    else:
        m_o = jax.lax.stop_gradient((rendered.tri_id >= 0).astype(jnp.float32))[..., None]
    if "mask" in weights:
        terms = []
        for g in blurs:
            b_r, b_o = _blur(m_r, g), _blur(m_o, g)
            diff = jnp.sum((b_r - b_o) ** 2, axis=(1, 2, 3))
            terms.append(diff / (jnp.sum(b_r**2 + b_o**2, axis=(1, 2, 3)) + 1e-6))
        total = total + weights["mask"] * sum(terms) / len(terms)
    if "rgb" in weights:
        terms = []
        rgb_r, rgb_o = rendered.rgb, obs["rgb"] * m_o
        if rgb_normalize:
            rgb_r, rgb_o = normalize_brightness(rgb_r), normalize_brightness(rgb_o)
        for g in blurs:
            d = _blur(rgb_r, g) - _blur(rgb_o, g)
            w = jax.lax.stop_gradient(jnp.maximum(_blur(m_r, g), _blur(m_o, g)))[..., 0]
            err = jnp.mean(_charbonnier(d), axis=-1)
            terms.append(jnp.sum(w * err, axis=(1, 2)) / (jnp.sum(w, axis=(1, 2)) + 1e-6))
        total = total + weights["rgb"] * sum(terms) / len(terms)
    if "depth" in weights:
        ok = (rendered.tri_id >= 0) & obs["depth_ok"]
        err = _charbonnier((rendered.depth - obs["depth"]) / diameter_m[:, None, None])
        err = jnp.where(ok, err, 0.0)
        count = jnp.sum(ok, axis=(1, 2))
        total = total + weights["depth"] * jnp.sum(err, axis=(1, 2)) / jnp.maximum(count, 1)
    return total


def fit_pose(
    objects: ObjectSet,
    obj_idx: jax.Array,
    R0: jax.Array,
    t0: jax.Array,
    K: jax.Array,
    observation: Observation,
    *,
    steps: int = 50,
    learning_rate: float = 0.2,
    weights: Mapping[str, float] | None = None,
    crop_size: int = 64,
    zoom: float = 2.0,
    blur_px: Sequence[float] = (0.0, 2.0, 4.0),
    rot_unit_rad: float = 0.1,
    trans_unit_frac: float = 0.1,
    min_t_z_m: float = 0.05,
    rgb_normalize: bool = True,
    light_dir_cam: Sequence[float] | jax.Array = (0.0, 0.0, -1.0),
    ambient: float = 0.4,
    diffuse: float = 0.6,
) -> FitResult:
    """Fit N poses to an observation by gradient descent through the renderer (module docstring).

    Args:
      objects: the ObjectSet whose meshes are rendered (``objects.meshes.diameter`` sets the
        translation unit).
      obj_idx: (N,) int index into objects. R0 (N, 3, 3), t0 (N, 3) metres: initial poses
        (T_cam_obj), e.g. PPN's or MARN's.
      K: (3, 3) or (N, 3, 3) intrinsics of the observation, pixels.
      observation: `Observation` (image, optional mask and depth).
      steps: static number of Adam steps (>= 1). learning_rate: Adam's initial step, in units
        of x (module docstring), decayed by a cosine to a tenth.
      weights: {"mask", "rgb", "depth"} -> weight >= 0 (missing terms: 0); default
        {"mask": 1.0}. A term with a weight > 0 needs its part of the observation. A weight may
        be a traced scalar (one compiled fit for several weightings; the term is then always
        computed, and not checked).
      crop_size: side of the compared window in pixels (static); zoom: its side over the
        projected box's larger side at the initial pose; blur_px: the pyramid's sigmas, crop px.
      rot_unit_rad, trans_unit_frac: the units of x (radians; fraction of the diameter).
      min_t_z_m: smallest depth a pose may take, metres.
      rgb_normalize: compare colours divided by their brightness (module docstring); False
        compares raw RGB, for renders shaded like the scene.
      light_dir_cam, ambient, diffuse: shading of the render (`renderers.render`).

    Returns:
      FitResult (see its docstring). Works under jit (every argument but the arrays and
      traced weights static) and vmap; raises ValueError naming the argument for bad shapes,
      weights or sizes (TypeError for a wrong objects / observation type).
    """
    if not isinstance(objects, ObjectSet):
        raise TypeError(f"fit_pose: objects must be an ObjectSet, got {type(objects).__name__}")
    if not isinstance(observation, Observation):
        raise TypeError(
            f"fit_pose: observation must be an Observation, got {type(observation).__name__}"
        )
    if isinstance(steps, bool) or not isinstance(steps, int | np.integer) or steps < 1:
        _fail(f"steps must be an int >= 1, got {steps!r}")
    for name, v in (("learning_rate", learning_rate), ("zoom", zoom)):
        if not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
            _fail(f"{name} must be a finite number > 0, got {v!r}")
    for name, v in (("rot_unit_rad", rot_unit_rad), ("trans_unit_frac", trans_unit_frac)):
        if not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
            _fail(f"{name} must be a finite number > 0, got {v!r}")
    if isinstance(crop_size, bool) or not isinstance(crop_size, int | np.integer) or crop_size < 8:
        _fail(f"crop_size must be an int >= 8, got {crop_size!r}")
    blur_px = tuple(float(s) for s in blur_px)
    if not blur_px or any(not (np.isfinite(s) and s >= 0) for s in blur_px):
        _fail(f"blur_px must be a non-empty sequence of sigmas >= 0, got {blur_px}")
    weights = _check_weights(weights, observation)

    if np.ndim(obj_idx) != 1:
        _fail(f"obj_idx must have shape (N,), got {tuple(np.shape(obj_idx))}")
    n = int(np.shape(obj_idx)[0])
    if not jnp.issubdtype(jnp.result_type(obj_idx), jnp.integer):
        _fail(f"obj_idx must be an integer array, got {jnp.result_type(obj_idx)}")
    _check_shape("R0", R0, [(n, 3, 3)])
    _check_shape("t0", t0, [(n, 3)])
    _check_shape("K", K, [(3, 3), (n, 3, 3)])
    image_shape = tuple(np.shape(observation.image))
    if len(image_shape) not in (3, 4) or image_shape[-1] != 3:
        _fail(f"observation.image must have shape (N, H, W, 3) or (H, W, 3), got {image_shape}")
    h, w = image_shape[-3:-1]
    _check_shape("observation.image", observation.image, [(n, h, w, 3), (h, w, 3)])
    if observation.mask is not None:
        _check_shape("observation.mask", observation.mask, [(n, h, w)])
    if observation.depth is not None:
        _check_shape("observation.depth", observation.depth, [(n, h, w), (h, w)])

    obj_idx = jnp.asarray(obj_idx, jnp.int32)
    R0 = jnp.asarray(R0, jnp.float32)
    t0 = jnp.asarray(t0, jnp.float32)
    K = jnp.broadcast_to(jnp.asarray(K, jnp.float32), (n, 3, 3))
    ok0 = jnp.all(jnp.isfinite(R0), axis=(1, 2)) & jnp.all(jnp.isfinite(t0), axis=1)
    ok0 = ok0 & (t0[:, 2] >= min_t_z_m)
    R0 = jnp.where(ok0[:, None, None], R0, jnp.eye(3, dtype=jnp.float32))
    t0 = jnp.where(ok0[:, None], t0, jnp.array([0.0, 0.0, 1.0], jnp.float32))

    meshes = objects.meshes
    diameter_m = meshes.diameter[obj_idx]
    unit_t = trans_unit_frac * diameter_m
    win = crops.object_window(
        K,
        R0,
        t0,
        meshes.bbox_min[obj_idx],
        meshes.bbox_max[obj_idx],
        (crop_size, crop_size),
        (h, w),
        zoom,
    )
    # the observation is data, not a function of the pose: no gradient through the window
    obs = crop_observation(observation, jax.lax.stop_gradient(win.coords))
    K_crop = jax.lax.stop_gradient(win.K_crop)
    blurs = [_gaussian_matrix(crop_size, s) for s in blur_px]

    def pose(x):
        R = geometry.axis_angle_to_rotmat(rot_unit_rad * x[:, :3]) @ R0
        d = unit_t[:, None] * x[:, 3:]
        z = jnp.maximum(t0[:, 2] + d[:, 2], min_t_z_m)
        return R, (t0 + d.at[:, 2].set(0.0)) * (z / t0[:, 2])[:, None]

    def losses_at(x):
        R, t = pose(x)
        out = render(
            meshes,
            obj_idx,
            R,
            t,
            K_crop,
            height=crop_size,
            width=crop_size,
            light_dir_cam=light_dir_cam,
            ambient=ambient,
            diffuse=diffuse,
        )
        per = _instance_losses(out, obs, weights, blurs, diameter_m, rgb_normalize)
        return jnp.where(jnp.isfinite(per), per, jnp.inf)

    def total(x):
        per = losses_at(x)
        return jnp.sum(jnp.where(jnp.isfinite(per), per, 0.0)), per

    schedule = optax.cosine_decay_schedule(learning_rate, steps, alpha=0.1)
    optimizer = optax.adam(schedule)

    def step(carry, _):
        x, state = carry
        (_, per), g = jax.value_and_grad(total, has_aux=True)(x)
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        updates, state = optimizer.update(g, state)
        return (x + updates, state), (x, per)

    x0 = jnp.zeros((n, 6), jnp.float32)
    (x_last, _), (xs, per_steps) = jax.lax.scan(step, (x0, optimizer.init(x0)), None, length=steps)
    xs = jnp.concatenate([xs, x_last[None]], axis=0)  # (T + 1, N, 6)
    losses = jnp.concatenate([per_steps, losses_at(x_last)[None]], axis=0)  # (T + 1, N)
    best = jnp.argmin(losses, axis=0).astype(jnp.int32)
    x_best = jnp.take_along_axis(xs, best[None, :, None], axis=0)[0]
    R, t = pose(x_best)
    losses = jnp.moveaxis(losses, 0, 1)

    valid = ok0 & win.in_front & jnp.isfinite(jnp.min(losses, axis=1))
    if "mask" in obs and ("mask" in weights or "rgb" in weights):
        valid = valid & (jnp.sum(obs["mask"], axis=(1, 2)) >= 1.0)
    valid = valid & jnp.all(jnp.isfinite(R), axis=(1, 2)) & jnp.all(jnp.isfinite(t), axis=1)
    R = jnp.where(valid[:, None, None], R, R0)
    t = jnp.where(valid[:, None], t, t0)
    losses = jnp.where(jnp.isfinite(losses), losses, jnp.finfo(jnp.float32).max)
    return FitResult(R=R, t=t, losses=losses, best_step=best, valid=valid)
