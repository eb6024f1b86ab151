"""Whole sequences on the real firmware in the simulated dome: every exposure holds exactly its lamp."""
import numpy as np

from dome.controller import Controller


def wait_camera_ready(sim, shots):
    """Stand-in for the camera backend's 'image stored' until the simulated camera serves files."""
    sim.wait_camera_ready(shots)


def exposures(sim):
    return sim.exposures()


def test_64_frame_sequence_each_exposure_holds_exactly_its_lamp(dome):
    sim, link = dome
    ctl = Controller(link)
    lamps = [(k * 29) % 64 for k in range(64)]  # a permutation: a wiring or indexing error would show
    seq = ctl.load(ctl.plan(lamps, pulse_us=400, xsync_timeout_ms=500, confirm_us=3000), release_ms=20)
    shots = []

    def on_frame(r):
        shots.append(r)
        wait_camera_ready(sim, len(shots))
        return "advance"

    out = ctl.run(seq, on_frame=on_frame, timeout_s=10)
    assert (out.state, out.alarm) == ("DONE", "NONE")
    assert [r.lamp for r in shots] == lamps and all(r.ok for r in shots), [(r.lamp, r.status) for r in shots if not r.ok]
    ex = exposures(sim)
    assert len(ex) == 64
    # the whole flash inside the shutter window: the light of its trigger's length (the simulated tube's discharge,
    # tau 400 us, in units of a 500 us pulse's 503 us of light; sim/harness.py)
    on_us = [e["on_us"] for e in sim.trace() if e["ev"] == "lamp_off"]
    for e, lamp, on in zip(ex, lamps, on_us):
        assert list(e["lamps"]) == [str(lamp)], e
        assert abs(e["lamps"][str(lamp)] - (1 - np.exp(-on / 400)) / (1 - np.exp(-503 / 400))) < 1e-3


def test_repeat_and_missing_xsync(dome):
    sim, link = dome
    ctl = Controller(link)
    seq = ctl.load(ctl.plan([5, 6], xsync_timeout_ms=100), release_ms=20)
    sim.command("camera-busy 1")
    seen = []

    def on_frame(r):
        seen.append((r.lamp, r.status, r.attempt))
        if r.status == "NO_XSYNC":
            sim.command("camera-busy 0")
            return "repeat"
        wait_camera_ready(sim, len([s for s in seen if s[1] == "OK"]))
        return "advance"

    out = ctl.run(seq, on_frame=on_frame, timeout_s=10)
    assert (out.state, out.alarm) == ("DONE", "NONE")
    assert seen == [(5, "NO_XSYNC", 0), (5, "OK", 1), (6, "OK", 0)]
    assert [list(e["lamps"]) for e in exposures(sim)] == [["5"], ["6"]]


def test_host_trigger_mode(dome):
    sim, link = dome
    ctl = Controller(link)
    seq = ctl.load(ctl.plan([30, 31, 32]), trigger="HOST")
    done = []

    def on_frame(r):
        done.append(r)
        wait_camera_ready(sim, len(done))
        return "advance"

    out = ctl.run(seq, on_frame=on_frame, on_armed=lambda f: sim.command("trigger"), timeout_s=10)
    assert (out.state, out.alarm) == ("DONE", "NONE") and [r.status for r in done] == ["OK"] * 3
    assert not [e for e in sim.trace() if e["ev"] == "release"]  # the release line was never used
    assert [list(e["lamps"]) for e in exposures(sim)] == [["30"], ["31"], ["32"]]


def test_interlock_opened_mid_sequence_raises_alarm(dome):
    sim, link = dome
    ctl = Controller(link)
    seq = ctl.load(ctl.plan(range(10)), release_ms=20)
    frames = []

    def on_frame(r):
        frames.append(r)
        if len(frames) == 3:
            sim.command("interlock 0")
        else:
            wait_camera_ready(sim, len(frames))
        return "advance"

    out = ctl.run(seq, on_frame=on_frame, timeout_s=10)
    assert out.state == "ALARM" and out.alarm == "INTERLOCK"
    assert len([e for e in sim.trace() if e["ev"] == "lamp_on"]) == 3


def test_every_lamp_lights_within_a_microsecond_of_its_x_sync_edge(dome_factory):
    """The X-sync edge fires the lamp from its interrupt's first instructions: nothing the main loop does may hold
    it. (It did: copying the capture record and reading the clock with interrupts off held an edge up to 4 us.)
    Three free-running sequences, simulated flat out, measured on the simulator's cycle-exact trace."""
    with dome_factory(time_scale=0) as (sim, link):
        link.call("SET_SETTING", key="HOST_TIMEOUT_MS", value=60000)
        link.call("SET_SETTING", key="DUTY_REFILL_MS", value=20)
        ctl = Controller(link)
        records = []
        for start in (0, 64, 128):
            sim.wait_camera_idle()
            seq = ctl.load(ctl.plan([(start + k) % 64 for k in range(64)], pulse_us=300, xsync_timeout_ms=500,
                                    confirm_us=2000), pacing="FREE_RUN", release_ms=10, interval_ms=60)
            out = ctl.run(seq, timeout_s=60)
            assert out.state == "DONE" and all(r.ok for r in out.frames)
            records += out.frames
        latencies, edge, edges, lamps_on = [], None, [], []
        for e in sim.trace():
            if e["ev"] == "xsync" and e["closed"] == 1:
                edge = e["cycle"]
            elif e["ev"] == "lamp_on" and edge is not None:
                latencies.append((e["cycle"] - edge) / 16.0)  # cycles at 16 MHz -> us
                edges.append(edge / 16.0)
                lamps_on.append(e["cycle"] / 16.0)
                edge = None
    assert len(latencies) == 192
    assert max(latencies) <= 1.0, sorted(latencies)[-5:]
    # The firmware's own times of those edges and lamps, over 12 s of simulated time (some 360 overflows of its
    # 32.768 ms timer, whose interrupt lets the X-sync one cut into it): one clock with the trace's, to the tick.
    for ours, theirs in (([r.t_xsync for r in records], edges), ([r.t_fire for r in records], lamps_on)):
        offsets = [t - c for t, c in zip(ours, theirs)]
        assert max(offsets) - min(offsets) <= 1.5, (min(offsets), max(offsets))
