"""Ambient frames on the simulated dome: the camera exposed with no lamp fired, first in a session and last (the
real firmware's SEQ_AMBIENT in simavr), the room's light measured, subtracted from every frame by its time, and
too much of it warned of."""
import pytest
import serial

from dome import stack as st
from dome.camera.simulated import RoomLight
from dome.capture import CaptureEngine, CapturePolicy
from dome.controller import NO_LAMP, Controller, FramePlan
from dome.ports import BAUD
from dome.protocol import Link
from dome.session import Session
from dome.sim import DomeSim, synth


@pytest.fixture(scope="module")
def relief(tmp_path_factory):
    """A 16-lamp synthetic relief (160x120): every fourth lamp of the dome."""
    full = synth.generate(tmp_path_factory.mktemp("relief"), synth.Scene(camera=synth.CameraModel(160, 120)))
    lamps = full.lamp_indices[::4]
    return st.Stack(root=full.root, name="part", lamps=[full.lamp(k) for k in lamps],
                    images=[im for im in full.images if im.lamp in lamps], encoding=full.encoding, source=full.source,
                    truth=full.truth)


def run(tmp_path, stack, room=None, faults=(), **policy):
    dirs = {im.lamp: stack.lamp(im.lamp).direction for im in stack.images}
    session = Session.create(tmp_path / "sessions", object_name="relief", lamps=stack.lamp_indices, light_dirs=dirs)
    events = []
    with DomeSim(faults=faults) as sim:
        port = serial.Serial(sim.port, BAUD, timeout=0.05)
        with Link(port) as link, sim.simulated_camera(stack, seed=7, room_light=room) as cam:
            state = CaptureEngine(link, cam, session, CapturePolicy(**policy), on_event=events.append).run()
            records = list(cam.records)
        port.close()
        exposures = sim.exposures()
        assert sim.stop() == 0 and not sim.violations()
    return session, state, events, exposures, records


def test_the_shortest_pulse_ends_on_time(tmp_path):
    """A 10 us pulse (the protocol's minimum) ends within microseconds: its end was once set after the timer had
    passed it, and the lamp stayed on until the controller's overrun alarm, 10 ms later."""
    with DomeSim() as sim:
        port = serial.Serial(sim.port, BAUD, timeout=0.05)
        with Link(port) as link:
            ctl = Controller(link)
            seq = ctl.load([FramePlan(lamp=9, pulse_us=10, xsync_timeout_ms=500)], release_ms=20)
            out = ctl.run(seq, timeout_s=10)
        port.close()
        on = [e["on_us"] for e in sim.trace() if e["ev"] == "lamp_off"]
        assert sim.stop() == 0 and not sim.violations()
    assert out.state == "DONE" and out.frames[0].status == "OK" and out.frames[0].pulse_us < 30
    assert len(on) == 1 and on[0] < 30


def test_the_firmware_exposes_an_ambient_frame_without_a_lamp(tmp_path, relief):
    with DomeSim() as sim:
        port = serial.Serial(sim.port, BAUD, timeout=0.05)
        with Link(port) as link:
            ctl = Controller(link)
            seq = ctl.load([FramePlan.ambient(500), FramePlan(lamp=9, xsync_timeout_ms=500), FramePlan.ambient(500)],
                           release_ms=20)      # (verified against the controller's digest)
            info = link.call("GET_FRAME", index=2)
            assert info["lamp"] == NO_LAMP and info["pulse_us"] == 0
            out = ctl.run(seq, on_frame=lambda r: sim.wait_camera_ready(r.frame + 1) or "advance", timeout_s=10)
        port.close()
        exposures = sim.exposures()
        lit = [e for e in sim.trace() if e["ev"] == "lamp_on"]
        assert sim.stop() == 0 and not sim.violations()
    assert out.state == "DONE" and [(f.lamp, f.status) for f in out.frames] == [(NO_LAMP, "OK"), (9, "OK"),
                                                                                (NO_LAMP, "OK")]
    assert [f.pulse_us for f in out.frames][::2] == [0, 0] and all(f.t_xsync for f in out.frames)
    assert [e["lamps"] for e in exposures][::2] == [{}, {}] and list(exposures[1]["lamps"]) == ["9"]
    assert [e["lamp"] for e in lit] == [9]                                   # no other lamp output ever went on


def test_room_light_measured_subtracted_by_time_and_warned_of(tmp_path, relief):
    # The room's light grows from 2 % to 4 % of the mean lamp's over the session (a lamp switched on in the room).
    room = RoomLight(share=0.02, end=0.04, shots=19)
    s, state, events, exposures, records = run(tmp_path, relief, room=room, check_shot_every=0, hdr="off")
    assert state == "done", s.manifest.get("reason")
    assert sorted(s.ambient) == ["end", "start"]
    assert [e["which"] for e in events if e["ev"] == "ambient_captured"] == ["start", "end"]
    assert [e["lamps"] for e in exposures][0] == {} and exposures[-1]["lamps"] == {}   # first and last shot
    start, end = s.ambient["start"], s.ambient["end"]
    assert end.mean > 1.5 * start.mean and end.wall_s > start.wall_s
    # told, with the figure; kept in session.json
    warned = [e for e in events if e["ev"] == "warning" and e["what"] == "ambient_light"]
    assert len(warned) == 1 and warned[0]["reason"].startswith("room light reaches the object: ")
    assert "close the dome's skirt" in warned[0]["reason"]
    assert 0.015 < s.manifest["ambient_share"] < 0.06
    # each frame read from the stack is its lamp's light alone: the room's, at its time, subtracted
    exported = st.open_stack(s.root)
    assert [a.file for a in exported.ambient] == ["linear/ambient-start.tif", "linear/ambient-end.tif"]
    errors, raw_errors = [], []
    for i, im in enumerate(exported.images):
        w = im.ambient_weights
        assert w is not None and abs(sum(w) - 1) < 1e-6
        truth = relief.read(relief.lamp_indices.index(im.lamp))
        got = exported.read(i)
        raw = st.read_image(s.root / im.file)
        ok = (raw < 0.98) & (truth > 0.02)
        errors.append(abs(float(got[ok].mean() / truth[ok].mean()) - 1))       # (the light's bias; the noise
        raw_errors.append(abs(float(raw[ok].mean() / truth[ok].mean()) - 1))   #  averages out)
    assert max(errors) < 0.005 and min(raw_errors) > 0.01
    # the weights follow time: the first frames lean on the start, the last on the end
    first, last = exported.images[0].ambient_weights, exported.images[-1].ambient_weights
    assert first[0] > 0.8 and last[1] > 0.8


def test_a_dark_room_subtracts_nothing_and_says_nothing(tmp_path, relief):
    s, state, events, _, _ = run(tmp_path, relief)
    assert state == "done" and sorted(s.ambient) == ["end", "start"]
    assert s.manifest["ambient_share"] < 0.001                     # read noise only
    assert not [e for e in events if e["ev"] == "warning" and e["what"] == "ambient_light"]
    assert all(im.ambient_weights is None for im in st.open_stack(s.root).images)   # (it would add only noise)


def test_ambient_frames_off(tmp_path, relief):
    s, state, events, exposures, _ = run(tmp_path, relief, ambient_frames=False)
    assert state == "done" and s.ambient == {} and all(e["lamps"] for e in exposures)
    assert "ambient_share" not in s.manifest

