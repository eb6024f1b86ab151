"""The modelling light on the real firmware in the simulated dome: its PWM output seen by the board, and every
rule that keeps it out of an exposure, checked by the simulator's safety monitor (the fixture fails any run where
it lit an exposure or a lamp)."""
import time

import pytest

from dome.controller import Controller
from dome.protocol import ControllerError


def levels(sim) -> list[int]:
    """The light's levels as the board saw them, in order (the harness samples the pin every 100 us)."""
    return [e["level"] for e in sim.trace() if e["ev"] == "modlight"]


def wait_level(sim, level: int, timeout: float = 3.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if levels(sim)[-1:] == [level]:
            return
        time.sleep(0.02)
    raise AssertionError(f"the board never saw the modelling light at {level} %: {levels(sim)}")


def off_events(link) -> list[dict]:
    out = []
    while (ev := link.next_event(timeout=0.3)) is not None:
        if ev.name == "MODLIGHT_OFF":
            out.append(ev.fields)
    return out


def test_levels_reach_the_pin_and_a_sequence_turns_it_off_before_its_first_release(dome):
    sim, link = dome
    ctl = Controller(link)
    for level in (25, 80, 100, 0, 60):
        assert ctl.modlight(level).level == level
        wait_level(sim, level)                       # the duty on OC2B, or the pin held plainly at 0 and 100 %
    state = ctl.modlight_state()
    assert state.level == 60 and 295 <= state.remaining_s <= 300 and state.cause == "HOST"
    seq = ctl.load(ctl.plan([3, 4]), release_ms=20)
    out = ctl.run(seq, on_frame=lambda r: (sim.wait_camera_ready(r.frame + 1), "advance")[1], timeout_s=10)
    assert out.state == "DONE"
    trace = sim.trace()
    off_at = next(e["t_us"] for e in trace if e["ev"] == "modlight" and e["level"] == 0 and e["t_us"] > 0
                  and any(x["ev"] == "modlight" and x["level"] == 60 and x["t_us"] < e["t_us"] for x in trace))
    first_release = next(e["t_us"] for e in trace if e["ev"] == "release")
    assert off_at < first_release
    assert ctl.modlight_state().cause == "SEQUENCE"
    assert len(sim.exposures()) == 2                 # and the monitor saw no exposure with it on


def test_refused_while_a_sequence_runs_and_off_with_the_dome_open(dome):
    sim, link = dome
    ctl = Controller(link)
    seq = ctl.load(ctl.plan([7, 8]), release_ms=20)
    refused = []

    def on_frame(r):
        with pytest.raises(ControllerError) as e:
            ctl.modlight(50)
        refused.append(e.value.code)
        sim.wait_camera_ready(r.frame + 1)
        return "advance"

    assert ctl.run(seq, on_frame=on_frame, timeout_s=10).state == "DONE"
    assert refused == ["BAD_STATE", "BAD_STATE"] and levels(sim)[-1] == 0
    ctl.modlight(70)
    wait_level(sim, 70)
    off_events(link)                                 # (the sequence's events)
    sim.command("interlock 0")
    wait_level(sim, 0)
    assert off_events(link) == [{"cause": 4, "level": 70}]   # INTERLOCK
    with pytest.raises(ControllerError) as e:
        ctl.modlight(70)
    assert e.value.code == "INTERLOCK_OPEN"
    link.call("SET_SETTING", key="MODLIGHT_INTERLOCK", value=0)
    assert ctl.modlight(70).level == 70              # allowed with the dome open, when the lab says so
    wait_level(sim, 70)
