"""Bilinear sampling and flow-guided feature warping (paper eq. 2-3).

Pixel convention (project-wide): pixel (row i, col j) has its centre at image coordinates
(x=j, y=i); coordinates and flows are in pixels, (x, y) = (dx, dy) order.

Border handling (both functions): ``padding="zeros"`` (default) treats every pixel outside the
image as 0, so each of the four bilinear neighbours contributes only if it lies inside; a sample
fades linearly to 0 within one pixel outside the image and is exactly 0 (with zero gradient)
beyond. This is PyTorch ``grid_sample(padding_mode="zeros", align_corners=True)``.
``padding="border"`` clamps the sample position to the image (edge pixels repeat; zero gradient
with respect to the position outside). The optional validity mask is True where the sample
position lies inside ``[0, W-1] x [0, H-1]``, i.e. all of its weight comes from real pixels.

Everything is differentiable in the image/features and in the coordinates/flow (the gradient
with respect to the position is the piecewise-linear one of bilinear interpolation, undefined
only on the measure-zero set of integer positions, where JAX takes the one-sided value).
Non-finite-free by construction: positions are clamped before the integer conversion, so huge
coordinates (e.g. from a point projected close to the camera plane) give finite zeros.
"""

from typing import Literal

import jax.numpy as jnp

Padding = Literal["zeros", "border"]


def _check_padding(padding: str) -> None:
    if padding not in ("zeros", "border"):
        raise ValueError(f"padding must be 'zeros' or 'border', got {padding!r}")


def bilinear_sample(
    image: jnp.ndarray,
    coords_xy: jnp.ndarray,
    padding: Padding = "zeros",
    return_valid: bool = False,
) -> jnp.ndarray | tuple[jnp.ndarray, jnp.ndarray]:
    """Samples ``image`` bilinearly at sub-pixel positions.

    Args:
      image: (B, H, W, C) any float dtype (the output has this dtype).
      coords_xy: (B, h, w, 2) float, sample positions in pixels of ``image``, (x, y) order.
      padding: "zeros" or "border" (see the module docstring).
      return_valid: also return the (B, h, w) bool mask of positions inside the image.

    Returns:
      (B, h, w, C) samples, and the validity mask if ``return_valid``.
    """
    _check_padding(padding)
    if image.ndim != 4:
        raise ValueError(f"image must be (B, H, W, C), got shape {image.shape}")
    if coords_xy.ndim != 4 or coords_xy.shape[-1] != 2 or coords_xy.shape[0] != image.shape[0]:
        raise ValueError(
            f"coords_xy must be (B, h, w, 2) with B = {image.shape[0]}, got {coords_xy.shape}"
        )
    b, height, width, channels = image.shape
    _, h_out, w_out, _ = coords_xy.shape
    coords = coords_xy.astype(jnp.promote_types(coords_xy.dtype, jnp.float32))
    x, y = coords[..., 0], coords[..., 1]
    valid = (x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)

    if padding == "border":
        x = jnp.clip(x, 0.0, width - 1.0)
        y = jnp.clip(y, 0.0, height - 1.0)
    else:
        # Beyond one pixel outside every neighbour is padding: clamping there keeps the value
        # (0) and its gradient (0) and keeps the int conversion below in range.
        x = jnp.clip(x, -1.0, float(width))
        y = jnp.clip(y, -1.0, float(height))

    x0f = jnp.floor(x)
    y0f = jnp.floor(y)
    wx1 = x - x0f
    wy1 = y - y0f
    wx0 = 1.0 - wx1
    wy0 = 1.0 - wy1
    x0 = x0f.astype(jnp.int32)
    y0 = y0f.astype(jnp.int32)

    flat = image.reshape(b, height * width, channels)
    out = jnp.zeros((b, h_out * w_out, channels), image.dtype)
    for dy, wy in ((0, wy0), (1, wy1)):
        for dx, wx in ((0, wx0), (1, wx1)):
            xi = x0 + dx
            yi = y0 + dy
            inside = (xi >= 0) & (xi <= width - 1) & (yi >= 0) & (yi <= height - 1)
            idx = jnp.clip(yi, 0, height - 1) * width + jnp.clip(xi, 0, width - 1)
            gathered = jnp.take_along_axis(flat, idx.reshape(b, h_out * w_out, 1), axis=1)
            weight = jnp.where(inside, wx * wy, 0.0).reshape(b, h_out * w_out, 1)
            out = out + weight.astype(image.dtype) * gathered
    out = out.reshape(b, h_out, w_out, channels)
    if return_valid:
        return out, valid
    return out


def pixel_grid(batch: int, height: int, width: int, dtype=jnp.float32) -> jnp.ndarray:
    """(batch, height, width, 2) pixel-centre coordinates (x=j, y=i)."""
    ys, xs = jnp.meshgrid(
        jnp.arange(height, dtype=dtype), jnp.arange(width, dtype=dtype), indexing="ij"
    )
    grid = jnp.stack([xs, ys], axis=-1)
    return jnp.broadcast_to(grid[None], (batch, height, width, 2))


def backproject_depth(depth: jnp.ndarray, K: jnp.ndarray) -> jnp.ndarray:
    """Camera-frame points (N, H, W, 3) metres of each pixel's centre at its depth: depth
    (N, H, W) metres along the optical axis (0 off the object gives the camera origin), K
    (N, 3, 3) the camera (or crop) intrinsics."""
    n, h, w = depth.shape
    uv = pixel_grid(n, h, w, depth.dtype)
    pix = jnp.concatenate([uv, jnp.ones((n, h, w, 1), depth.dtype)], -1)
    rays = jnp.einsum("nij,nhwj->nhwi", jnp.linalg.inv(K).astype(depth.dtype), pix)
    return rays * depth[..., None]


def warp(
    features: jnp.ndarray,
    flow: jnp.ndarray,
    padding: Padding = "zeros",
    return_valid: bool = False,
) -> jnp.ndarray | tuple[jnp.ndarray, jnp.ndarray]:
    """Flow-guided bilinear warp, eq. 2-3: ``F_w(x) = F_r(x + flow(x))``.

    Following the paper (and FlowNet2's warping layer) the feature map is sampled at the
    position the flow points to, with the flow given on the output grid. (With a flow from
    render to image, sampling F_im would be the geometric inverse; the paper warps F_r, and the
    flow net is trained end to end through this op, so we do as the paper.)

    Args:
      features: (B, H, W, C) feature map F_r, any float dtype (the output has this dtype).
      flow: (B, H, W, 2) flow in pixels, (dx, dy) order.
      padding: "zeros" or "border" (see the module docstring).
      return_valid: also return the (B, H, W) bool mask of samples inside the feature map.

    Returns:
      (B, H, W, C) warped features F_w, and the validity mask if ``return_valid``.
    """
    if features.ndim != 4:
        raise ValueError(f"features must be (B, H, W, C), got shape {features.shape}")
    if flow.shape != (*features.shape[:3], 2):
        raise ValueError(
            f"flow must be (B, H, W, 2) = {(*features.shape[:3], 2)}, got {flow.shape}"
        )
    b, height, width, _ = features.shape
    dtype = jnp.promote_types(flow.dtype, jnp.float32)
    coords = pixel_grid(b, height, width, dtype) + flow.astype(dtype)
    return bilinear_sample(features, coords, padding=padding, return_valid=return_valid)
