"""Exports read by their real consumers: relight's own tools (../shared/tools/relight) open the image folder and the
dome file exactly as they would a lab's capture."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from relight_tools import domeprobe, run

from dome import stack as st
from dome.export.lpfolder import write_lp_folder
from dome.export.rtifit import fit_rti
from dome.lightfiles import image_centre_mm
from dome.paths import realrti_stacks
from dome.sim import synth

ITEM9 = realrti_stacks() / "item9"


@pytest.fixture(scope="module")
def relief(tmp_path_factory):
    root = tmp_path_factory.mktemp("relief")
    return synth.generate(root / "stack", synth.Scene(camera=synth.CameraModel(width=160, height=120)),
                          name="export relief")


def _held_out_psnr(folder: Path, k: int, out: Path) -> float:
    """relight-cli's PTM built without image k, rendering k's light, against image k (its -E: PSNR in dB on its
    own linear 8-bit images; the 7th field of the line it prints)."""
    r = run("relight-cli", "-b", "ptm", "-p", "18", "-E", k, folder, out)
    return float(r.stdout.strip().splitlines()[-1].split(",")[6])


def _rendered(built: Path, light, out: Path) -> np.ndarray:
    """relight-cli's rendering of an RTI in its format under a light direction, (H, W, 3) in [0, 1]: linear for
    one it built from sRGB photographs, in the stored values' own encoding for one it converted."""
    run("relight-cli", "-L", ":".join(f"{v:.6f}" for v in light), "-D", out, built)
    return st.read_image(out, encoding="linear")[..., :3]


def _dome(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dome.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=300)


def test_the_image_folder_opens_in_relight_cli_with_every_light_on_its_own_image(relief, tmp_path):
    folder = write_lp_folder(relief, tmp_path / "lp")
    assert len(list(folder.glob("*.jpg"))) == len(relief.images)
    built = tmp_path / "built"
    run("relight-cli", "-b", "ptm", "-p", "18", folder, built)
    info = json.loads((built / "info.json").read_text())
    lights = np.array(info["lights"], dtype=float).reshape(-1, 3)
    centre = image_centre_mm(relief.camera)
    mine = np.array([relief.lamp(im.lamp).position_mm for im in sorted(relief.images, key=lambda im: im.lamp)])
    mine = (mine - centre) / np.linalg.norm(mine - centre, axis=1, keepdims=True)
    assert lights.shape == mine.shape and np.abs(lights - mine).max() < 1e-3       # (relight keeps 3 decimals)
    # Each light goes with its own image: relight's rendering under lamp k's light is nearer lamp k's photograph
    # than the photograph of the lamp 7 places on (another azimuth), for every lamp tried, and the other way round
    # once the files are paired otherwise (each named for the lamp 7 places back).
    photos = np.stack([relief.read(i) for i in sorted(range(len(relief.images)), key=lambda i: relief.images[i].lamp)])
    n = len(photos)
    tried = (0, 12, 25, 40)         # (lamps of the lower three rings: relight's PTM of the top ring is too coarse)

    def errors(built):
        return [((photos - _rendered(built, lights[k], tmp_path / f"r{k}.png")[None]) ** 2).mean(axis=(1, 2, 3))
                for k in tried]

    assert all(e[k] < e[(k + 7) % n] for k, e in zip(tried, errors(built)))
    shuffled = tmp_path / "shuffled"
    shuffled.mkdir()
    names = sorted(p.name for p in folder.glob("*.jpg"))
    for i, name in enumerate(names):
        (shuffled / name).write_bytes((folder / names[(i + 7) % n]).read_bytes())
    (shuffled / "dirs.lp").write_bytes((folder / "dirs.lp").read_bytes())
    run("relight-cli", "-b", "ptm", "-p", "18", shuffled, tmp_path / "built-shuffled")
    assert all(e[k] > e[(k + 7) % n] for k, e in zip(tried, errors(tmp_path / "built-shuffled")))


def test_a_real_capture_exports_and_builds_in_relight(tmp_path):
    stack = st.open_stack(ITEM9)
    r = _dome("export", ITEM9, "--format", "lp", "--out", tmp_path / "item9", "--quiet")
    assert r.returncode == 0, r.stderr
    folder = Path(r.stdout.strip().splitlines()[-1])
    assert len(list(folder.glob("*.jpg"))) == len(stack.images) and not (folder / "lights.dome").exists()
    made = json.loads((folder / "export.json").read_text())          # what it was made from, and by what
    assert made["format"] == "lp" and made["stack"] == str(ITEM9.resolve()) and made["software"].startswith("dome ")
    assert "dirs.lp" in made["files"] and len(made["files"]) == len(stack.images) + 1
    assert _held_out_psnr(folder, 10, tmp_path / "e10") > 25


