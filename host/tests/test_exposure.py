"""The exposure check's rule (dome.exposure): the noise floor, how far a clipping exposure must come down, and the
recommendation it turns into camera settings."""
import numpy as np
import pytest

from dome import exposure as ex

RNG = np.random.default_rng(7)


def _settings(iso="400", aperture="f/8"):
    return [{"name": "imgsettings/iso", "value": iso, "choices": ["100", "200", "400", "800", "1600"]},
            {"name": "capturesettings/aperture", "value": aperture, "choices": ["f/4", "f/5.6", "f/8", "f/11", "f/16"]}]


@pytest.mark.parametrize("sigma", [0.002, 0.01])
def test_noise_floor_recovers_the_noise_of_a_shaded_textured_frame(sigma):
    """A frame of smooth shading, a few hard edges and a clipped patch, plus Gaussian noise of known sigma: the
    estimate is within 10 % (the edges and the clipped patch do not drag it)."""
    y, x = np.mgrid[0:240, 0:320] / 320.0
    clean = 0.2 + 0.5 * x * y + 0.1 * np.sin(6 * x)
    clean[60:120, 100:110] += 0.3                                   # edges
    img = clean + RNG.normal(0, sigma, clean.shape)
    img[150:200, 200:260] = 1.0                                     # a clipped highlight
    got = ex.noise_floor(np.clip(img, 0, 1)[..., None].repeat(3, axis=2))
    assert got == pytest.approx(sigma, rel=0.1)


def _tail(kind: str, n=200_000):
    """Luminance of an object (full scale 1, before clipping) with a highlight tail of the given shape."""
    if kind == "power":                          # a metal's highlights: P(L > x) ~ x^-3 over the diffuse base
        return np.concatenate([RNG.uniform(0.05, 0.3, n), 0.3 * (1 + RNG.pareto(3.0, n // 4))])
    return 0.1 + RNG.exponential(0.15, n)       # a matte object: an exponential tail


@pytest.mark.parametrize("kind,gain", [("power", 1.6), ("power", 2.0), ("exp", 1.2), ("exp", 1.8)])
def test_lowering_factor_brings_the_clipped_share_under_the_limit_without_overdoing_it(kind, gain):
    """The true luminance is known here: lowered by the factor the clipped frame gives, at most CLIP_LIMIT of the
    pixels clip, and the factor is not more than twice what was needed (or the one-stop minimum)."""
    true = _tail(kind) * gain
    shot = np.minimum(true, 1.0)
    clipped = float((true >= ex.CLIP_LEVEL).mean())
    assert ex.CLIP_LIMIT < clipped <= ex.HEAVY_CLIP
    f = ex.lowering_factor(shot, clipped)
    assert float((true / f >= ex.CLIP_LEVEL).mean()) <= ex.CLIP_LIMIT
    need = float(np.quantile(true, 1 - ex.CLIP_LIMIT)) / ex.CLIP_LEVEL
    assert f <= max(2.0, 2 * need)


def test_lowering_factor_steps_two_stops_on_heavy_clipping_and_is_one_when_nothing_clips():
    assert ex.lowering_factor(np.full(1000, 1.0), 0.5) == 4.0
    assert ex.lowering_factor(np.linspace(0, 0.9, 1000), 0.0) == 1.0


def _lamp(k, clipped=0.0, p50=0.3, p999=0.7, noise=0.003, lower_by=1.0, elev=45.0):
    verdict = "clips" if clipped > ex.CLIP_LIMIT else "dark" if p50 / noise < ex.MIN_SNR else "ok"
    return ex.LampExposure(k, elev, clipped, 0.01, p50, p999, noise, p50 / noise, verdict, lower_by)


def test_advice_lowers_the_iso_by_the_step_that_does_the_job():
    """Lamp 3 clips and needs 1.7x less light: ISO 400 -> 200 (one stop: enough, and the least change), an aperture
    step and the pulse offered too; the first option is what `apply` carries."""
    a = ex.advise([_lamp(3, clipped=0.041, lower_by=1.7, elev=8), _lamp(40)], _settings(), pulse_us=1000)
    assert not a.passed and a.apply == {"imgsettings/iso": "200"}
    assert a.text.startswith("lamp 3 (8°) clips 4.1 % of the object: ISO 400 → 200")
    assert "aperture f/8 → f/11" in a.text and a.pulse_us == round(1000 / 1.7)


def test_advice_raises_a_dark_exposure_and_says_when_no_single_exposure_serves():
    dark = ex.advise([_lamp(0, p50=0.006, p999=0.05, elev=8), _lamp(60, p50=0.1, p999=0.2)], _settings(iso="100"), pulse_us=500)
    assert not dark.passed and dark.apply == {"imgsettings/iso": "400"} and "is dark" in dark.text   # 2.5-4x
    both = ex.advise([_lamp(0, p50=0.006, elev=8), _lamp(60, clipped=0.09, lower_by=4.0)], _settings(),
                     pulse_us=500)
    assert not both.passed and not both.apply and "wider than one exposure" in both.text and "HDR" in both.text
    ok = ex.advise([_lamp(0), _lamp(60)], _settings(), pulse_us=500)
    assert ok.passed and ok.text.startswith("exposure good")


def test_default_lamps_are_the_lowest_the_highest_and_the_brightest():
    dirs = {0: [1, 0, 0.1], 5: [0, 0, 1], 9: [0.7, 0, 0.7], 12: [0, 1, 0.3]}
    gains = {0: [1, 1, 1], 5: [1, 1, 1], 9: [1.3, 1.2, 1.3], 12: [1, 1, 1]}
    assert ex.choose_lamps(dirs, gains) == [0, 5, 9]
    assert ex.choose_lamps(dirs) == [0, 5]


def test_check_frames_marks_the_clipped_pixels():
    base = np.full((60, 80, 3), 0.2, np.float32) + RNG.normal(0, 0.003, (60, 80, 3)).astype(np.float32)
    hot = base.copy()
    hot[10:30, 10:30] = 1.0
    check, mask = ex.check_frames({1: base, 2: hot}, {1: 10.0, 2: 80.0}, _settings(), pulse_us=500)
    assert [r.verdict for r in check.lamps] == ["ok", "clips"]
    assert check.lamps[1].clipped == pytest.approx(400 / mask.sum(), rel=0.01)
    pic = ex.marked(hot, mask, check.lamps[1].noise_floor)
    assert (pic[10:30, 10:30] == (255, 0, 0)).all() and not (pic[40:, 40:] == (255, 0, 0)).all(axis=-1).any()
