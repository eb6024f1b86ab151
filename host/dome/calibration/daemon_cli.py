"""`dome calibrate` through the daemon: it captures the target now in the dome (spheres or the white card), solves
the calibration, keeps it in its calibrations folder and puts it in force; the command follows the progress."""
from __future__ import annotations

import sys


def calibrate_through_daemon(args) -> int:
    from ..cli import _client, _follow

    params = {"target": args.target, "sphere_diameter_mm": args.sphere_diameter_mm,
              "tolerance_mm": args.tolerance_mm, "target_height_mm": args.target_height_mm,
              "activate": not args.no_activate, "allow_missing": args.allow_missing}
    if args.spheres:
        params["spheres"] = args.spheres
    if args.lamps:
        params["lamps"] = [int(x) for x in args.lamps.split(",")]
    if args.grid:
        from .cli import _grid

        params["grid"] = list(_grid(args.grid))
    if args.previous or args.out or args.camera:
        print("dome calibrate: --previous, --camera and --out are for capture folders; the daemon compares with "
              "the calibration in force, uses its configured camera and keeps every version (dome calibrate "
              "CAPTURE … --out CAL.json to calibrate a folder offline)", file=sys.stderr)
        return 2
    with _client(args) as c:
        c.subscribe()
        job = c.call("calibration.run", **params)
        print(f"calibration ({job['target']} target) queued as job {job['job']}")
        ev = _follow(c, job["job"])
    cal = ev.get("calibration") or {}
    print(cal.get("file", ""))
    return 0 if cal.get("ev") == "calibration_finished" else 1