def test_the_dome_file_is_read_by_relight_as_our_lamps(relief, tmp_path):
    r = _dome("export", relief.root, "--format", "dome", "--out", tmp_path / "relief.dome")
    assert r.returncode == 0, r.stderr
    parsed = domeprobe(tmp_path / "relief.dome")
    assert json.loads((tmp_path / "relief.dome.export.json").read_text())["files"] == ["relief.dome"]
    order = sorted(relief.images, key=lambda im: im.lamp)
    mine = np.array([relief.lamp(im.lamp).position_mm for im in order]) - image_centre_mm(relief.camera)
    assert parsed["lightConfiguration"] == "lights3d"
    assert np.abs(parsed["used"] - mine).max() < 0.01
    assert abs(parsed["imageWidth"] - relief.camera["width"] * relief.camera["position_mm"][2] / relief.camera["fx"]
               ) < 0.01


def test_exports_refuse_what_they_cannot_read_with_a_plain_error(tmp_path):
    r = _dome("export", tmp_path / "nowhere", "--format", "lp")
    assert r.returncode == 2 and "no such folder" in r.stderr
    r = _dome("export", ITEM9, "--format", "dome", "--out", tmp_path / "x.dome")
    assert r.returncode == 2 and "directions only" in r.stderr and not (tmp_path / "x.dome").exists()
    fit = tmp_path / "fit"
    fit.mkdir()
    (fit / "fit.json").write_text("{not json")
    r = _dome("export", fit, "--format", "lp")
    assert r.returncode == 2 and "fit.json" in r.stderr and "Traceback" not in r.stderr


def _read_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A binary little-endian PLY's vertices (N, 3) and triangle indices (F, 3), read by its header, as a 3-D
    package reads it (the header names the elements, their counts and property types)."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode().splitlines()
    assert header[:2] == ["ply", "format binary_little_endian 1.0"]
    counts = {ln.split()[1]: int(ln.split()[2]) for ln in header if ln.startswith("element")}
    names = [ln.split()[-1] for ln in header if ln.startswith("property") and "list" not in ln]
    types = {"float": "<f4", "uchar": "u1"}
    vdt = [(n, types[ln.split()[1]]) for n, ln in zip(names, [ln for ln in header if ln.startswith("property")
                                                                 and "list" not in ln])]
    v = np.frombuffer(data, dtype=vdt, count=counts["vertex"], offset=end)
    f = np.frombuffer(data, dtype=[("n", "u1"), ("i", "<i4", (3,))], count=counts["face"],
                      offset=end + v.nbytes)
    assert (f["n"] == 3).all()
    return np.stack([v["x"], v["y"], v["z"]], axis=-1), f["i"]


def test_the_height_map_from_the_fitted_normals_matches_the_relief_within_5_percent_of_its_depth(tmp_path):
    from dome.fit.pipeline import fit_stack

    scene = synth.Scene(camera=synth.CameraModel(width=320, height=240), relief=synth.Relief(engraving_mm=0.0))
    stack = synth.generate(tmp_path / "smooth", scene, name="smooth relief")
    fit_stack(stack, tmp_path / "smooth" / "fit")
    r = _dome("export", tmp_path / "smooth", "--format", "height", "--out", tmp_path / "h")
    assert r.returncode == 0, r.stderr
    height = st.read_image(tmp_path / "h" / "height.tif", encoding="linear")[..., 0]
    truth = st.read_image(stack.root / stack.truth["height_mm"], encoding="linear")[..., 0]
    mask = st.read_image(stack.root / stack.truth["mask"], encoding="linear")[..., 0] > 0
    depth = float(truth[mask].max() - truth[mask].min())
    err = (height - truth)[mask]
    shape_rms = float(np.sqrt(((err - err.mean()) ** 2).mean()))     # (heights are relative: up to a constant)
    assert shape_rms < 0.05 * depth, (shape_rms, depth)
    assert abs(float(np.median(height[~mask]))) < 0.05 * depth         # the baseplate at 0
    # The mesh as a 3-D package reads it: its vertices are the height map's pixels, at the camera's scale.
    verts, faces = _read_ply(tmp_path / "h" / "height.ply")
    assert len(verts) == height.size and len(faces) == 2 * (height.shape[0] - 1) * (height.shape[1] - 1)
    assert np.allclose(verts[:, 2], height.ravel(), atol=1e-6)
    pitch = stack.camera["position_mm"][2] / stack.camera["fx"]
    assert np.isclose(verts[1, 0] - verts[0, 0], pitch) and np.isclose(verts[0, 1] - verts[320, 1], pitch)
    stl = (tmp_path / "h" / "height.stl").read_bytes()
    assert int.from_bytes(stl[80:84], "little") == len(faces) and len(stl) == 84 + 50 * len(faces)


