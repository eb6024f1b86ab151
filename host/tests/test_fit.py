"""The photometric fit on synthetic stacks with ground truth (metallic relief, gold and silver, near light, cast
and attached shadows, noise, two lobe shapes) and on the real captures; bad input; relighting, flyover, batch."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dome import stack as st
from dome.fit import FitError, FitParams, fit_stack, read_map
from dome.fit.report import angular_error_deg, truth_errors, write_report
from dome.paths import realrti_stacks
from dome.sim import synth

REAL = realrti_stacks()


def _scene(lobe: str, seed: int) -> synth.Scene:
    return synth.Scene(camera=synth.CameraModel(width=160, height=120, field_mm=64.0), lobe=synth.Lobe(kind=lobe),
                       seed=seed)


@pytest.fixture(scope="module")
def stacks(tmp_path_factory):
    root = tmp_path_factory.mktemp("fitstacks")
    return {k: synth.generate(root / k, _scene(k, seed), name=k) for k, seed in (("lorentzian", 3), ("ggx", 4))}


@pytest.fixture(scope="module")
def fits(stacks, tmp_path_factory):
    root = tmp_path_factory.mktemp("fits")
    out = {}
    for k, s in stacks.items():
        fit_stack(s, root / k)
        out[k] = root / k
    return out


def _errors(stack: st.Stack, fit_dir: Path, region: str):
    tn = st.read_image(stack.root / stack.truth["normals"])
    mask = st.read_image(stack.root / stack.truth["mask"])[..., 0] > 0.5
    pts = st.read_image(stack.root / stack.truth["points_mm"])
    r = np.hypot(pts[..., 0], pts[..., 1])
    inner = stack.truth["scene"]["relief"]["inner_radius_mm"]
    sel = mask & ((r < inner) if region == "silver" else (r >= inner))
    e = angular_error_deg(read_map(fit_dir, "normals.exr"), tn)[sel]
    e_ls = angular_error_deg(read_map(fit_dir, "normals_ls.exr"), tn)[sel]
    return e.mean(), e_ls.mean()


@pytest.mark.parametrize("lobe", ["lorentzian", "ggx"])
@pytest.mark.parametrize("region", ["silver", "gold"])
def test_normals_within_1_5_degrees_and_3x_better_than_least_squares(stacks, fits, lobe, region):
    err, err_ls = _errors(stacks[lobe], fits[lobe], region)
    assert err <= 1.5, f"{lobe}/{region}: mean angular error {err:.2f} deg"
    assert err_ls >= 3 * err, f"{lobe}/{region}: least squares {err_ls:.2f} deg vs fit {err:.2f} deg"


def test_the_papers_fixed_band_is_kept_as_an_option_and_is_worse_on_dark_glossy_metal(stacks, tmp_path):
    fit_stack(stacks["lorentzian"], tmp_path / "cum", FitParams(selection="cumulative"))
    err_cum, _ = _errors(stacks["lorentzian"], tmp_path / "cum", "silver")
    m = json.loads((tmp_path / "cum" / "fit.json").read_text())
    assert m["params"]["selection"] == "cumulative"
    assert err_cum > 1.5          # the observation: the fixed band lands in the specular tail


def test_lorentzian_lobe_parameters_are_recovered(stacks, fits):
    lobe = stacks["lorentzian"].truth["lobe"]
    mask = st.read_image(stacks["lorentzian"].root / "truth/mask.png")[..., 0] > 0.5
    med = {k: float(np.nanmedian(read_map(fits["lorentzian"], f"{k}.exr")[..., 0][mask])) for k in ("pa", "ps", "fa", "fs")}
    assert abs(med["ps"] - lobe["ps"]) / lobe["ps"] < 0.2, med
    assert abs(med["pa"] - lobe["pa"]) / lobe["pa"] < 0.3, med
    assert abs(med["fs"] - lobe["fs"]) < 0.15, med
    assert abs(med["fa"] - lobe["fa"]) < 0.002, med


def test_albedo_and_specular_colour_tell_gold_from_silver(stacks, fits):
    s = stacks["lorentzian"]
    pts = st.read_image(s.root / "truth/points.exr")
    mask = st.read_image(s.root / "truth/mask.png")[..., 0] > 0.5
    r = np.hypot(pts[..., 0], pts[..., 1])
    gold, silver = mask & (r > 18) & (r < 24), mask & (r < 12)
    alb = read_map(fits["lorentzian"], "albedo.exr")
    truth = st.read_image(s.root / "truth/albedo.exr")
    rel = np.median(np.abs(alb[gold | silver] - truth[gold | silver]) / truth[gold | silver])
    assert rel < 0.15, f"albedo off by {rel:.0%}"
    sc = read_map(fits["lorentzian"], "specular_colour.exr")
    chroma = lambda x: np.median(x[..., 2] / np.maximum(x[..., 0], 1e-9))
    assert chroma(sc[gold]) < 0.6 < 0.9 < chroma(sc[silver])      # gold's specular is yellow, silver's neutral


def test_kernel_cumulative_band_matches_the_numpy_reference(stacks, tmp_path):
    from dome.fit.geometry import light_geometry
    from dome.fit.reference import bounded_regression, light_vectors

    s = stacks["ggx"]
    fit_stack(s, tmp_path / "c", FitParams(selection="cumulative", min_samples=3, lobe_refine=0))
    pix = np.stack([s.read(i) for i in range(len(s.images))], axis=2)
    geom = light_geometry(s)
    L, fall = light_vectors(pix.shape[:2], geom)
    n_ref, _ = bounded_regression(pix, L, fall)
    e = angular_error_deg(read_map(tmp_path / "c", "normals.exr"), n_ref)
    # (the two differ only where a sample's cumulative value sits on a band edge within float rounding)
    assert np.median(e) < 0.01 and np.mean(e < 0.1) > 0.97, f"only {np.mean(e < 0.1):.1%} of pixels agree"


def test_the_rank_bands_walk_from_a_guess_finds_the_exact_order_statistic():
    from dome.fit.kernels.selection import order_statistic

    rng = np.random.default_rng(7)
    for trial in range(3000):
        n = int(rng.integers(3, 70))
        # ties (integer values) on half the trials, the unlit samples as +inf, guesses near and far
        a = rng.integers(1, 30, n).astype(float) if trial % 2 else rng.random(n) + 0.01
        a[rng.random(n) < 0.2] = np.inf
        finite = np.sort(a[np.isfinite(a)])
        if finite.size == 0:
            continue
        r = int(rng.integers(0, finite.size))
        guess = abs(rng.choice(finite) + rng.normal() * (0.05 if trial % 3 else 5.0))
        got = order_statistic(a.view(np.int64), n, r, np.array([guess]).view(np.int64)[0])
        assert np.array([got]).view(np.float64)[0] == finite[r], (a, r, guess)


def test_pooled_3x3_mode_runs_and_stays_close(stacks, tmp_path):
    fit_stack(stacks["lorentzian"], tmp_path / "p", FitParams(pool=3))
    err, _ = _errors(stacks["lorentzian"], tmp_path / "p", "silver")
    assert err < 1.5


def test_peak_memory_is_bounded_by_the_strip_not_the_image(stacks, tmp_path):
    # Tiny strips give the same maps: the fit does not depend on holding the stack in memory.
    # (2048 pixels: 12 rows of 160 per strip, the last strip 12 of 120 rows; every map, each its own channel block)
    from dome.fit.pipeline import MAPS

    fit_stack(stacks["ggx"], tmp_path / "small", FitParams(strip_pixels=2048))
    fit_stack(stacks["ggx"], tmp_path / "big", FitParams(strip_pixels=1 << 20))
    for name, _, channels in MAPS:
        a, b = read_map(tmp_path / "small", name), read_map(tmp_path / "big", name)
        assert a.shape == (120, 160, len(channels)), name
        assert np.allclose(a, b, atol=1e-5, equal_nan=True), name
    assert np.array_equal(read_map(tmp_path / "small", "valid.png"), read_map(tmp_path / "big", "valid.png"))


def test_16_bit_strips_read_as_stored_scale_to_the_same_linear_values(stacks):
    from dome.fit.strips import StripReader

    s = stacks["ggx"]
    native, plain = StripReader(s, native=True), StripReader(s)
    try:
        assert native.native and native.dtype == np.uint16 and not plain.native
        for y0, y1 in ((0, 40), (39, 120)):          # (the second overlaps: served partly from the kept rows)
            a = native.read(y0, y1).astype(np.float64) * native.pixel_scale[:, None, None, None]
            b = plain.read(y0, y1)
            assert a.shape == b.shape == (len(s.images), y1 - y0, 160, 3)
            assert np.allclose(a, b, rtol=1e-6, atol=1e-7) and a.max() > 0.05
    finally:
        native.close(), plain.close()


def test_clipping_is_judged_on_the_stored_values_not_after_the_exposure_is_divided_out(stacks, tmp_path):
    # Lamp 5's image blown out (full scale everywhere) and taken at twice the exposure: divided out, its values are
    # 0.5, but the camera clipped them: no pixel may use that lamp (with "all", every unclipped sample is used).
    root = _copy(stacks["ggx"], tmp_path / "s")
    img = st.read_image(root / "images/lamp05.tif")
    st.write_image(root / "images/lamp05.tif", np.ones_like(img), "uint16")
    m = json.loads((root / "stack.json").read_text())
    for e in m["images"]:
        e.pop("sha256", None)
        if e["lamp"] == 5:
            e["exposure"] = 2.0
    (root / "stack.json").write_text(json.dumps(m))
    fit_stack(root, tmp_path / "f", FitParams(selection="all", lobe_refine=0))
    fit_stack(stacks["ggx"], tmp_path / "ref", FitParams(selection="all", lobe_refine=0))
    used, ref = read_map(tmp_path / "f", "samples.exr")[..., 0], read_map(tmp_path / "ref", "samples.exr")[..., 0]
    valid = read_map(tmp_path / "f", "valid.png")[..., 0] > 0
    assert valid.mean() > 0.5 and np.all(used[valid] <= ref[valid] - 1)


def test_a_full_disk_while_writing_maps_is_an_error_and_leaves_no_map(stacks, tmp_path):
    # The maps are written by a thread of their own while the next strip is fitted: a write that fails there (a
    # full disk: this map's temporary file is /dev/full) must end the fit with the reason, and discard every map.
    from dome.atomic import temp_path

    out = tmp_path / "out"
    out.mkdir()
    temp_path(out / "normals.exr").symlink_to("/dev/full")
    with pytest.raises(FitError, match=r"normals\.exr.*(disk full|No space)"):
        fit_stack(stacks["ggx"], out, FitParams(strip_pixels=2048))
    assert sorted(p.name for p in out.iterdir()) == []


# ---------------------------------------------------------------------------------------------- bad input
def _copy(stack: st.Stack, dst: Path) -> Path:
    shutil.copytree(stack.root, dst)
    return dst


def test_images_of_different_sizes_are_refused_by_name(stacks, tmp_path):
    root = _copy(stacks["ggx"], tmp_path / "s")
    img = st.read_image(root / "images/lamp07.tif")
    st.write_image(root / "images/lamp07.tif", img[:-2], "uint16")
    with pytest.raises(FitError, match="lamp07.tif is 160x118"):
        fit_stack(st.open_stack(root), tmp_path / "out")
    assert not (tmp_path / "out" / "normals.exr").exists()   # nothing half-written


def test_a_mask_that_excludes_everything_is_an_error(stacks, tmp_path):
    st.write_image(tmp_path / "m.png", np.zeros((120, 160, 1)), "uint8")
    with pytest.raises(FitError, match="excludes every pixel"):
        fit_stack(stacks["ggx"], tmp_path / "out", mask=tmp_path / "m.png")


def test_mask_nan_and_dark_pixels_are_masked_not_garbage(stacks, tmp_path):
    root = _copy(stacks["ggx"], tmp_path / "s")
    for k in range(64):       # a black corner in every image (an all-dark pixel block)
        p = root / f"images/lamp{k:02d}.tif"
        img = st.read_image(p)
        img[:10, :10] = 0
        st.write_image(p, img, "uint16")
    exr = tmp_path / "nan.exr"
    img = st.read_image(root / "images/lamp00.tif")
    img[50:60, 50:60] = np.nan
    st.write_image(exr, img, "float")
    s = st.open_stack(root)
    s.images[0].file = str(exr)                         # one image with NaNs
    mask = np.ones((120, 160), np.uint8)
    mask[:, 150:] = 0
    fit_stack(s, tmp_path / "out", mask=mask)
    valid = read_map(tmp_path / "out", "valid.png")[..., 0]
    n = read_map(tmp_path / "out", "normals.exr")
    assert valid[:10, :10].max() == 0 and valid[:, 150:].max() == 0
    assert np.all(np.isfinite(n))
    assert valid[50:60, 50:60].min() == 1                # NaN samples dropped; the other 63 lamps fit it
    e = angular_error_deg(n, st.read_image(root / "truth/normals.exr"))[50:60, 50:60]
    assert e.mean() < 5


def test_too_few_lamps_and_count_mismatch(stacks, tmp_path):
    with pytest.raises(FitError, match="at least 6 lamps"):
        fit_stack(stacks["ggx"], tmp_path / "o", exclude=list(range(60)))
    root = _copy(stacks["ggx"], tmp_path / "s")
    m = json.loads((root / "stack.json").read_text())
    m["images"] = m["images"][:-1] + [dict(m["images"][-1], lamp=99)]
    (root / "stack.json").write_text(json.dumps(m))
    with pytest.raises(Exception, match="99"):
        fit_stack(st.open_stack(root), tmp_path / "o2")


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="selection"):
        FitParams(selection="magic").validate()
    with pytest.raises(ValueError, match="unknown fit parameter"):
        FitParams.from_dict({"band_low": 0.1})
    with pytest.raises(ValueError, match="band"):
        FitParams(band_lo=0.3, band_hi=0.2).validate()
    with pytest.raises(ValueError, match="converge_deg"):
        FitParams(converge_deg=-1).validate()
    with pytest.raises(ValueError, match="lm_damping"):
        FitParams(lm_damping=0.0).validate()


# ---------------------------------------------------------------------------------------------- real data, CLI
def test_dome_fit_on_a_real_lp_folder_writes_the_maps(tmp_path):
    assert (REAL / "item9" / "dirs.lp").exists(), f"the real captures are expected in {REAL}"
    out = tmp_path / "fit9"
    r = subprocess.run([sys.executable, "-m", "dome.cli", "fit", str(REAL / "item9"), "--out", str(out), "--quiet"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    n = read_map(out, "normals.exr")
    valid = read_map(out, "valid.png")[..., 0] > 0.5
    assert n.shape == (289, 279, 3) and valid.mean() > 0.95
    assert np.allclose(np.linalg.norm(n[valid], axis=1), 1, atol=1e-4)
    assert np.median(n[valid][:, 2]) > 0.8          # a coin lying flat faces the camera
    for f in ("albedo.exr", "pa.exr", "ps.exr", "fa.exr", "fs.exr", "specular_normal.exr", "index.html",
              "normals.png", "plot_quotient.png"):
        assert (out / f).exists(), f
    m = json.loads((out / "fit.json").read_text())
    assert m["geometry"]["near"] is False and m["encoding"] == "srgb"
    # and its default exports: the image folder beside the fit; no dome file, the .lp having directions only
    lp = out / "export" / "lp"
    assert str(lp) in r.stdout.splitlines() and len(list(lp.glob("*.jpg"))) == 48 and (lp / "dirs.lp").exists()
    assert "export dome skipped" in r.stderr and "directions only" in r.stderr
    assert not (out / "export" / "dome").exists()


def test_dome_fit_error_is_plain(tmp_path):
    r = subprocess.run([sys.executable, "-m", "dome.cli", "fit", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "is not a folder" in r.stderr


# ---------------------------------------------------------------------------------------------- relight etc.
def test_leave_one_out_relighting_beats_ptm_and_hsh_on_synthetic_metal(stacks):
    from dome.fit.loo import leave_one_out
    rows = leave_one_out(stacks["lorentzian"], [20, 45])
    for r in rows:
        assert r["model_psnr"] > 24, r
        assert r["model_psnr"] > r["ptm_psnr"] + 3 and r["model_psnr"] > r["hsh_psnr"] + 3, r
        assert r["model_ssim"] > r["ptm_ssim"], r
        assert r["model_psnr"] > r["rbf_psnr"] + 3 and r["model_psnr"] > r["rbf9_psnr"] + 3, r   # (relight's RBF)
    assert not any(r["rim"] for r in rows)          # (lamps 20 and 45: inside the lights' hull)


def test_relight_several_lights_add_up(fits):
    from dome.fit.relight import load_maps, parse_lights, relight
    maps = load_maps(fits["lorentzian"])
    l1, _ = parse_lights(["30,40"])
    l2, _ = parse_lights(["200,65"])
    both, _ = parse_lights(["30,40", "200,65"])
    a, b, ab = relight(maps, l1), relight(maps, l2), relight(maps, both)
    assert np.abs(a + b - ab).max() < 1e-3 * ab.max()
    assert a.mean() > 0 and not np.allclose(a, b)
    with pytest.raises(FitError):
        parse_lights(["30"])


def test_relight_from_a_position_goes_through_the_camera_models_rays(fits):
    """A lamp position relights each pixel from its own surface point: through the pinhole when the camera has no
    distortion, through the full model (distortion, tilt) when it has; checked against Eq. 3 in numpy."""
    import copy

    from dome.fit.geometry import LightGeometry
    from dome.fit.kernels.relighting import SPECULAR_COLOUR_MIN
    from dome.fit.relight import load_maps, relight

    base = load_maps(fits["lorentzian"])
    lamp = np.array([[150.0, -80.0, 380.0]])
    plain = relight(base, lamp, near=True, shadows=False)
    maps = load_maps(fits["lorentzian"])
    maps.manifest = copy.deepcopy(maps.manifest)
    c, t = np.cos(np.radians(4)), np.sin(np.radians(4))
    tilt = np.array([[1, 0, 0], [0, c, -t], [0, t, c]]) @ np.diag([1.0, -1.0, -1.0])
    cam = dict(maps.manifest["geometry"]["camera"], distortion=[-0.2, 0.05, 0.002, -0.001, 0], rotation=tilt.tolist())
    maps.manifest["geometry"]["camera"] = cam
    modelled = relight(maps, lamp, near=True, shadows=False)      # (Eq. 3 alone: the shadows are tested below)
    assert maps._points is not None and maps._points.shape == (120, 160, 3)
    g = maps.manifest["geometry"]
    geom = LightGeometry(True, lamp, cam, g["surface_height_mm"], g["reference_mm"])
    pts = geom.surface_points(0, 120, 160)
    # Eq. 3 by hand at a spread of pixels, from their model points
    rows, cols = np.mgrid[5:120:23, 7:160:29]
    for r, cc in zip(rows.ravel(), cols.ravel()):
        p = pts[r, cc]
        d = lamp[0] - p
        dist = np.linalg.norm(d)
        l = d / dist
        n, a, s = maps.normal[r, cc], maps.albedo[r, cc], maps.specular_colour[r, cc]
        pa, ps, fa, fs = maps.lobe[r, cc]
        ln = float(l @ n)
        if not (ln > 0 and np.all(np.isfinite([pa, ps]))):
            continue
        w = np.degrees(np.arccos(np.clip(l @ maps.axis[r, cc], -1, 1)))
        f1 = pa / (1 + (w / ps) ** 2) + fa * w + fs - 1
        wm = np.array([0.2126, 0.7152, 0.0722])
        if not wm @ s > SPECULAR_COLOUR_MIN * (wm @ a):     # no specular colour measured: the albedo's
            s = a
        k = (wm @ a) / (wm @ s) if wm @ s > 1e-9 else 0.0
        want = ln / (dist / g["reference_mm"]) ** 2 * np.maximum(a + f1 * s * k, 0)
        assert np.allclose(modelled[r, cc], want, rtol=2e-3, atol=1e-6), (r, cc, modelled[r, cc], want)
    # and the model's points are not the pinhole's: the two renderings differ
    assert np.abs(modelled - plain).max() > 1e-3 * plain.max()


def test_a_pixel_without_a_measured_specular_colour_keeps_its_lobe():
    """S = 0 (no lamp measured inside the specular cone): the relit pixel still follows the fitted lobe, in the
    albedo's colour — I = l.n A f(w) — and not the Lambertian part alone; with a measured colour, Eq. 3."""
    from dome.fit.relight import FittedMaps, relight
    one = lambda *v: np.array(v, dtype=np.float32).reshape(1, 1, -1)
    maps = FittedMaps(normal=one(0, 0, 1), albedo=one(0.3, 0.2, 0.1), axis=one(0, 0, 1),
                      specular_colour=one(0, 0, 0), lobe=one(2.0, 10.0, -0.004, 1.0), manifest={})
    light = np.array([[np.sin(np.radians(10)), 0.0, np.cos(np.radians(10))]])
    f = 2.0 / (1 + 1.0) - 0.004 * 10 + 1.0
    got = relight(maps, light)[0, 0]
    assert np.allclose(got, np.cos(np.radians(10)) * f * np.array([0.3, 0.2, 0.1]), rtol=1e-4), got
    maps.specular_colour = one(0.5, 0.5, 0.5)        # a grey highlight measured: the excess is grey
    got = relight(maps, light)[0, 0]
    am = 0.2126 * 0.3 + 0.7152 * 0.2 + 0.0722 * 0.1
    want = np.cos(np.radians(10)) * (np.array([0.3, 0.2, 0.1]) + (f - 1) * am)
    assert np.allclose(got, want, rtol=1e-4), (got, want)


