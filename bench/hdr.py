"""HDR by flash pulse against one exposure per lamp, on a synthetic metal relief exposed so that its highlights
clip hard (64 near lamps, cast shadows, shot and read noise, clipping at full scale before encoding): (a) one frame
per lamp as shot; (b) hdr "auto" as a session does it — each frame with more than 0.2 % of its pixels clipped is
shot again at a 4x or 16x shorter pulse (the most clipped first, at most 30 % of the lamps), whose light the simulated flash tube gives as 1/2.61 or 1/8.54 (not 1/4 or
1/16), and merged by dome.hdr with the ratio measured. Both are fitted with the default parameters and scored
against the ground truth over the object: normals, the Lorentzian peak (pa) and width (ps) relative to the scene's,
the specular normal, and held-out relighting (fit without the lamp, render it, PSNR against the true unclipped
light, both scaled to that light's peak) on the clipped lamps.
Then the beam falloff: a relief lit by lamps whose beams fall off 20 % across the field, fitted with and without
the white-card correction (the beam grids in its stack).
Last lines: hdr extra_frames= clipped_samples= normal_deg_single= normal_deg_hdr= pa_err_single= pa_err_hdr=
ps_err_single= ps_err_hdr= specular_deg_single= specular_deg_hdr= psnr_single= psnr_hdr=
and beam normal_deg_corrected= normal_deg_uncorrected=
Usage: python bench/hdr.py [--size 200x150] [--exposure 6] [--loo N]"""
import argparse
import dataclasses
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from dome import hdr
from dome import stack as st
from dome.capture import CapturePolicy
from dome.fit import FitParams
from dome.fit.loo import psnr_ssim
from dome.fit.pipeline import fit_stack, read_map
from dome.fit.relight import load_maps, relight
from dome.fit.report import angular_error_deg, truth_errors
from dome.sim import synth

ROOT = Path(__file__).resolve().parent.parent
TAU_US, LONG_US = 400.0, 503.0          # the simulated flash (sim/harness.py): discharge, a 500 us pulse's light
CLIP_SHARE, BUDGET = CapturePolicy.hdr_clip_share, CapturePolicy.hdr_budget   # [capture]'s defaults


def flash_ratio(step: int) -> float:
    """The light of the 500 us flash over one `step` times shorter, as the simulated tube gives it (the firmware's
    gate closes 3-4 us late)."""
    short = 500 / step + 4.0
    return (1 - np.exp(-LONG_US / TAU_US)) / (1 - np.exp(-short / TAU_US))


def render(name: str, scene: synth.Scene) -> st.Stack:
    path = ROOT / "build/bench/hdr" / name
    if not (path / "stack.json").exists():
        print(f"rendering {name} ...", file=sys.stderr)
        synth.generate(path, scene, name=name)
    return st.open_stack(path)


def hdr_stack(long: st.Stack, shorts: dict[int, st.Stack], out: Path) -> tuple[st.Stack, int]:
    """The session's stack under hdr "auto": per lamp its frame, or (clipping over the share) its frame merged
    with its bracket (shorts: the whole stack shot at each step). Returns it and how many lamps were bracketed."""
    out.mkdir(parents=True, exist_ok=True)
    images, n = [], 0
    shares = {im.lamp: float((long.read(i).max(axis=2) >= 0.999).mean()) for i, im in enumerate(long.images)}
    chosen = set(hdr.to_bracket(shares, CLIP_SHARE, int(BUDGET * len(long.images))))
    for i, im in enumerate(long.images):
        if im.lamp not in chosen:
            images.append(im)
            continue
        frame = long.read(i)
        short = shorts[hdr.step_for(shares[im.lamp])].read(i)
        m = hdr.merge(frame, short)
        name = f"hdr/lamp{im.lamp:02d}.exr"
        (out / "hdr").mkdir(exist_ok=True)
        st.write_image(out / name, m.image, "half", {"compression": "zip"})
        images.append(st.StackImage(lamp=im.lamp, file=name, exposure=1.0 / m.ratio.value))
        n += 1
    # (the frames not bracketed are read from the long stack's folder)
    rel = [im if im.file.startswith("hdr/") else dataclasses.replace(im, file=str((long.root / im.file).resolve()))
           for im in images]
    st.write_manifest(out, "hdr", long.lamps, rel, encoding="linear", camera=long.camera, truth={
        k: str((long.root / v).resolve()) if isinstance(v, str) else v for k, v in long.truth.items()})
    return st.open_stack(out), n


def lobe_errors(fit_dir: Path, stack: st.Stack, lobe: synth.Lobe) -> dict:
    """Median relative error of pa and ps over the object, and the specular normal's mean angle to the true
    normal (the scene's lobe is about it)."""
    valid = read_map(fit_dir, "valid.png")[..., 0] > 0.5
    mask = (st.read_image(stack.root / stack.truth["mask"], encoding="linear")[..., 0] > 0.5) & valid
    pa, ps = read_map(fit_dir, "pa.exr")[..., 0][mask], read_map(fit_dir, "ps.exr")[..., 0][mask]
    tn = st.read_image(stack.root / stack.truth["normals"], encoding="linear")
    spec = angular_error_deg(read_map(fit_dir, "specular_normal.exr"), tn)[mask]
    # (a pixel fitted without a lobe has none: NaN; the figure is over those with one)
    return {"pa_err": float(np.nanmedian(np.abs(pa - lobe.pa) / lobe.pa)),
            "ps_err": float(np.nanmedian(np.abs(ps - lobe.ps) / lobe.ps)), "specular_deg": float(np.nanmean(spec)),
            "no_lobe": float(np.isnan(pa).mean())}


