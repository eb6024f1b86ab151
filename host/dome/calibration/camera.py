"""Camera calibration: camera files (a camera model, docs/stack-format.md, with how it was measured) and the
model's intrinsics and pose from checkerboard images (OpenCV's chessboard detector, calibrateCamera, solvePnP).
The model itself, its rays and projection, is dome.optics."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..atomic import atomic_write_json, read_versioned_json
from ..optics import intrinsic_matrix

CAMERA_SCHEMA = "dome-camera/1"


class CameraCalibrationError(ValueError):
    pass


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
    ok, rvec, tvec = cv2.solvePnP(board_corners(board, square_mm), c, intrinsic_matrix(intrinsics),
                                  np.asarray(intrinsics.get("distortion") or np.zeros(5), float))
    if not ok:
        raise CameraCalibrationError("the camera pose could not be solved from the baseplate image")
    R_cb, _ = cv2.Rodrigues(rvec)                 # board -> camera
    R_db = np.asarray(board_rotation, float) if board_rotation is not None else np.diag([1.0, -1.0, -1.0])
    R_dc = R_db @ R_cb.T                          # camera -> dome
    centre_board = -R_cb.T @ tvec.ravel()         # camera centre in board coordinates
    position = np.asarray(board_origin_mm, float) + R_db @ centre_board
    return dict(intrinsics, position_mm=np.round(position, 4).tolist(), rotation=np.round(R_dc, 8).tolist())
