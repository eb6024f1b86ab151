"""The host's protocol Link against the real firmware running in simavr, through a pty."""
import time

import pytest

from dome.protocol import ControllerError, LinkTimeout, RangeError
from dome.ports import BAUD


def wait_event(link, name, timeout=3.0, **match):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ev = link.next_event(timeout=0.1)
        if ev and ev.name == name and all(ev.fields[k] == v for k, v in match.items()):
            return ev
    raise AssertionError(f"no {name} event {match} within {timeout} s")


def test_identity_handshake(dome):
    sim, link = dome
    ident = link.identify()
    assert ident["proto"] == 1 and ident["lamp_count"] == 64 and ident["max_pulse_us"] == 10000
    assert ident["reset_cause"] & 1  # power-on
    boot = wait_event(link, "BOOT")
    assert boot.fields["proto"] == 1


def test_test_fire_confirmed_by_photodiode(dome):
    sim, link = dome
    link.call("TEST_FIRE", lamp=17, pulse_us=800, confirm_us=5000)
    ev = wait_event(link, "FRAME", lamp=17)
    f = ev.fields
    assert f["status"] == 0 and f["frame"] == 255
    assert 0 < f["t_confirm"] - f["t_fire"] < 100  # the simulated flash answers after 20 us
    assert 795 <= f["pulse_us"] <= 810
    ons = [e for e in sim.trace() if e["ev"] == "lamp_on"]
    assert [e["lamp"] for e in ons] == [17]


def test_photodiode_delay_is_configurable(dome_factory):
    with dome_factory(flash_delay_us=150) as (sim, link):
        link.call("TEST_FIRE", lamp=2, pulse_us=300, confirm_us=5000)
        f = wait_event(link, "FRAME", lamp=2).fields
        assert 148 <= f["t_confirm"] - f["t_fire"] <= 152


def test_dead_lamp_reported(dome_factory):
    with dome_factory(dead_lamps=[12]) as (sim, link):
        link.call("TEST_FIRE", lamp=12, pulse_us=500, confirm_us=3000)
        ev = wait_event(link, "FRAME", lamp=12)
        assert ev.fields["status"] == 2  # NO_FLASH
        assert ev.fields["t_confirm"] == 0


def test_refusals_are_errors_with_reasons(dome):
    sim, link = dome
    with pytest.raises(RangeError):
        link.call("SET_SETTING", key="MIN_REFIRE_MS", value=50)  # refused before sending
    link.call("TEST_FIRE", lamp=3, pulse_us=500, confirm_us=50000)  # in flight for 50 ms of simulated time
    with pytest.raises(ControllerError) as err:  # still in flight
        link.call("TEST_FIRE", lamp=4, pulse_us=500, confirm_us=3000)
    assert err.value.code == "BAD_STATE"
    wait_event(link, "FRAME", lamp=3)
    with pytest.raises(ControllerError) as err:
        link.call("TEST_FIRE", lamp=3, pulse_us=500, confirm_us=3000)
    assert err.value.code == "SAFETY_REFIRE" and 0 < err.value.detail <= 1000
    assert "re-armed" in str(err.value)
    with pytest.raises(ControllerError) as err:
        link.call("SEQ_START", seq_id=77)
    assert err.value.code == "NOT_LOADED"


def test_interlock_open_refuses_fire(dome):
    sim, link = dome
    sim.command("interlock 0")
    time.sleep(0.1)
    assert link.call("STATUS")["interlock_closed"] == 0
    with pytest.raises(ControllerError) as err:
        link.call("TEST_FIRE", lamp=1, pulse_us=500, confirm_us=3000)
    assert err.value.code == "INTERLOCK_OPEN"
    assert not [e for e in sim.trace() if e["ev"] == "lamp_on"]


def test_serial_noise_loses_and_duplicates_nothing(dome_factory):
    """With 1 % of bytes corrupted or dropped both ways, every command gets exactly one effect."""
    with dome_factory(noise=0.01, seed=7) as (sim, link):
        fired = []
        for lamp in range(40):
            link.call("TEST_FIRE", lamp=lamp, pulse_us=200, confirm_us=2000)
            fired.append(lamp)
            link.call("SET_SETTING", key="BOARD_ID", value=1000 + lamp)
            assert link.call("GET_SETTING", key="BOARD_ID")["value"] == 1000 + lamp
            ev = wait_event(link, "FRAME", timeout=5.0)
            assert ev.fields["lamp"] == lamp and ev.fields["status"] == 0
        time.sleep(0.5)
        while (ev := link.next_event(timeout=0.1)) is not None:
            assert ev.name != "FRAME", f"an event was delivered twice: {ev}"
        ons = [e["lamp"] for e in sim.trace() if e["ev"] == "lamp_on"]
        assert ons == fired, "a retransmitted command was executed twice, or one was lost"
        assert link.stats.retransmissions > 0 and link.stats.bad_frames > 0  # the noise did bite