def test_a_height_export_needs_a_fit(relief, tmp_path):
    r = _dome("export", relief.root, "--format", "height", "--out", tmp_path / "h")
    assert r.returncode == 2 and "dome fit" in r.stderr and not (tmp_path / "h").exists()


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(1.0 / max(float(np.mean((np.asarray(a, float) - np.asarray(b, float)) ** 2)), 1e-12)))


def _decode_ptm(path: Path, light) -> np.ndarray:
    """An LRGB PTM_1.2 file rendered under a light, decoded from the format description (HP Labs' PTM file format:
    text header; per pixel six coefficient bytes, a_i = (c_i - bias_i) * scale_i giving the luminance in 0-255,
    then the RGB bytes; rows from the bottom up) — not by our writer's code. Returns (H, W, 3) display values in
    [0, 1]."""
    data = path.read_bytes()
    lines, pos = [], 0
    for _ in range(6):
        end = data.index(b"\n", pos)
        lines.append(data[pos:end].decode())
        pos = end + 1
    assert lines[0] == "PTM_1.2" and lines[1] == "PTM_FORMAT_LRGB"
    w, h = int(lines[2]), int(lines[3])
    scale = np.array(lines[4].split(), dtype=float)
    bias = np.array(lines[5].split(), dtype=float)
    coeff = np.frombuffer(data, np.uint8, w * h * 6, pos).reshape(h, w, 6).astype(float)
    rgb = np.frombuffer(data, np.uint8, w * h * 3, pos + w * h * 6).reshape(h, w, 3) / 255.0
    assert len(data) == pos + w * h * 9
    a = (coeff - bias) * scale
    u, v = light[0], light[1]
    lum = a @ np.array([u * u, v * v, u * v, u, v, 1.0])
    return np.clip((lum[..., None] / 255.0 * rgb)[::-1], 0, 1)


def test_the_ptm_file_renders_in_relight_and_in_a_decoder_from_the_format_as_our_fit_does(relief, tmp_path):
    from dome.export.lpfolder import export_directions
    from dome.export.ptm import write_ptm

    ptm = fit_rti(relief, "ptm", tmp_path)
    path = write_ptm(ptm, tmp_path / "relief.ptm")
    dirs = export_directions(relief)
    # relight's LRti reads it into its own format. (This relight build then dies of SIGFPE after writing that
    # format, on its own .ptm files too: the test takes the output and its rendering, not the exit status.)
    run("relight-cli", path, tmp_path / "converted", signals_ok=("SIGFPE",))
    assert (tmp_path / "converted" / "info.json").exists() and len(list((tmp_path / "converted").glob("*.jpg"))) == 3
    for k in (3, 27, 44):
        mine = ptm.render(dirs[k])
        assert _psnr(_decode_ptm(path, dirs[k]), mine) >= 35          # the file holds our fit (8-bit steps only)
        # (relight renders a .ptm's values as they are stored, display values: it converts only images it knows
        # to be sRGB, as it did the JPEGs of the image folder)
        theirs = _rendered(tmp_path / "converted", dirs[k], tmp_path / f"p{k}.png")
        assert _psnr(theirs, mine) >= 35, k


def test_a_real_capture_as_a_ptm_file_renders_in_relight_as_our_fit_does(tmp_path):
    from dome.export.lpfolder import export_directions

    r = _dome("export", ITEM9, "--format", "ptm", "--out", tmp_path / "item9.ptm", "--quiet")
    assert r.returncode == 0, r.stderr
    stack = st.open_stack(ITEM9)
    ptm, dirs = fit_rti(stack, "ptm", tmp_path), export_directions(stack)
    run("relight-cli", tmp_path / "item9.ptm", tmp_path / "converted", signals_ok=("SIGFPE",))
    for k in (0, 20, 40):
        mine = ptm.render(dirs[k])
        assert _psnr(_decode_ptm(tmp_path / "item9.ptm", dirs[k]), mine) >= 35
        assert _psnr(_rendered(tmp_path / "converted", dirs[k], tmp_path / f"p{k}.png"), mine) >= 35, k




