"""MARN input crops: projected-box mask and a window on the projected object centre.

Paper, "Input Crops": the real image is *masked* (not cropped) by the axis-aligned box of the
object's projected 3D bounding box at the current pose, padded by epsilon = 10 px per side;
then a fixed H x W (256 x 256) window centred on the projected object centre is cut from it.
The rendered crop is drawn with ``K_crop`` so that it aligns with the real crop pixel for pixel.

Conventions: pixel (row i, col j) has its centre at (x=j, y=i). A crop of width W_c is centred
on ``c`` when its middle, crop coordinates ((W_c - 1) / 2, (H_c - 1) / 2), falls on ``c``:
``top_left_xy = c - ((W_c - 1) / 2, (H_c - 1) / 2)`` and crop pixel (i, j) is the image sampled
at ``top_left_xy + (j, i)`` (bilinear, zeros outside the image, differentiable in the position).
Then ``K_crop = intrinsics_for_crop(K, top_left_xy)`` (principal point minus the top-left
corner) projects a point to crop coordinates ``uv - top_left_xy``.

Zoom-in crops (DeepIM style, ``zoom > 0``): the window's side in image pixels is ``zoom`` times
the larger side of the projected 3D box (unpadded) at the current pose, and it is resampled to
the crop size, so objects of any size and distance fill the crop. With ``scale = crop_w /
side`` crop pixel (i, j) is the image sampled at ``top_left_xy + (j, i) / scale``,
``top_left_xy = c - ((W_c - 1) / 2, (H_c - 1) / 2) / scale``, and ``K_crop = diag(scale, scale,
1) intrinsics_for_crop(K, top_left_xy)``; ``scale = K_crop[0, 0] / K[0, 0]``. ``zoom = 0`` is the
paper's fixed native-resolution window (scale 1).

Mask softness: ``softness_px = 0`` is the paper's hard box (inside, edges included, = 1). With
``softness_px = s > 0`` each edge is a logistic ramp ``sigmoid(distance_inside / s)`` (0.5 on the
padded edge), so the mask, and the crop, have gradients with respect to the pose through the
box corners, not only through the crop position.
"""

import jax
import jax.numpy as jnp
from flax import struct

from jaxpose import geometry
from jaxpose.flow import bilinear_sample, pixel_grid

# Projections of points near the camera plane are finite but can be huge; clamping keeps every
# later difference finite (far beyond any image, so the mask and crop are unchanged).
_MAX_ABS_PX = 1e6


def padded_box(uv_corners: jnp.ndarray, epsilon_px: float = 10.0) -> jnp.ndarray:
    """Axis-aligned box of projected corners, padded by ``epsilon_px`` per side.

    Args:
      uv_corners: (..., 8, 2) float pixels (any number of points works).
      epsilon_px: padding per side in pixels.

    Returns:
      (..., 4) float32 (x_min, y_min, x_max, y_max) in pixels.
    """
    uv = jnp.clip(uv_corners.astype(jnp.float32), -_MAX_ABS_PX, _MAX_ABS_PX)
    lo = jnp.min(uv, axis=-2) - epsilon_px
    hi = jnp.max(uv, axis=-2) + epsilon_px
    return jnp.concatenate([lo, hi], axis=-1)


def _mask_at(box: jnp.ndarray, xs: jnp.ndarray, ys: jnp.ndarray, softness_px: float):
    """Box (B, 4) evaluated at positions xs, ys (B, h, w) -> (B, h, w) float32."""
    x_min, y_min, x_max, y_max = (box[:, k, None, None] for k in range(4))
    if softness_px > 0:
        s = float(softness_px)
        return (
            jax.nn.sigmoid((xs - x_min) / s)
            * jax.nn.sigmoid((x_max - xs) / s)
            * jax.nn.sigmoid((ys - y_min) / s)
            * jax.nn.sigmoid((y_max - ys) / s)
        )
    inside = (xs >= x_min) & (xs <= x_max) & (ys >= y_min) & (ys <= y_max)
    return inside.astype(jnp.float32)


def box_mask(
    uv_corners: jnp.ndarray,
    height: int,
    width: int,
    epsilon_px: float = 10.0,
    softness_px: float = 0.0,
) -> jnp.ndarray:
    """Image-sized mask of the padded axis-aligned box of projected 3D box corners.

    Args:
      uv_corners: (..., 8, 2) float, projected corners in pixels.
      height, width: image size in pixels.
      epsilon_px: padding per side in pixels (paper: 10).
      softness_px: 0 for the hard box; > 0 for logistic edges of that width (module docstring).

    Returns:
      (..., height, width) float32 mask in [0, 1].
    """
    if uv_corners.ndim < 2 or uv_corners.shape[-1] != 2:
        raise ValueError(f"uv_corners must be (..., 8, 2), got shape {uv_corners.shape}")
    lead = uv_corners.shape[:-2]
    box = padded_box(uv_corners, epsilon_px).reshape(-1, 4)
    grid = pixel_grid(box.shape[0], height, width)
    mask = _mask_at(box, grid[..., 0], grid[..., 1], softness_px)
    return mask.reshape(*lead, height, width)


