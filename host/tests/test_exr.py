"""The fit's own uncompressed EXR writer (dome.fit.exr), read back through OpenImageIO (OpenEXR's own reader)."""
import numpy as np
import OpenImageIO as oiio
import pytest

from dome.fit.exr import ScanlineWriter
from dome.fit.strips import FitError, MapWriter


def _read(path):
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    spec = inp.spec()
    img = inp.read_image(0, 0, 0, spec.nchannels, "float")
    inp.close()
    return spec, img


@pytest.mark.parametrize("channels", [["X", "Y", "Z"], ["R", "G", "B"], ["Y"], ["q10", "q02", "q33", "q01"]])
def test_a_map_written_in_strips_reads_back_value_for_value(tmp_path, channels):
    rng = np.random.default_rng(len(channels))
    H, W = 37, 23
    img = rng.normal(size=(H, W, len(channels))).astype(np.float32)
    img[3, 4, 0], img[5, 6, -1], img[7, 8, 0] = np.nan, np.inf, -0.0
    path = tmp_path / "m.exr"
    with open(path, "wb") as f:
        w = ScanlineWriter(f, W, H, channels, {"dome:frame": "x image right", "dome:stack": "/a/b"})
        for r0 in (0, 5, 6, 30):                    # strips of uneven heights, the last one short
            w.write(img[r0:{0: 5, 5: 6, 6: 30, 30: H}[r0]])
        assert w.complete()
    spec, back = _read(path)
    assert (spec.width, spec.height, spec.format) == (W, H, oiio.FLOAT)
    assert spec.get_string_attribute("compression") == "none"
    assert spec.get_string_attribute("dome:frame") == "x image right"
    assert spec.get_string_attribute("dome:stack") == "/a/b"
    # OpenImageIO gives R, G, B in that order, other names as the file sorts them: compare by name
    names = list(spec.channelnames)
    assert sorted(names) == sorted(channels)
    for j, c in enumerate(channels):
        assert np.array_equal(back[..., names.index(c)], img[..., j], equal_nan=True), c
    assert np.signbit(back[7, 8, names.index(channels[0])])


def test_rows_that_do_not_fit_the_image_are_refused(tmp_path):
    with open(tmp_path / "m.exr", "wb") as f:
        w = ScanlineWriter(f, 4, 3, ["Y"])
        with pytest.raises(ValueError, match="do not fit"):
            w.write(np.zeros((3, 5, 1), np.float32))
        w.write(np.zeros((2, 4, 1), np.float32))
        with pytest.raises(ValueError, match="do not fit"):
            w.write(np.zeros((2, 4, 1), np.float32))
        assert not w.complete()


def test_a_map_writer_takes_the_fast_path_only_for_uncompressed_float_exr(tmp_path):
    img = np.linspace(0, 1, 6 * 5 * 3, dtype=np.float32).reshape(6, 5, 3)
    for comp in ("none", "zip"):
        w = MapWriter(tmp_path / f"{comp}.exr", 5, 6, ["R", "G", "B"], "float", {"dome:frame": "f"}, comp)
        assert (w.exr_file is not None) == (comp == "none")
        w.write(img[:4])
        w.write(img[4:])
        w.commit()
        spec, back = _read(tmp_path / f"{comp}.exr")
        assert spec.get_string_attribute("compression") == comp
        assert np.array_equal(back, img)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["none.exr", "zip.exr"]     # no temporary file left


def test_a_map_cut_short_is_not_put_in_place(tmp_path):
    w = MapWriter(tmp_path / "m.exr", 5, 6, ["Y"], "float", None, "none")
    w.write(np.zeros((4, 5, 1), np.float32))
    with pytest.raises(FitError, match="4 of 6 rows"):
        w.commit()
    w.discard()
    assert list(tmp_path.iterdir()) == []
