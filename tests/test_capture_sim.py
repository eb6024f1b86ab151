"""Capture sessions end to end on the simulated dome: store, verify, re-shoot, stop with a reason, resume."""
import errno
import fnmatch
import json
import os
import re
import signal
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
import serial

from dome import stack as st
from dome.capture import CaptureEngine, CapturePolicy
from dome.ports import BAUD
from dome.protocol import Link
from dome.session import Session, lamp_ranges
from dome.sim import DomeSim, synth


def mechanics(**policy) -> CapturePolicy:
    """The policy for these tests of the capture's mechanics (shots, order, re-shoots, resume): without HDR brackets,
    which shoot clipped frames again at the end, and ambient frames, first and last (tests/test_hdr_sim.py and
    tests/test_ambient_sim.py have them)."""
    return CapturePolicy(**{"hdr": "off", "ambient_frames": False, **policy})


@pytest.fixture(scope="module")
def relief(tmp_path_factory):
    """A 64-lamp synthetic relief (240x180), rendered once for the module."""
    return synth.generate(tmp_path_factory.mktemp("relief"), synth.Scene(camera=synth.CameraModel(240, 180)))


def new_session(tmp_path, stack, name="coin"):
    dirs = {im.lamp: stack.lamp(im.lamp).direction for im in stack.images}
    pos = {im.lamp: stack.lamp(im.lamp).position_mm for im in stack.images
           if stack.lamp(im.lamp).position_mm is not None} or None          # (an .lp folder has directions only)
    return Session.create(tmp_path / "sessions", object_name=name, lamps=stack.lamp_indices, light_dirs=dirs,
                          positions_mm=pos)


def capture(tmp_path, stack, faults=(), session=None, file_format="tiff", **policy):
    session = session or new_session(tmp_path, stack)
    events = []
    with DomeSim(faults=faults) as sim:
        port = serial.Serial(sim.port, BAUD, timeout=0.05)
        with Link(port) as link, sim.simulated_camera(stack, seed=7, file_format=file_format) as cam:
            state = CaptureEngine(link, cam, session, mechanics(**policy), on_event=events.append).run()
        port.close()
        assert sim.stop() == 0 and not sim.violations()
    return session, state, events


def test_full_session_verified_end_to_end(tmp_path, relief):
    s, state, events = capture(tmp_path, relief)
    assert state == "done" and s.remaining() == []
    report = s.verification_report()
    assert [r["status"] for r in report] == ["ok"] * 64
    again = Session.open(s.root)  # everything is on disk and intact
    assert sorted(again.frames) == relief.lamp_indices and again.state == "done"
    exported = st.open_stack(s.root)
    assert len(exported.images) == 64 and exported.verify_checksums() == []
    assert (s.root / "export" / "dirs.lp").read_text().splitlines()[0] == "64"
    # each stored frame is its own lamp's picture, not a neighbour's
    for k in (0, 21, 63):
        got = exported.read(exported.lamp_indices.index(k))
        err = [np.abs(got - relief.read(j)).mean() for j in range(64)]
        assert int(np.argmin(err)) == k
    assert sum(e["ev"] == "frame_verified" for e in events) == 64
    if shutil.disk_usage(tmp_path).free > 4 << 30:                     # room for it: no disk warning (its top
        assert not [e for e in events if e["ev"] == "warning" and e["what"] != "frames_clipped"]   # lamps clip)


def test_a_store_held_up_by_the_disk_does_not_hold_back_the_next_frames(tmp_path, relief, monkeypatch):
    """Lamp 3's store (an fsync on a busy disk) is held until lamp 6's file has been announced: the capture goes on
    meanwhile, and every frame is still stored, journalled in order and verified."""
    import threading

    later = threading.Event()
    held = {}
    store = Session.store_original

    def slow(self, lamp, data, suffix):
        if lamp == 3:
            held["released"] = later.wait(timeout=10)
        return store(self, lamp, data, suffix)

    def on_event(e):
        if e["ev"] == "frame_captured" and e["lamp"] == 6:
            later.set()

    monkeypatch.setattr(Session, "store_original", slow)
    session = new_session(tmp_path, relief)
    with DomeSim() as sim:
        port = serial.Serial(sim.port, BAUD, timeout=0.05)
        with Link(port) as link, sim.simulated_camera(relief, seed=7) as cam:
            state = CaptureEngine(link, cam, session, mechanics(), on_event=on_event).run()
        port.close()
    assert held["released"], "lamp 6 was not shot while lamp 3's store was held"
    assert state == "done" and [r["status"] for r in session.verification_report()] == ["ok"] * 64
    stored = [e["lamp"] for e in session.read_journal() if e["ev"] == "stored" and e["file"].startswith("original/")]
    assert stored == relief.lamp_indices


def test_a_check_shot_is_recorded_only_once_stored_and_not_at_all_when_its_store_fails(tmp_path, relief,
                                                                                       monkeypatch):
    """Check shots are compared while they are stored: the first one's store is slowed past its comparison, and its
    record must still follow its "stored" line; the second one's store fails (a full disk): no record, and the
    session stops with the disk's reason rather than waiting for it."""
    store = Session.store_check_shot
    calls = []

    def flaky(self, lamp, data, suffix):
        calls.append(lamp)
        if len(calls) == 1:
            time.sleep(0.3)
        elif len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return store(self, lamp, data, suffix)

    monkeypatch.setattr(Session, "store_check_shot", flaky)
    s, state, _ = capture(tmp_path, relief)
    assert state == "needs_attention" and "No space left on device" in s.manifest["reason"]
    journal = s.read_journal()
    checks = [i for i, j in enumerate(journal) if j["ev"] == "check_shot"]
    first = next(i for i, j in enumerate(journal) if j["ev"] == "stored" and j["file"].startswith("check/"))
    assert len(checks) == 1 and checks[0] > first and journal[checks[0]]["file"] == journal[first]["file"]
    assert journal[checks[0]]["status"] == "ok" and (s.root / journal[first]["file"]).exists()


