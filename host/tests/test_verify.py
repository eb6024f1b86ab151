"""Per-frame checks: size, dark, saturated, lit from the wrong side, camera motion."""
import copy
from dataclasses import replace

import numpy as np
import pytest

from dome import paths
from dome import stack as st
from dome.camera.simulated import shift_image
from dome.registration import (CubicShifter, apodisation, binned_mono, channel_mean, estimate_shift,
                               gradient_of_log, local_lighting_model, log_of, phase_correlation,
                               refine_shift)
from dome.verify import Verifier, VerifyConfig

ITEM12 = paths.realrti_stacks() / "item12"


def gradient_magnitude(img):
    """The log monochrome image's gradient magnitude, normalised to mean 1 (what the registration compares)."""
    return gradient_of_log(log_of(binned_mono(img)[0]))


@pytest.fixture(scope="module")
def item12():
    s = st.open_stack(ITEM12)
    return s, [s.read(i) for i in range(len(s.images))]


def run(stack, imgs, replace=None, config=None):
    v = Verifier(config=config or VerifyConfig())
    out = []
    for i, im in enumerate(stack.images):
        img = replace(i, imgs[i]) if replace else imgs[i]
        out.append(v.check(im.lamp, stack.lamp(im.lamp).direction, img))
    return out


def test_clean_real_capture_passes_every_check(item12):
    s, imgs = item12
    results = run(s, imgs)
    assert [r.reason for r in results if not r.ok] == []
    # (the brightness centroid alone put lamp 10 of this face at -0.29: on the wrong side)
    assert sum(r.side_method == "shading" for r in results) >= 30


@pytest.mark.parametrize("name", ["item9", "item12"])
def test_wrong_lamp_mid_session_is_caught_by_the_shading(name):
    s = st.open_stack(paths.realrti_stacks() / name)
    imgs = [s.read(i) for i in range(len(s.images))]
    d = s.directions()
    low = [i for i in range(8, len(d)) if np.degrees(np.arcsin(d[i, 2])) < 60]
    caught = []
    v = Verifier()
    for i in range(len(d)):
        if i in low:
            opposite = int(np.argmin(d[:, :2] @ d[i, :2]))  # the lamp across the dome fired instead
            r = copy.deepcopy(v).check(s.images[i].lamp, d[i], imgs[opposite])
            assert r.side_method == "shading"
            caught.append((not r.ok) and "other side" in r.reason and "shading" in r.reason)
        v.check(s.images[i].lamp, d[i], imgs[i])
    assert len(low) >= 20 and all(caught)
    with pytest.raises(ValueError, match="side_min_references"):
        VerifyConfig(side_min_references=2)


def test_dark_and_resized_frames_fail_with_reasons_and_a_clipped_one_is_kept_flagged(item12):
    s, imgs = item12

    def spoil(i, img):
        if i == 10:
            return img * 0.01  # the flash did not light it
        if i == 11:
            return np.clip(img * 20, 0, 1)  # over-exposed: much of the face at full scale
        if i == 12:
            return img[:-2]  # another size
        return img

    r = run(s, imgs, spoil)
    assert not r[10].ok and "dark" in r[10].reason and "flash" in r[10].reason
    over = (np.clip(imgs[11] * 20, 0, 1) >= 0.999).any(axis=-1)
    rows, cols = np.flatnonzero(over.any(axis=1)), np.flatnonzero(over.any(axis=0))
    assert r[11].ok and r[11].clipped and r[11].saturated == pytest.approx(over.mean()) and over.mean() > 0.1
    assert r[11].clipped_box == (cols[0], rows[0], cols[-1] + 1, rows[-1] + 1)
    assert not r[12].ok and "500x498" in r[12].reason
    assert r[13].ok and not r[13].clipped and r[13].clipped_box is None


