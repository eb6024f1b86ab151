"""Stack folders and .lp folders: reading the real captures, writing and checking stacks, bad input."""
import json
import shutil

import numpy as np
import pytest

from dome import paths
from dome import stack as st

REALRTI = paths.realrti_stacks()


@pytest.fixture(scope="module")
def realrti():
    assert REALRTI.is_dir(), f"the real captures are expected at {REALRTI} (../shared beside the checkout)"
    return REALRTI


@pytest.mark.parametrize("item, count, shape", [("item9", 48, (289, 279)), ("item12", 47, (500, 500))])
def test_real_lp_stacks_open(realrti, item, count, shape):
    s = st.open_stack(realrti / item)
    assert s.source == "lp" and s.encoding == "srgb"
    if item == "item12":  # its dirs.lp says 47 and lists 48: the count wins, as in RTIBuilder and relight
        assert s.warnings and "first 47" in s.warnings[0]
    assert len(s.images) == count and s.shape() == shape
    d = s.directions()
    assert d.shape == (count, 3) and np.allclose(np.linalg.norm(d, axis=1), 1.0)
    assert (d[:, 2] > 0).all()  # every light above the object
    img = s.read(0)
    assert img.shape == shape + (3,) and img.dtype == np.float32
    assert 0.0 <= img.min() and img.max() <= 1.0
    raw = st.read_image(realrti / item / s.images[0].file, encoding="linear")  # the same file, not decoded
    assert img.mean() < raw.mean()  # sRGB decoding darkens mid-tones
    assert np.allclose(st.linear_to_srgb(img), raw, atol=1e-5)


def test_srgb_round_trip():
    v = np.linspace(0, 1, 1001, dtype=np.float32)
    assert np.allclose(st.linear_to_srgb(st.srgb_to_linear(v)), v, atol=1e-6)
    assert st.srgb_to_linear(np.float32(0.5)) == pytest.approx(0.21404, abs=1e-5)


