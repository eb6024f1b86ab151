"""X-sync edge -> lamp output latency of the real firmware, from the simulator's cycle-exact trace.

Runs free-running 128-frame sequences on the simulated dome (flat out, not locked to wall-clock time) until at
least --frames exposures have happened, pairs every X-sync closing edge with the lamp output it switched on, and
prints the distribution. Last line: sync_latency_us median=M p1=A p99=B frames=N
"""
import argparse
import statistics
import sys

import serial

from dome.controller import Controller
from dome.ports import BAUD
from dome.protocol import Link
from dome.sim import DomeSim


def percentile(sorted_values, q):
    k = (len(sorted_values) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(sorted_values) - 1)
    return sorted_values[lo] + (sorted_values[hi] - sorted_values[lo]) * (k - lo)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1024)
    args = ap.parse_args()
    with DomeSim(time_scale=0) as sim:
        port = serial.Serial(sim.port, BAUD, timeout=0.05)
        link = Link(port)
        link.open()
        # Flat out, simulated time runs ~6x faster than ours: give the host-silence watchdog room, and let the
        # duty budget keep up with 16 frames/s (the per-lamp re-fire interval still applies: 64 lamps in turn).
        link.call("SET_SETTING", key="HOST_TIMEOUT_MS", value=60000)
        link.call("SET_SETTING", key="DUTY_REFILL_MS", value=20)
        ctl = Controller(link)
        done = 0
        while done < args.frames:
            n = min(128, args.frames - done)
            sim.wait_camera_idle()  # the last sequence's last file written: a release now is not ignored
            seq = ctl.load(ctl.plan([(done + k) % 64 for k in range(n)], pulse_us=300, xsync_timeout_ms=500,
                                    confirm_us=2000), pacing="FREE_RUN", release_ms=10, interval_ms=60,
                           verify=False)
            out = ctl.run(seq, timeout_s=60)
            if out.state != "DONE" or not all(r.ok for r in out.frames):
                sys.exit(f"sequence ended {out.state}/{out.alarm} with {sum(not r.ok for r in out.frames)} bad frames: "
                         f"{[r for r in out.frames if not r.ok][:3]}")
            done += n
        link.close()
        port.close()
        sim.stop()
        trace = sim.trace()
        freq = 16e6
    latencies, edge = [], None
    for e in trace:
        if e["ev"] == "xsync" and e["closed"] == 1:
            edge = e["cycle"]
        elif e["ev"] == "lamp_on" and edge is not None:
            latencies.append((e["cycle"] - edge) / freq * 1e6)
            edge = None
    if len(latencies) < args.frames:
        sys.exit(f"only {len(latencies)} X-sync -> lamp pairs in the trace")
    latencies.sort()
    med, p1, p99 = statistics.median(latencies), percentile(latencies, 0.01), percentile(latencies, 0.99)
    print(f"X-sync -> lamp output over {len(latencies)} frames (firmware in simavr, 16 MHz, cycle-exact trace)")
    print(f"  min {latencies[0]:.3f} us, max {latencies[-1]:.3f} us, p99-p1 {p99 - p1:.3f} us")
    print(f"sync_latency_us median={med:.3f} p1={p1:.3f} p99={p99:.3f} frames={len(latencies)}")


if __name__ == "__main__":
    main()