@pytest.mark.parametrize("step,lamp,reason", [("store", 5, "storing a frame failed unexpectedly"),
                                              ("check", 7, "verification failed unexpectedly")])
def test_a_step_that_fails_unexpectedly_stops_the_session_with_a_reason_and_keeps_what_came_before(
        tmp_path, relief, monkeypatch, step, lamp, reason):
    """A bug in the store thread, or in the worker's check ("verify": the session stops from "record")."""
    from dome.verify import Verifier

    cls, name = {"store": (Session, "store_original"), "check": (Verifier, "check")}[step]
    real = getattr(cls, name)

    def broken(self, k, *args):
        if k == lamp:
            raise RuntimeError("simulated bug")
        return real(self, k, *args)

    monkeypatch.setattr(cls, name, broken)
    s, state, _ = capture(tmp_path, relief)
    assert state == "needs_attention" and f"{reason}: simulated bug" in s.manifest["reason"]
    assert all(s.frames[k].ok for k in relief.lamp_indices[:lamp]) and lamp not in s.frames


def test_a_frame_that_cannot_be_decoded_is_shot_again_and_the_frames_stay_in_order_when_records_lag(
        tmp_path, relief, monkeypatch):
    """The worker decodes and checks a frame in one thread ("verify") and records it in the next ("record"). Lamp
    5's first file will not decode: it is failed (in "record") and shot again. Recording is slowed for lamps 20 and
    21 (a disk that holds the linear copies back), so "verify" runs ahead: the records and their verdicts still come
    in the order shot, each for its own lamp."""
    read, add = st.read_image, Session.add_frame
    spoiled = []

    def read_image(path, *args, **kw):
        if str(path).endswith("original/lamp05.tif") and not spoiled:
            spoiled.append(path)
            raise st.StackError(f"cannot read {path}: simulated broken file")
        return read(path, *args, **kw)

    def slow_add(self, **kw):
        if kw["lamp"] in (20, 21):
            time.sleep(0.4)
        return add(self, **kw)

    monkeypatch.setattr(st, "read_image", read_image)
    monkeypatch.setattr(Session, "add_frame", slow_add)
    s, state, events = capture(tmp_path, relief)
    assert state == "done" and spoiled and s.frames[5].ok and s.frames[5].attempt == 1
    failed = [j for j in s.read_journal() if j["ev"] == "frame_failed"]
    assert [j["lamp"] for j in failed] == [5] and "could not be decoded" in failed[0]["reason"]
    stored = [j["lamp"] for j in s.read_journal() if j["ev"] == "stored" and j["file"].startswith("original/")]
    recorded = [j["lamp"] for j in s.read_journal() if j["ev"] == "frame"]
    assert [k for k in stored if k != 5] + [5] == recorded
    verdicts = [e["lamp"] for e in events if e["ev"] == "frame_verified"]
    assert verdicts == recorded and [r["status"] for r in s.verification_report()] == ["ok"] * 64


def test_a_file_left_on_the_camera_before_the_run_is_discarded_not_taken_for_the_first_lamp(tmp_path, relief):
    session = new_session(tmp_path, relief)
    with DomeSim() as sim:
        port = serial.Serial(sim.port, BAUD, timeout=0.05)
        with Link(port) as link, sim.simulated_camera(relief, seed=7, file_format="tiff") as cam:
            cam.trigger()                   # an exposure before the run, without a flash: its file is queued
            sim.wait_camera_ready(1)
            state = CaptureEngine(link, cam, session, mechanics()).run()
            stray = cam.records[0]["file"]
        port.close()
    assert state == "done" and [r["status"] for r in session.verification_report()] == ["ok"] * 64
    assert [e["file"] for e in session.read_journal() if e["ev"] == "stray_file_discarded"] == [f"/sim/{stray}"]
    got = st.open_stack(session.root)
    err = [np.abs(got.read(got.lamp_indices.index(0)) - relief.read(j)).mean() for j in range(64)]
    assert int(np.argmin(err)) == 0         # the first lamp's own picture


def test_a_first_frame_event_read_late_keeps_its_own_file(tmp_path, relief, monkeypatch):
    """On a busy machine the first frame's file can be queued before its frame event is read: it is that frame's
    file, not one from before the run, and the frame is not shot again."""
    late = {"first": True}
    on_frame = CaptureEngine._on_frame

    def read_late(self, r):
        if late["first"]:
            late["first"] = False
            deadline = time.monotonic() + 5                 # until the camera has announced the frame's file
            while self.camera._events.empty() and time.monotonic() < deadline:
                time.sleep(0.01)
        return on_frame(self, r)

    monkeypatch.setattr(CaptureEngine, "_on_frame", read_late)
    session, state, events = capture(tmp_path, relief)
    assert state == "done" and not late["first"]
    assert [e for e in session.read_journal() if e["ev"] == "stray_file_discarded"] == []
    assert [e["lamp"] for e in events if e["ev"] == "frame_captured"] == list(range(64))   # none shot twice