def test_the_visibility_map_holds_each_lamps_cast_shadows(stacks, fits):
    """The synthetic relief casts shadows under low lamps: where a photograph is black but the model lights the
    pixel, the lamp's visibility level is 0; where the photograph shows the model's light it is 1; relit at that
    lamp, the shadow is there (and not without the visibility map)."""
    from dome.fit.pipeline import visibility_levels
    from dome.fit.relight import load_maps, relight
    s = stacks["lorentzian"]
    maps = load_maps(fits["lorentzian"])
    assert maps.visibility.shape == (120, 160, 16) and maps.visibility.dtype == np.uint8
    pos = s.positions_mm()
    valid = read_map(fits["lorentzian"], "valid.png")[..., 0] > 0.5
    checked = 0
    for i in (0, 8, 20, 28):
        photo = s.read(i).mean(axis=2)
        bare = relight(maps, pos[i][None, :], near=True, shadows=False).mean(axis=2)
        shaded = relight(maps, pos[i][None, :], near=True).mean(axis=2)
        v = visibility_levels(maps.visibility, i)
        shadow = valid & (photo < 1e-3) & (bare > 0.02)
        lit = valid & (np.abs(photo - bare) < 0.1 * bare) & (bare > 0.02)
        assert shadow.sum() > 50, (i, shadow.sum())
        assert (v[shadow] == 0).mean() > 0.97, i
        assert (v[lit] == 1).mean() > 0.97, i
        # relit from the lamp itself, the shadow is back: its own level all but alone decides
        assert np.median(shaded[shadow]) < 0.02 * np.median(bare[shadow]), i
        assert (np.abs(shaded[lit] - bare[lit]) < 0.02 * bare[lit]).mean() > 0.97, i
        checked += 1
    assert checked == 4


