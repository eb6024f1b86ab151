"""The simulated camera replays recorded stacks: each exposure becomes the right image, served through the
Camera interface (file-added events, download), for the real captures and for the faults that change images."""

import numpy as np
import pytest

from dome import paths
from dome.controller import Controller
from dome.stack import StackError, open_stack, read_image
from dome.camera.simulated import SOURCE_FULL, shift_image

REALRTI = paths.realrti_stacks()


def capture(sim, link, cam, lamps, tmp_path, **load):
    """Run a host-acked sequence; after each frame wait for the camera's file, download it, decode it."""
    ctl = Controller(link)
    seq = ctl.load(ctl.plan(lamps, xsync_timeout_ms=500), release_ms=20, **load)
    got = []

    def on_frame(r):
        ev = cam.wait_for_event(timeout=5)
        assert ev.kind == "file_added", f"frame {r.frame}: {ev}"
        path = tmp_path / ev.name
        path.write_bytes(cam.download(ev.folder, ev.name))
        got.append((r, read_image(path)))
        return "advance"

    out = ctl.run(seq, on_frame=on_frame, timeout_s=15)
    assert out.state == "DONE", out
    return got


@pytest.mark.parametrize("item", ["item9", "item12"])
def test_real_stack_replays_frame_for_frame(dome_factory, tmp_path, item):
    stack = open_stack(REALRTI / item)
    with dome_factory() as (sim, link):
        with sim.simulated_camera(stack, read_noise=0, full_well_e=0) as cam:
            got = capture(sim, link, cam, stack.lamp_indices, tmp_path)
    assert len(got) == len(stack.images)
    for r, img in got:
        ref = stack.read(stack.lamp_indices.index(r.lamp))
        # 16-bit TIFF of the same light; the flash's energy follows its trigger's length, which the firmware's
        # gate ends within a microsecond or two of its time (0.1-0.3 % of a 500 us flash's light)
        ref = np.where(ref >= SOURCE_FULL, np.float32(1.0), ref)   # (clipped when recorded: full scale)
        assert (np.abs(img - ref) <= 0.003 * ref + 1 / 65535 + 1e-6).all(), f"lamp {r.lamp}"


def test_noise_dark_frame_and_jpeg(dome_factory, tmp_path):
    stack = open_stack(REALRTI / "item9")
    with dome_factory(faults=["no-xsync:frame=1"]) as (sim, link):
        with sim.simulated_camera(stack, file_format="jpeg", seed=3) as cam:
            ctl = Controller(link)
            seq = ctl.load(ctl.plan([0, 1], xsync_timeout_ms=200), release_ms=20)
            statuses, images = [], []

            def on_frame(r):
                ev = cam.wait_for_event(timeout=5)
                (tmp_path / ev.name).write_bytes(cam.download(ev.folder, ev.name))
                images.append(read_image(tmp_path / ev.name))
                statuses.append(r.status)
                return "advance"

            assert ctl.run(seq, on_frame=on_frame, timeout_s=10).state == "DONE"
    assert statuses == ["OK", "NO_XSYNC"]  # the camera exposed but its X-sync contact failed: no lamp fired
    lit, dark = images
    ref = stack.read(0)
    assert np.corrcoef(lit.ravel(), ref.ravel())[0, 1] > 0.99  # noise and JPEG, but the same picture
    assert dark.mean() < 0.01 and dark.std() > 0  # a dark frame with sensor noise


def test_double_flash_and_partial_exposure(dome_factory, tmp_path):
    stack = open_stack(REALRTI / "item9")
    # frame 0: the flash fires twice inside the exposure; frame 1: X-sync 19.8 ms into a 20 ms exposure, so the
    # first 180 us of the 500 us flash fall inside the window: (1 - e^-180/400) / (1 - e^-500/400) = 0.51 of its
    # light (the discharge decays: more than the 0.36 of its duration).
    with dome_factory(faults=["double-flash:frame=0", "late-xsync:frame=1,us=19800"]) as (sim, link):
        with sim.simulated_camera(stack, read_noise=0, full_well_e=0) as cam:
            got = capture(sim, link, cam, [5, 6], tmp_path)
        fractions = [e["lamps"] for e in sim.exposures()]
    # (each flash's light as the firmware's gate timed it: within a few tenths of a percent of nominal)
    assert fractions[0] == {"5": pytest.approx(2.0, rel=0.005)}
    assert fractions[1]["6"] == pytest.approx(0.508, abs=0.02)
    (r0, twice), (r1, part) = got
    ref5, ref6 = stack.read(5), stack.read(6)
    unsat = ref5 < 0.45
    assert np.allclose(twice[unsat], fractions[0]["5"] * ref5[unsat], atol=2e-4)
    assert np.allclose(part, np.where(ref6 >= SOURCE_FULL, 1.0, fractions[1]["6"] * ref6), atol=2e-4)
    assert r1.t_xsync - r1.t_release > 19000


