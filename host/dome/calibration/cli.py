"""`dome calibrate` (lamp positions from chrome-sphere captures, lamp output from a white-target capture; offline
on capture folders, or through the daemon, which captures the target itself) and `dome camera-calibrate`
(intrinsics, distortion and pose from checkerboard images)."""
from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from ..console import grid_size


def print_summary(cal, lamps=None, failed_outputs=()) -> tuple[list, list]:
    """Print the per-lamp problems and the summary; returns (failed, flagged) among the measured lamps."""
    measured = [r for r in cal.lamps if lamps is None or r.lamp in lamps]     # (the kept ones were reported then)
    failed = [r for r in measured if not r.ok]
    flagged = [r for r in measured if r.ok and r.message]
    for note in cal.method.get("sphere_notes") or []:
        print(f"  {note}")
    for r in failed + flagged:
        print(f"  {r.message if r.message.startswith('lamp') else f'lamp {r.lamp}: ' + r.message}")
    for o in failed_outputs:
        print(f"  {o.message}")
    good = [r for r in measured if r.ok]
    if good:
        print(f"{len(good)} lamps calibrated with {cal.method['spheres']} spheres; 95 % bound median "
              f"{np.median([r.bound95_mm for r in good]):.2f} mm, worst {max(r.bound95_mm for r in good):.2f} mm")
    lit = [r for r in cal.lamps if r.gain]
    if lit:
        iv = [r.intensity for r in lit]
        print(f"{len(lit)} lamps' output measured: intensity {min(iv):.3f}..{max(iv):.3f} of the median lamp")
    return failed, flagged


def sphere_hints(text: str) -> list[tuple[float, float]]:
    """--sphere-hint X,Y;X,Y... as [(x, y)] pixels."""
    import argparse

    try:
        out = [tuple(float(v) for v in part.split(",")) for part in text.split(";") if part.strip()]
        if not out or any(len(h) != 2 or min(h) < 0 for h in out):
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give the balls' pixel positions as X,Y;X,Y (e.g. "
                                         "410,330;1190,330)") from None
    return out


def writable_or_refuse(out: Path):
    """Before the work: the file `out` can be written once its folder is made (ValueError saying why not)."""
    folder = out.resolve().parent
    existing = next(p for p in (folder, *folder.parents) if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"--out {out}: cannot write in {existing}" + (" (not a folder)" if not existing.is_dir()
                                                                        else " (permission denied)"))


def cmd_calibrate(args) -> int:
    if not args.capture and not args.white_capture:
        from .daemon_cli import calibrate_through_daemon

        return calibrate_through_daemon(args)
    from ..stack import StackError
    from .calibrate import Calibration, add_outputs, calibrate, load_calibration, merge, write_calibration
    from .camera import CameraCalibrationError, load_camera_file
    from .intensity import IntensityError
    from .solve import LampError
    from .spheres import SphereError

    out = Path(args.out) if args.out else None
    failed_outputs = []
    try:
        if out is None:
            raise ValueError("--out CAL.json is needed for an offline calibration (of capture folders)")
        writable_or_refuse(out)
        previous = load_calibration(args.previous) if args.previous else None
        camera = load_camera_file(args.camera) if args.camera else None
        reference = ({r["lamp"]: np.array(r["position_mm"]) for r in previous["lamps"] if r["ok"]}
                     if previous else None)
        lamps = [int(x) for x in args.lamps.split(",")] if args.lamps else None
        if lamps and not previous:
            raise ValueError("--lamps re-measures some lamps: give the calibration to keep the others from "
                             "(--previous CAL.json)")
        if args.capture:
            cal = calibrate(args.capture, args.sphere_diameter_mm / 2, spheres=args.spheres, lamps=lamps,
                            reference=reference, tolerance_mm=args.tolerance_mm, camera=camera,
                            reference_label="previous" if previous else "nominal", sphere_hints=args.sphere_hint)
            if lamps:
                cal = merge(previous, cal)
        elif previous:
            cal = Calibration.from_dict(previous)
            cal.method = dict(cal.method, previous=previous["id"],
                              history=previous.get("method", {}).get("history", []) + [previous["id"]])
        else:
            raise ValueError("--white measures the lamps' output at calibrated positions: give the sphere capture "
                             "too, or the calibration in force (--previous CAL.json)")
        if args.white_capture:
            failed_outputs = add_outputs(cal, args.white_capture, target_height_mm=args.target_height_mm,
                                         grid=grid_size(args.grid) if args.grid else None, camera=camera)
    except (StackError, SphereError, LampError, IntensityError, CameraCalibrationError, ValueError, OSError) as exc:
        print(f"dome calibrate: {exc} (no calibration file was written)", file=sys.stderr)
        return 2
    failed, _ = print_summary(cal, lamps if args.capture else [], failed_outputs)
    if (failed or failed_outputs) and not args.allow_missing:
        print(f"dome calibrate: {len(failed) + len(failed_outputs)} lamp(s) could not be calibrated; the previous "
              "calibration stays in force (re-shoot, or --allow-missing to write the rest)", file=sys.stderr)
        return 1
    out.parent.mkdir(parents=True, exist_ok=True)
    write_calibration(cal, out)
    print(f"calibration {cal.id} (report: {out.with_suffix('.html')})")
    print(out)
    return 0


