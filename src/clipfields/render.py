"""Heatmap colours, PLY export and z-buffered point-splat rendering.

- :func:`heat_colors`: scores ``[M]`` -> colours ``[M,3] uint8``: a matplotlib colour map over
  the upper half of the scores (from the median to the maximum), blended over a dimmed grey copy
  of the scene colours below it, so the answer stands out while the scene stays readable.
- :func:`heatmap_ply`: a binary PLY with those colours and the raw ``score`` as a vertex property.
- :func:`render_points`: pinhole rendering of coloured points from a camera (``pose`` camera-to-
  world, OpenCV axes; ``K`` in pixels), each point a square splat whose size follows its depth
  (``point_size`` metres), resolved with a z-buffer (the nearest splat wins per pixel).
- :func:`birds_eye_camera`: a camera far above the scene looking down along ``-up`` (nearly
  orthographic), framing the whole cloud.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from clipfields.errors import ClipFieldsError
from clipfields.files import atomic_write_bytes
from clipfields.fusion import write_ply
from clipfields.geometry import project
from clipfields.navigation import horizontal_basis


def colormap(values: np.ndarray, cmap: str = "turbo") -> np.ndarray:
    """``[N]`` values in [0,1] -> ``[N,3] uint8`` colours of a matplotlib colour map."""
    import matplotlib

    try:
        cm = matplotlib.colormaps[cmap]
    except KeyError:
        raise ClipFieldsError(f"unknown colour map {cmap!r}") from None
    rgba = cm(np.clip(np.nan_to_num(np.asarray(values, dtype=np.float64)), 0.0, 1.0))
    return (rgba[:, :3] * 255 + 0.5).astype(np.uint8)


def heat_colors(
    scores: np.ndarray,
    rgb: np.ndarray | None = None,
    cmap: str = "turbo",
    low: float | None = None,
    high: float | None = None,
) -> np.ndarray:
    """Colour scene points by score.

    Args:
        scores: ``[M]`` scores (any scale).
        rgb: ``[M,3] uint8`` scene colours, or None (then every point takes the colour map).
        low, high: scores mapped to the ends of the colour map (default: median and maximum);
            with ``rgb``, points below ``low`` show the dimmed grey scene colour and the colour
            map fades in between ``low`` and ``high``.

    Returns:
        ``[M,3] uint8``.
    """
    s = np.asarray(scores, dtype=np.float64)
    finite = np.isfinite(s)
    if not finite.any():
        raise ClipFieldsError("no finite scores to colour")
    lo = float(np.median(s[finite])) if low is None else float(low)
    hi = float(s[finite].max()) if high is None else float(high)
    t = np.clip((s - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    t[~finite] = 0.0
    heat = colormap(t, cmap).astype(np.float32)
    if rgb is None:
        return heat.astype(np.uint8)
    grey = np.asarray(rgb, dtype=np.float32).mean(axis=1, keepdims=True) * 0.6 + 40.0
    a = np.sqrt(t)[:, None]
    return np.clip((1 - a) * grey + a * heat, 0, 255).astype(np.uint8)


def heatmap_ply(path, xyz: np.ndarray, scores: np.ndarray, rgb=None, cmap: str = "turbo"):
    """Write ``xyz [M,3]`` coloured by ``scores [M]`` (see :func:`heat_colors`) as a binary PLY
    with a float ``score`` vertex property, atomically."""

    s = np.asarray(scores, dtype=np.float32)
    if s.shape != (len(xyz),):
        raise ClipFieldsError(f"{len(s)} scores for {len(xyz)} points")
    write_ply(Path(path), np.asarray(xyz, np.float32), heat_colors(s, rgb, cmap), {"score": s})


def render_points(
    xyz: np.ndarray,
    colors: np.ndarray,
    pose: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    point_size: float | None = None,
    radius_px: int = 1,
    max_radius_px: int = 6,
    background=(255, 255, 255),
    near: float = 1e-3,
) -> tuple[np.ndarray, np.ndarray]:
    """Render coloured points with z-buffered square splats.

    Args:
        xyz: ``[M,3]`` world points (metres); colors: ``[M,3] uint8``.
        pose: ``[4,4]`` camera-to-world (OpenCV axes); K: ``[3,3]`` pixels.
        width, height: image size in pixels.
        point_size: splat side in metres (its pixel size follows ``fx * size / depth``,
            clamped to ``max_radius_px``); None: every splat has half-side ``radius_px``.
        background: RGB of empty pixels.
        near: points closer than this (m) along the optical axis are dropped.

    Returns:
        ``(image [H,W,3] uint8, depth [H,W] float32)`` (depth ``inf`` where empty).
    """
    xyz = np.asarray(xyz, dtype=np.float32)
    colors = np.asarray(colors, dtype=np.uint8)
    uv, z = project(xyz, K, pose)
    ok = z > near
    uv, z, col = uv[ok], z[ok], colors[ok]
    u = np.rint(uv[:, 0]).astype(np.int64)
    v = np.rint(uv[:, 1]).astype(np.int64)
    if point_size is not None:
        r = np.clip(np.ceil(float(K[0, 0]) * point_size / (2 * z) - 0.5), 0, max_radius_px)
        r = r.astype(np.int64)
    else:
        r = np.full(len(z), int(radius_px), np.int64)
    inside = (u + r >= 0) & (u - r < width) & (v + r >= 0) & (v - r < height)
    u, v, z, col, r = u[inside], v[inside], z[inside], col[inside], r[inside]
    pix_l, z_l, c_l = [], [], []
    for rad in np.unique(r):
        sel = np.flatnonzero(r == rad)
        offs = np.arange(-rad, rad + 1)
        du, dv = np.meshgrid(offs, offs)
        uu = (u[sel, None] + du.ravel()[None]).ravel()
        vv = (v[sel, None] + dv.ravel()[None]).ravel()
        ii = np.repeat(sel, du.size)
        keep = (uu >= 0) & (uu < width) & (vv >= 0) & (vv < height)
        pix_l.append(vv[keep] * width + uu[keep])
        z_l.append(z[ii[keep]])
        c_l.append(ii[keep])
    img = np.empty((height * width, 3), np.uint8)
    img[:] = np.asarray(background, np.uint8)
    depth = np.full(height * width, np.inf, np.float32)
    if pix_l:
        pix = np.concatenate(pix_l)
        zz = np.concatenate(z_l)
        ci = np.concatenate(c_l)
        order = np.lexsort((zz, pix))  # by pixel, nearest first
        pix, zz, ci = pix[order], zz[order], ci[order]
        first = np.ones(len(pix), bool)
        first[1:] = pix[1:] != pix[:-1]
        img[pix[first]] = col[ci[first]]
        depth[pix[first]] = zz[first]
    return img.reshape(height, width, 3), depth.reshape(height, width)


def birds_eye_camera(
    xyz: np.ndarray, up, width: int = 800, height: int = 600, margin: float = 0.05
) -> tuple[np.ndarray, np.ndarray]:
    """A camera above the cloud looking down along ``-up``: ``(pose [4,4], K [3,3])``.

    The camera stands 20 scene diameters away with a matching long focal length, so the view is
    nearly orthographic; image x follows the horizontal axis of largest extent; the frame fits
    the 0.5th-99.5th percentiles of the cloud (stray points may fall outside).
    """

    xyz = np.asarray(xyz, dtype=np.float64)
    up = np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    e1, e2 = horizontal_basis(up)
    # Principal horizontal axes of the cloud, so the image fills well.
    uv = np.stack([xyz @ e1, xyz @ e2], axis=1)
    c = uv.mean(axis=0)
    w, vec = np.linalg.eigh(np.cov((uv - c).T))
    a1 = vec[0, 1] * e1 + vec[1, 1] * e2
    a2 = np.cross(-up, a1)  # image y (down in the image) for a camera looking along -up
    # Robust extents (0.5th-99.5th percentiles): a few stray depth points do not shrink the view.
    lo1, hi1 = np.percentile(xyz @ a1, [0.5, 99.5])
    lo2, hi2 = np.percentile(xyz @ a2, [0.5, 99.5])
    ext1, ext2 = hi1 - lo1, hi2 - lo2
    centre = a1 * (lo1 + hi1) / 2 + a2 * (lo2 + hi2) / 2 + up * float((xyz @ up).mean())
    diam = float(max(ext1, ext2, 1e-3))
    dist = 20.0 * diam
    top = float((xyz @ up).max() - (xyz @ up).mean())
    f = min(width / (ext1 * (1 + 2 * margin) + 1e-9), height / (ext2 * (1 + 2 * margin) + 1e-9))
    f *= dist + top
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = a1, a2, -up
    pose[:3, 3] = centre + up * (dist + top)
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    return pose, K


def draw_markers(img: np.ndarray, points: np.ndarray, pose, K, radius: int = 7) -> np.ndarray:
    """Circle ``points [N,3]`` (best first: the first in white on black, others black)."""
    import cv2

    out = np.ascontiguousarray(img.copy())
    if len(points) == 0:
        return out
    uv, z = project(np.asarray(points, np.float32), K, pose)
    for j in range(len(uv) - 1, -1, -1):
        if z[j] <= 0:
            continue
        c = (int(round(uv[j, 0])), int(round(uv[j, 1])))
        if j == 0:
            cv2.circle(out, c, radius + 2, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.circle(out, c, radius + 2, (255, 255, 255), 1, cv2.LINE_AA)
        else:
            cv2.circle(out, c, max(radius - 3, 2), (0, 0, 0), 1, cv2.LINE_AA)
    return out


def add_caption(img: np.ndarray, text: str) -> np.ndarray:
    """A white band with ``text`` above the image."""
    import cv2

    h, w = img.shape[:2]
    band = np.full((28, w, 3), 255, np.uint8)
    cv2.putText(
        band, text[:120], (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA
    )
    return np.concatenate([band, img], axis=0)


def label_palette(n: int) -> np.ndarray:
    """``[n,3] uint8`` distinct colours (tab20, then hsv), label 0 included."""
    import matplotlib

    base = (np.asarray(matplotlib.colormaps["tab20"].colors) * 255).astype(np.uint8)
    if n <= len(base):
        return base[:n]
    extra = colormap(np.linspace(0, 1, n - len(base), endpoint=False), "hsv")
    return np.concatenate([base, extra])


def segmentation_image(
    labels: np.ndarray, names: list[str], rgb: np.ndarray | None = None, alpha: float = 0.6
) -> np.ndarray:
    """Colour-coded ``[H,W]`` label ids (-1 black) with a legend to the right, over ``rgb``
    when given; returns ``[H, W + legend, 3] uint8``. Only labels present are listed."""
    import cv2

    h, w = labels.shape
    pal = label_palette(max(len(names), 1))
    col = np.zeros((h, w, 3), np.uint8)
    valid = labels >= 0
    col[valid] = pal[labels[valid]]
    if rgb is not None:
        blend = (1 - alpha) * np.asarray(rgb, np.float32) + alpha * col.astype(np.float32)
        col = np.where(valid[..., None], blend, 0.3 * np.asarray(rgb, np.float32)).astype(np.uint8)
    present, counts = np.unique(labels[valid], return_counts=True)
    order = present[np.argsort(-counts)]
    lw = 260
    legend = np.full((h, lw, 3), 255, np.uint8)
    y = 20
    for lab in order[: max(1, (h - 20) // 22)]:
        cv2.rectangle(legend, (8, y - 12), (24, y + 2), tuple(int(c) for c in pal[lab]), -1)
        cv2.putText(
            legend,
            str(names[lab])[:30],
            (30, y),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
        y += 22
    if (~valid).any() and y < h:
        cv2.rectangle(legend, (8, y - 12), (24, y + 2), (0, 0, 0), -1)
        cv2.putText(legend, "no depth", (30, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    return np.concatenate([col, legend], axis=1)


def png_bytes(img: np.ndarray) -> bytes:
    """PNG encoding of an ``[H,W,3] uint8`` or ``[H,W] uint8/uint16`` image."""
    from PIL import Image

    a = np.asarray(img)
    buf = io.BytesIO()
    if a.dtype == np.uint16:
        Image.fromarray(a, mode="I;16").save(buf, format="PNG")
    else:
        Image.fromarray(a.astype(np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def save_png(path, img: np.ndarray) -> Path:
    """Write an image as PNG atomically."""
    atomic_write_bytes(Path(path), png_bytes(img))
    return Path(path)