def test_raw_session_keeps_the_raw_originals_and_verifies_their_linear_copies(tmp_path, relief):
    s, state, _ = capture(tmp_path, relief, file_format="dng")
    assert state == "done" and [r["status"] for r in s.verification_report()] == ["ok"] * 64
    assert sorted(p.name for p in (s.root / "original").iterdir())[:2] == ["lamp00.dng", "lamp01.dng"]
    exported = st.open_stack(s.root)                       # the fit's input: linear 16-bit TIFF copies
    assert exported.verify_checksums() == []
    got = exported.read(exported.lamp_indices.index(21))
    assert abs(got.mean() / relief.read(21).mean() - 1) < 0.02     # LibRaw's decode keeps the photometric scale


def test_misfire_once_is_reshot(tmp_path, relief):
    s, state, events = capture(tmp_path, relief, faults=["misfire:lamp=12,frame=12"])
    assert state == "done"
    assert s.frames[12].attempt == 1 and s.frames[12].ok
    assert any(e["ev"] == "retry" and e["lamp"] == 12 for e in events)


def test_dead_lamp_stops_with_a_plain_reason(tmp_path, relief):
    s, state, _ = capture(tmp_path, relief, faults=["misfire:lamp=12"])
    assert state == "needs_attention"
    assert s.manifest["reason"].startswith("lamp 12 did not fire — check the flash unit")
    assert "three times" in s.manifest["reason"]
    assert all(s.frames[k].ok for k in relief.lamp_indices[:12])  # what came before is kept


def test_a_miswired_lamp_is_caught_by_the_shading_and_stops_the_session(tmp_path, relief):
    # Lamp 37's output cable goes to the flash unit across the dome: the flash is confirmed, the light is wrong.
    d = relief.directions()
    k = relief.lamp_indices.index(37)
    assert np.degrees(np.arcsin(d[k, 2])) < 60
    across = relief.lamp_indices[int(np.argmin(d[:, :2] @ d[k, :2]))]
    s, state, events = capture(tmp_path, relief, faults=[f"miswired:lamp=37,to={across}"])
    assert state == "needs_attention"
    reason = s.manifest["reason"]
    assert reason.startswith("lamp 37: the image is lit from the other side") and "shading" in reason
    assert "a wrong lamp fired, or the lamp map is wrong" in reason and "three times" in reason
    assert sum(e["ev"] == "retry" and e["lamp"] == 37 for e in events) == 2
    assert all(s.frames[j].ok for j in relief.lamp_indices[:k])       # what came before is kept


@pytest.mark.parametrize("every", [16, 0])
def test_real_coin_session_no_false_alarm_and_its_clipped_frames_kept_flagged(tmp_path, every):
    # The real item9 capture replayed: its lamps are 20-25 deg apart, and a few frames read 0.5-0.73 px against
    # their one verified neighbour (the shading's pull), or against two that disagree: left to the check shots,
    # which read the camera in register. Lamp 46 (overhead, on a polished coin) is 21 % clipped: kept, flagged,
    # not shot again, and the session completes and says which frames clipped (with hdr off: test_hdr_sim.py
    # has them bracketed).
    from dome import paths

    coin = st.open_stack(paths.realrti_stacks() / "item9")
    s, state, events = capture(tmp_path, coin, check_shot_every=every)
    assert state == "done", s.manifest.get("reason")
    assert all(s.frames[k].ok for k in coin.lamp_indices)             # no camera-motion false alarm
    # (no re-shot for a camera-motion reading or a clipped frame; a transient misfire may be re-shot)
    assert not [e for e in events if e["ev"] == "retry" and ("camera moved" in e["reason"] or e["lamp"] == 46)]
    shots_46 = [e for e in events if e["ev"] == "frame_verified" and e["lamp"] == 46]
    assert len(shots_46) == 1 and shots_46[0]["ok"] and shots_46[0]["clipped"] > 0.10
    clipped = s.manifest["clipped_frames"]
    assert 46 in [c["lamp"] for c in clipped] and all(c["share"] > 0.10 and len(c["box"]) == 4 for c in clipped)
    warned = [e for e in events if e["ev"] == "warning" and e["what"] == "frames_clipped"]
    assert len(warned) == 1 and warned[0]["lamps"] == [c["lamp"] for c in clipped]
    share = next(c["share"] for c in clipped if c["lamp"] == 46)
    assert f"lamp 46 clips {100 * share:.1f} % of its pixels (over 10 %): kept" in warned[0]["reason"] or \
        f"lamp 46 most, {100 * share:.1f} %" in warned[0]["reason"]
    # (21 %: the recording's own full-scale pixels read full scale, as a saturated photosite does, not pulled
    # below it by the simulated noise)
    assert "dome exposure-check" in warned[0]["reason"] and 0.19 < share < 0.23
    noted = [e for e in events if e["ev"] == "frame_verified" and e.get("note")]
    assert noted and all("check shot" in e["note"] for e in noted)
    checks = [e for e in events if e["ev"] == "check_shot_verified"]
    assert all(e["status"] == "ok" for e in checks) and checks
    report = {r["lamp"]: r for r in s.verification_report()}
    assert all("check shot" in report[e["lamp"]]["reason"] for e in noted)
    assert report[46]["status"] == "ok" and f"kept, clipped: {100 * share:.1f} % of the pixels at full scale " \
        "within x" in report[46]["reason"]