def cmd_camera_calibrate(args) -> int:
    from ..stack import StackError, read_image
    from .camera import CameraCalibrationError, calibrate_intrinsics, pose_from_board, write_camera_file

    try:
        board = tuple(int(v) for v in args.board.lower().split("x"))
        if len(board) != 2 or min(board) < 2:
            raise ValueError
    except ValueError:
        print(f"dome camera-calibrate: --board {args.board!r}: give the inner corners as COLSxROWS, e.g. 9x6",
              file=sys.stderr)
        return 2
    try:
        writable_or_refuse(Path(args.out))
        grey = [read_image(p).mean(axis=2) ** (1 / 2.2) for p in args.images]
        res = calibrate_intrinsics(grey, board, args.square_mm, names=[str(p) for p in args.images])
        cam = res["camera"]
        if args.plate_image:
            origin = [float(v) for v in args.board_origin_mm.split(",")]
            cam = pose_from_board(cam, read_image(args.plate_image).mean(axis=2) ** (1 / 2.2), board,
                                  args.square_mm, origin)
            pose = f"from {args.plate_image} (board on the baseplate, first corner at {origin} mm)"
        else:
            cam = dict(cam, position_mm=[0.0, 0.0, args.height_mm])
            pose = f"nominal: looking straight down from {args.height_mm} mm above the baseplate centre"
    except (StackError, CameraCalibrationError, ValueError, OSError) as exc:
        print(f"dome camera-calibrate: {exc} (no camera file was written)", file=sys.stderr)
        return 2
    for name in res["rejected"]:
        print(f"  {name}: board not found, left out")
    print(f"{res['views']} views, reprojection rms {res['rms_px']:.3f} px: fx {cam['fx']:.1f} fy {cam['fy']:.1f} "
          f"cx {cam['cx']:.1f} cy {cam['cy']:.1f} px, distortion {[round(v, 5) for v in cam['distortion']]}")
    print(f"pose {pose}: position {[round(v, 2) for v in cam['position_mm']]} mm")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    write_camera_file(cam, Path(args.out), {"board": list(board), "square_mm": args.square_mm,
                                           "views": res["views"], "rms_px": res["rms_px"], "pose": pose})
    print(args.out)
    return 0


def cmd_calibrations(args) -> int:
    import json

    from ..console import client_for

    with client_for(args) as c:
        if args.activate:
            s = c.call("calibration.activate", id=args.activate)
            print(f"calibration {s['id']} is now in force ({s['lamps']} lamps)")
            return 0
        rows = c.call("calibration.list")
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    for v in rows:
        print(f"{'*' if v['active'] else ' '} {v['id']:<32} {v['date']:<26} {v['lamps']:>2} lamps, "
              f"{v['spheres']} spheres, output {v['outputs'] or '-'}"
              + (f", re-measured {v['partial']}" if v.get("partial") else "")
              + (f", failed {v['failed']}" if v["failed"] else ""))
    if not rows:
        print("no calibration yet: put the sphere target in the dome and run `dome calibrate`")
    return 0