@pytest.mark.parametrize("name, dtype, channels", [("a.jpg", "uint8", 3), ("a.png", "uint16", 3), ("a.png", "uint8", 1)])
def test_srgb_integers_decode_as_their_floats_do(tmp_path, name, dtype, channels):
    """read_image takes an 8- or 16-bit sRGB image's integers through a table: every value as OpenImageIO's float
    decoding followed by srgb_to_linear gives it, bit for bit."""
    import OpenImageIO as oiio
    top = 255 if dtype == "uint8" else 65535
    ints = np.random.default_rng(3).integers(0, top + 1, (19, 29, channels)).astype(dtype)
    ints.flat[:2] = (0, top)
    buf = oiio.ImageBuf(oiio.ImageSpec(29, 19, channels, dtype))
    buf.set_pixels(oiio.ROI(), ints)
    assert buf.write(str(tmp_path / name))
    inp = oiio.ImageInput.open(str(tmp_path / name))
    floats = np.asarray(inp.read_image(0, 0, 0, channels, "float"), dtype=np.float32).reshape(19, 29, channels)
    inp.close()
    expected = np.repeat(st.srgb_to_linear(floats), 3 // channels, axis=2)
    back = st.read_image(tmp_path / name, "srgb")
    assert back.dtype == np.float32 and back.shape == (19, 29, 3)
    assert np.array_equal(back, expected)
    assert back.max() == 1.0 and back.min() == 0.0


@pytest.mark.parametrize("name, dtype, tol", [("a.tif", "uint16", 1 / 65535), ("a.exr", "float", 0), ("a.png", "uint16", 1 / 65535)])
def test_image_write_read_round_trip(tmp_path, name, dtype, tol):
    rng = np.random.default_rng(1)
    img = rng.random((17, 23, 3), dtype=np.float32)
    st.write_image(tmp_path / name, img, dtype)
    back = st.read_image(tmp_path / name)
    assert back.shape == img.shape
    assert np.abs(back - img).max() <= tol + 1e-7
    assert [p.name for p in tmp_path.iterdir()] == [name]  # no temporary file left behind


@pytest.mark.parametrize("name, dtype", [("a.tif", "uint16"), ("a.png", "uint8")])
def test_values_out_of_range_are_written_clamped(tmp_path, name, dtype):
    img = np.full((4, 5, 3), 0.5, dtype=np.float32)
    img[0, :4, 0] = [-0.3, 1.7, np.nan, np.inf]
    st.write_image(tmp_path / name, img, dtype)
    back = st.read_image(tmp_path / name, "linear")
    assert back[0, :4, 0].tolist() == [0.0, 1.0, 0.0, 1.0] and np.allclose(back[1:], 0.5, atol=1 / 255)


@pytest.mark.parametrize("name, dtype, attributes", [("a.tif", "uint16", None), ("a.jpg", "uint8", {"Compression": "jpeg:95"})])
def test_an_image_in_memory_decodes_as_its_file_does(tmp_path, name, dtype, attributes):
    """As a check shot is compared: from the bytes downloaded, JPEG taken as sRGB by its suffix as a file is."""
    img = np.random.default_rng(2).random((17, 23, 3), dtype=np.float32)
    st.write_image(tmp_path / name, img, dtype, attributes)
    data = (tmp_path / name).read_bytes()
    assert np.array_equal(st.read_image_bytes(data, name[1:]), st.read_image(tmp_path / name))
    with pytest.raises(st.StackError, match="cannot read"):
        st.read_image_bytes(data[:40], name[1:])


def test_manifest_round_trip_and_checksums(tmp_path):
    (tmp_path / "images").mkdir()
    lamps, images = [], []
    for k in range(3):
        pos = np.array([100.0 * k, 50.0, 400.0])
        lamps.append(st.Lamp(index=k, direction=pos / np.linalg.norm(pos), position_mm=pos))
        st.write_image(tmp_path / f"images/l{k}.tif", np.full((4, 5, 3), 0.1 * (k + 1), np.float32))
        images.append(st.StackImage(lamp=k, file=f"images/l{k}.tif"))
    st.write_manifest(tmp_path, "t", lamps, images, camera={"width": 5, "height": 4})
    s = st.open_stack(tmp_path)
    assert s.lamp_indices == [0, 1, 2] and s.camera["width"] == 5
    assert np.allclose(s.positions_mm()[2], [200, 50, 400])
    assert s.verify_checksums() == []
    assert s.read(2).mean() == pytest.approx(0.3, abs=1e-4)
    st.write_image(tmp_path / "images/l1.tif", np.zeros((4, 5, 3), np.float32))
    assert s.verify_checksums() == ["images/l1.tif"]


def test_bad_stacks_say_what_is_wrong(tmp_path, realrti):
    lp = tmp_path / "lp"
    lp.mkdir()
    shutil.copy(realrti / "item9" / "image00.jpg", lp)
    (lp / "dirs.lp").write_text("2\nimage00.jpg 0 0 1\nimage01.jpg 0 0.5 0.5\n")
    with pytest.raises(st.StackError, match="image01.jpg is missing"):
        st.open_stack(lp)
    (lp / "dirs.lp").write_text("1\nimage00.jpg 0 0 1\nimage01.jpg 0 0.5 0.5\n")
    assert st.open_stack(lp).warnings  # extra lines beyond the count: used as RTIBuilder would, with a warning
    (lp / "dirs.lp").write_text("3\nimage00.jpg 0 0 1\n")
    with pytest.raises(st.StackError, match="says 3 images but lists 1"):
        st.open_stack(lp)
    (lp / "dirs.lp").write_text("1\nimage00.jpg 0 0 0\n")
    with pytest.raises(st.StackError, match="no direction"):
        st.open_stack(lp)
    m = tmp_path / "m"
    m.mkdir()
    (m / "stack.json").write_text(json.dumps({"schema": "dome-stack/9", "lamps": [], "images": []}))
    with pytest.raises(st.StackError, match="dome-stack/9"):
        st.open_stack(m)
    (m / "stack.json").write_text("{not json")
    with pytest.raises(st.StackError, match="not valid JSON"):
        st.open_stack(m)
    (tmp_path / "junk.tif").write_bytes(b"not an image")
    with pytest.raises(st.StackError, match="junk.tif"):
        st.read_image(tmp_path / "junk.tif")
    with pytest.raises(st.StackError, match="not a folder"):
        st.open_stack(tmp_path / "nowhere")


def test_ambient_frames_are_subtracted_by_every_reader(tmp_path):
    """A stack with ambient frames: Stack.read and the fit's strip reader both give each image less its weights of
    them, except where a channel is at full scale (a clipped sample stays clipped)."""
    from dome.fit.strips import StripReader

    rng = np.random.default_rng(3)
    (tmp_path / "images").mkdir()
    room = [rng.uniform(0.0, 0.05, (12, 16, 3)).astype(np.float32) for _ in range(2)]
    lit = [rng.uniform(0.1, 0.9, (12, 16, 3)).astype(np.float32) for _ in range(3)]
    lit[2][0, 0] = 1.0                                               # clipped in all channels
    weights = [(1.0, 0.0), (0.5, 0.5), (0.0, 1.0)]
    for j, a in enumerate(room):
        st.write_image(tmp_path / f"images/ambient{j}.tif", a, "uint16")
    images = []
    for i, (img, w) in enumerate(zip(lit, weights)):
        shot = np.minimum(img + w[0] * room[0] + w[1] * room[1], 1.0)
        st.write_image(tmp_path / f"images/lamp{i}.tif", shot, "uint16")
        images.append(st.StackImage(lamp=i, file=f"images/lamp{i}.tif", ambient_weights=w))
    lamps = [st.Lamp(index=i, direction=np.array([0.3 * i, 0.0, 1.0]) / np.hypot(0.3 * i, 1.0)) for i in range(3)]
    ambient = [st.StackImage(lamp=-1, file=f"images/ambient{j}.tif") for j in range(2)]
    st.write_manifest(tmp_path, "ambient", lamps, images, ambient=ambient)
    stack = st.open_stack(tmp_path)
    assert [a.file for a in stack.ambient] == ["images/ambient0.tif", "images/ambient1.tif"]
    reader = StripReader(stack)
    strips = reader.read(0, 12)
    reader.close()
    for i, img in enumerate(lit):
        got = stack.read(i)
        assert np.allclose(strips[i], got, atol=1e-6)                # the fit reads what every reader reads
        want = img.copy()
        if i == 2:
            want[0, 0] = 1.0                                          # (clipped: left as stored)
        assert np.abs(got - want).max() < 3e-4                        # (16-bit quantisation of three images)
    broken = json.loads((tmp_path / "stack.json").read_text())
    broken["images"][0]["ambient_weights"] = [1.0]
    (tmp_path / "stack.json").write_text(json.dumps(broken))
    with pytest.raises(st.StackError, match="1 ambient weights for 2 ambient frames"):
        st.open_stack(tmp_path)
