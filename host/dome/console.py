"""What the CLI's commands share: the daemon's socket and a client for it, a progress bar, and the printer of a job's
progress from the event stream (dome capture, resume, calibrate, demo)."""
from __future__ import annotations

import os
import sys

from .session import lamp_ranges


def bar(done: int, total: int, width: int = 32) -> str:
    filled = int(width * done / total)
    return "[" + "#" * filled + "-" * (width - filled) + f"] {done}/{total}"


DEFAULT_SOCKET = os.environ.get("DOME_SOCKET", "/run/dome/domed.sock")


def client_for(args):
    from .client import DomeClient

    return DomeClient(args.socket)


def follow(client, job: int, out=sys.stdout) -> dict:
    """Print one job's progress from the event stream until it finishes; returns the finishing event."""
    session, total, tty = None, 0, out.isatty()
    calibration = None
    for ev in client.events():
        if ev.get("ev") == "fault" and ev.get("what") == "job_failed" and ev.get("job") == job:
            print(f"job {job} failed: {ev.get('reason')}", file=out)      # (before or during its session)
            return {"state": "failed", "reason": ev.get("reason", "")}
        if ev.get("ev") == "session_started" and ev.get("job") == job:
            session, total = ev["session"], ev["lamps"]
            print(f"session {session}: {ev['object']}, {ev['remaining']} of {total} lamps to capture", file=out)
        elif session is None or ev.get("session") != session:
            continue
        elif ev["ev"] == "frame_verified":
            mark = "ok" if ev["ok"] else "FAILED: " + ev["reason"]
            if ev["ok"] and ev.get("note"):
                mark = f"ok ({ev['note']})"
            if ev["ok"] and ev.get("clipped"):
                mark += f" (kept, clipped: {100 * ev['clipped']:.1f} % of its pixels)"
            shift = f"{ev['shift_px']:.2f} px" if ev["shift_px"] is not None else "  — px"
            line = f"{bar(ev['done'], total)} lamp {ev['lamp']:2d} shift {shift}  {mark}"
            quiet = tty and ev["ok"] and not ev.get("note") and not ev.get("clipped")
            print(("\r" + line) if quiet else line, end="" if quiet else "\n",
                  file=out, flush=True)
        elif ev["ev"] == "check_shot_verified":
            shift = f"{ev['shift_px']:.3f} px" if ev["shift_px"] is not None else "not measured"
            mark = "in register" if ev["status"] == "ok" else f"{ev['status'].upper()}: {ev['reason']}"
            print(f"\n  check shot (lamp {ev['lamp']} again) {check_covers(ev)}: {shift}, {mark}", file=out,
                  flush=True)
        elif ev["ev"] == "retry":
            print(f"\n  re-shooting lamp {ev['lamp']}: {ev['reason']}", file=out)
        elif ev["ev"] == "warning":
            print(f"\n  WARNING, {ev['what'].replace('_', ' ')}: {ev['reason']}", file=out, flush=True)
        elif ev["ev"] == "fault":
            print(f"\n  {ev['what'].replace('_', ' ')}" + (f": {ev.get('cause')}" if ev.get("cause") else ""), file=out)
        elif ev["ev"] == "state" and ev.get("state") == "fitting":
            print(("\n" if tty else "") + "fitting: normals, albedo, gloss and lobe maps ...", file=out, flush=True)
        elif ev["ev"] == "fit_progress":
            print(f"\r  fit {ev['percent']:3d} %", end="" if tty else "\n", file=out, flush=True)
        elif ev["ev"] == "fit_finished":
            print(("\n" if tty else "") + f"  fitted in {ev['seconds']} s: {ev['folder']}", file=out)
        elif ev["ev"] == "fit_failed":
            print(f"\n  the fit failed: {ev['reason']}", file=out)
        elif ev["ev"] == "export_finished":
            print(f"  export {ev['format']}: {ev['folder']}", file=out)
        elif ev["ev"] == "export_failed":
            print(f"  export {ev['format']} failed: {ev['reason']}", file=out)
        elif ev["ev"] == "state" and ev.get("state") == "calibrating":
            print(("\n" if tty else "") + "calibrating ...", file=out, flush=True)
        elif ev["ev"] in ("calibration_finished", "calibration_failed"):
            calibration = ev
            for line in ev.get("problems") or []:
                print(f"  {line}", file=out)
            if ev["ev"] == "calibration_finished":
                print(f"calibration {ev['id']}: {ev['lamps']} lamps" + (", now in force" if ev["active"] else
                      " (not activated)") + f"\n  report: {ev['report']}", file=out)
            else:
                print(f"the calibration failed: {ev['reason']}", file=out)
        elif ev["ev"] == "session_finished" and ev.get("job") == job:
            print(("\n" if tty else "") + f"session {session}: {ev['state']}"
                  + (f" — {ev['reason']}" if ev.get("reason") else ""), file=out)
            return dict(ev, calibration=calibration) if calibration else ev
    return {}


def check_covers(check: dict) -> str:
    """What a check shot vouches for, for `dome verify`: the lamps shot since the last good check shot."""
    if "covers" not in check:          # (sessions from before the field)
        return f"after {check['after_frames']} frames"
    if not check["covers"]:
        return "against the earlier frames"     # (a resumed session's first, before any new frame)
    return f"for lamps {lamp_ranges(check['covers'])}"


def grid_size(text: str) -> tuple[int, int]:
    """--grid ROWSxCOLS (a white card's patches), checked."""
    try:
        r, c = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--grid {text!r}: give ROWSxCOLS, e.g. 6x8") from None
    if not (1 <= r <= 64 and 1 <= c <= 64):
        raise ValueError("--grid: 1..64 rows and columns")
    return r, c
