"""Exports read by their real consumers: relight's own tools (../shared/tools/relight) open the image folder and the
dome file exactly as they would a lab's capture."""
import json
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
    """relight-cli's rendering of its built RTI under a light direction: linear (H, W, 3)."""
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
    assert _held_out_psnr(folder, 10, tmp_path / "e10") > 25


def test_the_dome_file_is_read_by_relight_as_our_lamps(relief, tmp_path):
    r = _dome("export", relief.root, "--format", "dome", "--out", tmp_path / "relief.dome")
    assert r.returncode == 0, r.stderr
    parsed = domeprobe(tmp_path / "relief.dome")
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