def test_real_face_session_completes_with_every_frame_verified(tmp_path):
    # The real item12 capture replayed (a bronze face filling the view): its brightness centroid put lamps 0, 1, 10
    # and 33 on the wrong side, and lamp 10 (a quarter of its neighbours' light) reads tens of pixels against each
    # neighbour once the simulator's noise is on it. The shading decides the side; readings that disagree are the
    # estimator failing, not a motion.
    from dome import paths

    face = st.open_stack(paths.realrti_stacks() / "item12")
    s, state, events = capture(tmp_path, face)
    assert state == "done", s.manifest.get("reason")
    assert all(s.frames[k].ok for k in face.lamp_indices)
    assert not [e for e in events if e["ev"] == "retry"]
    report = s.verification_report()
    assert len(report) == len(face.lamp_indices) and all(r["status"] == "ok" for r in report)
    unreliable = [r for r in report if "unreliable" in r["reason"]]
    assert all(r["shift_px"] is None for r in unreliable)
    assert max(r["shift_px"] for r in report if r["shift_px"] is not None) < 1.5


def exposures(lamps, every=16):
    """What the camera exposes, in order, for one pass over `lamps`: a check shot of the first after every
    `every` frames and at the end (CapturePolicy.check_shot_every); the simulator's faults count exposures."""
    out = []
    for i, k in enumerate(lamps):
        out.append(("frame", k))
        if (i + 1) % every == 0 or i + 1 == len(lamps):
            out.append(("check", lamps[0]))
    return out


def test_camera_drift_at_frame_40_detected(tmp_path, relief):
    shots = exposures(relief.lamp_indices)
    s, state, events = capture(tmp_path, relief, faults=["drift:frame=40,dx=0.6,dy=0"])
    assert state == "needs_attention"
    moved_at = shots[40][1]                                   # the lamp exposed when the camera moved
    # The frame's own reading names it, and leaves it to the next check shot (under the 1.5 px knock limit).
    noted = next(e for e in events if e["ev"] == "frame_verified" and e.get("note"))
    assert noted["lamp"] == moved_at and noted["ok"] and "0.6" in noted["note"] and "check shot" in noted["note"]
    assert not [e for e in events if e["ev"] == "retry" and e["lamp"] == moved_at]
    checks = s.check_shots
    assert [c["status"] for c in checks] == ["ok", "ok", "moved"] and checks[2]["after_frames"] == 48
    assert max(c["shift_px"] for c in checks[:2]) < 0.05 and abs(checks[2]["dx"] - 0.6) < 0.05
    assert "camera moved 0.6" in s.manifest["reason"] and "measured on it fired again" in s.manifest["reason"]
    good = relief.lamp_indices[:32]                           # shot before the last good check shot: kept
    assert all(s.frames[k].ok for k in good)
    shifts = [s.frames[k].verification["shift_px"] for k in good]
    assert max(x for x in shifts if x is not None) < 0.5      # no false alarm before the drift
    suspect = [k for k in relief.lamp_indices[32:48] if k in s.frames]
    assert suspect and not any(s.frames[k].ok for k in suspect)  # shot since: marked failed, to be shot again
    assert any(e["ev"] == "fault" and e["what"] == "camera_moved" for e in events)


def test_a_move_only_the_last_check_shot_sees_leaves_no_exports_until_resumed(tmp_path, relief):
    """The exports are written as soon as the last frame is verified, before the last check shot is compared: when
    it fails they go again."""
    shots = exposures(relief.lamp_indices)
    s, state, events = capture(tmp_path, relief, faults=[f"drift:frame={len(shots) - 4},dx=0.6,dy=0"])
    assert state == "needs_attention" and [c["status"] for c in s.check_shots] == ["ok", "ok", "ok", "moved"]
    journal = [(e["ev"], e.get("state") or e.get("status")) for e in s.read_journal()]
    assert journal.index(("state", "verifying")) < journal.index(("check_shot", "moved"))  # written before it
    assert not any((s.root / name).exists() for name in Session.EXPORTS)
    assert s.remaining() == relief.lamp_indices[48:]          # shot since the last good check: again
    again, state, _ = capture(tmp_path, relief, session=Session.open(s.root))
    assert state == "done" and len(st.open_stack(again.root).images) == 64
    assert (again.root / "export" / "dirs.lp").read_text().splitlines()[0] == "64"


