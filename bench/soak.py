"""Soak: many sessions on the simulated dome back to back, through domed, under everything that goes wrong at once.

The daemon captures a queue of SESSIONS objects (the synthetic relief, 64 lamps each) with serial noise on the
controller link (1e-3 per byte, corrupted or dropped), and is killed with SIGKILL at random moments, some chosen
for the end of a session (every frame journalled, the session not yet done), then started again with
`[daemon] on_restart = "resume"`; each of its lifetimes may also see the camera unplugged or the controller browning
out. A client polls `sessions.list` and `session.get` throughout.

At the end every session is read back and checked:
  lost        lamps of a session with no verified frame once it is done (or never done)
  duplicated  lamps whose frame was accepted more than once (shot again although it was already good), and the
              frames of every session beyond an object's first (the job shot again into a second session)
  wrong_lamp  frames whose picture is not their lamp's (the nearest frame of the rendered stack is another lamp's)
  stuck       sessions not done at the end
Last line: soak sessions= frames= lost= duplicated= wrong_lamp= stuck= kills= resumed=

    make bench-soak                 # 30 sessions
    make bench-soak SESSIONS=100    # the long run
"""
from __future__ import annotations

import argparse
import collections
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from dome import stack as st
from dome.client import DaemonError, DomeClient
from dome.session import Session
from dome.sim import synth


def start_domed(work: Path, stack_root: Path, faults: list[str]) -> subprocess.Popen:
    sock = work / "domed.sock"
    args = [sys.executable, "-m", "dome.daemon", "--sim", str(stack_root), "--socket", str(sock), "--sessions",
            str(work / "sessions"), "--calibrations", str(work / "cal"), "--config", str(work / "domed.toml"),
            "--no-fit", *[x for f in faults for x in ("--fault", f)]]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=open(work / "domed.log", "a"))
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"soak: domed exited {proc.returncode} at start (see {work / 'domed.log'})")
        try:
            with DomeClient(str(sock), timeout=5) as c:
                c.call("status")
            return proc
        except (DaemonError, OSError):
            time.sleep(0.1)
    raise SystemExit("soak: domed did not answer within 60 s")


def lifetime_faults(rng: random.Random) -> list[str]:
    """Serial noise always; now and then a camera unplug or a controller brown-out at a random frame."""
    faults = ["serial-noise:rate=0.001"]
    pick = rng.random()
    if pick < 0.25:
        faults.append(f"unplug:frame={rng.randint(5, 150)},replug_s=0.5")
    elif pick < 0.45:
        faults.append(f"brownout:frame={rng.randint(5, 150)}")
    return faults


def poll(sock: Path, stop: threading.Event, counts: dict):
    """A second client, reading throughout (reconnecting across the daemon's restarts)."""
    while not stop.is_set():
        try:
            with DomeClient(str(sock), timeout=10) as c:
                while not stop.is_set():
                    rows = c.call("sessions.list")
                    for row in rows[-2:]:
                        c.call("session.get", session_id=row["id"])
                    counts["polls"] += 1
                    time.sleep(0.05)
        except (DaemonError, OSError):
            time.sleep(0.1)


def at_a_session_end(sessions: Path) -> bool:
    """Some session has every frame journalled and is not yet done."""
    for p in sessions.iterdir():
        s = Session(root=p, manifest={})
        j = s.read_journal() if (p / "journal.jsonl").exists() else []
        if not j:
            continue
        lamps = next((e["lamps"] for e in j if e["ev"] == "created"), [])
        done = {e["lamp"] for e in j if e["ev"] == "frame"}
        states = [e["state"] for e in j if e["ev"] == "state"]
        if lamps and done >= set(lamps) and states and states[-1] != "done":
            return True
    return False


