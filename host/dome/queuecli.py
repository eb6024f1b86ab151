"""`dome queue [next|release]`: the jobs waiting in domed's queue; start the one that waits for the operator; let a
queue held after a crash go on (added to the `dome` CLI's parser)."""
from __future__ import annotations

from .console import DEFAULT_SOCKET, client_for


def cmd_queue(args) -> int:
    with client_for(args) as c:
        if args.action == "release":
            r = c.call("queue.release")
            print("queue released" if r["released"] else "the queue was not held", f"({r['queue_length']} job(s))")
            return 0
        if args.action == "next":
            r = c.call("queue.next")
            print(f"starting job {r['started']}: {r['object']} ({r['queue_length']} more queued)")
            return 0
        st = c.call("status")
    if st.get("queue_held"):
        print(f"held: {st['queue_held']}")
    waiting = (st.get("queue_waiting") or {}).get("job")
    for j in st["queue"]:
        print(f"job {j.get('job')}: {j['kind']} {j['object']}" + (f" (session {j['session']})" if j["session"] else "")
              + ("  — waits for the operator (`dome queue next`, the foot switch)" if j.get("job") == waiting else ""))
    if not st["queue"]:
        print("the queue is empty")
    return 0


def add_commands(sub):
    c = sub.add_parser("queue", help="the jobs waiting; `next` starts the one waiting for the operator; `release` "
                                     "lets a queue held after a crash go on")
    c.add_argument("action", nargs="?", choices=["next", "release"])
    c.add_argument("--socket", default=DEFAULT_SOCKET, help=f"domed's socket (default {DEFAULT_SOCKET})")
    c.set_defaults(func=cmd_queue)