def test_flash_energy_follows_the_discharge_not_the_pulse(dome_factory, tmp_path):
    """A flash gives light while its trigger is held: a quarter of the pulse gives more than a quarter of the
    light ((1 - e^-128/400) / (1 - e^-503/400) = 0.383: the gate closes 3 us late), a pulse past the discharge
    no more than the tube holds."""
    stack = open_stack(REALRTI / "item9")
    with dome_factory() as (sim, link):
        with sim.simulated_camera(stack, read_noise=0, full_well_e=0) as cam:
            ctl = Controller(link)
            plan = ctl.plan([5, 6, 7], xsync_timeout_ms=500)
            plan[1].pulse_us, plan[2].pulse_us = 125, 10000
            seq = ctl.load(plan, release_ms=20)
            images = []

            def on_frame(r):
                ev = cam.wait_for_event(timeout=5)
                (tmp_path / ev.name).write_bytes(cam.download(ev.folder, ev.name))
                images.append(read_image(tmp_path / ev.name))
                return "advance"

            assert ctl.run(seq, on_frame=on_frame, timeout_s=15).state == "DONE"
        fractions = [e["lamps"] for e in sim.exposures()]
    assert fractions[0]["5"] == pytest.approx(1.0, abs=0.01)
    assert fractions[1]["6"] == pytest.approx(0.383, abs=0.01)
    assert fractions[2]["7"] == pytest.approx(0.9994 / 0.7156, abs=0.01)   # 3 ms of discharge
    ref6 = stack.read(6)
    # scaled before clipping; what the recording has at full scale stays there (how bright it was is not recorded)
    assert np.allclose(images[1], np.where(ref6 >= SOURCE_FULL, 1.0, np.clip(fractions[1]["6"] * ref6, 0, 1)),
                       atol=2e-4)


def test_drift_shifts_images_from_frame_k(dome_factory, tmp_path):
    stack = open_stack(REALRTI / "item9")
    with dome_factory(faults=["drift:frame=2,dx=0.6,dy=0"]) as (sim, link):
        with sim.simulated_camera(stack, read_noise=0, full_well_e=0) as cam:
            got = capture(sim, link, cam, [0, 1, 2, 3], tmp_path)
        fractions = [e["lamps"] for e in sim.exposures()]
    for (r, img) in got:
        # each flash's light as the firmware's gate timed it (0.1-0.3 % from nominal), then moved and saturated
        recorded = stack.read(r.lamp)
        ref = fractions[r.frame][str(r.lamp)] * recorded
        want = np.clip(shift_image(ref, 0.6, 0), 0, 1) if r.frame >= 2 else np.clip(ref, 0, 1)
        full = recorded >= SOURCE_FULL            # (clipped when recorded: at full scale, moved with the image)
        want = np.where(shift_image(full.astype(np.float32), 0.6, 0) > 0.5 if r.frame >= 2 else full, 1.0, want)
        assert np.abs(img - want).max() < 2e-4, r.frame
    assert np.abs(got[3][1] - stack.read(3)).max() > 0.01  # and the shift is visible


def test_raw_dng_frames_decode_to_the_stack_through_libraw(dome_factory, tmp_path):
    # The simulated camera shoots raw (a 12-bit Bayer mosaic in a DNG); LibRaw demosaics it back to linear RGB
    # on the same scale in every frame.
    stack = open_stack(REALRTI / "item9")
    with dome_factory() as (sim, link):
        with sim.simulated_camera(stack, file_format="dng", read_noise=0, full_well_e=0) as cam:
            got = capture(sim, link, cam, [3, 30], tmp_path)
    assert sorted(p.suffix for p in tmp_path.iterdir() if p.suffix == ".dng") == [".dng", ".dng"]
    for r, img in got:
        ref = stack.read(stack.lamp_indices.index(r.lamp))
        assert img.shape == ref.shape and img.dtype == np.float32
        # demosaicing blurs edges a little; the level is the same (no auto-brightening, white level = 1)
        assert abs(img.mean() / ref.mean() - 1) < 0.01, f"lamp {r.lamp}"
        assert np.median(np.abs(img - ref)) < 0.01 and np.corrcoef(img.ravel(), ref.ravel())[0, 1] > 0.98


def test_an_unreadable_raw_file_is_a_plain_error(tmp_path):
    bad = tmp_path / "lamp00.nef"
    bad.write_bytes(b"not a raw file at all")
    with pytest.raises(StackError, match="cannot decode the raw file"):
        read_image(bad)
