"""Synthetic posed RGB-D scenes with known geometry, and writers for every capture layout.

The scene is the world plane ``z = PLANE_Z`` (metres), textured with a colour that is a known
function of the world position. Cameras look roughly along +z (OpenCV axes). For each pixel
centre the exact world point (ray-plane intersection) is known, so a reader is right when the
points it unprojects land on those exact points (up to the depth encoding's quantisation).
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from clipfields.geometry import invert_pose, opencv_to_opengl

PLANE_Z = 2.0


def make_K(w: int, h: int, f: float | None = None) -> np.ndarray:
    f = f or 0.9 * w
    return np.array([[f, 0, (w - 1) / 2], [0, f * 1.02, (h - 1) / 2 + 0.7], [0, 0, 1.0]])


def make_poses(n: int, roll_only: bool = False, seed: int = 0) -> list[np.ndarray]:
    """Camera-to-world poses (OpenCV axes) looking at the plane from ~PLANE_Z - 1.3 m.

    ``roll_only``: rotations only about the optical axis, so the plane stays fronto-parallel
    (constant depth per frame: nearest-neighbour depth resampling is then exact).
    """
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        T = np.eye(4)
        if roll_only:
            R = Rotation.from_euler("z", 0.3 * i + 0.1).as_matrix()
        else:
            R = Rotation.from_euler("xyz", [0.15 * np.sin(i), -0.1 + 0.07 * i, 0.4 * i]).as_matrix()
        T[:3, :3] = R
        T[:3, 3] = [0.1 * i - 0.2, 0.05 * rng.standard_normal(), 0.5 + 0.1 * i]
        out.append(T)
    return out


def render(K: np.ndarray, pose: np.ndarray, w: int, h: int):
    """Exact depth ``[h,w] float64`` (m), colour ``[h,w,3] uint8`` and world points ``[h,w,3]``
    of the plane seen by a camera (pixel centres at integer coordinates)."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    y = (v - K[1, 2]) / K[1, 1]
    x = (u - K[0, 2] - K[0, 1] * y) / K[0, 0]
    d_cam = np.stack([x, y, np.ones_like(x)], -1)
    d_w = d_cam @ pose[:3, :3].T
    s = (PLANE_Z - pose[2, 3]) / d_w[..., 2]
    pts = pose[:3, 3] + s[..., None] * d_w
    rgb = colour_at(pts)
    return s, rgb, pts


def colour_at(pts: np.ndarray) -> np.ndarray:
    """The plane's texture: a smooth colour that is a function of world x, y."""
    r = 128 + 100 * np.sin(3 * pts[..., 0])
    g = 128 + 100 * np.cos(2 * pts[..., 1])
    b = 128 + 60 * np.sin(pts[..., 0] + pts[..., 1])
    return np.clip(np.stack([r, g, b], -1), 0, 255).astype(np.uint8)


def write_png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    assert cv2.imwrite(str(path), img)


def write_jpg(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(
        str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95]
    )


def mm16(depth_m: np.ndarray, scale: float = 1000.0) -> np.ndarray:
    return np.clip(np.rint(depth_m * scale), 0, 65535).astype(np.uint16)


# --- layouts -----------------------------------------------------------------------------


