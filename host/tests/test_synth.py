"""The synthetic-stack generator: deterministic, its ground truth consistent with its images."""

import numpy as np

from dome import stack as st
from dome.sim import synth


def small(**kw):
    kw.setdefault("camera", synth.CameraModel(width=96, height=72))
    return synth.Scene(**kw)


def falloff_corrected(s, truth_pos, pts):
    """(N, H, W, 3) images divided by (R/d)^2, and (N, H, W, 3) unit light vectors, from the true positions."""
    imgs, lights = [], []
    for i, im in enumerate(s.images):
        to = truth_pos[im.lamp] - pts
        d = np.linalg.norm(to, axis=-1)
        lights.append(to / d[..., None])
        imgs.append(s.read(i) / ((520.0 / d) ** 2)[..., None])
    return np.array(imgs), np.array(lights)


def test_deterministic_from_seed(tmp_path):
    a = synth.generate(tmp_path / "a", small(seed=5))
    b = synth.generate(tmp_path / "b", small(seed=5))
    c = synth.generate(tmp_path / "c", small(seed=6))
    assert [i.sha256 for i in a.images] == [i.sha256 for i in b.images]
    assert [i.sha256 for i in a.images] != [i.sha256 for i in c.images]


def test_dome_geometry_and_truth_files(tmp_path):
    s = synth.generate(tmp_path / "s", small(lamp_jitter_mm=10.0))
    assert len(s.images) == 64 and s.camera["fx"] > 0
    pos = s.positions_mm()
    el = np.degrees(np.arcsin(pos[:, 2] / np.linalg.norm(pos, axis=1)))
    assert el.min() < 10 and np.isclose(el, 45, atol=0.01).sum() >= 1
    assert np.allclose(np.linalg.norm(pos, axis=1), 520)
    true = np.array(s.truth["lamp_positions_mm"])
    assert 0 < np.abs(true - pos).max() <= 10  # the truth differs from the nominal geometry, within 10 mm
    n = st.read_image(s.root / s.truth["normals"], "linear")
    assert np.allclose(np.linalg.norm(n, axis=-1), 1, atol=1e-5)
    mask = st.read_image(s.root / s.truth["mask"], "linear")[..., 0] > 0.5
    assert 0.2 < mask.mean() < 0.9


def test_lambertian_truth_recovered_by_near_light_least_squares(tmp_path):
    s = synth.generate(tmp_path / "s", small(lobe=synth.Lobe(kind="none"), cast_shadows=False, noise=False))
    pts = st.read_image(s.root / s.truth["points_mm"], "linear")
    n_true = st.read_image(s.root / s.truth["normals"], "linear")
    albedo = st.read_image(s.root / s.truth["albedo"], "linear")
    imgs, lights = falloff_corrected(s, np.array(s.truth["lamp_positions_mm"]), pts)
    mono = imgs.mean(axis=-1)
    lit = np.einsum("nhwk,hwk->nhw", lights, n_true) > 0.05  # use lights that see the point
    w = lit.astype(float)
    a = np.einsum("nhw,nhwi,nhwj->hwij", w, lights, lights)
    b = np.einsum("nhw,nhwi,nhw->hwi", w, lights, mono)
    g = np.linalg.solve(a, b[..., None])[..., 0]
    rho = np.linalg.norm(g, axis=-1)
    n_est = g / rho[..., None]
    err = np.degrees(np.arccos(np.clip(np.einsum("hwk,hwk->hw", n_est, n_true), -1, 1)))
    assert np.median(err) < 0.2 and np.percentile(err, 99) < 1.0
    assert np.allclose(rho, albedo.mean(axis=-1), rtol=0.01, atol=2e-4)


