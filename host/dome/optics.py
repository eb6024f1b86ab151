"""The camera model: pinhole intrinsics, Brown-Conrady distortion and the camera's pose in the dome frame; pixel
rays and projection through it (OpenCV's undistortPoints and projectPoints).

A camera model is the stack manifest's `camera` dict (docs/stack-format.md): `fx fy cx cy width height`,
`distortion` (k1 k2 p1 p2 k3), `position_mm` (projection centre, dome frame) and optionally `rotation`, the 3x3
matrix taking camera axes (OpenCV: x right, y down, z forward) to dome axes. Without it the camera looks straight
down: diag(1, -1, -1).
"""
from __future__ import annotations

import numpy as np

LOOKING_DOWN = np.diag([1.0, -1.0, -1.0])


def intrinsic_matrix(camera: dict) -> np.ndarray:
    """(3, 3) pinhole matrix K in pixels."""
    return np.array([[camera["fx"], 0.0, camera["cx"]], [0.0, camera.get("fy", camera["fx"]), camera["cy"]],
                     [0.0, 0.0, 1.0]])


def distortion(camera: dict) -> np.ndarray | None:
    """(5,) Brown-Conrady coefficients k1 k2 p1 p2 k3, or None for a lens without distortion."""
    d = np.asarray(camera.get("distortion") or [0, 0, 0, 0, 0], dtype=float)
    return d if np.any(d != 0) else None


def rotation(camera: dict) -> np.ndarray:
    """(3, 3) camera axes -> dome axes."""
    return np.asarray(camera["rotation"], dtype=float) if camera.get("rotation") is not None else LOOKING_DOWN


def undistort(camera: dict, cols, rows) -> np.ndarray:
    """(N, 2) normalised image coordinates (x / z, y / z in camera axes) of pixel positions, distortion removed."""
    cols = np.asarray(cols, dtype=float).ravel()
    rows = np.asarray(rows, dtype=float).ravel()
    dist = distortion(camera)
    if dist is None:
        return np.stack([(cols - camera["cx"]) / camera["fx"],
                         (rows - camera["cy"]) / camera.get("fy", camera["fx"])], axis=-1)
    import cv2

    pts = np.stack([cols, rows], axis=-1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
    return cv2.undistortPoints(pts, intrinsic_matrix(camera), dist, criteria=crit).reshape(-1, 2)


def pixel_rays(camera: dict, cols, rows) -> np.ndarray:
    """(N, 3) unit rays in the dome frame through pixel positions (distortion removed)."""
    n = undistort(camera, cols, rows)
    d = np.hstack([n, np.ones((len(n), 1))]) @ rotation(camera).T
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def project(camera: dict, points_mm) -> np.ndarray:
    """(N, 2) pixel (col, row) of dome-frame points (mm), distortion applied."""
    import cv2

    P = np.asarray(points_mm, dtype=float).reshape(-1, 3)
    R = rotation(camera).T                       # dome -> camera
    t = -R @ np.asarray(camera["position_mm"], dtype=float)
    rvec, _ = cv2.Rodrigues(R)
    dist = distortion(camera)
    uv, _ = cv2.projectPoints(P, rvec, t, intrinsic_matrix(camera), np.zeros(5) if dist is None else dist)
    return uv.reshape(-1, 2)
