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
    from dome.export.ptm import fit_ptm, write_ptm

    ptm = fit_ptm(relief)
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
    from dome.export.ptm import fit_ptm

    r = _dome("export", ITEM9, "--format", "ptm", "--out", tmp_path / "item9.ptm", "--quiet")
    assert r.returncode == 0, r.stderr
    stack = st.open_stack(ITEM9)
    ptm, dirs = fit_ptm(stack), export_directions(stack)
    run("relight-cli", tmp_path / "item9.ptm", tmp_path / "converted", signals_ok=("SIGFPE",))
    for k in (0, 20, 40):
        mine = ptm.render(dirs[k])
        assert _psnr(_decode_ptm(tmp_path / "item9.ptm", dirs[k]), mine) >= 35
        assert _psnr(_rendered(tmp_path / "converted", dirs[k], tmp_path / f"p{k}.png"), mine) >= 35, k


def test_relight_s_web_format_renders_in_relight_as_our_fit_does(relief, tmp_path):
    from dome.export.lpfolder import export_directions
    from dome.export.ptm import fit_ptm
    from dome.fit.pipeline import fit_stack

    session = tmp_path / "relief"
    shutil.copytree(relief.root, session)
    fit_stack(session, session / "fit")                                 # (normals.jpg comes from the fit)
    r = _dome("export", session, "--format", "relight", "--out", tmp_path / "web", "--quiet")
    assert r.returncode == 0, r.stderr
    web = tmp_path / "web"
    info = json.loads((web / "info.json").read_text())
    assert (info["type"], info["colorspace"], info["nplanes"]) == ("ptm", "lrgb", 9)
    assert sorted(p.name for p in web.glob("*.jpg")) == ["normals.jpg", "plane_0.jpg", "plane_1.jpg", "plane_2.jpg"]
    ptm, dirs = fit_ptm(relief), export_directions(relief)
    for k in (3, 27, 44):
        assert _psnr(_rendered(web, dirs[k], tmp_path / f"w{k}.png"), ptm.render(dirs[k])) >= 35, k
    normals = st.read_image(web / "normals.jpg", encoding="linear") * 2 - 1
    fitted = st.read_image(session / "fit" / "normals.exr", encoding="linear")
    assert np.abs(normals - fitted).mean() < 0.02