def test_silent_controller_times_out_with_advice(dome):
    sim, link = dome
    link.reply_timeout, link.retries = 0.05, 2
    sim.command("noise 1.0")  # every byte lost: as good as a pulled cable
    time.sleep(0.05)
    with pytest.raises(LinkTimeout, match="check the cable"):
        link.call("STATUS")
    sim.command("noise 0")
    time.sleep(0.05)
    link.reply_timeout, link.retries = 0.25, 12
    assert link.call("STATUS")["state"] == 0


def test_busy_caller_cannot_starve_event_acknowledgements():
    """Even with no acknowledging thread at all, every command first acknowledges delivered events, so the
    controller's 8-deep event queue never fills however fast the caller works."""
    import serial

    from dome.protocol import Link
    from dome.sim import DomeSim

    with DomeSim() as sim:
        link = Link(serial.Serial(sim.port, BAUD, timeout=0.05), keepalive=0)
        link._threads = link._threads[:1]  # the reader only: no housekeeping thread
        link.open()
        for lamp in range(20):
            link.call("TEST_FIRE", lamp=lamp, pulse_us=100, confirm_us=500)
            while (ev := link.next_event(timeout=1)) is None or ev.name != "FRAME":
                pass
        assert link.call("STATUS")["events_pending"] <= 1
        link.close()


def test_a_loaded_sequence_is_checked_by_its_digest_and_a_changed_frame_is_named(dome):
    from dome.controller import Controller, FramePlan, SequenceError

    sim, link = dome
    ctl = Controller(link)
    plan = [FramePlan(lamp=k) for k in (3, 7, 11)]
    config = dict(trigger="CONTROLLER", pacing="HOST_ACK", focus_lead_ms=0, release_ms=50, interval_ms=0)
    seq = ctl.load(plan, **config)                 # the digest agrees (load verifies)
    assert link.call("GET_SEQ_DIGEST")["seq_id"] == seq
    # frame 1 changed behind the host's back: the digest differs, and the read-back names the frame
    link.call("SEQ_FRAME", index=1, lamp=8, pulse_us=500, xsync_timeout_ms=2000, confirm_us=5000)
    with pytest.raises(SequenceError, match="frame 1, not lamp 7"):
        ctl.verify(seq, plan, **config)
    # the same frames under another release time: only the digest can tell, and it does
    with pytest.raises(SequenceError, match="configured otherwise"):
        ctl.verify(seq, [FramePlan(lamp=k) for k in (3, 8, 11)], **dict(config, release_ms=60))


def test_a_sequence_loads_in_runs_of_shared_limits_and_without_seq_lamps_frame_by_frame(dome):
    """68 frames with one odd frame in them: SEQ_LAMPS carries the runs (at most 40 frames each), SEQ_FRAME the
    odd one; every frame reads back as planned. A firmware that does not know SEQ_LAMPS (UNKNOWN_MSG) gets the
    same sequence frame by frame."""
    from dome.controller import Controller, FramePlan

    sim, link = dome
    plan = [FramePlan(lamp=(k * 37) % 64) for k in range(68)]
    plan[50] = FramePlan(lamp=9, pulse_us=700)
    config = dict(trigger="CONTROLLER", pacing="HOST_ACK", focus_lead_ms=0, release_ms=50, interval_ms=0)

    class Counting:
        """The real link, counting the commands sent, and (old=True) refusing SEQ_LAMPS as older firmware does."""

        def __init__(self, old=False):
            self.old, self.sent = old, []

        def call(self, name, **fields):
            self.sent.append(name)
            if self.old and name == "SEQ_LAMPS":
                raise ControllerError(name, "UNKNOWN_MSG", None, 0)
            return link.call(name, **fields)

    for old in (False, True):
        counting = Counting(old)
        ctl = Controller(counting)
        ctl.load(plan, **config)  # verified by the digest
        loads = [n for n in counting.sent if n in ("SEQ_LAMPS", "SEQ_FRAME")]
        if old:
            assert loads == ["SEQ_LAMPS"] + ["SEQ_FRAME"] * 68
        else:
            assert loads == ["SEQ_LAMPS", "SEQ_LAMPS", "SEQ_FRAME", "SEQ_LAMPS"]  # 0-39, 40-49, 50, 51-67
        for i in (0, 39, 40, 49, 50, 51, 67):
            back = link.call("GET_FRAME", index=i)
            assert (back["lamp"], back["pulse_us"], back["xsync_timeout_ms"], back["confirm_us"]) == plan[i].as_tuple()
