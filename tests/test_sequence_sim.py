"""Whole sequences on the real firmware in the simulated dome: every exposure holds exactly its lamp."""
import time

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
    for e, lamp in zip(ex, lamps):
        assert list(e["lamps"]) == [str(lamp)], e
        assert abs(e["lamps"][str(lamp)] - 1.0) < 1e-3  # the whole flash inside the shutter window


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