@pytest.mark.parametrize("dx,dy", [(0.15, 0.05), (-0.05, -0.25)])
def test_small_drift_is_caught_by_the_check_shots_and_resume_checks_the_register_first(tmp_path, relief, dx, dy):
    # Far under the per-frame limit (0.5 px without a fiducial): only the check shots see it.
    s, state, _ = capture(tmp_path, relief, faults=[f"drift:frame=40,dx={dx},dy={dy}"])
    assert state == "needs_attention"
    frame_failures = [e for e in s.read_journal() if e["ev"] == "frame_failed" and "out of register" not in e["reason"]]
    assert frame_failures == []                               # no frame's own check saw it
    ok, moved = s.check_shots[:2], s.check_shots[2]
    assert [c["status"] for c in ok] == ["ok", "ok"] and max(c["shift_px"] for c in ok) < 0.05
    assert moved["status"] == "moved" and abs(moved["dx"] - dx) < 0.03 and abs(moved["dy"] - dy) < 0.03
    assert sorted(s.remaining())[:1] == [relief.lamp_indices[32]]
    assert all(s.frames[k].ok for k in relief.lamp_indices[:32])
    shown = subprocess.run([sys.executable, "-m", "dome.cli", "verify", str(s.root)], capture_output=True, text=True)
    stretch = relief.lamp_indices[32:48]                      # what the moved check shot vouched for
    assert moved["after_frames"] == 48 and moved["covers"] == stretch and ok[1]["covers"] == relief.lamp_indices[16:32]
    frames = [ln for ln in shown.stdout.splitlines() if ln.startswith("lamp ")]
    assert len(frames) == 64 and all(re.match(r"lamp +\d+ \w+ +shift +(\d+\.\d{3}|-)  ", ln) for ln in frames)
    [line] = [ln for ln in shown.stdout.splitlines() if ln.startswith("check shot") and " moved " in ln]
    assert shown.returncode == 1 and f"check shot (lamp 0 again) for lamps {lamp_ranges(stretch)} " in line
    # resumed with the camera still displaced: the first shot is a check, it fails, nothing else is shot
    again = Session.open(s.root)
    assert again.remaining() == s.remaining() and len(again.check_shots) == 3  # all of it journalled
    shot_before = {k: r.sha256 for k, r in again.frames.items()}
    again, state, _ = capture(tmp_path, relief, faults=[f"drift:frame=0,dx={dx},dy={dy}"], session=again)
    assert state == "needs_attention" and again.check_shots[-1]["status"] == "moved"
    assert {k: r.sha256 for k, r in again.frames.items() if k in shot_before} == shot_before
    # resumed with the camera put back: a check first, then the rest, and every frame in register
    again, state, _ = capture(tmp_path, relief, session=Session.open(s.root))
    assert state == "done" and again.remaining() == []
    assert [c["status"] for c in again.check_shots[4:]] == ["ok"] * len(again.check_shots[4:])
    first, rest = [e for e in again.read_journal() if e["ev"] == "sequence"][-2:]
    assert first["shots"] == [relief.lamp_indices[0]] and rest["lamps"][0] == relief.lamp_indices[32]


def test_quarter_pixel_drift_at_frame_40_detected_by_the_lighting_model(tmp_path, relief):
    from dome.verify import VerifyConfig

    # Without check shots (they would see it too): this is the per-frame registration on its own.
    s, state, _ = capture(tmp_path, relief, faults=["drift:frame=40,dx=0.25,dy=0"], check_shot_every=0,
                          verify=VerifyConfig(registration_method="lighting-model"))
    assert state == "needs_attention"
    assert "camera moved" in s.manifest["reason"] and f"at lamp {relief.lamp_indices[40]}" in s.manifest["reason"]
    first = next(e for e in s.read_journal() if e["ev"] == "frame_failed")
    assert first["lamp"] == relief.lamp_indices[40] and first["shots"] == 1
    assert "camera moved 0.2" in first["reason"] and "lighting predicted from lamps" in first["reason"]  # 0.25 px
    before = [s.frames[k].verification for k in relief.lamp_indices[:40]]
    assert all(s.frames[k].ok for k in relief.lamp_indices[:40])
    model = [v["shift_px"] for v in before if v["registration"] == "lighting-model"]
    assert model and max(model) < 0.12                                   # and nothing before it, at that limit


@pytest.fixture(scope="module")
def fine_relief(tmp_path_factory):
    """The relief at 512x384 (registered unbinned), its lamps 1 mm off nominal and their energies within 5 %.
    Clean, lamps 6, 10 and 16 read 0.51-0.59 px against the one verified lamp within 35 deg of each (the ring
    neighbour before it): over the 0.5 px per-frame limit, with nothing to confirm or refute it."""
    return synth.generate(tmp_path_factory.mktemp("fine"), synth.Scene(
        camera=synth.CameraModel(512, 384), lamp_jitter_mm=1.0, intensity_spread=0.05))


def test_without_periodic_check_shots_a_reading_in_doubt_is_settled_by_one_check_shot_at_the_end_even_on_resume(
        tmp_path, fine_relief):
    # The last lamp never fires: the session stops before its end, the readings in doubt still unsettled.
    order = fine_relief.lamp_indices
    s, state, _ = capture(tmp_path, fine_relief, faults=[f"misfire:lamp={order[-1]}"], check_shot_every=0)
    assert state == "needs_attention" and s.remaining() == [order[-1]] and s.check_shots == []
    doubted = [k for k in order[:-1] if s.frames[k].verification["deferred"]]
    assert doubted and all(s.frames[k].ok and "left to a check shot at the end" in s.frames[k].verification["note"]
                           for k in doubted)
    assert all(s.frames[k].verification["shift_px"] >= s.frames[k].verification["limit_px"] for k in doubted)
    # Resumed: the last frame, then the check shot the readings were left to, which finds the camera in register.
    s, state, _ = capture(tmp_path, fine_relief, session=Session.open(s.root), check_shot_every=0)
    assert state == "done", s.manifest.get("reason")
    journal = s.read_journal()
    assert [e["frames"] for e in journal if e["ev"] == "check_shot_owed"] == [doubted]
    [check] = s.check_shots
    assert check["status"] == "ok" and check["shift_px"] < 0.05 and check["lamp"] == order[0]
    assert sorted(check["covers"]) == sorted(order)              # every frame, those from before the resume too
    last_frame = max(i for i, e in enumerate(journal) if e["ev"] == "frame")
    assert next(i for i, e in enumerate(journal) if e["ev"] == "check_shot") > last_frame
    assert [r["status"] for r in s.verification_report()] == ["ok"] * 64


