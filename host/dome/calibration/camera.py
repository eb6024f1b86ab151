"""The camera model the calibration works in: pinhole intrinsics, Brown-Conrady distortion and the camera's pose in
the dome frame; pixel rays and projection through it (OpenCV), camera files, and intrinsics from checkerboard
images (OpenCV's chessboard detector and calibrateCamera).

A camera model is the stack manifest's `camera` dict (docs/stack-format.md): `fx fy cx cy width height`,
`distortion` (k1 k2 p1 p2 k3), `position_mm` (projection centre, dome frame) and optionally `rotation`, the 3x3
matrix taking camera axes (OpenCV: x right, y down, z forward) to dome axes. Without it the camera looks straight
down: diag(1, -1, -1).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..atomic import atomic_write_json, read_versioned_json

CAMERA_SCHEMA = "dome-camera/1"
LOOKING_DOWN = np.diag([1.0, -1.0, -1.0])


class CameraCalibrationError(ValueError):
    pass


def _k(camera: dict) -> np.ndarray:
    return np.array([[camera["fx"], 0.0, camera["cx"]], [0.0, camera.get("fy", camera["fx"]), camera["cy"]],
                     [0.0, 0.0, 1.0]])


def _dist(camera: dict) -> np.ndarray | None:
    d = np.asarray(camera.get("distortion") or [0, 0, 0, 0, 0], dtype=float)
    return d if np.any(d != 0) else None


def rotation(camera: dict) -> np.ndarray:
    return np.asarray(camera["rotation"], dtype=float) if camera.get("rotation") is not None else LOOKING_DOWN


def pixel_rays(camera: dict, cols, rows) -> np.ndarray:
    """(N, 3) unit rays in the dome frame through pixel positions (distortion removed)."""
    cols = np.asarray(cols, dtype=float).ravel()
    rows = np.asarray(rows, dtype=float).ravel()
    dist = _dist(camera)
    if dist is None:
        xn = (cols - camera["cx"]) / camera["fx"]
        yn = (rows - camera["cy"]) / camera.get("fy", camera["fx"])
    else:
        import cv2

        pts = np.stack([cols, rows], axis=-1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
        n = cv2.undistortPoints(pts, _k(camera), dist, criteria=crit).reshape(-1, 2)
        xn, yn = n[:, 0], n[:, 1]
    d = np.stack([xn, yn, np.ones_like(xn)], axis=-1) @ rotation(camera).T
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def project(camera: dict, points_mm) -> np.ndarray:
    """(N, 2) pixel (col, row) of dome-frame points, distortion applied."""
    import cv2

    P = np.asarray(points_mm, dtype=float).reshape(-1, 3)
    R = rotation(camera).T                       # dome -> camera
    t = -R @ np.asarray(camera["position_mm"], dtype=float)
    rvec, _ = cv2.Rodrigues(R)
    dist = _dist(camera)
    uv, _ = cv2.projectPoints(P, rvec, t, _k(camera), np.zeros(5) if dist is None else dist)
    return uv.reshape(-1, 2)


# ---------------------------------------------------------------------------------------------- camera files
def write_camera_file(model: dict, path: Path, meta: dict | None = None) -> Path:
    """A camera file (JSON, atomically): the model plus how it was measured."""
    path = Path(path)
    doc = {"schema": CAMERA_SCHEMA, "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "camera": model,
           "method": meta or {}}
    atomic_write_json(path, doc)
    return path


def load_camera_file(path: Path) -> dict:
    doc = read_versioned_json(path, CAMERA_SCHEMA, "camera file", CameraCalibrationError)
    cam = doc["camera"]
    for key in ("fx", "fy", "cx", "cy", "width", "height", "position_mm"):
        if key not in cam:
            raise CameraCalibrationError(f"{path}: the camera model has no {key!r}")
    return cam


# ---------------------------------------------------------------------------------------------- checkerboards
def board_corners(board: tuple, square_mm: float) -> np.ndarray:
    """(cols*rows, 3) inner-corner positions on the board (mm, board plane z = 0), OpenCV's corner order."""
    cols, rows = board
    g = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2)
    return np.hstack([g * square_mm, np.zeros((len(g), 1))]).astype(np.float32)


