"""The DiLiGenT benchmark's folder layout read as a stack (dome.diligent, stack.open_stack), fitted by `dome fit`
and scored with --score-against, on a folder this test writes in that layout: a shiny sphere under far lights of
unequal intensity, rendered here with a Blinn-Phong lobe (a reflectance the fit does not assume)."""
import subprocess
import sys

import numpy as np
import pytest

from dome import stack as st

SIZE, RADIUS, LAMPS = 64, 28.0, 30


def _write_diligent(folder, rng, intensities_file=True):
    """Render into `folder` as DiLiGenT lays an object out; returns the true normals (H, W, 3) and mask."""
    folder.mkdir()
    r, c = np.mgrid[0:SIZE, 0:SIZE]
    x, y = (c + 0.5 - SIZE / 2) / RADIUS, -(r + 0.5 - SIZE / 2) / RADIUS       # y up: the image's top
    inside = x * x + y * y < 0.97
    n = np.stack([x, y, np.sqrt(np.clip(1 - x * x - y * y, 0, 1))], axis=-1) * inside[..., None]
    az, el = rng.uniform(0, 2 * np.pi, LAMPS), np.radians(rng.uniform(25, 80, LAMPS))
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    gains = rng.uniform(0.6, 1.4, (LAMPS, 3))
    albedo = np.array([0.55, 0.45, 0.35])
    names = []
    for k in range(LAMPS):
        h = dirs[k] + [0, 0, 1.0]
        h /= np.linalg.norm(h)
        shade = albedo * np.clip(n @ dirs[k], 0, None)[..., None] + 0.25 * np.clip(n @ h, 0, None)[..., None] ** 40
        img = np.clip(shade * gains[k] * 0.8 * inside[..., None], 0, 1).astype(np.float32)
        names.append(f"{k + 1:03d}.png")
        st.write_image(folder / names[-1], img, "uint16")
    (folder / "filenames.txt").write_text("\n".join(names) + "\n")
    np.savetxt(folder / "light_directions.txt", dirs, fmt="%.6f")
    np.savetxt(folder / "light_intensities.txt", gains if intensities_file else np.ones_like(gains), fmt="%.6f")
    st.write_image(folder / "mask.png", np.repeat(inside[..., None].astype(np.float32), 3, axis=2), "uint8")
    np.savetxt(folder / "Normal_gt.txt", n.reshape(-1, 3), fmt="%.6f")
    return n, inside


def test_a_diligent_folder_opens_as_a_far_light_stack_with_its_gains_mask_and_truth(tmp_path):
    n, inside = _write_diligent(tmp_path / "ballPNG", np.random.default_rng(3))
    s = st.open_stack(tmp_path / "ballPNG")
    assert s.source == "diligent" and len(s.images) == LAMPS and s.encoding == "linear"
    assert s.positions_mm() is None and s.mask == "mask.png"
    assert s.truth == {"mask": "mask.png", "normals": "Normal_gt.txt"}
    d = np.loadtxt(tmp_path / "ballPNG" / "light_directions.txt")
    assert np.allclose(s.directions(), d / np.linalg.norm(d, axis=1, keepdims=True), atol=1e-6)
    assert s.read(0).shape == (SIZE, SIZE, 3) and s.read(0).max() <= 1.0


def test_dome_fit_scores_a_diligent_object_against_its_ground_truth(tmp_path):
    """The fit of the written folder, scored against the folder (its Normal_gt.txt) and against the same truth as a
    PNG, agree and are small; with the light intensities left out (all ones) it is worse: they are used."""
    rng = np.random.default_rng(5)
    _write_diligent(tmp_path / "ball", rng)
    r = subprocess.run([sys.executable, "-m", "dome.cli", "fit", str(tmp_path / "ball"), "--out", str(tmp_path / "fit"),
                        "--export", "none", "--no-report", "--quiet", "--score-against", str(tmp_path / "ball")],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    line = next(ln for ln in r.stdout.splitlines() if ln.startswith("against "))
    mean = float(line.split("mean angular error ")[1].split("°")[0])
    assert mean < 2.0, line
    from dome.fit.report import angular_error_deg, read_normals
    from dome.fit.pipeline import read_map

    truth = read_normals(tmp_path / "ball" / "Normal_gt.txt", (SIZE, SIZE))
    inside = st.read_image(tmp_path / "ball" / "mask.png")[..., 0] > 0.5
    valid = read_map(tmp_path / "fit", "valid.png")[..., 0] > 0.5
    assert not valid[~inside].any()                                  # the folder's mask was the fit's
    ours = angular_error_deg(read_map(tmp_path / "fit", "normals.exr"), truth)[inside & valid].mean()
    assert ours == pytest.approx(mean, abs=0.01)
    st.write_image(tmp_path / "gt.png", ((truth + 1) / 2).astype(np.float32), "uint16")
    r = subprocess.run([sys.executable, "-m", "dome.cli", "fit", str(tmp_path / "ball"), "--out", str(tmp_path / "f2"),
                        "--export", "none", "--no-report", "--quiet", "--score-against", str(tmp_path / "gt.png")],
                       capture_output=True, text=True, timeout=600)
    png = float(r.stdout.split("mean angular error ")[1].split("°")[0])
    assert r.returncode == 0 and png == pytest.approx(mean, abs=0.05), r.stdout + r.stderr
    rng = np.random.default_rng(5)
    _write_diligent(tmp_path / "flat", rng, intensities_file=False)
    r = subprocess.run([sys.executable, "-m", "dome.cli", "fit", str(tmp_path / "flat"), "--out", str(tmp_path / "f3"),
                        "--export", "none", "--no-report", "--quiet", "--score-against", str(tmp_path / "flat")],
                       capture_output=True, text=True, timeout=600)
    assert float(r.stdout.split("mean angular error ")[1].split("°")[0]) > mean + 1.0, r.stdout


def test_a_broken_diligent_folder_is_refused_naming_the_file(tmp_path):
    _write_diligent(tmp_path / "b", np.random.default_rng(1))
    d = np.loadtxt(tmp_path / "b" / "light_directions.txt")
    np.savetxt(tmp_path / "b" / "light_directions.txt", d[:-1])
    with pytest.raises(st.StackError, match=r"light_directions.txt: 29 rows of 3 numbers; filenames.txt lists 30"):
        st.open_stack(tmp_path / "b")
    np.savetxt(tmp_path / "b" / "light_directions.txt", d)
    (tmp_path / "b" / "007.png").unlink()
    with pytest.raises(st.StackError, match=r"filenames.txt: 1 image\(s\) missing, the first 007.png"):
        st.open_stack(tmp_path / "b")
    r = subprocess.run([sys.executable, "-m", "dome.cli", "fit", str(tmp_path / "b"), "--out", str(tmp_path / "f")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "007.png" in r.stderr
