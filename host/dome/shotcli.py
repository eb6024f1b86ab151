"""`dome preview`, `dome focus`, `dome camera`, `dome light` and `dome exposure-check`: the camera's live view, the
focus aid, the camera's settings and presets, the modelling light and the exposure check, through domed (added to
the `dome` CLI's parser)."""
from __future__ import annotations

import base64
import sys
import time
from pathlib import Path

from .console import DEFAULT_SOCKET, client_for


def _box(text: str | None) -> dict:
    """The `box` parameter of camera.preview, or none (the daemon's default: the centre)."""
    if text is None:
        return {}
    try:
        box = [int(v) for v in text.split(",")]
    except ValueError:
        box = []
    if len(box) != 4:
        raise SystemExit(f"dome: --box {text!r}: give X0,Y0,X1,Y1 in pixels of the live view")
    return {"box": box}


def cmd_preview(args) -> int:
    from .client import DaemonError

    try:
        with client_for(args) as c:
            frame = c.call("camera.preview", **_box(args.box))
    except DaemonError as exc:
        print(f"dome preview: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.write_bytes(base64.b64decode(frame["jpeg"]))
    print(f"{out} ({frame['width']}x{frame['height']}); sharpness {frame['sharpness']:.4g} in box "
          f"{','.join(map(str, frame['box']))}")
    return 0


def cmd_focus(args) -> int:
    """The focus figure live as a bar against the best so far, until Ctrl-C (or --frames)."""
    from .client import DaemonError

    tty = sys.stdout.isatty()
    n = 0
    try:
        with client_for(args) as c:
            while args.frames is None or n < args.frames:
                frame = c.call("camera.preview", reset=n == 0, **_box(args.box))
                n += 1
                s, best = frame["sharpness"], frame["best"]
                filled = int(round(32 * min(1.0, s / best))) if best > 0 else 0
                line = f"focus [{'#' * filled}{'-' * (32 - filled)}] {s:.4g} (best so far {best:.4g})"
                print(f"\r{line}" if tty else line, end="" if tty else "\n", flush=True)
                time.sleep(args.interval)
    except DaemonError as exc:
        print(f"\ndome focus: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        pass
    if tty:
        print()
    return 0


def _setting_line(s: dict) -> str:
    allowed = (", ".join(map(str, s["choices"])) if s["choices"] else
               f"{s['range'][0]:g}..{s['range'][1]:g}" if s["range"] else s["kind"])
    return f"{s['name']:40s} {str(s['value']):16s} {'(read-only) ' if s['readonly'] else ''}[{allowed}]"


def cmd_camera(args) -> int:
    from .client import DaemonError

    try:
        with client_for(args) as c:
            if args.action == "get":
                for s in c.call("camera.config.get"):
                    if not args.names or any(s["name"] == n or s["name"].endswith("/" + n) for n in args.names):
                        print(_setting_line(s))
            elif args.action == "set":
                values = {}
                for item in args.names:
                    k, eq, v = item.partition("=")
                    if not eq:
                        raise SystemExit(f"dome camera set: {item!r}: give NAME=VALUE")
                    values[k] = v
                for k, v in c.call("camera.config.set", values=values)["set"].items():
                    print(f"{k} = {v}")
            elif args.action == "presets":
                for name, p in c.call("camera.presets").items():
                    print(f"{name} ({p['source']}): " + ", ".join(f"{k}={v}" for k, v in p["settings"].items()))
            else:
                if len(args.names) != 1:
                    raise SystemExit(f"dome camera {args.action}: give one preset name")
                r = c.call(f"camera.preset.{args.action}", preset=args.names[0])
                print(f"saved {r['saved']} ({r['settings']} settings)" if args.action == "save" else
                      f"applied {r['preset']}: " + ", ".join(f"{k}={v}" for k, v in r["set"].items()))
    except DaemonError as exc:
        print(f"dome camera: {exc}", file=sys.stderr)
        return 2
    return 0


def cmd_light(args) -> int:
    from .client import DaemonError

    word = (args.level or "").lower()
    if word in ("", "status"):
        call = ("modlight.get", {})
    elif word in ("off", "on"):
        call = ("modlight.set", {"level": 0 if word == "off" else 100})
    elif word.rstrip("%").isdigit():
        call = ("modlight.set", {"level": int(word.rstrip("%"))})
    else:
        raise SystemExit(f"dome light: {args.level!r}: give a level 0-100 (%), on, off, or nothing for the state")
    try:
        with client_for(args) as c:
            r = c.call(call[0], **call[1])
    except DaemonError as exc:
        print(f"dome light: {exc}", file=sys.stderr)
        return 2
    if r["level"]:
        print(f"modelling light {r['level']} %, off by itself in {r['remaining_s']} s")
    else:
        print("modelling light off" + (f" ({r['cause'].lower().replace('_', ' ')})" if r["cause"] != "HOST" else ""))
    return 0


def _lamp_line(r: dict) -> str:
    return (f"lamp {r['lamp']:2d} ({r['elevation_deg']:4.0f}°)  clipped {100 * r['clipped']:6.2f} %  light p1 "
            f"{r['p1']:.4f}  p50 {r['p50']:.4f}  p99.9 {r['p999']:.4f}  noise {r['noise_floor']:.5f}  "
            f"median {r['snr']:.0f}× noise  {r['verdict']}")


def cmd_exposure_check(args) -> int:
    """Queue the check, wait for its result, print it; with --apply, set what it recommends. 0: passed."""
    from .client import DaemonError

    lamps = {}
    if args.lamps:
        try:
            lamps = {"lamps": [int(v) for v in args.lamps.split(",")]}
        except ValueError:
            raise SystemExit(f"dome exposure-check: --lamps {args.lamps!r}: give lamp numbers, e.g. 0,31,63") from None
    try:
        with client_for(args) as c:
            c.subscribe()
            queued = c.call("exposure.check", **lamps)
            job = queued["job"]
            print(f"exposure check: shooting lamps {', '.join(map(str, queued['lamps']))}", flush=True)
            for ev in c.events():
                if ev["ev"] == "exposure_checked" and ev["job"] == job:
                    break
                if ev["ev"] == "session_finished" and ev["job"] == job:
                    print(f"\ndome exposure-check: the check did not complete: {ev['reason']}", file=sys.stderr)
                    return 2
            print(ev["session"])
            for r in ev["lamps"]:
                print("  " + _lamp_line(r))
            print(("PASSED: " if ev["passed"] else "") + ev["recommendation"])
            print(f"picture: {ev['picture']}")
            if args.apply and ev["apply"]:
                for fin in c.events():        # (the camera is the check's session's until that has finished)
                    if fin["ev"] == "session_finished" and fin["job"] == job:
                        break
                done = c.call("camera.config.set", values=ev["apply"])["set"]
                print("set " + ", ".join(f"{k}={v}" for k, v in done.items()) + ": check again")
    except DaemonError as exc:
        print(f"\ndome exposure-check: {exc}", file=sys.stderr)
        return 2
    return 0 if ev["passed"] else 1


def add_commands(sub):
    c = sub.add_parser("exposure-check", help="shoot a few lamps and say whether the exposure clips or is too dark")
    c.add_argument("--lamps", help="lamps to shoot, e.g. 0,31,63 (default: the lowest, the highest, the brightest)")
    c.add_argument("--apply", action="store_true", help="set the camera settings the check recommends")
    c.add_argument("--socket", default=DEFAULT_SOCKET)
    c.set_defaults(func=cmd_exposure_check)
    c = sub.add_parser("light", help="the modelling light (to frame and focus by): dome light 60 | on | off")
    c.add_argument("level", nargs="?", help="0-100 (%%), on (100), off; nothing: its state")
    c.add_argument("--socket", default=DEFAULT_SOCKET)
    c.set_defaults(func=cmd_light)
    c = sub.add_parser("camera", help="the camera's settings and named presets, through domed")
    c.add_argument("action", choices=["get", "set", "presets", "save", "apply"],
                   help="get [NAME…]: settings with their choices; set NAME=VALUE…; presets; save NAME; apply NAME")
    c.add_argument("names", nargs="*", metavar="ARG")
    c.add_argument("--socket", default=DEFAULT_SOCKET)
    c.set_defaults(func=cmd_camera)
    c = sub.add_parser("preview", help="one frame of the camera's live view, with its focus figure")
    c.add_argument("--out", default="preview.jpg")
    c.add_argument("--box", help="X0,Y0,X1,Y1: the focus figure's region (default: the centre)")
    c.add_argument("--socket", default=DEFAULT_SOCKET)
    c.set_defaults(func=cmd_preview)
    c = sub.add_parser("focus", help="the focus aid: the live view's sharpness as a bar, with the best so far")
    c.add_argument("--box", help="X0,Y0,X1,Y1: the region to focus on (default: the centre)")
    c.add_argument("--frames", type=int, help="stop after N frames (default: until Ctrl-C)")
    c.add_argument("--interval", type=float, default=0.1, help="seconds between frames (default 0.1)")
    c.add_argument("--socket", default=DEFAULT_SOCKET)
    c.set_defaults(func=cmd_focus)