def test_visibility_weights_follow_the_nearest_lamps_continuously():
    from dome.fit.relight import visibility_weights
    rng = np.random.default_rng(5)
    lamps = rng.normal(size=(40, 3))
    lamps[:, 2] = np.abs(lamps[:, 2])
    lamps /= np.linalg.norm(lamps, axis=1, keepdims=True)
    # at a lamp's own direction that lamp carries almost all the weight
    idx, w = visibility_weights(lamps, lamps[[7]])
    assert idx[0, 0] == 7 and w[0, 0] > 0.98 and np.isclose(w.sum(), 1.0)
    # along a path, each lamp's total weight changes by small steps (no jump when the nearest set changes)
    t = np.linspace(0, 1, 2001)[:, None]
    path = (1 - t) * lamps[3] + t * lamps[11]
    path /= np.linalg.norm(path, axis=1, keepdims=True)
    idx, w = visibility_weights(lamps, path)
    dense = np.zeros((len(path), len(lamps)))
    np.put_along_axis(dense, idx, w, axis=1)
    assert np.allclose(dense.sum(axis=1), 1.0)
    assert np.abs(np.diff(dense, axis=0)).max() < 0.05
    # fewer lamps than neighbours, and lights equidistant from all: still weights that sum to 1
    idx, w = visibility_weights(lamps[:2], np.array([[0.0, 0.0, 1.0]]))
    assert idx.shape == (1, 2) and np.isclose(w.sum(), 1.0)


