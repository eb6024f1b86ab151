"""Synthetic checkerboard views with ground truth for the camera calibration: a printed board in any pose in
front of a camera with known intrinsics and lens distortion, rendered by tracing every pixel's (distorted) ray to
the board plane, supersampled, blurred and with sensor noise."""
from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter

from ..optics import undistort


def board_pose(tilt_x_deg: float, tilt_y_deg: float, centre_mm, board=(9, 6), square_mm=25.0):
    """(R, t): board -> camera (OpenCV axes) for a board whose middle sits at centre_mm (camera frame) and is
    tilted about the camera's x and y axes (0, 0: facing the camera)."""
    ax, ay = np.radians(tilt_x_deg), np.radians(tilt_y_deg)
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    R = rx @ ry
    middle = np.array([(board[0] - 1) * square_mm / 2, (board[1] - 1) * square_mm / 2, 0.0])
    return R, np.asarray(centre_mm, float) - R @ middle


def render_board(camera: dict, R: np.ndarray, t: np.ndarray, board=(9, 6), square_mm=25.0, *, supersample=2,
                 blur_px=0.5, noise=0.004, seed=0) -> np.ndarray:
    """(H, W) image in [0, 1] of the board (inner corners `board`, one square of margin all round) at pose R, t
    (board -> camera) seen by `camera` (with its distortion)."""

    h, w, s = camera["height"], camera["width"], supersample
    rows, cols = np.mgrid[0:h * s, 0:w * s].astype(np.float64)
    n = undistort(camera, (cols + 0.5) / s - 0.5, (rows + 0.5) / s - 0.5)
    rays = np.hstack([n, np.ones((len(n), 1))])
    normal = R[:, 2]
    depth = (normal @ t) / (rays @ normal)
    Xb = (depth[:, None] * rays - t) @ R                  # board coordinates (R^T (X - t))
    i, j = np.floor(Xb[:, 0] / square_mm), np.floor(Xb[:, 1] / square_mm)
    on = (i >= -1) & (i <= board[0] - 1) & (j >= -1) & (j <= board[1] - 1) & (depth > 0)
    border = (i >= -2) & (i <= board[0]) & (j >= -2) & (j <= board[1]) & (depth > 0)
    val = np.where(border, 0.9, 0.3)
    val = np.where(on & ((i + j) % 2 == 0), 0.05, val)
    img = val.reshape(h, s, w, s).mean(axis=(1, 3)) if s > 1 else val.reshape(h, w)
    if blur_px:
        img = gaussian_filter(img, blur_px)
    rng = np.random.default_rng(seed)
    return np.clip(img + rng.normal(0, noise, img.shape), 0, 1)
