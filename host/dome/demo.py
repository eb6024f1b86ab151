"""`dome demo`: the whole system on the simulated dome, as far as it is built.

Today that is: the real firmware in simavr behind a pty, the host protocol Link over pyserial, a 64-lamp sequence
paced by the simulated camera, and a check that every exposure was lit by exactly its lamp. Image replay,
per-frame verification, the daemon and fitting are not built yet; the demo says so instead of pretending.
"""
from __future__ import annotations

import sys
import time

import serial

from .controller import Controller
from .protocol import Link
from .sim import DomeSim

NOT_YET = ("image replay from recorded stacks (hw-sim issue), the daemon and session folders, "
           "per-frame verification, lamp calibration and photometric fitting")


def _bar(done: int, total: int, width: int = 32) -> str:
    filled = int(width * done / total)
    return "[" + "#" * filled + "-" * (width - filled) + f"] {done:2d}/{total}"


def run(camera: str = "fast", lamps: int = 64, out=sys.stdout) -> int:
    t0 = time.monotonic()
    with DomeSim(camera=camera, workdir=None) as sim:
        port = serial.Serial(sim.port, 250000, timeout=0.05)
        link = Link(port)
        ident = link.open()
        print(f"controller: firmware {ident['fw_major']}.{ident['fw_minor']}.{ident['fw_patch']} "
              f"(build {ident['build_id']:08x}), protocol {ident['proto']}, {ident['lamp_count']} lamps, "
              f"in simavr on {sim.port}", file=out)
        ctl = Controller(link)
        plan = ctl.plan(range(lamps), pulse_us=500, xsync_timeout_ms=2000, confirm_us=5000)
        seq = ctl.load(plan, release_ms=20)
        results = []

        def on_frame(r):
            results.append(r)
            sim.wait_camera_ready(len(results))
            mark = "ok" if r.ok else r.status
            line = (f"{_bar(len(results), lamps)} lamp {r.lamp:2d} {mark:<10} "
                    f"X-sync→fire {(r.t_fire - r.t_xsync):.1f} µs, fire→light {r.t_confirm - r.t_fire:>3d} µs")
            tty = getattr(out, "isatty", lambda: False)()
            print(("\r" + line) if tty else line, end="" if tty else "\n", file=out, flush=True)
            return "advance"

        outcome = ctl.run(seq, on_frame=on_frame, timeout_s=30)
        print(file=out)
        link.close()
        port.close()
        exposures = sim.exposures()
        wrong = [(e["shot"], e["lamps"]) for e, k in zip(exposures, range(lamps)) if list(e["lamps"]) != [str(k)]]
        rc = sim.stop()
        violations = sim.violations()
        ok = (outcome.state == "DONE" and len(results) == lamps and all(r.ok for r in results)
              and len(exposures) == lamps and not wrong and not violations and rc == 0)
        print(f"sequence: {outcome.state}, {sum(r.ok for r in results)}/{lamps} frames confirmed by the photodiode, "
              f"{len(exposures)} exposures each lit by exactly its lamp: {'yes' if not wrong else wrong}", file=out)
        print(f"safety monitor: {len(violations)} violations; link: {link.stats.retransmissions} retransmissions; "
              f"wall time {time.monotonic() - t0:.1f} s", file=out)
        print(f"not built yet: {NOT_YET}.", file=out)
        print("demo " + ("PASSED" if ok else "FAILED"), file=out)
        return 0 if ok else 1
