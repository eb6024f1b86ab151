"""Leave-one-out relighting quality: fit without lamp k, render lamp k, compare with the photograph (PSNR, SSIM),
for the fitting model and for a plain PTM and HSH fit of the same images and relight's RBF (its default: Gaussian
blending over the light directions, sigma 0.125; uncompressed, and with its 9 PCA planes) — on the two real captures
(../shared/stacks/realrti: item9, a bimetallic coin, 48 lamps; item12, a bronze face, 47 lamps) and on two
synthetic reliefs (Lorentzian and GGX lobes, 64 lamps, near light). Every fourth lamp is left out in turn; the
lamps on the rim of the lights' hull (an extrapolation for every method) are reported apart from those inside it.

This is the guard for changes to the fit that the synthetic tests cannot see: a change that keeps the synthetic
normals but lands real pixels in worse minima shows here as lower held-out PSNR on item9.
Last line: relight-loo stacks=N lamps=L model_psnr_median=M ptm_psnr_median=P hsh_psnr_median=H
noshadow_psnr_median=S noambient_psnr_median=A rbf_psnr_median=R model_inside=I rbf_inside=RI model_rim=E
rbf_rim=RE (real captures; S: the model without the cast shadows of its visibility map; A: without its ambient
floor; R: relight's RBF uncompressed; I/RI and E/RE: the model's and the RBF's medians over the lamps inside the
hull and on its rim)
Usage: python bench/relight.py [--every N] [--param NAME=VALUE ...]
"""
import argparse
import statistics
import sys
import time
from pathlib import Path

from dome import stack as st
from dome.fit import FitParams
from dome.fit.cli import parse_param
from dome.fit.loo import leave_one_out
from dome.paths import realrti_stacks
from dome.sim import synth

ROOT = Path(__file__).resolve().parent.parent


def synthetic(kind: str, seed: int) -> st.Stack:
    path = ROOT / f"build/bench/loo-{kind}"
    if not (path / "stack.json").exists():
        print(f"rendering the synthetic {kind} relief ...", file=sys.stderr)
        scene = synth.Scene(camera=synth.CameraModel(width=320, height=240, field_mm=64.0), lobe=synth.Lobe(kind=kind),
                            seed=seed)
        synth.generate(path, scene, name=f"loo-{kind}")
    return st.open_stack(path)


def medians(rows: list[dict]) -> dict:
    """The median of every figure (PSNR, SSIM per method) over the rows (one per lamp left out)."""
    return {k: statistics.median(r[k] for r in rows) for k in rows[0] if k not in ("lamp", "rim")}


def by_place(rows: list[dict]) -> dict:
    """Medians of the lamps inside the lights' hull and of those on its rim (an empty class is left out)."""
    return {place: medians(sel) for place, sel in (("inside", [r for r in rows if not r["rim"]]),
                                                   ("rim", [r for r in rows if r["rim"]])) if sel}


def summarise(name: str, rows: list[dict], seconds: float) -> None:
    med = medians(rows)
    wins = sum(r["model_psnr"] > max(r["ptm_psnr"], r["hsh_psnr"]) for r in rows)
    print(f"{name}: {len(rows)} lamps left out ({seconds:.0f} s); median PSNR model {med['model_psnr']:.2f} dB "
          f"(without its cast shadows {med['model_noshadow_psnr']:.2f}, without its ambient floor "
          f"{med['model_noambient_psnr']:.2f}), PTM {med['ptm_psnr']:.2f}, "
          f"HSH {med['hsh_psnr']:.2f}; median SSIM model {med['model_ssim']:.3f} "
          f"({med['model_noshadow_ssim']:.3f}), PTM {med['ptm_ssim']:.3f}, HSH {med['hsh_ssim']:.3f}; "
          f"model best on {wins} of {len(rows)}")
    for place, m in by_place(rows).items():
        n = sum(1 for r in rows if r["rim"] == (place == "rim"))
        beat = sum(1 for r in rows
                   if r["rim"] == (place == "rim") and r["model_psnr"] > max(r["rbf_psnr"], r["rbf9_psnr"]))
        where = "inside the hull" if place == "inside" else "on its rim"
        print(f"  {where} ({n} lamps): median PSNR model {m['model_psnr']:.2f} dB, relight's RBF "
              f"{m['rbf_psnr']:.2f} (9 planes {m['rbf9_psnr']:.2f}), HSH {m['hsh_psnr']:.2f}, PTM {m['ptm_psnr']:.2f};"
              f" SSIM model {m['model_ssim']:.3f}, RBF {m['rbf_ssim']:.3f}; model above the RBF on {beat} of {n}")
    print("  per lamp (model / without shadows / PTM / HSH / RBF dB, * on the rim): " + ", ".join(
        f"{r['lamp']}{'*' if r['rim'] else ''}: {r['model_psnr']:.1f}/{r['model_noshadow_psnr']:.1f}/"
        f"{r['ptm_psnr']:.1f}/{r['hsh_psnr']:.1f}/{r['rbf_psnr']:.1f}" for r in rows))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--every", type=int, default=4, help="leave out every N-th lamp (default 4)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="a fit parameter other than its default (JSON value), e.g. joint_lobe=\"auto\"")
    a = ap.parse_args()
    try:
        params = FitParams.from_dict(dict(parse_param(p) for p in a.param))
    except (TypeError, ValueError) as e:
        sys.exit(f"bench/relight.py: {e}")
    real_rows = []
    stacks = []
    root = realrti_stacks()
    for item in ("item9", "item12"):
        if (root / item).is_dir():
            stacks.append((item, st.open_stack(root / item), True))
        else:
            print(f"{root / item}: not found (set DOME_REALRTI); the real capture is left out", file=sys.stderr)
    stacks += [(f"synthetic {k}", synthetic(k, seed), False) for k, seed in (("lorentzian", 3), ("ggx", 4))]
    for name, s, real in stacks:
        lamps = s.lamp_indices[::a.every]
        t = time.perf_counter()
        rows = leave_one_out(s, lamps, params)
        summarise(name, rows, time.perf_counter() - t)
        if real:
            real_rows += rows
    if not real_rows:
        sys.exit("no real capture found: nothing to report on the last line")
    med = medians(real_rows)
    n_real = sum(1 for _, _, real in stacks if real)
    print(f"relight-loo stacks={n_real} lamps={len(real_rows)} model_psnr_median={med['model_psnr']:.2f} "
          f"ptm_psnr_median={med['ptm_psnr']:.2f} hsh_psnr_median={med['hsh_psnr']:.2f} "
          f"noshadow_psnr_median={med['model_noshadow_psnr']:.2f} noambient_psnr_median={med['model_noambient_psnr']:.2f} "
          f"rbf_psnr_median={med['rbf_psnr']:.2f} " + " ".join(
              f"model_{place}={m['model_psnr']:.2f} rbf_{place}={m['rbf_psnr']:.2f}"
              for place, m in by_place(real_rows).items()))


if __name__ == "__main__":
    main()
