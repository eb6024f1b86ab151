"""HDR by flash pulse on the simulated dome: clipped frames are bracketed at a shorter pulse in the same session,
merged with the ratio measured (the flash's light is not proportional to its pulse), registered against their
frames, learnt in the flash table, and given to the fit; on the real coin replay and on a relief rendered to clip."""
import json

import numpy as np
import pytest
import serial

from dome import hdr, paths
from dome import stack as st
from dome.camera.simulated import SOURCE_FULL
from dome.capture import CaptureEngine, CapturePolicy
from dome.flashtable import FlashTable
from dome.ports import BAUD
from dome.protocol import Link
from dome.session import Session
from dome.sim import DomeSim, synth

TAU_US = 400.0     # the simulated flash tube's discharge (sim/harness.py's default)


def true_ratio(s: Session, lamp: int) -> float:
    """The light of the lamp's frame over its bracket's, as the simulator gave them (its first exposure of the
    lamp and its last)."""
    lit = [e["lamps"][str(lamp)] for e in s.exposures if str(lamp) in e["lamps"]]
    return lit[0] / lit[-1]


def run(tmp_path, stack, gain=1.0, noise=True, name="coin", room=None, **policy):
    dirs = {im.lamp: stack.lamp(im.lamp).direction for im in stack.images}
    session = Session.create(tmp_path / "sessions", object_name=name, lamps=stack.lamp_indices, light_dirs=dirs)
    events = []
    policy.setdefault("flash_ratios_file", str(tmp_path / "flash-ratios.json"))
    cam_opts = ({} if noise else {"read_noise": 0, "full_well_e": 0}) | ({"room_light": room} if room else {})
    with DomeSim() as sim:
        port = serial.Serial(sim.port, BAUD, timeout=0.05)
        with Link(port) as link, sim.simulated_camera(stack, seed=7, gain=gain, **cam_opts) as cam:
            state = CaptureEngine(link, cam, session, CapturePolicy(**policy), on_event=events.append).run()
        port.close()
        exposures = sim.exposures()
        assert sim.stop() == 0 and not sim.violations()
    session.exposures = exposures      # (the simulator's own record of each exposure's light)
    return session, state, events


def test_real_coin_clipped_frames_bracketed_and_merged(tmp_path):
    coin = st.open_stack(paths.realrti_stacks() / "item9")
    s, state, events = run(tmp_path, coin)
    assert state == "done", s.manifest.get("reason")
    shares = {k: s.frames[k].verification["saturated"] for k in coin.lamp_indices}
    clipping = sorted((k for k in shares if shares[k] > 0.002), key=lambda k: -shares[k])
    assert len(clipping) <= 0.3 * len(coin.lamp_indices)                        # (within hdr_budget: all of them)
    assert 46 in clipping and sorted(s.brackets) == sorted(clipping)          # the most clipped, and no other
    b = s.brackets[46]
    assert b.pulse_us == 500 // 16 and b.long_pulse_us == 500                  # 21 % clipped: 16x shorter
    # the ratio measured is the flash's, not the pulses': 8.5, where 500/31 would be 16
    assert b.ratio == pytest.approx(true_ratio(s, 46), rel=0.01) and b.ratio < 0.6 * 500 / b.pulse_us
    assert b.check["status"] == "ok" and b.check["shift_px"] < 0.05            # the same light: in register
    assert b.replaced > 0.10                                                    # its clipped pixels replaced
    # the stack the fit reads gives lamp 46 as its merged frame, back in its frame's units
    exported = st.open_stack(s.root)
    i = exported.lamp_indices.index(46)
    assert exported.images[i].file == "hdr/lamp46.exr" and exported.verify_checksums() == []
    merged = exported.read(i)
    long = st.read_image(s.root / s.frames[46].linear)
    ok = long.max(axis=2) < hdr.FULL_SCALE
    assert np.allclose(merged[ok], long[ok], atol=1e-3)                       # unclipped: the frame itself
    short = st.read_image(s.root / b.file)
    assert np.allclose(merged[~ok], b.ratio * short[~ok], rtol=2e-3, atol=1e-4)  # clipped: the bracket, scaled
    # (the replay's highlight was clipped when recorded: the simulated camera keeps it at full scale whatever the
    # flash, so it stays clipped in the bracket and in the merged frame, and the fit leaves it out)
    recorded = coin.read(coin.lamp_indices.index(46))
    assert (merged[recorded >= SOURCE_FULL] >= 0.98 * b.ratio).all() and b.still_clipped > 0
    # not reported as clipped any more; every bracket in the events and the flash table
    assert 46 not in [c["lamp"] for c in s.manifest.get("clipped_frames", [])]
    assert {e["lamp"] for e in events if e["ev"] == "frame_bracketed"} == set(clipping)
    table = FlashTable.load(tmp_path / "flash-ratios.json")
    assert table.readings[f"46:500>{b.pulse_us}"] == [pytest.approx(b.ratio, abs=1e-4)]
    assert "bracketed at 31 us" in next(r["reason"] for r in s.verification_report() if r["lamp"] == 46)
    again = Session.open(s.root)                                                # journalled, intact on disk
    assert sorted(again.brackets) == sorted(clipping) and again.brackets[46].ratio == b.ratio


