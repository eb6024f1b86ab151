#!/usr/bin/env python3
"""Capture a list of objects unattended through domed (e.g. overnight, with a sample changer between them).

    python examples/unattended.py objects.txt [--socket /run/dome/domed.sock]

objects.txt: one object name per line. Each object is captured as its own session; a session that stops for
attention is reported and the queue goes on. Prints one line per session and a summary; exits 1 if any failed.
"""
import argparse
import sys

from dome.client import DaemonError, DomeClient


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("objects")
    ap.add_argument("--socket", default="/run/dome/domed.sock")
    args = ap.parse_args()
    names = [ln.strip() for ln in open(args.objects) if ln.strip() and not ln.startswith("#")]
    try:
        with DomeClient(args.socket, timeout=None) as c:
            c.subscribe()
            c.call("queue.add", jobs=[{"object": n, "operator": "unattended"} for n in names])
            results = []
            for ev in c.events():
                if ev["ev"] == "frame_verified" and not ev["ok"]:
                    print(f"  {ev['session']}: lamp {ev['lamp']}: {ev['reason']}", flush=True)
                if ev["ev"] == "warning":
                    print(f"  {ev.get('session') or 'domed'}: {ev['reason']}", flush=True)
                if ev["ev"] == "session_finished":
                    results.append(ev)
                    print(f"{ev['state']:<16} {ev['folder']}" + (f"  ({ev['reason']})" if ev["reason"] else ""),
                          flush=True)
                    if len(results) == len(names):
                        break
    except DaemonError as exc:
        sys.exit(f"unattended: {exc}")
    ok = sum(r["state"] == "done" for r in results)
    print(f"{ok}/{len(names)} sessions done")
    return 0 if ok == len(names) else 1


if __name__ == "__main__":
    sys.exit(main())