def test_wrong_lamp_is_caught_by_the_lit_side():
    s = st.open_stack(paths.realrti_stacks() / "item9")
    d = s.directions()
    low = [i for i in range(len(d)) if np.degrees(np.arcsin(d[i, 2])) < 40]
    caught = 0
    for i in low:
        opposite = int(np.argmin(d[:, :2] @ d[i, :2]))  # the lamp across the dome
        r = Verifier().check(s.images[i].lamp, d[i], s.read(opposite))
        caught += (not r.ok) and "other side" in r.reason
    assert caught >= 0.8 * len(low)


def test_readings_that_disagree_far_past_the_limit_are_the_estimator_failing(item12):
    # item12's lamp 10 has a quarter of its neighbours' light; with noise on it, phase correlation locks onto noise
    s, imgs = item12
    d = s.directions()
    v = Verifier()
    for i in range(10):
        assert v.check(s.images[i].lamp, d[i], imgs[i]).ok
    noisy = np.clip(imgs[10] + np.random.default_rng(1).normal(0, 0.01, imgs[10].shape).astype(np.float32), 0, 1)
    r = v.check(s.images[10].lamp, d[10], noisy)
    assert len(r.readings) >= 2 and min(px for _, px in r.readings) > 1.5
    assert r.ok and r.unreliable and "unreliable" in r.note and r.as_dict()["shift_px"] is None
    assert [ref.lamp for ref in v._refs][-1] != s.images[10].lamp      # not a reference for the frames after it


def test_camera_motion_of_a_pixel_is_caught(item12):
    s, imgs = item12
    r = run(s, imgs, lambda i, img: shift_image(img, 1.0, 0.0) if i >= 30 else img)
    first = next(x for x in r[30:] if not x.ok and "camera moved" in x.reason)    # (item9 reads lamps 6, 15 alone)
    assert first.lamp == s.images[30].lamp and 0.7 < first.dx < 1.3
    assert "check the camera mount" in first.reason


def twice_as_fine(img):
    """Each pixel as a 2x2 block: the frame of a camera with twice the resolution, which binning by 2 (what
    verification does to frames wider than registration_size) returns exactly."""
    return np.repeat(np.repeat(img, 2, axis=0), 2, axis=1)


def test_per_frame_limits_are_in_the_registered_images_pixels(item12):
    """A frame wider than registration_size is binned before it is registered, and the lighting's pull on the reading
    is a share of the binned image's pixels: twice as many of a camera's twice as fine. Flagged at the limits in the
    frame's own pixels, a clean capture would fail from a camera of 24 MP; scaled with the binning it passes as at
    its own size, and a motion still reads in the frame's pixels."""
    s, imgs = item12
    assert VerifyConfig().registration_size < 2 * imgs[0].shape[1] <= 2 * VerifyConfig().registration_size
    small = run(s, imgs)
    big = run(s, imgs, lambda i, img: twice_as_fine(img))
    assert [r.reason for r in big if not r.ok] == []
    pairs = [(a, b) for a, b in zip(small, big) if a.reference_lamp is not None]
    assert len(pairs) >= 40
    for a, b in pairs:
        assert b.shift_px == pytest.approx(2 * a.shift_px, abs=1e-6) and b.limit_px == 2 * a.limit_px
    assert max(b.shift_px for _, b in pairs) >= VerifyConfig().shift_limit_px   # (unscaled, this capture would fail)
    moved = run(s, imgs, lambda i, img: shift_image(twice_as_fine(img), 2.0, 0.0) if i >= 30 else twice_as_fine(img))
    first = next(x for x in moved[30:] if not x.ok and "camera moved" in x.reason)
    assert first.lamp == s.images[30].lamp and 1.4 < first.dx < 2.6


@pytest.fixture(scope="module")
def item9():
    s = st.open_stack(paths.realrti_stacks() / "item9")
    return s, [s.read(i) for i in range(len(s.images))]