def write_r3d(
    path: Path,
    n: int = 4,
    size=(96, 128),
    depth_size=(24, 32),
    conf_pattern: bool = True,
    poses=None,
    meta_overrides: dict | None = None,
):
    """A Record3D archive; ``size``/``depth_size`` are ``(w, h)`` (portrait like an iPhone).

    Returns ``(K, poses_cv)``. Confidence is 2 everywhere except the depth map's first
    column (0) and second column (1).
    """
    import liblzfse

    w, h = size
    dw, dh = depth_size
    K = make_K(w, h)
    poses = poses or make_poses(n, roll_only=True)
    # the depth camera sees the same rays: its K is K scaled to the depth size
    from clipfields.geometry import scale_intrinsics

    Kd = scale_intrinsics(K, dw / w, dh / h)
    meta = {
        "K": K.T.reshape(-1).tolist(),  # column-major
        "w": w,
        "h": h,
        "dw": dw,
        "dh": dh,
        "fps": 30,
        "poses": [],
    }
    with zipfile.ZipFile(path, "w") as z:
        for i, T in enumerate(poses):
            gl = opencv_to_opengl(T)
            q = Rotation.from_matrix(gl[:3, :3]).as_quat()  # x y z w
            meta["poses"].append([*q.tolist(), *gl[:3, 3].tolist()])
            _, rgb, _ = render(K, T, w, h)
            depth, _, _ = render(Kd, T, dw, dh)
            ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            z.writestr(f"rgbd/{i}.jpg", jpg.tobytes())
            z.writestr(f"rgbd/{i}.depth", liblzfse.compress(depth.astype(np.float32).tobytes()))
            if conf_pattern:
                conf = np.full((dh, dw), 2, np.uint8)
                conf[:, 0] = 0
                conf[:, 1] = 1
                z.writestr(f"rgbd/{i}.conf", liblzfse.compress(conf.tobytes()))
        meta.update(meta_overrides or {})
        z.writestr("metadata", json.dumps(meta))
    return K, poses