def test_leave_one_out_carries_cast_shadows_from_the_neighbouring_lamps(stacks):
    """A low lamp left out: its shadows come from its neighbours' visibility, and the held-out photograph is
    matched better than by the model's light alone."""
    from dome.fit.loo import leave_one_out
    (row,) = leave_one_out(stacks["ggx"], [0])
    assert row["model_psnr"] > row["model_noshadow_psnr"] + 1.0, row
    assert row["model_ssim"] > row["model_noshadow_ssim"], row


def test_the_ambient_floor_gives_a_lamp_behind_the_surface_the_light_its_photograph_shows(stacks, tmp_path):
    """Ambient light added to every photograph of the relief: fitted without the lowest lamp, the pixels that lamp
    lights from behind are relit at the ambient level the other lamps behind them showed, not black."""
    from dome.fit.relight import load_maps, relight
    src, amb = stacks["lorentzian"], 0.02
    root = tmp_path / "ambient"
    shutil.copytree(src.root, root)
    s = st.open_stack(root)
    for i, im in enumerate(s.images):
        st.write_image(root / im.file, s.read(i) + np.float32(amb), "uint16")
    s = st.open_stack(root)
    pos = s.positions_mm()
    k = int(np.argmin(pos[:, 2]))                        # the lowest lamp
    fit_stack(s, tmp_path / "f", exclude=[s.lamp_indices[k]])
    maps = load_maps(tmp_path / "f")
    tn = st.read_image(root / s.truth["normals"])
    pts = st.read_image(root / s.truth["points_mm"])
    to_lamp = pos[k] - pts
    behind = (np.einsum("hwc,hwc->hw", tn, to_lamp) <= 0) & (st.read_image(root / s.truth["mask"])[..., 0] > 0.5)
    assert behind.sum() > 50, "the scene should have pixels facing away from its lowest lamp"
    photo = s.read(k).mean(axis=-1)[behind]
    floored = relight(maps, pos[k][None, :], near=True).mean(axis=-1)[behind]
    dark = relight(maps, pos[k][None, :], near=True, ambient=False).mean(axis=-1)[behind]
    assert abs(np.median(photo) - amb) < 0.2 * amb                   # (what the photograph shows there)
    assert abs(np.median(floored) - np.median(photo)) < 0.15 * amb, (np.median(floored), np.median(photo))
    assert np.median(dark) < 0.1 * amb, np.median(dark)
    a = read_map(tmp_path / "f", "ambient.exr")
    assert a.shape == tn.shape and np.all(a >= 0)
    # the flyover's frames too: where the (far) light is behind the fitted surface, the ambient level, not black
    from dome.fit.flyover import FrameRenderer
    d = pos[k] / np.linalg.norm(pos[k])
    away = (maps.normal @ d <= 0) & (maps.ambient.max(axis=-1) > 0.5 * amb)
    lit, unlit = (FrameRenderer(maps, 160, 120, exposure=10.0, ambient=f).render(d, (0, 0, 160, 120))
                  for f in (True, False))
    # (ambient light only adds: up to the 8-bit rounding, in which numba's cached and freshly compiled renderers
    # may differ by one code value)
    assert away.sum() > 50 and np.all(lit.astype(int) >= unlit.astype(int) - 1)
    assert lit[away].mean() > 80 and unlit[away].max() == 0      # (0.2 linear is about 124 in 8-bit sRGB)


