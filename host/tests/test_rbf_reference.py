"""The relighting bench's RBF reference (fit/loo.py: rbf_relight) against relight itself: relight-cli's RBF
(its default basis, 9 PCA planes, sigma 0.125) built from our image folder without one image renders that
image's light as our reference does from the same images."""
import json

import numpy as np
import pytest
from relight_tools import run

from dome import stack as st
from dome.export.lpfolder import write_lp_folder
from dome.fit.loo import rbf_relight, rbf_weights
from dome.sim import synth


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("rbf")
    relief = synth.generate(root / "stack", synth.Scene(camera=synth.CameraModel(width=160, height=120)),
                            name="rbf relief")
    return write_lp_folder(relief, root / "lp")


def _psnr(a, b) -> float:
    return float(10 * np.log10(1.0 / np.mean((np.clip(a, 0, 1) - np.clip(b, 0, 1)) ** 2)))


def test_the_weights_are_relights_normalised_pruned_gaussians():
    d = np.array([[0, 0, 1], [np.sin(0.1), 0, np.cos(0.1)], [np.sin(1.0), 0, np.cos(1.0)]], float)
    w = rbf_weights(d, np.array([0.0, 0.0, 1.0]))
    g = np.exp(-np.sum((d - [0, 0, 1]) ** 2, axis=1) / 0.125 ** 2)
    assert w[2] == 0.0 and g[2] / g.sum() < 0.001           # (the far light falls under relight's 0.001)
    assert np.isclose(w.sum(), 1.0) and np.isclose(w[0] / w[1], g[0] / g[1])


@pytest.mark.parametrize("k", [5, 30])
def test_relight_cli_renders_a_left_out_light_as_the_reference_does(folder, tmp_path, k):
    names = sorted(p.name for p in folder.glob("*.jpg"))
    run("relight-cli", "-b", "rbf", "-p", "9", folder, tmp_path / "all")
    lights = np.array(json.loads((tmp_path / "all" / "info.json").read_text())["lights"], float).reshape(-1, 3)
    built = tmp_path / f"without{k}"
    run("relight-cli", "-b", "rbf", "-p", "9", "-E", k, folder, built)
    run("relight-cli", "-L", ":".join(f"{v:.6f}" for v in lights[k]), "-D", tmp_path / "r.png", built)
    theirs = st.read_image(tmp_path / "r.png")[..., :3]          # (relight writes linear values)
    # The same images as relight reads them (sRGB JPEGs made linear), lamp k left out.
    images = np.stack([st.read_image(folder / n) for n in names])
    keep = np.arange(len(names)) != k
    ours = rbf_relight(images[keep], lights[keep], lights[k], planes=9)
    other_sigma = rbf_relight(images[keep], lights[keep], lights[k], sigma=0.3, planes=9)
    p, p_other = _psnr(ours, theirs), _psnr(other_sigma, theirs)
    print(f"lamp {k}: ours against relight-cli {p:.1f} dB; with sigma 0.3 {p_other:.1f} dB")
    assert p > 38 and p > p_other + 5
    # Uncompressed it is near (the same blend), and farther than with relight's 9 planes: its compression mirrored.
    uncompressed = _psnr(rbf_relight(images[keep], lights[keep], lights[k]), theirs)
    assert 25 < uncompressed < p - 5


def test_the_rim_of_the_lights_hull_is_the_lowest_ring():
    from dome.fit.loo import hull_rim
    az = np.radians(np.arange(0, 360, 30))
    rings = [np.stack([np.cos(el) * np.cos(az + el), np.cos(el) * np.sin(az + el), np.full_like(az, np.sin(el))], 1)
             for el in np.radians([10.0, 40.0, 70.0])]
    dirs = np.concatenate(rings)
    assert hull_rim(dirs) == set(range(12))