def held_out_psnr(stack: st.Stack, truth: st.Stack, lamps: list[int], scale: float, tmp: Path) -> list[float]:
    """Per lamp: fit without it, render it, PSNR against the true light (truth's frame times `scale`), both
    scaled to that light's peak over the object."""
    mask = st.read_image(truth.root / truth.truth["mask"], encoding="linear")[..., 0] > 0.5
    pos = stack.positions_mm()
    out = []
    for lamp in lamps:
        i = stack.lamp_indices.index(lamp)
        fit_dir = tmp / f"loo-{stack.name}-{lamp}"
        fit_stack(stack, fit_dir, FitParams.from_dict({"write_visibility": False}), exclude=[lamp])
        maps = load_maps(fit_dir)
        near = maps.manifest["geometry"]["near"]
        light = pos[i] if near else stack.directions()[i]
        pred = relight(maps, light[None, :], near, np.array([stack.lamp(lamp).gain or (1.0, 1.0, 1.0)]))
        true = truth.read(i) * np.float32(scale)
        peak = float(np.percentile(true[mask], 99.9))
        out.append(psnr_ssim(pred / peak, true / peak, mask)[0])
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", default="200x150")
    ap.add_argument("--exposure", type=float, default=3.0, help="the session's exposure (1: the diffuse light "
                    "fills the range)")
    ap.add_argument("--loo", type=int, default=6, help="clipped lamps held out for the relighting figure")
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    t0 = time.perf_counter()
    base = synth.Scene(camera=synth.CameraModel(width=w, height=h, field_mm=64.0), exposure=a.exposure, seed=5)
    tag = f"{w}x{h}-e{a.exposure:g}"
    long = render(f"long-{tag}", base)
    shorts = {step: render(f"short{step}-{tag}", dataclasses.replace(
        base, exposure=a.exposure / flash_ratio(step), seed=base.seed + step)) for step in (4, 16)}
    truth_scale = 64.0                    # the true light, unclipped: rendered noiseless 64x darker
    truth = render(f"truth-{tag}", dataclasses.replace(base, exposure=a.exposure / truth_scale, noise=False))
    mask = st.read_image(long.root / long.truth["mask"], encoding="linear")[..., 0] > 0.5
    clipped = np.stack([long.read(i).max(axis=2)[mask] >= 0.999 for i in range(len(long.images))])
    clipped_samples = float(clipped.mean())
    with tempfile.TemporaryDirectory(prefix="dome-hdr-") as tmp:
        tmp = Path(tmp)
        merged, n_bracketed = hdr_stack(long, shorts, tmp / "hdr-stack")
        rows = {}
        for label, stack in (("single", long), ("hdr", merged)):
            out = tmp / f"fit-{label}"
            fit_stack(stack, out, FitParams.from_dict({"write_visibility": False}))
            rows[label] = {"normal_deg": truth_errors(out)["normals"]["mean"], **lobe_errors(out, long, base.lobe)}
        worst = np.argsort(-clipped.mean(axis=1))[:a.loo]
        held = sorted(long.lamp_indices[i] for i in worst)
        for label, stack in (("single", long), ("hdr", merged)):
            rows[label]["psnr"] = statistics.median(held_out_psnr(stack, truth, held, truth_scale, tmp))
        # The beam falloff: fitted with the white card's beam grids, and with them taken away.
        beam = render(f"beam-{tag}", dataclasses.replace(base, exposure=1.0, beam_tilt=0.2, beam_grid=(6, 8)))
        flat = dataclasses.replace(beam, lamps=[dataclasses.replace(lp, beam=None) for lp in beam.lamps])
        beams = {}
        for label, stack in (("corrected", beam), ("uncorrected", flat)):
            out = tmp / f"beam-{label}"
            fit_stack(stack, out, FitParams.from_dict({"write_visibility": False}))
            beams[label] = truth_errors(out, truth_stack=beam)["normals"]["mean"]
    print(f"{'':10} {'normal deg':>10} {'pa err':>8} {'ps err':>8} {'spec deg':>9} {'PSNR dB':>8}")
    for label, r in rows.items():
        print(f"{label:10} {r['normal_deg']:10.3f} {r['pa_err']:8.3f} {r['ps_err']:8.3f} {r['specular_deg']:9.3f} "
              f"{r['psnr']:8.2f}")
    print(f"clipped samples over the object: {100 * clipped_samples:.1f} %; lamps bracketed: {n_bracketed} of "
          f"{len(long.images)}; held out: lamps {held}; {time.perf_counter() - t0:.0f} s")
    s, m = rows["single"], rows["hdr"]
    print(f"hdr extra_frames={n_bracketed / len(long.images):.3f} clipped_samples={clipped_samples:.3f} "
          f"normal_deg_single={s['normal_deg']:.3f} normal_deg_hdr={m['normal_deg']:.3f} "
          f"pa_err_single={s['pa_err']:.3f} pa_err_hdr={m['pa_err']:.3f} ps_err_single={s['ps_err']:.3f} "
          f"ps_err_hdr={m['ps_err']:.3f} specular_deg_single={s['specular_deg']:.3f} "
          f"specular_deg_hdr={m['specular_deg']:.3f} psnr_single={s['psnr']:.2f} psnr_hdr={m['psnr']:.2f}")
    print(f"beam normal_deg_corrected={beams['corrected']:.3f} normal_deg_uncorrected={beams['uncorrected']:.3f}")


if __name__ == "__main__":
    main()
