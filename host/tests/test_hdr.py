"""HDR merging by flash pulse (dome.hdr) and the flash table that learns each lamp's ratios (dome.flashtable)."""
import json

import numpy as np
import pytest

from dome import hdr
from dome.flashtable import FlashTable


def _pair(ratio=8.5, read_noise=0.002, seed=0, shape=(120, 160)):
    """A scene whose light spans 0-4x full scale, shot long (clipped at 1) and `ratio` times shorter, with read
    noise: (truth, long, short)."""
    rng = np.random.default_rng(seed)
    truth = np.clip(rng.gamma(0.6, 0.5, size=(*shape, 3)), 0, 4).astype(np.float32)
    long = np.clip(truth + rng.normal(0, read_noise, truth.shape), 0, 1).astype(np.float32)
    short = np.clip(truth / ratio + rng.normal(0, read_noise, truth.shape), 0, 1).astype(np.float32)
    return truth, long, short


def test_ratio_measured_without_the_noise_bias_of_a_median_of_ratios():
    truth, long, short = _pair(ratio=8.5, read_noise=0.004)
    r = hdr.measure_ratio(long, short)
    assert r.value == pytest.approx(8.5, rel=0.005) and r.pixels > 1000
    good = (long >= 0.1 * hdr.FULL_SCALE) & (long <= 0.9 * hdr.FULL_SCALE) & (short > 0)
    naive = float(np.median(long[good] / short[good]))
    assert abs(naive / 8.5 - 1) > 2 * abs(r.value / 8.5 - 1)       # (what the median of ratios would have said)


def test_merge_takes_the_long_frame_where_unclipped_and_the_bracket_elsewhere():
    truth, long, short = _pair(ratio=16.0, read_noise=0.0)
    m = hdr.merge(long, short)
    clipped = long.max(axis=2) >= hdr.FULL_SCALE
    assert np.array_equal(m.image[~clipped], long[~clipped] / np.float32(m.ratio.value))
    assert np.array_equal(m.image[clipped], short[clipped])
    back = m.image * m.ratio.value                                 # in the long frame's units, as a reader sees it
    unclipped_short = (short.max(axis=2) < hdr.FULL_SCALE)
    assert np.allclose(back[unclipped_short], truth[unclipped_short], rtol=1e-3, atol=1e-5)
    assert m.replaced == pytest.approx(clipped.mean()) and m.still_clipped == 0
    assert m.image.max() <= 1.0                                    # the short frame's units: a uint16 range


def test_the_most_clipped_frames_are_bracketed_within_the_budget():
    shares = {0: 0.001, 1: 0.30, 2: 0.05, 3: 0.0021, 4: 0.12}
    assert hdr.to_bracket(shares, 0.002, 10) == [1, 4, 2, 3]         # over the share, most clipped first
    assert hdr.to_bracket(shares, 0.002, 2) == [1, 4]
    assert hdr.to_bracket(shares, 0.002, 0) == [] and hdr.to_bracket(shares, 0.5, 5) == []


def test_bracket_pulse_and_the_cases_it_cannot_merge():
    assert hdr.step_for(0.005) == 4 and hdr.step_for(0.14) == 16
    assert hdr.short_pulse(500, hdr.step_for(0.14), 10) == 31
    assert hdr.short_pulse(100, 16, 10) == 10                        # never below the firmware's minimum
    _, long, short = _pair()
    with pytest.raises(hdr.HdrError, match="well exposed"):
        hdr.measure_ratio(np.ones_like(long), short)               # all clipped: nothing to measure from
    with pytest.raises(hdr.HdrError, match="did not fire"):
        hdr.measure_ratio(long, np.zeros_like(short))
    with pytest.raises(hdr.HdrError, match="160x120"):
        hdr.merge(long, short[:60])


def test_flash_table_learns_and_tells_a_changed_flash(tmp_path):
    path = tmp_path / "cal" / "flash-ratios.json"
    t = FlashTable.load(path)
    assert t.expected(5, 500, 31) is None and t.problem == ""
    for r in (8.4, 8.6, 8.5):
        assert t.check(5, 500, 31, r) is None                      # no history yet: nothing to compare with
        t.add(5, 500, 31, r)
    t.save()
    t = FlashTable.load(path)
    assert t.expected(5, 500, 31) == pytest.approx(8.5)
    assert t.check(5, 500, 31, 9.0) is None                        # 6 %: within the tolerance
    said = t.check(5, 500, 31, 10.2)
    assert said.startswith("lamp 5's 31 us flash gave 1/10.20") and "20 % off the 1/8.50" in said
    assert t.expected(5, 500, 125) is None                         # another pulse pair: its own history
    for _ in range(30):
        t.add(5, 500, 31, 8.5)
    assert len(t.readings["5:500>31"]) == 20                       # the newest kept
    path.write_text("{not json")
    t = FlashTable.load(path)
    assert t.readings == {} and "could not be read" in t.problem
    t.add(1, 500, 125, 3.1)
    t.save()
    assert json.loads(path.read_text())["readings"] == {"1:500>125": [3.1]}