def test_rendered_quotient_is_the_lobe_model(tmp_path):
    lobe = synth.Lobe(kind="lorentzian", pa=25.0, ps=7.0, fa=-0.003, fs=1.0)
    s = synth.generate(tmp_path / "s", small(lobe=lobe, cast_shadows=False, noise=False, exposure=0.25))
    pts = st.read_image(s.root / s.truth["points_mm"], "linear")
    n = st.read_image(s.root / s.truth["normals"], "linear")
    albedo = st.read_image(s.root / s.truth["albedo"], "linear").mean(axis=-1)
    mask = st.read_image(s.root / s.truth["mask"], "linear")[..., 0] > 0.5
    imgs, lights = falloff_corrected(s, np.array(s.truth["lamp_positions_mm"]), pts)
    view = np.array([0, 0, 560.0]) - pts
    view /= np.linalg.norm(view, axis=-1, keepdims=True)
    mirror = 2 * np.einsum("hwk,hwk->hw", n, view)[..., None] * n - view
    checked = 0
    for k in range(64):
        ndl = np.einsum("hwk,hwk->hw", lights[k], n)
        w = np.degrees(np.arccos(np.clip(np.einsum("hwk,hwk->hw", mirror, lights[k]), -1, 1)))
        ok = mask & (ndl > 0.2) & (imgs[k].max(axis=-1) < 0.999 * 0.25 * (520 / 560) ** 2 * 4)
        if not ok.any():
            continue
        q = imgs[k].mean(axis=-1)[ok] / (0.25 * albedo[ok] * ndl[ok])
        assert np.allclose(q, synth.lobe_quotient(w[ok], lobe), rtol=2e-3, atol=2e-3)
        checked += ok.sum()
    assert checked > 1000


def test_cast_and_attached_shadows(tmp_path):
    s = synth.generate(tmp_path / "s", small(noise=False))
    pts = st.read_image(s.root / s.truth["points_mm"], "linear")
    n = st.read_image(s.root / s.truth["normals"], "linear")
    mask = st.read_image(s.root / s.truth["mask"], "linear")[..., 0] > 0.5
    true = np.array(s.truth["lamp_positions_mm"])
    to = true[0] - pts
    l0 = to / np.linalg.norm(to, axis=-1, keepdims=True)
    facing = np.einsum("hwk,hwk->hw", l0, n) > 0.1
    dark = s.read(0).max(axis=-1) == 0
    assert (mask & facing & dark).sum() > 20  # lit side, yet black: cast by the rim or the boss
    flat = synth.generate(tmp_path / "f", small(noise=False, cast_shadows=False))
    assert (mask & facing & (flat.read(0).max(axis=-1) == 0)).sum() == 0


def test_spheres_show_glints_and_are_not_object(tmp_path):
    sc = small(spheres=[(-30.0, -22.0, 12.7)], camera=synth.CameraModel(width=200, height=150), noise=False)
    s = synth.generate(tmp_path / "s", sc)
    mask = st.read_image(s.root / s.truth["mask"], "linear")[..., 0] > 0.5
    assert s.truth["spheres"][0]["radius_mm"] == 12.7
    brightest = [np.unravel_index(np.argmax(s.read(k).mean(axis=-1) * ~mask), mask.shape) for k in (10, 40, 62)]
    assert len(set(brightest)) == 3  # the glint moves with the lamp


def test_a_moved_camera_renders_the_still_frame_displaced(tmp_path):
    """render_moved at no motion and one sample a pixel is generate's frame; a whole pixel right and one down is
    that frame displaced (x right, y down: the scene stands further right and lower in the image); and the
    pixel-integrated rendering of half a pixel lies between the two whole-pixel positions."""
    sc = small(seed=3, noise=False, lamp_jitter_mm=2.0, intensity_spread=0.1)
    s = synth.generate(tmp_path / "s", sc)
    k = 37
    still = synth.render_moved(sc, k, 0.0, 0.0, supersample=1)
    assert np.abs(still - s.read(s.lamp_indices.index(k))).max() < 2 / 65535
    moved = synth.render_moved(sc, k, 1.0, 1.0, supersample=1)
    assert np.abs(moved[5:-5, 5:-5] - still[4:-6, 4:-6]).max() < 1e-5
    assert np.abs(moved[5:-5, 5:-5] - still[5:-5, 5:-5]).max() > 0.01
    dense = synth.render_moved(sc, k, 0.0, 0.0, supersample=4)
    half = synth.render_moved(sc, k, 0.5, 0.0, supersample=4)
    plain = np.abs(half - dense)[8:-8, 8:-8].mean()
    assert 0 < plain < np.abs(np.roll(dense, 1, axis=1) - dense)[8:-8, 8:-8].mean()