def test_the_ambient_floor_on_the_real_captures(tmp_path):
    """Held out, a low lamp of the bronze face (item12) is matched far better with the ambient floor (the face's
    attached shadows are not black in the photographs: the room and the face light them), and the coin on paper
    (item9) is not made worse."""
    from dome.fit.loo import leave_one_out
    (face,) = leave_one_out(st.open_stack(REAL / "item12"), [16])
    assert face["model_psnr"] > face["model_noambient_psnr"] + 3.0, face
    assert face["model_psnr"] > face["ptm_psnr"] and face["model_ssim"] > face["ptm_ssim"], face
    (coin,) = leave_one_out(st.open_stack(REAL / "item9"), [8])
    assert coin["model_psnr"] > coin["model_noambient_psnr"] - 0.05, coin


def test_relight_cli_and_report(fits, tmp_path):
    r = subprocess.run([sys.executable, "-m", "dome.cli", "relight", str(fits["ggx"]), "--light", "45,30",
                        "--out", str(tmp_path / "r.png")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert st.read_image(tmp_path / "r.png").shape == (120, 160, 3)
    for name, extra in (("floored.exr", []), ("dark.exr", ["--no-ambient"])):
        r = subprocess.run([sys.executable, "-m", "dome.cli", "relight", str(fits["ggx"]), "--light", "45,12",
                            "--out", str(tmp_path / name)] + extra, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
    floored, dark = st.read_image(tmp_path / "floored.exr"), st.read_image(tmp_path / "dark.exr")
    assert np.all(floored >= dark - 1e-7) and (floored > dark).any()    # the floor only ever adds light
    html = write_report(fits["ggx"]).read_text()
    assert "Against ground truth" in html and "plot_specular_vs_normal.png" in html and "shadows.png" in html
    assert "ambient.png" in html
    # the shadow preview: the fraction of lamps each pixel is shadowed from — some pixels beside the relief's
    # raised parts under a few low lamps, most pixels under none
    shade = st.read_image(fits["ggx"] / "shadows.png", encoding="linear")[..., 0]
    assert shade.shape == (120, 160) and 0 < shade.mean() < 0.5 and shade.max() > 0.05
    t = truth_errors(fits["ggx"])
    assert t["ratio_ls_over_fit"] > 3


def test_flyover_writes_an_h264_mp4_with_one_frame_per_step(fits, tmp_path):
    import av
    from dome.fit.flyover import FrameRenderer, parse_keys, trajectory, write_flyover
    from dome.fit.relight import load_maps
    maps = load_maps(fits["ggx"])
    keys = parse_keys("0,30;3,30,40,30,60,40")
    frames = trajectory(keys, maps.shape, 0.1)
    assert len(frames) == int(round(3 * np.cos(np.radians(30)) / 0.1)) + 1
    info = write_flyover(maps, keys, tmp_path / "f.mp4", width=320, height=180)
    with av.open(str(tmp_path / "f.mp4")) as c:
        s = c.streams.video[0]
        assert s.codec_context.name == "h264" and (s.width, s.height) == (320, 180)
        decoded = [f for f in c.decode(s)]
    assert len(decoded) == info["frames"] == len(frames)
    # A player shows what was rendered: the frames' BT.709 limited-range Y'CbCr, as tagged, decodes to the
    # rendered sRGB (within H.264's loss at crf 20 on a relief's fine detail; read as full range, 14 codes off).
    first = decoded[0]
    assert (first.colorspace, first.color_range) == (1, 1)
    shown = first.to_ndarray(format="rgb24").astype(int)
    rendered = FrameRenderer(maps, 320, 180).render(*frames[0]).astype(int)
    assert 30 < rendered.mean() < 225
    assert np.abs(shown.mean(axis=(0, 1)) - rendered.mean(axis=(0, 1))).max() < 2.5
    assert np.median(np.abs(shown - rendered)) <= 3, np.median(np.abs(shown - rendered))
    # The encoder's frames are render()'s in BT.709 limited-range Y'CbCr 4:2:0 (rendered straight to it), for a
    # crop that is magnified, reaches past the image and is not pixel aligned, too.
    r = FrameRenderer(maps, 320, 180)
    for light, crop in (frames[0], (frames[-1][0], (-20.5, 10.25, 100.0, 56.25))):
        rgb = r.render(light, crop).astype(np.float64)
        yuv = r.render_yuv420(light, crop).astype(int)
        assert yuv.shape == (270, 320)
        y = 16 + (0.2126 * rgb[..., 0] + 0.7152 * rgb[..., 1] + 0.0722 * rgb[..., 2]) * 219 / 255
        blocks = rgb.reshape(90, 2, 160, 2, 3).mean(axis=(1, 3))
        luma = 0.2126 * blocks[..., 0] + 0.7152 * blocks[..., 1] + 0.0722 * blocks[..., 2]
        cb = 128 + (blocks[..., 2] - luma) / 1.8556 * 224 / 255
        cr = 128 + (blocks[..., 0] - luma) / 1.5748 * 224 / 255
        want = np.concatenate([y.ravel(), cb.ravel(), cr.ravel()]).reshape(270, 320)
        assert np.abs(yuv - want).max() <= 1, np.abs(yuv - want).max()
        assert rgb[..., 0].min() == 0 and rgb.mean() > 20    # (black past the image, something lit inside)
    with pytest.raises(FitError):
        parse_keys("0,30")
    with pytest.raises(FitError, match="even"):
        write_flyover(maps, keys, tmp_path / "odd.mp4", width=321, height=180)


def test_a_flyover_frame_is_the_relit_image_where_it_samples_the_maps_pixel_for_pixel(fits):
    """A frame whose crop maps output pixels onto map pixels one to one shows what relight() gives, tone mapped
    (within a code of rounding): the records the frame taps hold the maps' quantities as relight_kernel reads
    them, its excess colour and lobe included."""
    from dome.fit.flyover import SRGB8, FrameRenderer
    from dome.fit.geometry import light_from_azel
    from dome.fit.relight import load_maps, relight
    maps = load_maps(fits["lorentzian"])
    H, W = maps.shape
    for az, el in ((30, 40), (200, 15)):
        d = light_from_azel(az, el)
        r = FrameRenderer(maps, W, H, exposure=4.0)
        frame = r.render(d, (0, 0, W, H)).astype(int)
        lin = np.clip(relight(maps, d[None, :]) * 4.0, 0, 1)
        want = SRGB8[np.round(lin * (len(SRGB8) - 1)).astype(int)].astype(int)
        assert frame.shape == (H, W, 3) and np.abs(frame - want).max() <= 1
        assert 20 < frame.mean() < 235, frame.mean()       # (a test of something lit, not of two black images)


def test_a_flyover_frame_takes_the_cast_shadows_of_the_nearest_map_pixel_unless_it_is_magnified(fits):
    """With every odd column shadowed from every lamp and every even one in full light: a frame of half the
    size, whose samples fall midway between two columns, takes each sample's visibility from the nearer pixel
    (the odd one) and is dark throughout; pixel for pixel, the columns alternate; zoomed in twice, the
    visibility is interpolated between them (levels between the two)."""
    import dataclasses

    from dome.fit.flyover import FrameRenderer
    from dome.fit.geometry import light_from_azel
    from dome.fit.relight import load_maps
    maps = load_maps(fits["lorentzian"])
    H, W = maps.shape
    assert maps.visibility is not None
    vis = np.zeros_like(maps.visibility)
    vis[:, 0::2] = 0xFF                          # (every lamp's level at its top: 2 bits each)
    striped = dataclasses.replace(maps, visibility=vis)
    d = light_from_azel(30, 75)
    lit = maps.normal @ d > 0.2
    assert lit.mean() > 0.9

    def frame(m, w, h, crop, shadows=True, exposure=4.0):
        return FrameRenderer(m, w, h, exposure=exposure, shadows=shadows, ambient=False).render(d, crop).astype(int)

    half = frame(striped, W // 2, H // 2, (0, 0, W, H))
    assert frame(striped, W // 2, H // 2, (0, 0, W, H), shadows=False).mean() > 40
    assert half.max() == 0
    full = frame(striped, W, H, (0, 0, W, H))
    even, odd = full[:, 0::2][lit[:, 0::2]], full[:, 1::2][lit[:, 1::2]]
    assert even.min() > 0 and odd.max() == 0
    zoom = frame(striped, W, H, (W / 4, H / 4, W / 2, H / 2), exposure=1.5)[..., 1]
    unshadowed = dataclasses.replace(maps, visibility=np.full_like(maps.visibility, 0xFF))
    plain = frame(unshadowed, W, H, (W / 4, H / 4, W / 2, H / 2), exposure=1.5)[..., 1]
    bright = (plain > 60) & (plain < 250)       # (lit, and not clipped)
    assert bright.sum() > 1000
    # magnified, every sample falls a quarter or three quarters of the way between a lit and a shadowed column,
    # so it gets 3/4 or 1/4 of the light (in sRGB codes at most 0.89 of the unshadowed): never none, never all
    between = (zoom[bright] > 0) & (zoom[bright] < 0.92 * plain[bright])
    assert between.mean() > 0.95, between.mean()


def test_batch_fit_on_a_dask_local_cluster(stacks, tmp_path):
    from dask.distributed import Client, LocalCluster
    from dome.fit.batch import FitTask, fit_many
    tasks = [FitTask(str(stacks["ggx"].root), str(tmp_path / "fits" / "ggx")),
             FitTask(str(tmp_path / "missing"), str(tmp_path / "fits" / "missing"))]
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        res = fit_many(client, tasks, params={"lobe_refine": 0}, report=False)
    assert res[0].ok and (tmp_path / "fits" / "ggx" / "normals.exr").exists()
    assert res[0].worker.startswith(("inproc://", "tcp://"))
    assert not res[1].ok and "missing" in res[1].error


def test_per_lamp_quotients_on_request(stacks, tmp_path):
    fit_stack(stacks["ggx"], tmp_path / "q", FitParams(write_quotients=True, strip_pixels=4096))
    q = read_map(tmp_path / "q", "quotients.exr")
    qmax = read_map(tmp_path / "q", "quotient_max.exr")[..., 0]
    valid = read_map(tmp_path / "q", "valid.png")[..., 0] > 0.5
    assert q.shape == (120, 160, 64)
    assert np.allclose(np.nanmax(q[valid], axis=1), qmax[valid], rtol=1e-6)
    # A lamp that faces a pixel's mirror direction shows the gloss: the quotient spans far beyond 1.
    assert np.nanpercentile(q[valid], 99) > 3 and 0.7 < np.nanmedian(q[valid]) < 1.5


def test_a_camera_model_with_distortion_and_rotation_goes_through_its_own_rays(stacks, tmp_path):
    import dataclasses

    from dome.optics import project
    from dome.fit.geometry import light_geometry

    s = stacks["lorentzian"]
    # The pinhole camera of the rendered stack, told through the full model (a negligible distortion makes the
    # fit take the per-pixel ray path): the same maps as the pinhole path.
    modelled = dataclasses.replace(s, camera=dict(s.camera, distortion=[1e-12, 0, 0, 0, 0]))
    assert light_geometry(modelled).vector()[0] == 2 and light_geometry(s).vector()[0] == 1
    fit_stack(modelled, tmp_path / "rays")
    fits_pinhole = tmp_path / "pinhole"
    fit_stack(s, fits_pinhole)
    e = angular_error_deg(read_map(tmp_path / "rays", "normals.exr"), read_map(fits_pinhole, "normals.exr"))
    # (the undistortion's last-digit differences can flip a sample sitting on a selection threshold)
    assert np.nanmedian(e) < 1e-3 and np.nanmax(e) < 0.1
    # A real distortion and a tilted camera: each pixel's surface point projects back onto that pixel.
    c, t = np.cos(np.radians(3)), np.sin(np.radians(3))
    tilt = np.array([[1, 0, 0], [0, c, -t], [0, t, c]]) @ np.diag([1.0, -1.0, -1.0])
    cam = dict(s.camera, distortion=[-0.12, 0.03, 0.001, -0.0005, 0], rotation=tilt.tolist())
    geom = light_geometry(dataclasses.replace(s, camera=cam))
    assert geom.rays
    pts = geom.surface_points(10, 14, 160)
    uv = project(cam, pts.reshape(-1, 3)).reshape(4, 160, 2)
    rows, cols = np.mgrid[10:14, 0:160]
    assert np.abs(uv[..., 0] - cols).max() < 1e-3 and np.abs(uv[..., 1] - rows).max() < 1e-3
    assert np.allclose(pts[..., 2], 0.0)


_WARM_UP_COVERS = """
import sys
from pathlib import Path
import numpy as np
from dome import stack as st
from dome.fit import fit_stack
from dome.fit.flyover import parse_keys, write_flyover
from dome.fit.relight import load_maps, relight
from dome.fit.warmup import dispatchers, warm_up
warm_up()
before = {n: set(d.signatures) for n, d in dispatchers().items()}
out = Path(sys.argv[1])
fit_stack(sys.argv[2], out / "session")                 # a rendered stack of another size, 16-bit linear TIFF
fit_stack(st.open_stack(Path(sys.argv[3])), out / "lp")  # a real capture: an .lp folder of JPEGs
for name in ("session", "lp"):
    maps = load_maps(out / name)
    relight(maps, np.array([[0.3, 0.2, 0.93], [0.0, -0.5, 0.87]]))
    write_flyover(maps, parse_keys("0,30;2,40,10,10,100,60"), out / f"{name}.mp4", width=64, height=36)
maps = load_maps(out / "session")
relight(maps, np.array([[80.0, -40.0, 320.0]]), near=True)
new = {n: sorted(str(s) for s in set(d.signatures) - before[n]) for n, d in dispatchers().items()}
print({n: s for n, s in new.items() if s})
"""


def test_the_warm_up_compiles_every_kernel_a_fit_a_relighting_and_a_flyover_use(stacks, tmp_path):
    """`make setup` runs dome.fit.warmup so that fits load every kernel from numba's cache (one compiled in the
    fitting process gives slightly different maps): after the warm-up, fitting a session-like stack and a real
    .lp capture, relighting them by direction and position and writing flyovers needs no kernel compiled for
    another argument type (every call's signature was one the warm-up made)."""
    r = subprocess.run([sys.executable, "-c", _WARM_UP_COVERS, str(tmp_path), str(stacks["ggx"].root),
                        str(REAL / "item9")], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip().splitlines()[-1] == "{}", r.stdout[-3000:]
    from dome.fit.warmup import dispatchers
    assert {"strip.fit_strip_kernel", "relighting.relight_kernel", "flyover._render_crop_yuv420"} <= set(dispatchers())


def test_a_change_to_any_kernel_file_clears_the_cache_of_all_of_them(tmp_path):
    """numba checks a cached kernel against its own file only: a callee changed in another file must not leave the
    caller's stale copy in the cache. The warm-up clears every kernel file's cache when any source changed."""
    from dome.fit.warmup import clear_stale_cache, write_stamp

    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("x = 1\n")
    b.write_text("y = 2\n")
    cache = tmp_path / "__pycache__"
    cache.mkdir()
    files = [cache / "a.f-3.py311.nbi", cache / "a.f-3.py311.1.nbc", cache / "b.g-1.py311.nbi"]
    other = cache / "c.h-1.py311.nbi"                  # not one of the sources: left alone
    stamp = cache / "sources.sha256"

    def fill():
        for f in files + [other]:
            f.write_bytes(b"compiled")

    fill()
    assert sorted(clear_stale_cache([a, b], stamp)) == sorted(files)      # no stamp yet: all cleared
    assert other.exists() and not any(f.exists() for f in files)
    fill()
    write_stamp([a, b], stamp)
    assert clear_stale_cache([a, b], stamp) == [] and all(f.exists() for f in files)
    b.write_text("y = 3\n")                                              # only b changed: a's cache goes too
    assert sorted(clear_stale_cache([a, b], stamp)) == sorted(files)
    assert not any(f.exists() for f in files)