def test_a_shift_read_against_one_reference_only_is_not_taken_for_motion(item9):
    # item9's lamps are 20-25 deg apart: the shading pulls the nearest-lamp estimate by up to 0.64 px, and
    # differently against each reference; a camera motion would show against all of them.
    s, imgs = item9
    results = run(s, imgs)
    over = [r for r in results if r.readings]          # read at the limit against the nearest lamp
    assert over
    for r in over:
        assert r.readings[0][1] >= VerifyConfig().shift_limit_px
        assert r.shift_px == pytest.approx(min(px for _, px in r.readings), abs=1e-3)
    cleared = [r for r in over if r.ok]
    assert cleared and all(len(r.readings) > 1 for r in cleared)
    lone = [r for r in over if len(r.readings) == 1]
    assert lone and all(not r.ok and not r.reshoot and "camera moved" in r.reason for r in lone)
    # With check shots (the capture sets defer_to_check_shots) readings under the knock limit are left to them.
    deferred = run(s, imgs, config=VerifyConfig(defer_to_check_shots=True))
    for r in over:
        d = next(x for x in deferred if x.lamp == r.lamp)
        assert d.ok and "check shot" in d.note and f"{d.shift_px:.2f} px" in d.note
    assert not [x for x in deferred if not x.ok and "camera moved" in x.reason]


@pytest.mark.parametrize("which", ["item9", "item12"])
def test_camera_motion_is_confirmed_against_every_reference(item9, item12, which):
    s, imgs = item9 if which == "item9" else item12
    r = run(s, imgs, lambda i, img: shift_image(img, 1.0, 0.0) if i >= 30 else img)
    first = next(x for x in r[30:] if not x.ok and "camera moved" in x.reason)    # (item9 reads lamps 6, 15 alone)
    assert first.lamp == s.images[30].lamp
    assert 0.6 < first.dx < 1.4 and len(first.readings) > 1
    # a knock over the knock limit stops the session at the frame even with check shots on
    r = run(s, imgs, lambda i, img: shift_image(img, 2.5, 0.0) if i >= 30 else img,
            config=VerifyConfig(defer_to_check_shots=True))
    first = next(x for x in r if not x.ok and "camera moved" in x.reason)
    assert first.lamp == s.images[30].lamp and first.dx > 1.5


def test_shift_estimate_recovers_a_pure_translation():
    from skimage.filters import gaussian

    rng = np.random.default_rng(0)
    # smooth texture, so the bilinear sub-pixel shift is an accurate translation
    base = gaussian(rng.random((128, 160)), 2.0).astype(np.float32)
    base = np.repeat(((base - base.min()) / np.ptp(base) * 0.8 + 0.1)[..., None], 3, axis=2)
    g0 = gradient_magnitude(base)
    dx, dy = estimate_shift(g0, gradient_magnitude(shift_image(base, 2.5, -1.5)))
    assert dx == pytest.approx(2.5, abs=0.05) and dy == pytest.approx(1.5, abs=0.05)  # y toward image top
    # Sub-pixel: right direction, but pulled toward whole pixels (a known bias of this estimator, see verify.py)
    dx, dy = estimate_shift(g0, gradient_magnitude(shift_image(base, 0.3, -0.2)))
    assert 0.15 < dx <= 0.31 and 0.08 < dy <= 0.21


def test_fiducial_registration_flags_a_quarter_pixel_and_nothing_on_a_clean_stack(tmp_path):
    from dome.sim import synth

    scene = synth.Scene(fiducial=(22.0, -35.0, 12.0, 6), seed=4, exposure=0.7)
    s = synth.generate(tmp_path / "s", scene)
    c0 = scene.camera.project(np.array([22.0, -23.0, 0.0]))
    c1 = scene.camera.project(np.array([34.0, -35.0, 0.0]))
    box = (int(c0[0]) - 3, int(c0[1]) - 3, int(c1[0]) + 4, int(c1[1]) + 4)
    imgs = [s.read(i) for i in range(64)]
    clean = run_with(s, imgs, box)
    assert all(r.ok for r in clean) and max(r.shift_px for r in clean) < 0.05
    moved = run_with(s, imgs, box, lambda i, img: shift_image(img, 0.2, 0.15) if i >= 30 else img)  # 0.25 px
    first = next(r for r in moved if not r.ok)
    assert first.lamp == 30 and "camera moved" in first.reason and "fiducial" in first.reason