def test_without_periodic_check_shots_a_knock_left_in_doubt_fails_every_frame_since_once_a_later_frame_confirms_it(
        tmp_path, relief):
    # Lamp 6 has one verified lamp within 35 deg (lamp 5): its 0.7 px reading could be the change of light, and is
    # left to a check shot. The second ring's first lamps register against lamps 0-2 too, shot before the knock:
    # all three read it, and the session stops there, with every frame from lamp 6 on marked failed.
    order = relief.lamp_indices
    s, state, _ = capture(tmp_path, relief, faults=["drift:frame=6,dx=0.7,dy=0"], check_shot_every=0)
    assert state == "needs_attention" and s.check_shots == []
    v = s.frames[order[6]].verification
    assert len(v["readings"]) == 1 and 0.5 < v["shift_px"] < 1.5 and "left to a check shot at the end" in v["note"]
    found = next(e for e in s.read_journal() if e["ev"] == "frame_failed")
    assert found["lamp"] in order[16:] and "camera moved 0." in found["reason"]
    at = order.index(found["lamp"])
    moved = next(e for e in s.read_journal() if e["ev"] == "camera_moved")
    assert moved["frames"] == order[6:at] and abs(moved["dx"] - 0.7) < 0.3
    assert all(s.frames[k].ok for k in order[:6]) and not any(s.frames[k].ok for k in order[6:at + 1])
    assert f"shot since lamp {order[6]}'s reading was left in doubt, are marked failed" in s.manifest["reason"]
    assert s.remaining()[:at - 6] == order[6:at]


def test_serial_corruption_loses_duplicates_and_mixes_nothing(tmp_path, relief):
    s, state, _ = capture(tmp_path, relief, faults=["serial-noise:rate=0.001,seed=3"])
    assert state == "done" and len(s.frames) == 64
    journal = [e for e in s.read_journal() if e["ev"] == "frame"]
    assert sorted(e["lamp"] for e in journal) == relief.lamp_indices  # once each


def test_unplugged_camera_mid_session_resumes(tmp_path, relief):
    s, state, events = capture(tmp_path, relief, faults=["unplug:frame=10,replug_s=0.5"])
    assert state == "done"
    assert any(e["ev"] == "fault" and e["what"] == "camera_unplugged" for e in events)
    assert s.frames[relief.lamp_indices[10]].attempt == 1


def test_wedged_camera_is_usb_reset_and_the_session_completes(tmp_path, relief):
    # On the bus but answering nothing but I/O errors: after two failed re-opens the engine resets its USB.
    s, state, events = capture(tmp_path, relief, faults=["unplug:frame=12,wedged=1,replug_s=600"])
    assert state == "done" and sorted(s.frames) == relief.lamp_indices
    faults = [e["what"] for e in events if e["ev"] == "fault"]
    assert faults.index("camera_not_answering") < faults.index("camera_usb_reset") < faults.index("camera_replugged")
    assert any(j["ev"] == "camera_usb_reset" for j in s.read_journal())


def test_controller_brownout_is_recovered(tmp_path, relief):
    s, state, events = capture(tmp_path, relief, faults=["brownout:frame=20"])
    assert state == "done" and len(s.frames) == 64
    assert any(e["ev"] == "controller_reset" for e in s.read_journal())


def test_host_triggered_session(tmp_path, relief):
    """The host fires the camera (as over PTP) when the controller reports the lamp armed."""
    s, state, _ = capture(tmp_path, relief, trigger="HOST")
    assert state == "done" and len(s.frames) == 64


WORKER = """
import sys, serial
from dome import stack as st
from dome.capture import CaptureEngine, CapturePolicy
from dome.ports import BAUD
from dome.protocol import Link
from dome.session import Session
from dome.sim import DomeSim
stack = st.open_stack(sys.argv[1]); session = Session.open(sys.argv[2])
with DomeSim() as sim:
    with Link(serial.Serial(sim.port, BAUD, timeout=0.05)) as link, sim.simulated_camera(stack) as cam:
        CaptureEngine(link, cam, session, CapturePolicy(hdr="off", ambient_frames=False)).run()
"""


def test_daemon_killed_mid_session_resumes_with_every_frame_intact(tmp_path, relief):
    s = new_session(tmp_path, relief)
    proc = subprocess.Popen([sys.executable, "-c", WORKER, str(relief.root), str(s.root)])
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        frames = [e for e in s.read_journal() if e["ev"] == "frame"]
        if len(frames) >= 25:
            break
        assert proc.poll() is None, "the capture process ended before it was killed (its error is above)"
        time.sleep(0.02)
    os.killpg(os.getpgid(proc.pid), 0)
    proc.send_signal(signal.SIGKILL)  # no clean-up of any kind
    proc.wait()
    before = Session.open(s.root)
    done_before = {k: r.sha256 for k, r in before.frames.items()}
    assert len(done_before) >= 25
    # a frame being written when the kill came is at most a temp file (never under a frame's name), and the resume
    # clears it
    strays = [p.name for p in (s.root / "original").iterdir() if not p.name.startswith("lamp")]
    assert all(fnmatch.fnmatch(n, ".lamp*.part*") for n in strays), strays
    resumed, state, _ = capture(tmp_path, relief, session=before)
    assert state == "done" and len(resumed.frames) == 64
    assert not [p for p in (s.root / "original").iterdir() if not p.name.startswith("lamp")]
    assert {k: resumed.frames[k].sha256 for k in done_before} == done_before  # nothing earlier was touched


