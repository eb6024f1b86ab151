"""`dome calibrate`: lamp calibration from a chrome-sphere capture folder (a stack or session), a full one or
after servicing (--lamps), written as a new calibration file with its .lp export."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np


def cmd_calibrate(args) -> int:
    from ..stack import StackError
    from .calibrate import calibrate, load_calibration, merge, write_calibration
    from .solve import LampError
    from .spheres import SphereError

    out = Path(args.out)
    try:
        previous = load_calibration(args.previous) if args.previous else None
        reference = ({r["lamp"]: np.array(r["position_mm"]) for r in previous["lamps"] if r["ok"]}
                     if previous else None)
        lamps = [int(x) for x in args.lamps.split(",")] if args.lamps else None
        if lamps and not previous:
            raise ValueError("--lamps re-measures some lamps: give the calibration to keep the others from "
                             "(--previous CAL.json)")
        cal = calibrate(args.capture, args.sphere_diameter_mm / 2, spheres=args.spheres, lamps=lamps,
                        reference=reference, tolerance_mm=args.tolerance_mm)
        if lamps:
            cal = merge(previous, cal)
    except (StackError, SphereError, LampError, ValueError, OSError) as exc:
        print(f"dome calibrate: {exc} (no calibration file was written)", file=sys.stderr)
        return 2
    measured = [r for r in cal.lamps if lamps is None or r.lamp in lamps]     # (the kept ones were reported then)
    failed = [r for r in measured if not r.ok]
    flagged = [r for r in measured if r.ok and r.message]
    for r in failed + flagged:
        print(f"  {r.message if r.message.startswith('lamp') else f'lamp {r.lamp}: ' + r.message}")
    good = [r for r in measured if r.ok]
    if good:
        print(f"{len(good)} lamps calibrated with {cal.method['spheres']} spheres; 95 % bound median "
              f"{np.median([r.bound95_mm for r in good]):.2f} mm, worst {max(r.bound95_mm for r in good):.2f} mm")
    if failed and not args.allow_missing:
        print(f"dome calibrate: {len(failed)} lamp(s) could not be calibrated; the previous calibration stays in "
              "force (re-shoot, or --allow-missing to write the rest)", file=sys.stderr)
        return 1
    write_calibration(cal, out)
    print(f"calibration {cal.id}")
    print(out)
    return 0


def add_commands(sub) -> None:
    c = sub.add_parser("calibrate", help="lamp positions from a capture of chrome spheres (full or after servicing)")
    c.add_argument("capture", help="the capture folder (session or stack) of the sphere target under every lamp")
    c.add_argument("--sphere-diameter-mm", type=float, default=50.8, help="ball diameter (default 2 inch)")
    c.add_argument("--spheres", type=int, help="how many balls are on the target (default: all found)")
    c.add_argument("--lamps", help="re-measure only these lamps (after servicing), e.g. 12,13; needs --previous")
    c.add_argument("--previous", help="the calibration in force (compared against; kept for the other lamps)")
    c.add_argument("--tolerance-mm", type=float, default=3.0, help="flag lamps that moved more than this")
    c.add_argument("--allow-missing", action="store_true", help="write the file even if some lamps failed")
    c.add_argument("--out", required=True, help="the new calibration file (.json; the .lp export goes beside it)")
    c.set_defaults(func=cmd_calibrate)