def run_with(s, imgs, box, replace=None):
    v = Verifier(config=VerifyConfig(fiducial_box=box))
    return [v.check(im.lamp, s.lamp(im.lamp).direction, replace(i, imgs[i]) if replace else imgs[i])
            for i, im in enumerate(s.images)]


def smooth_texture(shape=(128, 160), seed=0):
    from skimage.filters import gaussian

    rng = np.random.default_rng(seed)
    base = gaussian(rng.random(shape), 2.0).astype(np.float32)
    return (base - base.min()) / np.ptp(base) * 0.8 + 0.1


def test_refinement_recovers_a_sub_pixel_translation_under_a_change_of_gain():
    base = smooth_texture()
    img = np.repeat(base[..., None], 3, axis=2)
    moved = shift_image(img, 0.3, -0.2) * 0.6 + 0.02                   # 0.3 px right, 0.2 px up; dimmer
    ref, frame = np.log(base + 0.01), np.log(moved.mean(axis=-1) + 0.01)
    coarse = estimate_shift(gradient_magnitude(img), gradient_magnitude(moved))
    dx, dy = refine_shift(frame, ref, [], coarse)
    assert dx == pytest.approx(0.3, abs=0.02) and dy == pytest.approx(0.2, abs=0.02)
    assert abs(dx - 0.3) < abs(coarse[0] - 0.3)                        # better than the phase correlation alone


@pytest.mark.parametrize("d", [(0.3, -0.7), (-0.01, 0.002), (0.0, 0.5), (0.0, 0.0), (2.6, -1.3), (-3.5, 4.25)])
def test_cubic_shifter_moves_an_image_as_ndimage_shift_does(d):
    from scipy import ndimage

    base = smooth_texture().astype(np.float64)
    want = ndimage.shift(base, d, order=3, mode="nearest")
    got = CubicShifter(base)(d)
    assert got.shape == base.shape
    assert np.abs(got - want).max() < 1e-9 * np.ptp(base)             # the edges too


@pytest.mark.parametrize("upsample,normalization", [(100, "phase"), (100, None), (10, "phase"), (20, "phase")])
def test_staged_phase_correlation_reads_as_scikit_image_does(upsample, normalization):
    from scipy import ndimage
    from skimage.registration import phase_cross_correlation

    rng = np.random.default_rng(4)
    for i in range(12):
        shape = (96, 128) if i % 2 else (95, 127)         # (odd sizes: the half spectra's mirrored columns)
        win = apodisation("hann", shape)
        base = ndimage.gaussian_filter(rng.standard_normal(shape), 2.0)
        d = rng.uniform(-3, 3, 2)
        moving = ndimage.shift(base, d, order=3, mode="nearest") + 0.05 * rng.standard_normal(base.shape)
        want = phase_cross_correlation(base * win, moving * win, upsample_factor=upsample,
                                       normalization=normalization)[0]
        got = phase_correlation(base * win, moving * win, upsample, normalization)
        assert np.abs(np.array(got) - want).max() < 1e-9          # the same point of the same 1/upsample grid


def test_channel_mean_is_numpys():
    img = np.random.default_rng(5).random((7, 9, 3)).astype(np.float32)
    assert np.array_equal(channel_mean(img), img.astype(np.float64).mean(axis=-1))