def test_exports_that_cannot_be_written_stop_the_session_with_what_to_do(tmp_path, relief, monkeypatch):
    """Every frame in, then the disk fills as the exports are written: needs attention, saying so, not a crash
    and not "done"; the frames stand and `dome resume` has nothing left to shoot."""
    def full(self):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Session, "write_exports", full)
    s, state, events = capture(tmp_path, relief, check_shot_every=0)
    assert state == "needs_attention"
    assert "write the session's exports" in s.manifest["reason"] and "free space" in s.manifest["reason"]
    assert events[-1]["ev"] == "state" and events[-1]["state"] == "needs_attention"
    assert len(Session.open(s.root).frames) == 64


DISK_WORKER = """
import json, shutil, sys, serial
from dome import stack as st
from dome.capture import CaptureEngine, CapturePolicy
from dome.ports import BAUD
from dome.protocol import Link
from dome.session import Session
from dome.sim import DomeSim
stack = st.open_stack(sys.argv[1])
dirs = {im.lamp: stack.lamp(im.lamp).direction for im in stack.images}
session = Session.create(sys.argv[2], object_name="full disk", lamps=stack.lamp_indices, light_dirs=dirs)
with DomeSim() as sim:
    with Link(serial.Serial(sim.port, BAUD, timeout=0.05)) as link, sim.simulated_camera(stack) as cam:
        events = []
        state = CaptureEngine(link, cam, session, CapturePolicy(hdr="off", ambient_frames=False),
                              on_event=events.append).run()
warnings = [e for e in events if e["ev"] == "warning"]
frames_before = len([e for e in events[:events.index(warnings[0])] if e["ev"] == "frame_verified"]) if warnings else None
print(json.dumps({"state": state, "reason": session.manifest["reason"], "warnings": warnings,
                  "frames_before_warning": frames_before}))
shutil.copytree(session.root, sys.argv[3])  # out of the tmpfs before it vanishes with the namespace
"""