@pytest.fixture(scope="module")
def fitted(relief, tmp_path_factory):
    """The relief as a session with its fit (normals.jpg and the BRDF maps come from the fit)."""
    from dome.fit.pipeline import fit_stack

    session = tmp_path_factory.mktemp("fitted") / "relief"
    shutil.copytree(relief.root, session)
    fit_stack(session, session / "fit")
    return session


def _openlime_rti(web: Path, light) -> np.ndarray:
    """relight's web format relit as OpenLIME's ShaderRTI does it (src/ShaderRTI.js), written from its source: the
    JPEG planes' values c in [0, 1], (c - bias) * scale per plane (scale and bias read as vec3s, three planes to a
    JPEG), PTM weights [1, x, y, x^2, xy, y^2] in "lrgb" (the luminance times plane 0's colour), HSH weights (its
    own formula: PI = 3.1415, elevation held 0.15 rad above the horizon) per channel in "rgb"."""
    info = json.loads((web / "info.json").read_text())
    n = info["nplanes"]
    scale = np.array(info["materials"][0]["scale"], dtype=float).reshape(-1, 3)
    bias = np.array(info["materials"][0]["bias"], dtype=float).reshape(-1, 3)
    planes = [(st.read_image(web / f"plane_{j}.jpg", encoding="linear")[..., :3] - bias[j]) * scale[j]
              for j in range((n + 2) // 3)]
    x, y, z = np.asarray(light, dtype=float) / np.linalg.norm(light)
    if info["type"] == "ptm":
        base = [1.0, x, y, x * x, x * y, y * y]
    else:
        pi = 3.1415
        phi = np.arctan2(y, x) % (2 * pi)
        t = min(np.arccos(z), pi / 2 - 0.15)
        cp, ct = np.cos(phi), np.cos(t)
        r = np.sqrt(ct - ct * ct)
        base = [1 / np.sqrt(2 * pi), np.sqrt(6 / pi) * cp * r, np.sqrt(3 / (2 * pi)) * (2 * ct - 1),
                np.sqrt(6 / pi) * r * np.sin(phi), np.sqrt(30 / pi) * np.cos(2 * phi) * (ct * ct - ct),
                np.sqrt(30 / pi) * cp * (2 * ct - 1) * r, np.sqrt(5 / (2 * pi)) * (1 - 6 * ct + 6 * ct * ct),
                np.sqrt(30 / pi) * (2 * ct - 1) * r * np.sin(phi), np.sqrt(30 / pi) * (ct * ct - ct) * np.sin(2 * phi)]
    if info["colorspace"] == "lrgb":
        lum = sum(base[3 * (j - 1) + c] * planes[j][..., c] for j in range(1, len(planes)) for c in range(3))
        return np.clip(lum[..., None] * planes[0], 0, 1)
    return np.clip(sum(base[j] * planes[j] for j in range(len(planes))), 0, 1)


@pytest.mark.parametrize("fmt, basis", [("relight", "hsh"), ("relight-ptm", "ptm")])
def test_relight_s_web_format_relights_in_relight_and_openlime_as_our_fit_does(fitted, tmp_path, fmt, basis):
    from dome.export.lpfolder import export_directions

    r = _dome("export", fitted, "--format", fmt, "--out", tmp_path / "web", "--quiet")
    assert r.returncode == 0, r.stderr
    web = tmp_path / "web"
    info = json.loads((web / "info.json").read_text())
    assert (info["type"], info["nplanes"]) == ((basis, 27) if basis == "hsh" else (basis, 9))
    assert (web / "normals.jpg").exists() and not list(web.glob(".*"))       # (no spool or temp file left)
    stack = st.open_stack(fitted)
    fit, dirs = fit_rti(stack, basis, tmp_path), export_directions(stack)
    for k in (3, 27, 44):
        mine = fit.render(dirs[k])
        assert _psnr(_rendered(web, dirs[k], tmp_path / f"w{k}.png"), mine) >= 35, k
        assert _psnr(_openlime_rti(web, dirs[k]), mine) >= 35, k
    # the fit is worth relighting: nearer the photograph it was fitted from than the photograph 7 lamps on
    photo = st.linear_to_srgb(np.clip(stack.read(27), 0, 1))
    other = st.linear_to_srgb(np.clip(stack.read(34), 0, 1))
    assert _psnr(fit.render(dirs[27]), photo) > _psnr(fit.render(dirs[27]), other) + 3
    normals = st.read_image(web / "normals.jpg", encoding="linear") * 2 - 1
    assert np.abs(normals - st.read_image(fitted / "fit" / "normals.exr", encoding="linear")).mean() < 0.02


def test_a_real_capture_in_relight_s_web_format_and_as_an_rti_file_relights_as_our_fits_do(tmp_path):
    from dome.export.lpfolder import export_directions

    r = _dome("export", ITEM9, "--format", "relight,rti,relight-ptm", "--out", tmp_path / "item9", "--quiet")
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == [str(tmp_path / "item9" / "relight"), str(tmp_path / "item9" / "rti" / "object.rti"),
                                str(tmp_path / "item9" / "relight-ptm")]
    stack = st.open_stack(ITEM9)
    fit, dirs = fit_rti(stack, "hsh", tmp_path), export_directions(stack)
    ptm = fit_rti(stack, "ptm", tmp_path)
    for k in (5, 30):
        mine = ptm.render(dirs[k])
        assert _psnr(_rendered(tmp_path / "item9" / "relight-ptm", dirs[k], tmp_path / f"p{k}.png"), mine) >= 35
        assert _psnr(_openlime_rti(tmp_path / "item9" / "relight-ptm", dirs[k]), mine) >= 35
    run("relight-cli", tmp_path / "item9" / "rti" / "object.rti", tmp_path / "converted", signals_ok=("SIGFPE",))
    for k in (0, 20, 40):
        mine = fit.render(dirs[k])
        assert _psnr(_rendered(tmp_path / "item9" / "relight", dirs[k], tmp_path / f"w{k}.png"), mine) >= 35, k
        assert _psnr(_openlime_rti(tmp_path / "item9" / "relight", dirs[k]), mine) >= 35, k
        assert _psnr(_decode_rti(tmp_path / "item9" / "rti" / "object.rti", dirs[k]), mine) >= 35, k
        assert _psnr(_rendered(tmp_path / "converted", dirs[k], tmp_path / f"c{k}.png"), mine) >= 35, k


def _decode_rti(path: Path, light) -> np.ndarray:
    """An HSH `.rti` relit, decoded from the layout relight's LRti::loadHSH reads (src/legacy_rti.cpp): '#' comment
    lines; the RTI type (3); width height components; terms basis-type size; float32 scales then biases; a byte per
    coefficient (byte / 255 * scale + bias), rows top first (loadHSH flips them into its bottom-up order), per pixel
    the red terms, the green, the blue. The HSH weights as relight's Rti::lightWeightsHsh computes them."""
    data = path.read_bytes()
    pos = 0
    while data[pos:pos + 1] == b"#":
        pos = data.index(b"\n", pos) + 1
    fields = []
    for _ in range(3):
        end = data.index(b"\n", pos)
        fields.append([int(v) for v in data[pos:end].split()])
        pos = end + 1
    assert fields[0] == [3] and fields[1][2] == 3
    w, h, terms = fields[1][0], fields[1][1], fields[2][0]
    scale = np.frombuffer(data, "<f4", terms, pos)
    bias = np.frombuffer(data, "<f4", terms, pos + 4 * terms)
    pos += 8 * terms
    assert len(data) == pos + w * h * 3 * terms
    coeff = np.frombuffer(data, np.uint8, w * h * 3 * terms, pos).reshape(h, w, 3, terms) / 255.0 * scale + bias
    x, y, z = np.asarray(light, dtype=float) / np.linalg.norm(light)
    phi = np.arctan2(y, x) % (2 * np.pi)
    t = min(np.arccos(z), np.pi / 2 - 0.01)
    cp, ct = np.cos(phi), np.cos(t)
    r = np.sqrt(ct - ct * ct)
    wts = np.array([1 / np.sqrt(2 * np.pi), np.sqrt(6 / np.pi) * cp * r, np.sqrt(3 / (2 * np.pi)) * (2 * ct - 1),
                    np.sqrt(6 / np.pi) * r * np.sin(phi), np.sqrt(30 / np.pi) * np.cos(2 * phi) * (ct * ct - ct),
                    np.sqrt(30 / np.pi) * cp * (2 * ct - 1) * r, np.sqrt(5 / (2 * np.pi)) * (1 - 6 * ct + 6 * ct * ct),
                    np.sqrt(30 / np.pi) * (2 * ct - 1) * r * np.sin(phi),
                    np.sqrt(30 / np.pi) * (ct * ct - ct) * np.sin(2 * phi)])
    return np.clip(coeff @ wts, 0, 1)


def test_the_rti_file_of_the_relief_relights_in_a_decoder_from_its_layout_and_in_relight(relief, tmp_path):
    from dome.export.lpfolder import export_directions
    from dome.export.rtifile import write_hsh_rti

    fit = fit_rti(relief, "hsh", tmp_path)
    path = write_hsh_rti(fit, tmp_path / "relief.rti")
    run("relight-cli", path, tmp_path / "converted", signals_ok=("SIGFPE",))
    assert json.loads((tmp_path / "converted" / "info.json").read_text())["type"] == "hsh"
    dirs = export_directions(relief)
    for k in (3, 27, 44):
        mine = fit.render(dirs[k])
        assert _psnr(_decode_rti(path, dirs[k]), mine) >= 35, k
        # (relight reads the rows top first: upside down, its rendering would be far from ours)
        theirs = _rendered(tmp_path / "converted", dirs[k], tmp_path / f"c{k}.png")
        assert _psnr(theirs, mine) >= 35 > _psnr(theirs[::-1], mine), k


def _openlime_deepzoom(dzi: Path, level_from_top: int = 0) -> np.ndarray:
    """One level of a Deep Zoom pyramid assembled as OpenLIME's `deepzoom1px` layout reads it (src/LayoutTiles.js,
    written from its source): TileSize, Overlap, Format and Size from the .dzi; nlevels = ceil(log2(max(w, h) /
    tilesize)) + 1 of its own, the file level being its level + ceil(log2(tilesize)); a level's width halves (down)
    from the finest; tile (x, y) is NAME_files/LEVEL/x_y.FORMAT, its overlap cropped on every side with a
    neighbour. level_from_top 0: the finest level."""
    import math
    import xml.etree.ElementTree as ET

    root = ET.parse(dzi).getroot()
    ns = {"d": "http://schemas.microsoft.com/deepzoom/2008"}
    tile, over, fmt = int(root.get("TileSize")), int(root.get("Overlap")), root.get("Format")
    size = root.find("d:Size", ns)
    W, H = int(size.get("Width")), int(size.get("Height"))
    nlevels = math.ceil(math.log2(max(W, H) / tile)) + 1
    level = nlevels - 1 - level_from_top
    w, h = W >> level_from_top, H >> level_from_top
    files = dzi.with_name(dzi.stem + "_files") / str(level + math.ceil(math.log2(tile)))
    rows = []
    for ty in range(math.ceil(h / tile)):
        row = []
        for tx in range(math.ceil(w / tile)):
            t = st.read_image(files / f"{tx}_{ty}.{fmt}", encoding="linear")
            t = t[(over if ty else 0):, (over if tx else 0):]
            row.append(t[:tile, :tile])
        rows.append(np.concatenate(row, axis=1))
    return np.concatenate(rows, axis=0)[:h, :w]


def test_deep_zoom_pyramids_open_as_openlime_tiles_them(relief, tmp_path):
    from dome.export.dzi import DziWriter

    # 600 x 520: three tile columns and rows, odd sizes on the way down
    img = np.random.default_rng(3).random((520, 600, 3)).astype(np.float32)
    img = (img + np.roll(img, 1, 0) + np.roll(img, 1, 1)) / 3          # (some smoothness: JPEG keeps it better)
    writer = DziWriter(tmp_path / "plane_0", 600, 520)
    for y0 in range(0, 520, 37):                                       # (rows in strips of any height)
        writer.write(img[y0:y0 + 37])
    dzi = writer.close()
    assert dzi == tmp_path / "plane_0.dzi"
    full = _openlime_deepzoom(dzi)
    assert full.shape == img.shape and _psnr(full, img) > 35
    half = _openlime_deepzoom(dzi, 1)
    mean = img.reshape(260, 2, 300, 2, 3).mean(axis=(1, 3))
    assert half.shape == (260, 300, 3) and _psnr(half, mean) > 35
    levels = sorted(int(p.name) for p in (tmp_path / "plane_0_files").iterdir())
    assert levels == list(range(11)) and st.read_image(tmp_path / "plane_0_files" / "0" / "0_0.jpg").shape[:2] == (1, 1)
    # and the web format carries one per plane
    r = _dome("export", relief.root, "--format", "relight", "--tiles", "--out", tmp_path / "web", "--quiet")
    assert r.returncode == 0, r.stderr
    for j in range(9):
        plane = st.read_image(tmp_path / "web" / f"plane_{j}.jpg", encoding="linear")
        assert _psnr(_openlime_deepzoom(tmp_path / "web" / f"plane_{j}.dzi"), plane) > 35, j


def test_the_brdf_maps_decode_in_openlime_s_shader_as_the_fit(fitted, tmp_path):
    """kd, ks, normals and gloss decoded as OpenLIME's ShaderBRDF decodes them (src/ShaderBRDF.js: sRGB to linear
    for the colorspaces "srgb", n = 2 c - 1, alpha = (1 - gloss (maxG - minG) - minG)^4) are the fit's albedo and
    normals, and the Ward lobe the export matched to each pixel's Lorentzian; our own lobe.png holds pa..fs."""
    from dome.export.brdf import ward_match
    from dome.fit.pipeline import read_map

    r = _dome("export", fitted, "--format", "brdf", "--out", tmp_path / "brdf", "--quiet")
    assert r.returncode == 0, r.stderr
    out = tmp_path / "brdf"
    manifest = json.loads((out / "brdf.json").read_text())
    ol = manifest["openlime"]
    assert ol["type"] == "brdf" and ol["colorspaces"] == {"kd": "srgb", "ks": "srgb"}

    def linear(name):
        c = st.read_image(out / ol["channels"][name], encoding="linear")
        return np.where(c < 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    fit = fitted / "fit"
    valid = read_map(fit, "valid.png")[..., 0] > 0
    albedo = read_map(fit, "albedo.exr")
    kd = linear("kd")
    assert np.abs(kd - np.clip(albedo, 0, 1))[valid].mean() < 0.01
    n = st.read_image(out / ol["channels"]["normals"], encoding="linear") * 2 - 1
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    assert np.degrees(np.arccos(np.clip((n * read_map(fit, "normals.exr")).sum(-1), -1, 1)))[valid].mean() < 2
    gloss = st.read_image(out / ol["channels"]["gloss"], encoding="linear")[..., 0]
    lo, hi = ol["alphaLimits"]
    min_g, max_g = 1 - hi ** 0.25, 1 - lo ** 0.25
    alpha = (1 - gloss * (max_g - min_g) - min_g) ** 4
    ps, pa = read_map(fit, "ps.exr")[..., 0], read_map(fit, "pa.exr")[..., 0]
    lobe = valid & (ps > 0)
    want_alpha, gain = ward_match(ps)
    assert np.median(np.abs(alpha / want_alpha - 1)[lobe]) < 0.05
    # where the fit measured no colour of its own for the highlight, the lobe is painted in the albedo's
    ks = linear("ks")[..., 1]
    plain = lobe & (gain * pa * albedo[..., 1] < 0.9) & (gain * pa * albedo[..., 1] > 0.05)
    assert plain.sum() > 100
    assert np.median(np.abs(ks[plain] / (gain * pa * albedo[..., 1])[plain] - 1)) < 0.1
    # our own lobe: the parameters back from their bytes and ranges
    import OpenImageIO as oiio

    packed = oiio.ImageBuf(str(out / manifest["lobe"]["file"])).get_pixels(oiio.FLOAT)      # (RGBA)
    lmin, lmax = np.array(manifest["lobe"]["min"]), np.array(manifest["lobe"]["max"])
    t = packed * (lmax - lmin) + lmin
    inside = lobe & (np.log10(ps) > lmin[1]) & (np.log10(ps) < lmax[1])
    assert np.median(np.abs(10 ** t[..., 1] / ps - 1)[inside]) < 0.02


def test_a_stepped_relief_integrates_with_its_flats_held_flat_by_the_robust_method(tmp_path, capsys):
    """Terraces with walls of about 73 degrees (synth.SteppedRelief): the Poisson surface bends the flats around
    the steps its normals get wrong; the robust integration keeps more of the error at the walls. Reported: each
    method's bending (RMS height error within each flat terrace, its own offset removed), the terraces' offsets
    (the steps' height errors) and the RMS error over the whole image, in mm and % of the depth."""
    from scipy import ndimage

    from dome.export.height import integrate_normals, pixel_pitch_mm
    from dome.fit.pipeline import fit_stack, read_map

    scene = synth.Scene(camera=synth.CameraModel(width=320, height=240), relief=synth.SteppedRelief())
    stack = synth.generate(tmp_path / "steps", scene, name="stepped relief")
    fit_stack(stack, tmp_path / "steps" / "fit")
    fit = tmp_path / "steps" / "fit"
    truth = st.read_image(stack.root / stack.truth["height_mm"], encoding="linear")[..., 0]
    pitch = pixel_pitch_mm(stack.camera)
    gy, gx = np.gradient(truth)
    terraces, n = ndimage.label(ndimage.binary_erosion(np.hypot(gx, gy) / pitch < 0.05, iterations=2))
    assert n == 4                                    # baseplate, disc, plateau, well
    depth = float(truth.max() - truth.min())
    normals, valid = read_map(fit, "normals.exr"), read_map(fit, "valid.png")[..., 0]

    def figures(z):
        e = z - truth
        offsets = np.array([e[terraces == i].mean() for i in range(1, n + 1)])
        bend = np.sqrt(np.mean(np.concatenate([(e[terraces == i] - offsets[i - 1]) ** 2 for i in range(1, n + 1)])))
        return float(bend), offsets - offsets[0], float(np.sqrt(((e - e.mean()) ** 2).mean()))
    res = {m: integrate_normals(normals, pitch, valid, method=m) for m in ("poisson", "robust")}
    with capsys.disabled():
        for m, z in res.items():
            bend, offsets, whole = figures(z)
            print(f"\nstepped relief ({depth:.2f} mm deep), {m}: flats bend {bend:.3f} mm ({100 * bend / depth:.1f} %), "
                  f"terrace offsets {', '.join(f'{o:+.3f}' for o in offsets)} mm, whole image {whole:.3f} mm "
                  f"({100 * whole / depth:.1f} %)")
    assert figures(res["robust"])[0] < 0.85 * figures(res["poisson"])[0]
    # and through the CLI, the method recorded
    r = _dome("export", tmp_path / "steps", "--format", "height", "--height-method", "robust",
              "--out", tmp_path / "h", "--quiet")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "h" / "height.json").read_text())["method"] == "robust"
    assert np.allclose(st.read_image(tmp_path / "h" / "height.tif", encoding="linear")[..., 0], res["robust"],
                       atol=1e-3)


def test_a_real_capture_s_fit_exports_its_brdf_maps_and_height(tmp_path):
    """item9 fitted (far light, no camera model: the height in pixels), then its BRDF maps decoded as OpenLIME's
    shader decodes them and its height map read back: the coin lies flat, its relief a few pixel pitches high."""
    from dome.fit.pipeline import read_map

    r = _dome("fit", ITEM9, "--out", tmp_path / "fit9", "--quiet", "--no-report", "--export", "brdf,height")
    assert r.returncode == 0, r.stderr
    fit, out = tmp_path / "fit9", tmp_path / "fit9" / "export"
    ol = json.loads((out / "brdf" / "brdf.json").read_text())["openlime"]
    c = st.read_image(out / "brdf" / ol["channels"]["kd"], encoding="linear")
    kd = np.where(c < 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    valid = read_map(fit, "valid.png")[..., 0] > 0
    assert np.abs(kd - np.clip(read_map(fit, "albedo.exr"), 0, 1))[valid].mean() < 0.01
    n = st.read_image(out / "brdf" / ol["channels"]["normals"], encoding="linear") * 2 - 1
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    assert np.degrees(np.arccos(np.clip((n * read_map(fit, "normals.exr")).sum(-1), -1, 1)))[valid].mean() < 2
    height = st.read_image(out / "height" / "height.tif", encoding="linear")[..., 0]
    info = json.loads((out / "height" / "height.json").read_text())
    assert info["camera"] is False and info["pixel_mm"] == 1.0 and np.isfinite(height).all()
    gy, gx = np.gradient(height)
    slope = np.degrees(np.arctan(np.hypot(gx, gy)))
    assert np.median(slope[valid]) < 15 and np.ptp(height) < 0.5 * max(height.shape)
    verts, faces = _read_ply(out / "height" / "height.ply")
    assert len(verts) == height.size and np.allclose(verts[:, 2], height.ravel(), atol=1e-5)