def _check_crop_hw(crop_hw) -> tuple[int, int]:
    if len(crop_hw) != 2 or min(crop_hw) < 1:
        raise ValueError(f"crop_hw must be (height, width) > 0, got {crop_hw}")
    return int(crop_hw[0]), int(crop_hw[1])


def _top_left(center_px: jnp.ndarray, crop_hw: tuple[int, int], scale: jnp.ndarray):
    half = jnp.array([(crop_hw[1] - 1) / 2.0, (crop_hw[0] - 1) / 2.0], jnp.float32)
    center = center_px.astype(jnp.float32)
    center = jnp.where(jnp.isfinite(center), center, 0.0)
    center = jnp.clip(center, -_MAX_ABS_PX, _MAX_ABS_PX)
    return center - half[None, :] / scale[:, None]


def zoom_scale(
    uv_corners: jnp.ndarray, crop_w: int, zoom: float | jnp.ndarray, image_hw: tuple[int, int]
) -> jnp.ndarray:
    """Crop pixels per image pixel of a zoom-in window (module docstring).

    uv_corners (B, 8, 2) projected box corners -> scale (B,) float32. The window side is
    ``zoom`` x the larger side of their axis-aligned box, kept between 8 px and 4 x the larger
    image side, so degenerate or huge projections give a finite scale.
    """
    uv = jnp.clip(uv_corners.astype(jnp.float32), -_MAX_ABS_PX, _MAX_ABS_PX)
    extent = jnp.max(jnp.max(uv, axis=-2) - jnp.min(uv, axis=-2), axis=-1)
    side = jnp.clip(zoom * extent, 8.0, 4.0 * max(image_hw))
    side = jnp.where(jnp.isfinite(side), side, 4.0 * max(image_hw))
    return crop_w / side