def find_corners(gray: np.ndarray, board: tuple) -> np.ndarray | None:
    """Sub-pixel inner corners of the (cols, rows) board in an (H, W) image in [0, 1], or None if not found."""
    import cv2

    img8 = np.clip(np.asarray(gray) * 255 + 0.5, 0, 255).astype(np.uint8)
    ok, corners = cv2.findChessboardCorners(img8, tuple(board),
                                            cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
    return cv2.cornerSubPix(img8, corners, (7, 7), (-1, -1), crit)


def calibrate_intrinsics(images: list, board: tuple, square_mm: float, *, names: list | None = None) -> dict:
    """Intrinsics and distortion from (H, W) grey images of a checkerboard in several poses.

    Returns {"camera": {fx fy cx cy width height distortion}, "rms_px": reprojection rms, "views": used,
    "rejected": [names where the board was not found]}. Needs the board found in three views at least (OpenCV's
    minimum is one; three poses or more make the focal length and distortion separable)."""
    import cv2

    names = names or [f"image {i}" for i in range(len(images))]
    obj, img_pts, rejected, shape = [], [], [], None
    for name, im in zip(names, images):
        if shape is None:
            shape = im.shape[:2]
        elif im.shape[:2] != shape:
            raise CameraCalibrationError(f"{name} is {im.shape[1]}x{im.shape[0]}, the first image "
                                         f"{shape[1]}x{shape[0]}: all views must come from the same camera mode")
        c = find_corners(im, board)
        if c is None:
            rejected.append(name)
            continue
        obj.append(board_corners(board, square_mm))
        img_pts.append(c)
    if len(obj) < 3:
        raise CameraCalibrationError(f"the {board[0]}x{board[1]} board was found in {len(obj)} view(s) "
                                     f"(not in: {', '.join(rejected) or 'none'}); three or more are needed — check "
                                     "the board size (inner corners) and that the whole board is in view")
    h, w = shape
    # k3 stays 0: with the handful of views a technician takes, k3 trades off against k2 (both grow large and
    # opposite) while k1, k2 describe ordinary lenses to a fraction of a pixel.
    rms, K, dist, _, _ = cv2.calibrateCamera(obj, img_pts, (w, h), None, None, flags=cv2.CALIB_FIX_K3)
    d = np.ravel(dist)[:5]
    return {"camera": {"width": int(w), "height": int(h), "fx": float(K[0, 0]), "fy": float(K[1, 1]),
                       "cx": float(K[0, 2]), "cy": float(K[1, 2]), "distortion": [float(x) for x in d]},
            "rms_px": float(rms), "views": len(obj), "rejected": rejected}


def pose_from_board(intrinsics: dict, image: np.ndarray, board: tuple, square_mm: float,
                    board_origin_mm, board_rotation=None) -> dict:
    """The camera's position and rotation in the dome frame from one image of the board lying on the baseplate
    with its first inner corner at board_origin_mm and its rows along dome +x, columns along dome -y (as it
    appears in the image: first corner top left) unless board_rotation (3x3 board -> dome) says otherwise."""
    import cv2

    c = find_corners(image, board)
    if c is None:
        raise CameraCalibrationError("the board is not found in the baseplate image")
    if c[-1].sum() < c[0].sum():       # the detector may start from either end: first corner top left, as laid
        c = c[::-1].copy()
    ok, rvec, tvec = cv2.solvePnP(board_corners(board, square_mm), c, _k(intrinsics),
                                  np.asarray(intrinsics.get("distortion") or np.zeros(5), float))
    if not ok:
        raise CameraCalibrationError("the camera pose could not be solved from the baseplate image")
    R_cb, _ = cv2.Rodrigues(rvec)                 # board -> camera
    R_db = np.asarray(board_rotation, float) if board_rotation is not None else np.diag([1.0, -1.0, -1.0])
    R_dc = R_db @ R_cb.T                          # camera -> dome
    centre_board = -R_cb.T @ tvec.ravel()         # camera centre in board coordinates
    position = np.asarray(board_origin_mm, float) + R_db @ centre_board
    return dict(intrinsics, position_mm=np.round(position, 4).tolist(), rotation=np.round(R_dc, 8).tolist())