def test_full_disk_stops_with_a_clear_message_and_keeps_completed_frames(tmp_path, relief):
    """A real full disk: the sessions folder on a 2 MiB tmpfs in a private mount namespace (util-linux unshare)."""
    disk, kept = tmp_path / "disk", tmp_path / "kept"
    disk.mkdir()
    script = tmp_path / "worker.py"
    script.write_text(DISK_WORKER)
    # Root (CI) needs only a mount namespace, with "/" left as it is (making it private fails where "/" is not a
    # mount point, as in a chroot); anyone else maps themselves to root in a user namespace (-r), which the kernel
    # refuses inside a chroot but allows on an ordinary machine. The tmpfs is unmounted whatever happens.
    flags = ["-m", "--propagation", "unchanged"] if os.geteuid() == 0 else ["-rm"]
    r = subprocess.run(["unshare", *flags, "sh", "-c", f"mount -t tmpfs -o size=2m tmpfs {disk} && "
                        f"trap 'umount {disk}' EXIT && {sys.executable} {script} {relief.root} {disk} {kept}"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["state"] == "needs_attention"
    assert "No space left on device" in out["reason"] and "free space" in out["reason"]
    # warned at the first frame stored, with the figures: about 63 more frames cannot fit in 2 MiB
    [warning] = out["warnings"]
    assert warning["what"] == "disk_space_low" and out["frames_before_warning"] == 0
    assert warning["free_bytes"] < 2 << 20 < warning["needed_bytes"] and "dome resume" in warning["reason"]
    s = Session.open(kept)
    assert 3 <= len(s.frames) < 64  # what fitted is there, and intact (open() checked every checksum)
    assert not [p for p in (kept / "original").iterdir() if p.name.startswith(".")]  # no partial file


def test_files_falling_one_behind_the_lamps_stop_the_session_at_once(tmp_path, relief):
    # From exposure 20 on, each file comes one exposure late (as a file held across a restart once did): after
    # the timeout and re-shot of that lamp, the next lamp is handed its picture again, which must not pass.
    late = exposures(relief.lamp_indices)[20][1]                      # exposure 20 (a check shot came before)
    after = relief.lamp_indices[relief.lamp_indices.index(late) + 1]
    s, state, events = capture(tmp_path, relief, faults=["late-file:frame=20"], camera_timeout_s=1.5)
    assert state == "needs_attention"
    assert "the same picture again" in s.manifest["reason"] and "out of step" in s.manifest["reason"]
    out_of_step = next(j for j in s.read_journal() if j["ev"] == "files_out_of_step")
    assert (out_of_step["same_as"], out_of_step["lamp"]) == (late, after)
    assert not s.frames[late].ok and not s.frames[after].ok            # both shot again on resume
    truth = [relief.read(i) for i in range(len(relief.images))]
    for k, rec in s.frames.items():                                    # what is kept is each lamp's own picture
        if rec.ok:
            got = st.read_image(s.root / rec.linear)
            assert int(np.argmin([np.abs(got - t).mean() for t in truth])) == relief.lamp_indices.index(k), k
    assert any(e["ev"] == "fault" and e["what"] == "files_out_of_step" for e in events)


def test_a_file_lost_in_its_download_after_next_is_shot_again_and_nothing_shifts(tmp_path, relief):
    """NEXT goes to the controller as soon as the camera announces a file; the download follows. A download that
    fails then leaves that frame missing, to be shot again in the next pass, and every other frame its own."""
    from dome.camera import CameraError
    from dome.camera.simulated import SimulatedCamera

    class FlakyDownload(SimulatedCamera):
        def download(self, folder, name):
            if name == "IMG_0010.tif" and not getattr(self, "failed_once", False):
                self.failed_once = True
                raise CameraError("I/O problem (simulated: the transfer broke off)")
            return super().download(folder, name)

    session, events = new_session(tmp_path, relief), []
    with DomeSim() as sim:
        port = serial.Serial(sim.port, BAUD, timeout=0.05)
        cam = FlakyDownload(sim.trace_path, lambda: sim.command("trigger"), relief, seed=7)
        with Link(port) as link, cam:
            engine = CaptureEngine(link, cam, session, mechanics(), on_event=events.append)
            state = engine.run()
        port.close()
        assert sim.stop() == 0 and not sim.violations()
    lost = relief.lamp_indices[10]                     # exposure 10: no check shot before frame 16
    assert state == "done" and sorted(session.frames) == relief.lamp_indices
    assert session.frames[lost].attempt == 1 and session.frames[relief.lamp_indices[11]].attempt == 0
    assert any(j["ev"] == "download_failed" and j["lamp"] == lost for j in session.read_journal())
    assert any(e["ev"] == "retry" and e["lamp"] == lost for e in events)
    exported = st.open_stack(session.root)
    for k in (relief.lamp_indices[9], lost, relief.lamp_indices[11]):
        got = exported.read(exported.lamp_indices.index(k))
        assert int(np.argmin([np.abs(got - relief.read(j)).mean() for j in range(64)])) == relief.lamp_indices.index(k)
    # the decision went out before the file was stored, every time
    assert all(t["decided"] <= t["stored"] for t in engine.timings if "stored" in t)


def test_check_shots_are_spaced_for_their_lamp_to_recover_when_the_camera_is_quick(tmp_path, relief):
    """The fast camera (55 ms a frame) shoots 16 frames in under the lamps' 1 s re-fire interval: told its cycle,
    the engine spreads 3 check shots instead of 4 (after 21, 43 and 64 frames), and the controller holds none for its lamp."""
    s, state, _ = capture(tmp_path, relief, camera_cycle_s=0.055)
    assert state == "done"
    checks = s.check_shots
    assert [c["after_frames"] for c in checks] == [21, 43, 64] and all(c["status"] == "ok" for c in checks)
    order = relief.lamp_indices
    # The controller holds a release only while its lamp is within MIN_REFIRE_MS (1 s) of its last flash. Each check
    # lamp had recovered before the frame ahead of its check shot was even released, so none was held. (In the
    # firmware's clock, so it holds on a loaded machine too; every 16 frames, 880 ms apart, it would not.)
    last_flash = s.frames[order[0]].timestamps_us["t_release"]  # the check lamp is the session's first
    for c in checks:
        before = s.frames[order[c["after_frames"] - 1]].timestamps_us["t_release"]
        assert before - last_flash >= 1_000_000, c
        assert c["timestamps_us"]["t_release"] > before
        last_flash = c["timestamps_us"]["t_release"]


@pytest.mark.parametrize("killed_after", ["frame", "state"])
def test_a_session_killed_at_its_end_is_finished_by_resume(tmp_path, relief, killed_after):
    """A kill -9 leaves the journal up to some line and the files written before it. Cut after the last frame's
    line (before the sequence's last check shot), or after the "verifying" state (its exports not yet written):
    the session shows as interrupted with nothing left to shoot, and resume fires the check shot it still owes for
    the frames since the last one, writes the stack manifest and exports, and is done, nothing shot again."""
    s, state, _ = capture(tmp_path, relief)
    assert state == "done"
    path = s.root / "journal.jsonl"
    lines = path.read_text().splitlines()
    entries = [json.loads(x) for x in lines]
    cut = max(i for i, e in enumerate(entries) if e["ev"] == killed_after and
              (killed_after == "frame" or e["state"] == "verifying")) + 1
    path.write_text("\n".join(lines[:cut]) + "\n")
    for name in Session.EXPORTS:
        (s.root / name).unlink(missing_ok=True)
    killed = Session.open(s.root)
    owed = list(killed.unchecked)
    assert killed.shown_state()[0] == "interrupted" and killed.remaining() == [] and owed
    assert set(owed) <= set(relief.lamp_indices[48:])
    hashes = {k: r.sha256 for k, r in killed.frames.items()}
    resumed, state, events = capture(tmp_path, relief, session=killed)
    assert state == "done" and not [e for e in events if e["ev"] == "frame_captured"]
    checks = [e for e in events if e["ev"] == "check_shot_verified"]
    assert len(checks) == 1 and checks[0]["covers"] == owed and checks[0]["status"] == "ok"
    assert {k: r.sha256 for k, r in resumed.frames.items()} == hashes
    assert st.open_stack(s.root).verify_checksums() == [] and (s.root / Session.DIRS_LP).exists()
    assert Session.open(s.root).shown_state() == ("done", "")
