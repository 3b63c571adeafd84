"""Synthetic captures and frames for label/dataset tests (written to a temp folder)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from clipfields.frame import Frame

W, H = 64, 48
K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])


def frame_depth(i: int) -> np.ndarray:
    """Background wall at 2 m, a box at ~1 m in the middle (moves a little per frame)."""
    d = np.full((H, W), 2.0, np.float32)
    x0 = 20 + (i % 3)
    d[14:34, x0 : x0 + 20] = 1.0 + 0.01 * i
    d[0:2, :] = 0.0  # invalid rows
    return d


def make_frame(i: int = 0) -> Frame:
    rng = np.random.default_rng(i)
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    pose = np.eye(4)
    pose[0, 3] = 0.05 * i
    return Frame(index=i, rgb=rgb, depth=frame_depth(i), K=K.copy(), pose=pose, source=f"f{i}")


def write_capture(root: Path, n: int = 6) -> Path:
    """A 7-Scenes-layout capture of ``n`` frames."""
    root.mkdir(parents=True, exist_ok=True)
    np.savetxt(root / "camera-intrinsics.txt", K)
    for i in range(n):
        f = make_frame(i)
        cv2.imwrite(str(root / f"frame-{i:06d}.color.png"), f.rgb[:, :, ::-1])
        cv2.imwrite(str(root / f"frame-{i:06d}.depth.png"), (f.depth * 1000).astype(np.uint16))
        np.savetxt(root / f"frame-{i:06d}.pose.txt", f.pose)
    return root