def test_the_saturated_share_counts_a_pixel_once_whichever_channels_are_full():
    from dome.verify import saturated_share

    img = np.random.default_rng(6).random((50, 60, 3)).astype(np.float32) * 0.9
    img[3, 4] = 1.0                        # every channel full
    img[5, 6, 2] = 1.0                     # one channel
    img[7, 8, :2] = 0.9995                 # two, just over the level
    img[9, 10, 1] = 0.9989                 # just under it
    assert saturated_share(img) == 3 / img[..., 0].size == float((img.max(axis=-1) >= 0.999).mean())
    assert saturated_share(img[..., 1]) == 2 / img[..., 0].size


def test_lighting_model_predicts_between_lamps_and_says_when_it_extrapolates():
    rng = np.random.default_rng(1)
    a, bx, by = rng.random((3, 20, 30))
    target = np.array([0.2, 0.1, 0.97])
    target /= np.linalg.norm(target)

    def log_image(d):                                                   # exactly linear in the direction
        return a + bx * d[0] + by * d[1]

    around = [target + e for e in ([0.1, 0, 0], [-0.1, 0, 0], [0, 0.1, 0], [0, -0.1, 0])]
    around = np.array([d / np.linalg.norm(d) for d in around])
    pred, derivs, ext = local_lighting_model(around, np.stack([log_image(d) for d in around]), target)
    assert np.abs(pred - log_image(target)).max() < 5e-3 and ext == pytest.approx(1.0, abs=0.05)
    assert len(derivs) == 2 and derivs[0].shape == (20, 30)
    one_side = np.array([d / np.linalg.norm(d) for d in (target + [[0.2, 0, 0], [0.3, 0.05, 0], [0.3, -0.05, 0]])])
    _, _, ext = local_lighting_model(one_side, np.stack([log_image(d) for d in one_side]), target)
    assert ext > 2.5                                                    # beyond its neighbours: not trusted


@pytest.fixture(scope="module")
def glossy(tmp_path_factory):
    from dome.sim import synth

    scene = synth.Scene(seed=2, lobe=synth.Lobe(kind="ggx"), exposure=0.8)   # a dark, heavy-tailed metal
    s = synth.generate(tmp_path_factory.mktemp("glossy") / "s", scene)
    return s, [s.read(i) for i in range(len(s.images))]


def run_model(s, imgs, replace=None):
    v = Verifier(config=VerifyConfig(registration_method="lighting-model"))
    return [v.check(im.lamp, s.lamp(im.lamp).direction, replace(i, imgs[i]) if replace else imgs[i])
            for i, im in enumerate(s.images)]


def test_lighting_model_registration_is_quiet_on_a_clean_stack(glossy):
    s, imgs = glossy
    clean = run_model(s, imgs)
    assert all(r.ok for r in clean), [r.reason for r in clean if not r.ok]
    model = [r.shift_px for r in clean if r.registration == "lighting-model"]
    nearest = [r.shift_px for r in clean if r.registration == "nearest-lamp"]
    assert len(model) >= len(s.images) // 2                            # most frames get the lighting-matched check
    assert max(model) < 0.1 and max(model) < max(nearest) / 2          # shading no longer reads as motion


@pytest.mark.parametrize("dx, dy", [(0.25, 0.0), (0.0, -0.25), (-0.18, 0.18)])
def test_lighting_model_registration_flags_a_quarter_pixel(glossy, dx, dy):
    s, imgs = glossy
    moved = run_model(s, imgs, lambda i, img: shift_image(img, dx, -dy) if i >= 30 else img)
    first = next(r for r in moved if not r.ok)
    assert first.lamp == s.images[30].lamp and first.registration == "lighting-model"
    assert "camera moved" in first.reason and "lighting predicted from lamps" in first.reason
    assert first.dx == pytest.approx(dx, abs=0.1) and first.dy == pytest.approx(dy, abs=0.1)


def test_unknown_registration_method_is_refused():
    with pytest.raises(ValueError, match="nearest-lamp, lighting-model"):
        VerifyConfig(registration_method="optical-flow")


