"""`dome footswitch list|watch`: the HID devices hidapi sees, and one pedal's reports as they come, decoded the way
domed's [footswitch] would decode them (to learn which button or key each pedal is), optionally recorded to a file.
These read the device directly: stop domed first if it holds the pedal."""
from __future__ import annotations

import sys

from . import footswitch as fs


def cmd_list(args) -> int:
    devices = fs.list_devices()
    for d in devices:
        print(f"{d['device']}  {d['manufacturer']} {d['product']}".rstrip()
              + (f"  serial {d['serial']}" if d["serial"] else "") + f"  (usage page {d['usage_page']:#06x}, "
              f"usage {d['usage']:#04x})")
    if not devices:
        print("no HID device is plugged in (or none can be seen: see docs/footswitch.md for the udev rule)")
    return 0


def cmd_watch(args) -> int:
    try:
        cfg = fs.FootswitchConfig.from_dict({"device": args.device, "report": args.report, "offset": args.offset,
                                             "actions": {"1" if args.report == "buttons" else "a": "next"}})
        dev = fs.open_hidapi(cfg)
    except (ValueError, fs.FootswitchError) as exc:
        print(f"dome footswitch: {exc}", file=sys.stderr)
        return 2
    out = open(args.record, "w") if args.record else None
    tracker = fs.PressTracker(cfg.report, cfg.offset)
    print(f"{args.device}: press the pedals ({args.seconds:g} s; Ctrl-C stops)", flush=True)

    def show(r: fs.Report):
        pressed = tracker.feed(r.data)
        print(f"{r.t:7.2f} s  {r.data.hex(' ')}  held: {', '.join(sorted(tracker.down)) or '-'}"
              + (f"  pressed: {', '.join(pressed)}" if pressed else ""), flush=True)
        if out:
            out.write(r.as_line() + "\n")

    try:
        fs.record(dev, show, args.seconds)
    except KeyboardInterrupt:
        pass
    except (OSError, ValueError) as exc:
        print(f"dome footswitch: {args.device} stopped answering ({exc}): unplugged?", file=sys.stderr)
        return 2
    finally:
        dev.close()
        if out:
            out.close()
    return 0


def add_commands(sub):
    c = sub.add_parser("footswitch", help="USB foot switches: list the HID devices, watch one pedal's presses")
    actions = c.add_subparsers(dest="action", required=True)
    a = actions.add_parser("list", help="every HID device hidapi sees, with its VID:PID")
    a.set_defaults(func=cmd_list)
    a = actions.add_parser("watch", help="one device's reports and the buttons or keys they press")
    a.add_argument("device", help="VID:PID in hex, e.g. 05f3:0268 (from `dome footswitch list`)")
    a.add_argument("--report", choices=fs.REPORTS, default="buttons", help="how to decode (as [footswitch] report)")
    a.add_argument("--offset", type=int, default=0, help="bytes before the report proper (as [footswitch] offset)")
    a.add_argument("--seconds", type=float, default=30.0)
    a.add_argument("--record", metavar="FILE", help="also write the reports to FILE (one JSON object per line)")
    a.set_defaults(func=cmd_watch)