def test_hdr_off_and_always(tmp_path):
    coin = st.open_stack(paths.realrti_stacks() / "item9")
    lamps = coin.lamp_indices[40:48]
    sub = st.Stack(root=coin.root, name="part", lamps=[coin.lamp(k) for k in lamps],
                   images=[im for im in coin.images if im.lamp in lamps], encoding=coin.encoding, source=coin.source)
    s, state, events = run(tmp_path / "off", sub, hdr="off")
    assert state == "done" and s.brackets == {} and not (s.root / "hdr").exists()
    assert not [e for e in events if e["ev"] == "bracket_captured"]
    warned = next(e for e in events if e["ev"] == "warning" and e["what"] == "frames_clipped")
    assert 'hdr = "auto"' in warned["reason"]
    shares = {k: s.frames[k].verification["saturated"] for k in lamps}
    s, state, events = run(tmp_path / "budget", sub, hdr_budget=0.25)        # 2 of the 8 lamps: the most clipped
    assert state == "done" and sorted(s.brackets) == sorted(sorted(shares, key=lambda k: -shares[k])[:2])
    assert sum(e["ev"] == "bracket_captured" for e in events) == 2
    s, state, events = run(tmp_path / "always", sub, hdr="always")
    assert state == "done" and sorted(s.brackets) == sorted(lamps)
    assert sum(e["ev"] == "bracket_captured" for e in events) == len(lamps)   # one bracket each, no more


def test_a_flash_that_changed_is_told_from_its_history(tmp_path):
    coin = st.open_stack(paths.realrti_stacks() / "item9")
    sub = st.Stack(root=coin.root, name="part", lamps=[coin.lamp(46)],
                   images=[im for im in coin.images if im.lamp == 46], encoding=coin.encoding, source=coin.source)
    table = FlashTable(tmp_path / "flash-ratios.json")
    for _ in range(5):
        table.add(46, 500, 31, 16.0)                                  # what a weaker short flash once gave
    table.save()
    s, state, events = run(tmp_path, sub, check_shot_every=0, hdr_budget=1.0)   # (one lamp: 30 % of it is none)
    assert state == "done" and 46 in s.brackets
    warned = [e for e in events if e["ev"] == "warning" and e["what"] == "flash_ratio_changed"]
    assert len(warned) == 1 and warned[0]["lamp"] == 46 and "% off the 1/16.00 it gave before" in warned[0]["reason"]
    assert len(json.loads((tmp_path / "flash-ratios.json").read_text())["readings"]["46:500>31"]) == 6


def test_relief_clipped_hard_merges_to_the_unclipped_light(tmp_path):
    """A relief shot four times too bright: its merged frames match the light the sensor would have recorded
    without clipping, to the short frame's quantisation, where the short pulse did not clip."""
    relief = synth.generate(tmp_path / "relief", synth.Scene(camera=synth.CameraModel(160, 120)))
    lamps = relief.lamp_indices[::8]
    sub = st.Stack(root=relief.root, name="part", lamps=[relief.lamp(k) for k in lamps],
                   images=[im for im in relief.images if im.lamp in lamps], encoding=relief.encoding,
                   source=relief.source)
    s, state, events = run(tmp_path, sub, gain=4.0, noise=False, name="relief")
    assert state == "done", s.manifest.get("reason")
    assert s.brackets, "nothing clipped: the test's exposure is not bright enough"
    exported = st.open_stack(s.root)
    for k, b in s.brackets.items():
        truth = 4.0 * relief.read(relief.lamp_indices.index(k))        # the light, unclipped
        merged = exported.read(exported.lamp_indices.index(k))
        short = st.read_image(s.root / b.file)
        good = (short.max(axis=2) < hdr.FULL_SCALE)[..., None] & (truth > 0.02)
        assert b.ratio == pytest.approx(true_ratio(s, k), rel=0.005)
        assert np.abs(merged - truth)[good].max() < 0.01 * truth.max(), f"lamp {k}"



def test_room_light_is_taken_out_before_the_ratio_is_measured(tmp_path):
    """With 4 % room light in every exposure (in the frame and its bracket alike), the bracket's ratio is still the
    flashes' (the start's ambient frame taken out of both first), and the merged frame holds no room light."""
    from dome.camera.simulated import RoomLight

    coin = st.open_stack(paths.realrti_stacks() / "item9")
    lamps = [39, 44, 45, 46, 47]
    sub = st.Stack(root=coin.root, name="part", lamps=[coin.lamp(k) for k in lamps],
                   images=[im for im in coin.images if im.lamp in lamps], encoding=coin.encoding, source=coin.source)
    s, state, events = run(tmp_path, sub, room=RoomLight(0.04), hdr_budget=1.0)
    assert state == "done" and 46 in s.brackets and s.manifest["ambient_share"] > 0.01, [e["reason"] for e in events if e["ev"] == "warning"]
    assert s.brackets[46].ratio == pytest.approx(true_ratio(s, 46), rel=0.02)
    exported = st.open_stack(s.root)
    i = exported.lamp_indices.index(46)
    assert exported.images[i].ambient_weights is None                       # (merged without it)
    frame = exported.images[exported.lamp_indices.index(39)]
    assert frame.ambient_weights is not None or 39 in s.brackets