def write_scannet(root: Path, n: int = 3, color=(162, 121), depth=(80, 60), labels=True,
                  instances=False):  # fmt: skip
    """A ScanNet export with colour and depth of different sizes and intrinsics (same rays).

    ``labels``: ``label-filt`` images (depth size) with ScanNet id 5 on the right half.
    ``instances``: also ``instance-filt`` images: two objects of that one class, instance 1 on
    the top rows (``v < depth[1] // 2``) of the right half, instance 2 on the bottom rows.

    Returns ``(K_color, K_depth, poses)``."""
    wc, hc = color
    wd, hd = depth
    Kc = make_K(wc, hc, f=0.9 * wc)
    Kd = make_K(wd, hd, f=0.95 * wd)  # a slightly narrower field of view than colour
    poses = make_poses(n, roll_only=True)
    (root / "intrinsic").mkdir(parents=True, exist_ok=True)
    for name, K in (("intrinsic_color.txt", Kc), ("intrinsic_depth.txt", Kd)):
        M = np.eye(4)
        M[:3, :3] = K
        np.savetxt(root / "intrinsic" / name, M)
    (root / "pose").mkdir(exist_ok=True)
    for i, T in enumerate(poses):
        _, rgb, _ = render(Kc, T, wc, hc)
        d, _, _ = render(Kd, T, wd, hd)
        write_jpg(root / "color" / f"{i}.jpg", rgb)
        write_png(root / "depth" / f"{i}.png", mm16(d))
        np.savetxt(root / "pose" / f"{i}.txt", T)
        if labels:
            lab = np.zeros((hd, wd), np.uint16)
            lab[:, wd // 2 :] = 5  # ScanNet id 5 on the right half
            write_png(root / "label-filt" / f"{i}.png", lab)
            if instances:
                ins = np.zeros((hd, wd), np.uint8)  # ScanNet's instance images are 8-bit
                ins[: hd // 2, wd // 2 :] = 1
                ins[hd // 2 :, wd // 2 :] = 2
                write_png(root / "instance-filt" / f"{i}.png", ins)
    return Kc, Kd, poses


def write_tum(root: Path, n: int = 6, name_hint="rgbd_dataset_freiburg2_synth"):
    """A TUM sequence (640x480, freiburg2 intrinsics from the folder name). The camera moves
    at constant linear and angular velocity, so interpolated poses are exact.

    Returns ``(root, K, pose_at(t))``."""
    from clipfields.io.tum import TUM_CAMERAS

    root = root / name_hint
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    fx, fy, cx, cy = TUM_CAMERAS["freiburg2"]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    t0 = 1305031102.0

    def pose_at(t):
        s = t - t0
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(np.array([0.05, 0.1, 0.3]) * s).as_matrix()
        T[:3, 3] = [0.2 * s, -0.1 * s, 0.3 + 0.1 * s]
        return T

    gt = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
    for k in range(int(n / 30 * 100) + 20):
        t = t0 - 0.05 + 0.01 * k
        T = pose_at(t)
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        gt.append(f"{t:.4f} " + " ".join(f"{v:.9f}" for v in [*T[:3, 3], *q]))
    rgb_lines = ["# color images", "# file: 'synth'", "# timestamp filename"]
    depth_lines = ["# depth maps", "# file: 'synth'", "# timestamp filename"]
    for i in range(n):
        tr = t0 + i / 30
        td = tr + 0.004 * (1 if i % 2 else -1)  # depth a few ms off, like the Kinect
        d, rgb, _ = render(K, pose_at(tr), 640, 480)
        write_png(root / "rgb" / f"{tr:.6f}.png", rgb)
        write_png(root / "depth" / f"{td:.6f}.png", mm16(d, 5000.0))
        rgb_lines.append(f"{tr:.6f} rgb/{tr:.6f}.png")
        depth_lines.append(f"{td:.6f} depth/{td:.6f}.png")
    # an extra rgb frame with no depth within 0.02 s
    rgb_lines.append(f"{t0 + 10:.6f} rgb/{tr:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    return root, K, pose_at, [t0 + i / 30 for i in range(n)]


def write_replica(root: Path, n: int = 3, size=(120, 68), cam_params: bool = True):
    """A NICE-SLAM Replica scene (small); with ``cam_params`` a cam_params.json sets K."""
    w, h = size
    K = np.array([[60.0, 0, 59.5], [0, 60.0, 33.5], [0, 0, 1]])
    poses = make_poses(n)
    (root / "results").mkdir(parents=True)
    lines = []
    for i, T in enumerate(poses):
        d, rgb, _ = render(K, T, w, h)
        write_jpg(root / "results" / f"frame{i:06d}.jpg", rgb)
        write_png(root / "results" / f"depth{i:06d}.png", mm16(d, 6553.5))
        lines.append(" ".join(f"{v:.12g}" for v in T.reshape(-1)))
    (root / "traj.txt").write_text("\n".join(lines) + "\n")
    if cam_params:
        (root / "cam_params.json").write_text(
            json.dumps(
                {
                    "camera": {
                        "w": w,
                        "h": h,
                        "fx": 60.0,
                        "fy": 60.0,
                        "cx": 59.5,
                        "cy": 33.5,
                        "scale": 6553.5,
                    }
                }
            )
        )
    return K, poses


def write_frames_folder(
    root: Path,
    n: int = 3,
    size=(80, 60),
    depth_encoding="png16",
    pose_mode="files",
    convention="camera_to_world",
    axes="opencv",
):
    """Frames in an arbitrary layout for a manifest; returns ``(K, poses_cv)``.

    ``pose_mode``: ``files`` (one 4x4 text per frame), ``traj16`` or ``tum``.
    """
    w, h = size
    K = make_K(w, h)
    poses = make_poses(n)
    for d in ("img", "dep", "cam"):
        (root / d).mkdir(parents=True, exist_ok=True)
    traj = []
    for i, T in enumerate(poses):
        d, rgb, _ = render(K, T, w, h)
        write_png(root / "img" / f"shot_{i}.png", rgb)
        if depth_encoding == "png16":
            write_png(root / "dep" / f"d{i:03d}.png", mm16(d, 4000.0))
        else:
            np.save(root / "dep" / f"d{i:03d}.npy", d.astype(np.float32))
        stored = T
        if axes == "opengl":
            stored = opencv_to_opengl(stored)
        if convention == "world_to_camera":
            stored = invert_pose(stored)
        if pose_mode == "files":
            np.savetxt(root / "cam" / f"pose{i}.txt", stored)
        elif pose_mode == "traj16":
            traj.append(" ".join(f"{v:.12g}" for v in stored.reshape(-1)))
        else:
            q = Rotation.from_matrix(stored[:3, :3]).as_quat()
            traj.append(f"{i * 0.1:.3f} " + " ".join(f"{v:.12g}" for v in [*stored[:3, 3], *q]))
    if traj:
        (root / "trajectory.txt").write_text("# poses\n" + "\n".join(traj) + "\n")
    np.savetxt(root / "K.txt", K)
    return K, poses
