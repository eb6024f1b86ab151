"""Every fault the simulator can inject, and the reaction protocol/PROTOCOL.md promises for it."""
import os
import time

import pytest

from dome.camera import CameraUnplugged
from dome.controller import Controller, ControllerReset
from dome.stack import open_stack

from dome import paths

REALRTI = paths.realrti_stacks()


def run_frames(sim, link, lamps, **load):
    ctl = Controller(link)
    seq = ctl.load(ctl.plan(lamps, xsync_timeout_ms=300, confirm_us=5000), release_ms=20, **load)
    frames = []

    def on_frame(r):
        frames.append(r)
        sim.wait_camera_idle()  # stands in for the camera backend's "image stored"
        return "advance"

    return ctl.run(seq, on_frame=on_frame, timeout_s=10), frames


def test_misfire_lamp_reported_no_flash(dome_factory):
    with dome_factory(faults=["misfire:lamp=12"]) as (sim, link):
        out, frames = run_frames(sim, link, [11, 12, 13])
    assert [f.status for f in frames] == ["OK", "NO_FLASH", "OK"]
    assert frames[1].t_fire and not frames[1].t_confirm  # fired, but no light came


def test_double_flash_reported(dome_factory):
    with dome_factory(faults=["double-flash:lamp=20"]) as (sim, link):
        out, frames = run_frames(sim, link, [19, 20])
    assert [f.status for f in frames] == ["OK", "DOUBLE_FLASH"]


def test_late_xsync_fires_late_and_says_when(dome_factory):
    with dome_factory(faults=["late-xsync:frame=1,us=12000"]) as (sim, link):
        out, frames = run_frames(sim, link, [1, 2])
    assert [f.status for f in frames] == ["OK", "OK"]
    lag0, lag1 = (f.t_xsync - f.t_release for f in frames)
    assert 11500 < lag1 - lag0 < 12500  # the lamp followed the X-sync, 12 ms late
    assert frames[1].t_fire - frames[1].t_xsync <= 1


def test_missing_xsync_and_busy_camera(dome_factory):
    with dome_factory(faults=["no-xsync:frame=0", "camera-busy:frame=1"]) as (sim, link):
        out, frames = run_frames(sim, link, [1, 2, 3])
        exposures = [list(e["lamps"]) for e in sim.exposures()]
    assert [f.status for f in frames] == ["NO_XSYNC", "NO_XSYNC", "OK"]
    assert out.state == "DONE"
    assert exposures == [[], ["3"]]  # frame 0 exposed without a flash; the busy camera took no picture


def test_interlock_opened_at_frame(dome_factory):
    with dome_factory(faults=["interlock:frame=2"]) as (sim, link):
        out, frames = run_frames(sim, link, [1, 2, 3, 4])
        lit = [e["lamp"] for e in sim.trace() if e["ev"] == "lamp_on"]
    assert (out.state, out.alarm) == ("ALARM", "INTERLOCK")
    assert [f.status for f in frames] == ["OK", "OK", "INTERLOCK"]
    assert lit == [1, 2]


def test_brownout_reported_as_controller_reset(dome_factory):
    with dome_factory(faults=["brownout:frame=2"]) as (sim, link):
        with pytest.raises(ControllerReset) as err:
            run_frames(sim, link, [1, 2, 3, 4])
        assert err.value.reset_cause == ["BROWN_OUT"] and len(err.value.frames) == 2
        assert "power supply" in str(err.value)
        ident = link.identify()
        assert ident["reset_cause"] == 4 and ident["boot_id"] == 2  # the boot counter survived in EEPROM
        assert link.stats.resets_seen == 1
        assert link.call("STATUS")["state"] == 0  # IDLE: the sequence is gone, the controller is ready again


def test_serial_noise_fault_spec(dome_factory):
    # 1 % of the bytes: at 0.3 % a run whose polls fell otherwise could pass without one byte hit
    with dome_factory(faults=["serial-noise:rate=0.01,seed=11"]) as (sim, link):
        out, frames = run_frames(sim, link, list(range(16)))
        assert [f.status for f in frames] == ["OK"] * 16 and out.state == "DONE"
        assert [e["lamp"] for e in sim.trace() if e["ev"] == "lamp_on"] == list(range(16))
        end_noise = link.stats.retransmissions + link.stats.bad_frames
    assert end_noise > 0


def test_unplugged_camera_raises_then_comes_back(dome_factory):
    stack = open_stack(REALRTI / "item9")
    with dome_factory(faults=["unplug:frame=1,replug_s=0.5"]) as (sim, link):
        with sim.simulated_camera(stack) as cam:
            ctl = Controller(link)
            seq = ctl.load(ctl.plan([0, 1, 2]), release_ms=20)
            seen = []

            def on_frame(r):
                try:
                    ev = cam.wait_for_event(timeout=2)
                    seen.append(ev.kind)
                except CameraUnplugged:
                    seen.append("unplugged")
                    time.sleep(0.6)
                    assert cam.wait_for_event(timeout=0.01).kind == "timeout"  # back, the lost file is not
                return "advance"

            assert ctl.run(seq, on_frame=on_frame, timeout_s=10).state == "DONE"
    assert seen == ["file_added", "unplugged", "file_added"]
    assert [r["file"] is None for r in cam.records] == [False, True, False]


def test_a_stopped_simulator_leaves_no_port_behind(dome_factory):
    """Stopped, the simulated board's port is gone (as an unplugged /dev/ttyACM0 is): the link to its pty left
    behind once led a reconnect to another test's simulator, which the system had given the freed pty number."""
    with dome_factory() as (sim, link):
        assert sim.link_path.is_symlink() and link.call("STATUS")["state"] is not None
        sim.stop()
        assert not os.path.lexists(sim.link_path)
        sim.replug(0.0)                  # (started again, behind the same link)
        assert sim.link_path.is_symlink()


def test_unknown_fault_is_refused():
    from dome.sim import faults

    with pytest.raises(faults.FaultSpecError, match="unknown fault"):
        faults.split(["melt:frame=1"])
    with pytest.raises(faults.FaultSpecError, match="key=number"):
        faults.split(["drift:frame=x"])