def add_commands(sub) -> None:
    c = sub.add_parser("calibrate", help="lamp positions (chrome spheres) and output (white target), offline on "
                                         "capture folders or through the daemon")
    c.add_argument("capture", nargs="*", help="capture folder(s) (session or stack) of the sphere target under every "
                                              "lamp; several: one sphere moved between positions. None: the "
                                              "daemon captures the target now")
    c.add_argument("--white", dest="white_capture", help="capture folder of a flat matte white target: measure "
                                                         "every lamp's intensity and colour")
    c.add_argument("--target", choices=["spheres", "white"], default="spheres",
                   help="through the daemon: what is in the dome (default spheres)")
    c.add_argument("--sphere-diameter-mm", type=float, default=50.8, help="ball diameter (default 2 inch)")
    c.add_argument("--spheres", type=int, help="how many balls are on the target (default: all found)")
    c.add_argument("--sphere-hint", type=sphere_hints, metavar="X,Y[;X,Y...]",
                   help="where the balls are, in pixels of the capture, for a target the detection does not find")
    c.add_argument("--lamps", help="re-measure only these lamps (after servicing), e.g. 12,13; needs --previous")
    c.add_argument("--previous", help="the calibration in force (compared against; kept for the other lamps)")
    c.add_argument("--camera", help="camera file (dome camera-calibrate) instead of the capture's camera model")
    c.add_argument("--tolerance-mm", type=float, default=3.0, help="flag lamps that moved more than this")
    c.add_argument("--target-height-mm", type=float, default=0.0, help="white target's surface above the baseplate")
    c.add_argument("--grid", help="also measure each lamp's beam falloff on a ROWSxCOLS grid (e.g. 6x8)")
    c.add_argument("--flash-ratios", action="store_true", help="white target, through the daemon: also fire each "
                   "lamp at the HDR brackets' shorter pulses and learn its light ratios (the flash table)")
    c.add_argument("--allow-missing", action="store_true", help="write the file even if some lamps failed")
    c.add_argument("--no-activate", action="store_true", help="through the daemon: keep the calibration in force")
    c.add_argument("--capture-only", action="store_true", help="through the daemon: capture the target, solve "
                                                              "later (one sphere moved between positions)")
    c.add_argument("--sessions", help="through the daemon: solve from these captured sessions (ID,ID,...) "
                                      "instead of capturing")
    c.add_argument("--out", help="the new calibration file (.json; .lp, .dome and .html go beside it); through "
                                 "the daemon it is kept in the daemon's calibrations folder")
    from ..console import DEFAULT_SOCKET
    c.add_argument("--socket", default=DEFAULT_SOCKET, help=f"domed's socket (default {DEFAULT_SOCKET})")
    c.set_defaults(func=cmd_calibrate)

    c = sub.add_parser("calibrations", help="the daemon's calibration versions (* = in force); --activate one")
    c.add_argument("--activate", metavar="ID", help="put this stored version in force")
    c.add_argument("--json", action="store_true")
    c.add_argument("--socket", default=DEFAULT_SOCKET, help=f"domed's socket (default {DEFAULT_SOCKET})")
    c.set_defaults(func=cmd_calibrations)

    c = sub.add_parser("camera-calibrate", help="camera intrinsics and distortion from checkerboard images")
    c.add_argument("images", nargs="+", help="images of the board in several poses (tilted, across the field)")
    c.add_argument("--board", default="9x6", help="inner corners COLSxROWS (default 9x6)")
    c.add_argument("--square-mm", type=float, required=True, help="the board's square size")
    c.add_argument("--plate-image", help="an image of the board lying flat on the baseplate: the camera's pose")
    c.add_argument("--board-origin-mm", default="0,0,0",
                   help="where the board's first inner corner lies (dome frame mm), for --plate-image; write "
                        "--board-origin-mm=-100,60,0 when the first value is negative")
    c.add_argument("--height-mm", type=float, default=560.0, help="without --plate-image: the projection centre's "
                                                                   "height above the baseplate centre")
    c.add_argument("--out", required=True, help="the camera file (.json)")
    c.set_defaults(func=cmd_camera_calibrate)
