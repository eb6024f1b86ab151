"""`dome calibrate` through the daemon: it captures the target now in the dome (spheres or the white card), solves
the calibration, keeps it in its calibrations folder and puts it in force; the command follows the progress."""
from __future__ import annotations

import sys


def calibrate_through_daemon(args) -> int:
    from ..console import client_for, follow, grid_size

    params = {"target": args.target, "sphere_diameter_mm": args.sphere_diameter_mm,
              "tolerance_mm": args.tolerance_mm, "target_height_mm": args.target_height_mm,
              "activate": not args.no_activate, "allow_missing": args.allow_missing}
    if args.spheres:
        params["spheres"] = args.spheres
    if args.lamps:
        params["lamps"] = [int(x) for x in args.lamps.split(",")]
    if args.capture_only:
        params["capture_only"] = True
    if args.sessions:
        params["sessions"] = [x.strip() for x in args.sessions.split(",") if x.strip()]
    if args.grid:
        params["grid"] = list(grid_size(args.grid))
    if args.flash_ratios:
        params["flash_ratios"] = True
    if args.sphere_hint:
        params["sphere_hints"] = [list(h) for h in args.sphere_hint]
    if args.previous or args.out or args.camera:
        print("dome calibrate: --previous, --camera and --out are for capture folders; the daemon compares with "
              "the calibration in force, uses its configured camera and keeps every version (dome calibrate "
              "CAPTURE … --out CAL.json to calibrate a folder offline)", file=sys.stderr)
        return 2
    with client_for(args) as c:
        c.subscribe()
        job = c.call("calibration.run", **params)
        print(f"calibration ({job['target']} target) queued as job {job['job']}"
              + ("" if job["capture"] else f", from sessions {', '.join(params['sessions'])}"))
        if job["capture"]:
            ev = follow(c, job["job"])
            if args.capture_only:
                print("captured; move the target and capture again, then solve all of them with "
                      "`dome calibrate --sessions ID,ID,…`")
                print(ev.get("folder", ""))
                return 0 if ev.get("state") == "done" else 1
            cal = ev.get("calibration") or {}
        else:
            cal = _wait_calibration(c, job["job"])
    print(cal.get("file", ""))
    return 0 if cal.get("ev") == "calibration_finished" else 1


def _wait_calibration(c, job: int) -> dict:
    for ev in c.events():
        if ev.get("job") != job or ev["ev"] not in ("calibration_finished", "calibration_failed"):
            continue
        for line in ev.get("problems") or []:
            print(f"  {line}")
        if ev["ev"] == "calibration_finished":
            print(f"calibration {ev['id']}: {ev['lamps']} lamps" + (", now in force" if ev["active"] else
                  " (not activated)") + f"\n  report: {ev['report']}")
        else:
            print(f"the calibration failed: {ev['reason']}")
        return ev
    return {}