def _reshoot(img: np.ndarray, seed: int, dx: float = 0.0, dy: float = 0.0, gain: float = 1.0) -> np.ndarray:
    """The same lamp shot again: displaced by (dx, dy) px (y toward image top), another flash energy, fresh shot
    and read noise, and 8-bit sRGB coding as a JPEG camera gives it."""
    x = shift_image(img, dx, -dy) * np.float32(gain)
    rng = np.random.default_rng(seed)
    x = rng.poisson(np.clip(x, 0, None) * 20000.0).astype(np.float32) / 20000.0
    x = np.clip(x + rng.normal(0, 0.002, x.shape).astype(np.float32), 0, 1)
    return st.srgb_to_linear(np.round(st.linear_to_srgb(x) * 255) / 255).astype(np.float32)


@pytest.mark.parametrize("which", ["item9", "item12"])
def test_check_shots_read_the_real_captures_to_a_hundredth_of_a_pixel(which):
    from dome.checkshot import check_repeat

    s = st.open_stack(paths.realrti_stacks() / which)
    cfg = VerifyConfig()
    for i in (0, len(s.images) // 2):
        frame = _reshoot(s.read(i), 1)
        clean = [check_repeat(0, frame, _reshoot(s.read(i), 10 + k, gain=g), cfg) for k, g in enumerate((1, 0.9))]
        assert [c.status for c in clean] == ["ok", "ok"] and max(c.shift_px for c in clean) < 0.02
        assert min(c.correlation for c in clean) > 0.98
        for k, (dx, dy) in enumerate([(0.1, 0.05), (-0.07, -0.12), (0.25, -0.25)]):
            c = check_repeat(0, frame, _reshoot(s.read(i), 20 + k, dx, dy), cfg)
            assert c.status == "moved" and abs(c.dx - dx) < 0.02 and abs(c.dy - dy) < 0.02, (which, i, dx, dy, c)
            assert "camera moved" in c.reason


def test_check_shots_read_a_camera_motion_rendered_as_a_sensor_takes_it():
    """The shifts above are cubic-spline interpolations, the very warp the registration refines with. Here the
    camera itself moves: the relief rendered three times denser with the principal point moved and averaged over
    each pixel (synth.render_moved), so the motion carries the sensor's aliasing as a real one does."""
    from dome.sim import synth
    from dome.checkshot import check_repeat

    scene = synth.Scene(seed=4, camera=synth.CameraModel(width=240, height=180, field_mm=64.0))
    lamp = 20
    frame = synth.render_moved(scene, lamp, 0.0, 0.0)
    again = check_repeat(0, frame, synth.render_moved(replace(scene, seed=5), lamp, 0.0, 0.0), VerifyConfig())
    assert again.status == "ok" and again.shift_px < 0.02
    for dx, dy in [(0.1, 0.05), (-0.07, -0.12), (0.25, -0.25)]:            # (image right, image top)
        c = check_repeat(0, frame, synth.render_moved(scene, lamp, dx, -dy), VerifyConfig())
        assert c.status == "moved" and abs(c.dx - dx) < 0.02 and abs(c.dy - dy) < 0.02, (dx, dy, c)


@pytest.mark.parametrize("which", ["item9", "item12"])
def test_check_shots_read_a_knock_of_several_pixels(which):
    """A check shot is first registered from no motion at all; a knock of several pixels, which that misses, is
    still read (by the coarse step it then falls back on)."""
    from dome.checkshot import check_repeat

    s = st.open_stack(paths.realrti_stacks() / which)
    frame = _reshoot(s.read(0), 1)
    for k, (dx, dy) in enumerate([(1.5, -0.5), (6.5, 1.0), (-8.0, 4.0)]):
        c = check_repeat(0, frame, _reshoot(s.read(0), 30 + k, dx, dy), VerifyConfig())
        assert c.status == "moved" and abs(c.dx - dx) < 0.02 and abs(c.dy - dy) < 0.02, (which, dx, dy, c)
        assert c.correlation > 0.98


def test_check_shot_of_another_lamp_or_of_no_flash_is_not_taken_for_motion(item12):
    from dome.checkshot import check_repeat

    s, imgs = item12
    d = np.array([s.lamp(im.lamp).direction for im in s.images])
    near = np.argsort(-(d @ d[0]))[1]                    # the lamp nearest lamp 0: the hardest to tell apart
    other = check_repeat(0, imgs[0], _reshoot(imgs[near], 3), VerifyConfig())
    assert other.status == "mismatch" and other.failed and "not lit as its frame is" in other.reason
    dark = check_repeat(0, imgs[0], _reshoot(imgs[0] * 0.05, 4), VerifyConfig())
    assert dark.status == "inconclusive" and not dark.failed and "dark" in dark.reason
    # a scene with nothing to register on (a smooth falloff, as on a white card): said so, not guessed at
    ys, xs = np.mgrid[0:200, 0:300]
    card = np.repeat((0.3 + 0.2 * xs / 300 + 0.1 * ys / 200)[..., None], 3, axis=2).astype(np.float32)
    blank = check_repeat(0, _reshoot(card, 5), _reshoot(card, 6, 0.3, 0.0), VerifyConfig())
    assert blank.status == "inconclusive" and "too little texture" in blank.reason



def test_blas_is_held_to_one_thread_while_checks_overlap_under_a_capture_and_given_back_after():
    """A capture holds BLAS to one thread for its run (CaptureEngine.run), while its "verify" and "record" threads
    check frames at the same time: it stays on one thread however their checks overlap, and has its threads back
    after; a check after that, in a thread of its own, holds it to one thread again."""
    import threading

    from threadpoolctl import threadpool_info

    from dome.blas import on_one_blas_thread, one_blas_thread

    def blas_threads():
        return {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}

    seen = {}
    a_in, b_in, a_out = threading.Event(), threading.Event(), threading.Event()

    @on_one_blas_thread
    def first():
        a_in.set()
        b_in.wait(5)
        seen["a"] = blas_threads()

    @on_one_blas_thread
    def second():
        b_in.set()
        a_out.wait(5)
        seen["b after a left"] = blas_threads()

    @on_one_blas_thread
    def later():
        seen["later"] = blas_threads()

    if min(blas_threads()) < 2:
        pytest.skip("BLAS runs on one thread here already")
    threads = blas_threads()

    def run():
        with one_blas_thread():
            ta = threading.Thread(target=lambda: (first(), a_out.set()))
            tb = threading.Thread(target=second)
            ta.start()
            a_in.wait(5)
            tb.start()
            ta.join(5), tb.join(5)
            seen["run"] = blas_threads()
        seen["after"] = blas_threads()

    capture = threading.Thread(target=run)     # (the daemon runs a capture in a thread of its own)
    capture.start(), capture.join(5)
    t = threading.Thread(target=later)
    t.start(), t.join(5)
    assert seen == {"a": {1}, "b after a left": {1}, "run": {1}, "after": threads, "later": {1}}
    assert blas_threads() == threads


def test_blas_loaded_after_the_first_check_is_held_too():
    """scipy brings its own OpenBLAS, and a daemon may load it only after its first check (a fit, a calibration):
    the next check holds that one to one thread as well. (In a process of its own: here scipy is loaded already.)"""
    import subprocess
    import sys

    code = """
import numpy, sys
from threadpoolctl import threadpool_info
from dome.blas import one_blas_thread
blas = lambda: [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
with one_blas_thread():
    first = blas()
assert "scipy" not in sys.modules, "scipy was loaded before the first check"
import scipy.linalg
with one_blas_thread():
    later = blas()
print(len(first), len(later), max(later), max(blas()))
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       env={**__import__("os").environ, "OPENBLAS_NUM_THREADS": "2"})
    assert r.returncode == 0, r.stderr
    n_first, n_later, held, after = map(int, r.stdout.split())
    assert n_later == n_first + 1 and held == 1 and after == 2, r.stdout     # the new one held, then given back