def crop_window(
    image: jnp.ndarray,
    center_px: jnp.ndarray,
    crop_hw: tuple[int, int] = (256, 256),
    scale: jnp.ndarray | None = None,
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Cuts a window centred on a sub-pixel position (zeros outside the image).

    Args:
      image: (B, H, W, C) float.
      center_px: (B, 2) float (x, y) pixels; the gradient flows into it.
      crop_hw: static (height, width) of the window.
      scale: (B,) crop pixels per image pixel (None: 1, the native resolution); the window
        covers crop_hw / scale image pixels, sampled bilinearly.

    Returns:
      crop (B, crop_h, crop_w, C) of image's dtype; top_left_xy (B, 2) float32, the image
      position of crop pixel (0, 0).
    """
    crop_h, crop_w = _check_crop_hw(crop_hw)
    if image.ndim != 4:
        raise ValueError(f"image must be (B, H, W, C), got shape {image.shape}")
    if center_px.shape != (image.shape[0], 2):
        raise ValueError(f"center_px must be (B, 2) = ({image.shape[0]}, 2), got {center_px.shape}")
    if scale is None:
        scale = jnp.ones((image.shape[0],), jnp.float32)
    top_left = _top_left(center_px, (crop_h, crop_w), scale)
    coords = _sample_positions(top_left, scale, crop_h, crop_w)
    return bilinear_sample(image, coords, padding="zeros"), top_left


def _sample_positions(top_left, scale, crop_h: int, crop_w: int) -> jnp.ndarray:
    """Image (x, y) of every crop pixel: (B, crop_h, crop_w, 2)."""
    grid = pixel_grid(top_left.shape[0], crop_h, crop_w)
    return grid / scale[:, None, None, None] + top_left[:, None, None, :]


@struct.dataclass
class Window:
    """A crop window on a posed object (B crops of h x w pixels).

    coords (B, h, w, 2) float32: image (x, y) of every crop pixel (sample the image there);
    K_crop (B, 3, 3): the intrinsics that render into the crop; scale (B,) crop pixels per image
    pixel; uv_corners (B, 8, 2) the projected 3D box corners, image pixels; in_front (B,) bool:
    every corner and the object origin in front of the camera.
    """

    coords: jnp.ndarray
    K_crop: jnp.ndarray
    scale: jnp.ndarray
    uv_corners: jnp.ndarray
    in_front: jnp.ndarray


def object_window(
    K: jnp.ndarray,
    R: jnp.ndarray,
    t: jnp.ndarray,
    bbox_min: jnp.ndarray,
    bbox_max: jnp.ndarray,
    crop_hw: tuple[int, int],
    image_hw: tuple[int, int],
    zoom: float | jnp.ndarray = 0.0,
) -> Window:
    """The window centred on the projected object origin at pose (R, t) (module docstring).

    K (B, 3, 3) of the image (image_hw = (H, W)); R (B, 3, 3), t (B, 3) metres; bbox_min /
    bbox_max (B, 3) metres, object frame; zoom 0: native resolution, > 0: ``zoom`` x the
    projected box's larger side (a Python number, or a traced scalar array, which must be > 0:
    a zoom-in window whose zoom varies under `jit`). Finite for any pose (see
    ``Window.in_front``).
    """
    crop_h, crop_w = _check_crop_hw(crop_hw)
    corners = geometry.box_corners(bbox_min, bbox_max)
    uv, corner_valid = geometry.project_box(K, R, t, corners)
    center_px, t_z_m = geometry.center_from_translation(t, K)
    if not isinstance(zoom, jax.Array) and float(zoom) <= 0:  # the native-resolution window
        scale = jnp.ones((K.shape[0],), jnp.float32)
    else:
        scale = zoom_scale(uv, crop_w, zoom, image_hw)
    top_left = _top_left(center_px, (crop_h, crop_w), scale)
    K_crop = geometry.intrinsics_for_crop(K, top_left)
    K_crop = K_crop * jnp.stack([scale, scale, jnp.ones_like(scale)], axis=-1)[..., None]
    return Window(
        coords=_sample_positions(top_left, scale, crop_h, crop_w),
        K_crop=K_crop,
        scale=scale,
        uv_corners=uv,
        in_front=jnp.all(corner_valid, axis=-1) & (t_z_m > 0),
    )


def real_crop(
    image: jnp.ndarray,
    K: jnp.ndarray,
    R: jnp.ndarray,
    t: jnp.ndarray,
    bbox_min: jnp.ndarray,
    bbox_max: jnp.ndarray,
    crop_hw: tuple[int, int] = (256, 256),
    epsilon_px: float = 10.0,
    softness_px: float = 0.0,
    zoom: float | jnp.ndarray = 0.0,
    masked: bool = True,
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """The real-image MARN input: box-masked image, window on the projected object centre.

    The mask is evaluated at the crop's sample positions (the same box as masking the whole
    image first; the two differ only by bilinear mixing within one pixel of the mask edge) so
    the full-resolution image is never masked.

    Args:
      image: (B, H, W, 3) float32 RGB in [0, 1].
      K: (B, 3, 3) or (3, 3) float32 intrinsics of ``image`` in pixels.
      R: (B, 3, 3), t: (B, 3) metres: current pose estimate T_cam_obj.
      bbox_min, bbox_max: (B, 3) metres, the object's 3D bounding box in the object frame.
      crop_hw: static (height, width) of the crop (paper: 256 x 256).
      epsilon_px: box padding per side in pixels (paper: 10).
      softness_px: mask edge softness (module docstring); 0 is the paper's hard mask.
      zoom: 0 for the paper's native-resolution window; > 0 for a zoom-in window of ``zoom`` x
        the projected box's larger side (module docstring); a traced scalar is a zoom-in
        window (`object_window`).
      masked: static; True masks the crop to the padded box (paper), False keeps the whole
        window (the validity test still uses the padded box).

    Returns:
      crop (B, crop_h, crop_w, 3) float32, zeros outside the image and outside the mask;
      K_crop (B, 3, 3) float32, the intrinsics to render the matching crop with;
      valid (B,) bool: all box corners in front of the camera and the padded box overlaps the
      image. Invalid entries still hold finite values.
    """
    crop_h, crop_w = _check_crop_hw(crop_hw)
    if image.ndim != 4 or image.shape[-1] != 3:
        raise ValueError(f"image must be (B, H, W, 3), got shape {image.shape}")
    b, height, width, _ = image.shape
    if K.shape == (3, 3):
        K = jnp.broadcast_to(K, (b, 3, 3))
    for name, arr, shape in (
        ("K", K, (b, 3, 3)),
        ("R", R, (b, 3, 3)),
        ("t", t, (b, 3)),
        ("bbox_min", bbox_min, (b, 3)),
        ("bbox_max", bbox_max, (b, 3)),
    ):
        if arr.shape != shape:
            raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")

    win = object_window(K, R, t, bbox_min, bbox_max, (crop_h, crop_w), (height, width), zoom)
    crop = bilinear_sample(image, win.coords, padding="zeros")
    box = padded_box(win.uv_corners, epsilon_px)
    if masked:
        mask = _mask_at(box, win.coords[..., 0], win.coords[..., 1], softness_px)
        crop = crop * mask[..., None].astype(crop.dtype)

    overlaps = (
        (box[:, 2] >= 0) & (box[:, 0] <= width - 1) & (box[:, 3] >= 0) & (box[:, 1] <= height - 1)
    )
    valid = win.in_front & overlaps
    K_crop = win.K_crop
    return crop, K_crop, valid