def check(sessions: Path, stack: st.Stack, expected: int) -> dict:
    refs = np.stack([stack.read(i)[::2, ::2].mean(axis=2) for i in range(len(stack.images))])
    out = {"sessions": 0, "frames": 0, "lost": 0, "duplicated": 0, "wrong_lamp": 0, "stuck": 0}
    for p in sorted(sessions.iterdir()):
        if not (p / "session.json").exists():
            continue
        s = Session.open(p)
        out["sessions"] += 1
        state = s.shown_state()[0]
        out["stuck"] += state != "done"
        ok = {k for k, r in s.frames.items() if r.ok}
        out["lost"] += len(set(s.manifest["lamps"]) - ok)
        accepted: dict[int, int] = {}
        for e in s.read_journal():
            if e["ev"] == "frame":
                good = e["status"] == "OK" and e["verification"].get("status") == "ok"
                if good and accepted.get(e["lamp"], 0) > 0:
                    out["duplicated"] += 1
                accepted[e["lamp"]] = int(good)        # (an invalidation sets it back)
        for k in ok:
            img = st.read_image(p / s.frames[k].linear)[::2, ::2].mean(axis=2)
            nearest = stack.images[int(np.argmin(np.abs(refs - img).mean(axis=(1, 2))))].lamp
            out["wrong_lamp"] += nearest != k
            out["frames"] += 1
    # One session per object: a second one shot the object again (its frames count as duplicated).
    shots: dict[str, list[int]] = collections.defaultdict(list)
    for p in sessions.iterdir():
        if (p / "session.json").exists():
            s = Session.open(p, check_files=False)
            shots[s.manifest["object"]].append(len(s.frames))
    out["duplicated"] += sum(sum(sorted(n)[:-1]) for n in shots.values())
    out["stuck"] += max(0, expected - len(shots))           # (queued but never begun)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=int(os.environ.get("SESSIONS") or 30))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--kill-every-s", type=float, default=12.0, help="mean time between kills")
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    work = Path(tempfile.mkdtemp(prefix="dome-soak-"))
    stack = synth.generate(work / "stack", synth.Scene(camera=synth.CameraModel(160, 120)))
    (work / "domed.toml").write_text('[daemon]\non_restart = "resume"\n')
    sock, sessions = work / "domed.sock", work / "sessions"
    t0 = time.monotonic()
    proc = start_domed(work, stack.root, lifetime_faults(rng))
    with DomeClient(str(sock)) as c:
        c.call("queue.add", jobs=[{"object": f"soak {i:03d}"} for i in range(args.sessions)])
    stop, counts = threading.Event(), {"polls": 0}
    poller = threading.Thread(target=poll, args=(sock, stop, counts), daemon=True)
    poller.start()
    kills = resumed = 0
    deadline = time.monotonic() + 120 + 30 * args.sessions
    while time.monotonic() < deadline:
        try:
            with DomeClient(str(sock), timeout=10) as c:
                status = c.call("status")
        except (DaemonError, OSError):
            status = None
        if status and status["state"] == "idle" and not status["queue"] and all_done(sock, args.sessions):
            break
        # a kill: at a session's end (one kill in three), or at a random moment
        wait = rng.expovariate(1 / args.kill_every_s)
        until = time.monotonic() + wait
        aim_end = rng.random() < 1 / 3
        finished = False
        while time.monotonic() < until and proc.poll() is None:
            if aim_end and at_a_session_end(sessions):
                break
            if int(time.monotonic() * 5) % 10 == 0 and all_done(sock, args.sessions):
                finished = True
                break
            time.sleep(0.01 if aim_end else 0.2)
        if finished:
            break
        if time.monotonic() >= deadline:
            break
        before = {r["id"]: r["state"] for r in _list(sock)}
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        kills += 1
        running = [sid for sid, state in before.items() if state in ("capturing", "verifying", "preparing")]
        proc = start_domed(work, stack.root, lifetime_faults(rng))
        resumed += len(running)
        print(f"  kill {kills} at {time.monotonic() - t0:.0f} s{' (a session end)' if aim_end else ''}; "
              f"{len(running)} session(s) to resume", flush=True)
    stop.set()
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=60)
    poller.join(timeout=10)
    wall = time.monotonic() - t0
    r = check(sessions, stack, args.sessions)
    print(f"  {wall:.0f} s, {counts['polls']} polls of sessions.list and session.get; work folder {work}")
    print(f"soak sessions={r['sessions']} frames={r['frames']} lost={r['lost']} duplicated={r['duplicated']} "
          f"wrong_lamp={r['wrong_lamp']} stuck={r['stuck']} kills={kills} resumed={resumed}")
    return 0 if not (r["lost"] or r["duplicated"] or r["wrong_lamp"] or r["stuck"]) else 1


def all_done(sock: Path, expected: int) -> bool:
    rows = _list(sock)
    return len(rows) >= expected and all(r["state"] == "done" for r in rows)


def _list(sock: Path) -> list[dict]:
    try:
        with DomeClient(str(sock), timeout=10) as c:
            return c.call("sessions.list")
    except (DaemonError, OSError, socket.timeout):
        return []


if __name__ == "__main__":
    raise SystemExit(main())
