"""Export speed and memory: every `dome export` format of the 10 MP bench fit (make bench-fit's stack and maps,
build/bench/), each alone in a child process (its own fits, its own peak RSS), then all of them in one process
as `dome export --format ALL --tiles` and domed run them (one PTM and one HSH fit shared, Deep Zoom pyramids of
the web formats).
Prints one line per format, then: export megapixels=P seconds=S peak_rss_mib=R (all formats together, tiles
included).
--writers-mp N: instead, the writers of the RTI formats alone (relight and relight-ptm with tiles, rti, ptm) on an
N-megapixel fit made up for them (spools of smooth values; no stack of that size is rendered), each in its own
process: what the strip-by-strip writing holds at sizes the bench stack does not reach.
Usage: python bench/export.py [--formats lp,dome,...] [--writers-mp 100]"""
import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FIT = ROOT / "build/bench/fit-out"


def child(fmts: str, out: str):
    from dome.export.formats import export, plan
    from dome.export.sources import open_source

    t = time.perf_counter()
    names = fmts.split(",")
    with plan(open_source(FIT), names) as src:
        for fmt in names:
            export(src, fmt, Path(out) / fmt if len(names) > 1 else Path(out), tiles=len(names) > 1)
    print(json.dumps({"seconds": time.perf_counter() - t,
                      "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def fake_fits(mp: float, folder: Path) -> dict:
    """PTM and HSH spools of about mp megapixels (4:3), values smooth in x and y, as rtifit would leave them."""
    import numpy as np

    from dome.export.rtifit import BASES, SPOOL_DTYPE, STRIP_PIXELS, RtiFit
    W = int(round((mp * 1e6 * 4 / 3) ** 0.5))
    H = int(round(W * 3 / 4))
    dirs = np.array([[np.cos(a) * 0.5, np.sin(a) * 0.5, 0.866] for a in np.linspace(0, 6.2, 64)])
    fits = {}
    for name, basis in BASES.items():
        path = folder / f".{name}.spool"
        rows = max(1, STRIP_PIXELS // W)
        x = np.linspace(0, 1, W, dtype=np.float32)
        with open(path, "wb") as f:
            for y0 in range(0, H, rows):
                y = np.linspace(y0 / H, min(H, y0 + rows) / H, min(H, y0 + rows) - y0, dtype=np.float32)
                base = (0.5 + 0.25 * np.sin(7 * x[None, :]) * np.cos(5 * y[:, None]))[..., None]
                f.write((base * np.linspace(0.2, 1, basis.channels, dtype=np.float32)).astype(SPOOL_DTYPE).tobytes())
        fits[name] = RtiFit(basis, W, H, path, np.zeros(basis.channels), np.ones(basis.channels), dirs)
    return fits


def writers_child(fmt: str, folder: str, mp: float):
    from dome.export.ptm import write_ptm
    from dome.export.relightweb import write_relight_web
    from dome.export.rtifile import write_hsh_rti

    fits = fake_fits(mp, Path(folder))
    t = time.perf_counter()
    out = Path(folder) / fmt
    if fmt == "relight":
        write_relight_web(fits["hsh"], out, tiles=True)
    elif fmt == "relight-ptm":
        write_relight_web(fits["ptm"], out, tiles=True)
    elif fmt == "rti":
        write_hsh_rti(fits["hsh"], out.with_suffix(".rti"))
    else:
        write_ptm(fits["ptm"], out.with_suffix(".ptm"))
    for f in fits.values():
        f.remove()
    print(json.dumps({"seconds": time.perf_counter() - t,
                      "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def writers(mp: float) -> int:
    peak = 0.0
    for fmt in ("relight", "relight-ptm", "rti", "ptm"):
        with tempfile.TemporaryDirectory(prefix="bench-writers-", dir=ROOT / "build") as tmp:
            r = subprocess.run([sys.executable, __file__, "--writers-child", fmt, tmp, str(mp)], capture_output=True,
                               text=True)
            if r.returncode != 0:
                print(f"{fmt}: failed\n{r.stderr[-2000:]}", file=sys.stderr)
                return 1
            res = json.loads(r.stdout.strip().splitlines()[-1])
            print(f"{fmt:11s} {res['seconds']:7.2f} s  peak {res['peak_rss_mib']:6.0f} MiB  (writing only)")
            peak = max(peak, res["peak_rss_mib"])
    print(f"export-writers megapixels={mp:.0f} peak_rss_mib={peak:.0f}")
    return 0


def main():
    ap = argparse.ArgumentParser()
    from dome.export.formats import FORMATS

    ap.add_argument("--formats", default=",".join(FORMATS))
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    ap.add_argument("--writers-child", nargs=3, help=argparse.SUPPRESS)
    ap.add_argument("--writers-mp", type=float)
    args = ap.parse_args()
    if args.child:
        child(*args.child)
        return 0
    if args.writers_child:
        writers_child(args.writers_child[0], args.writers_child[1], float(args.writers_child[2]))
        return 0
    if args.writers_mp:
        return writers(args.writers_mp)
    if not (FIT / "fit.json").exists():
        print(f"{FIT} is missing: run `make bench-fit` first (it renders and fits the 10 MP stack)", file=sys.stderr)
        return 1
    m = json.loads((FIT / "fit.json").read_text())
    mp = m["width"] * m["height"] / 1e6
    with tempfile.TemporaryDirectory(prefix="bench-export-", dir=ROOT / "build") as tmp:
        for fmt in args.formats.split(",") + [args.formats]:
            label = fmt if "," not in fmt else "together"
            out = Path(tmp) / label
            r = subprocess.run([sys.executable, __file__, "--child", fmt, str(out)], capture_output=True, text=True)
            if r.returncode != 0:
                print(f"{label}: failed\n{r.stderr[-2000:]}", file=sys.stderr)
                return 1
            res = json.loads(r.stdout.strip().splitlines()[-1])
            size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) if out.is_dir() else \
                sum(p.stat().st_size for p in out.parent.glob(out.name + "*"))
            print(f"{label:11s} {res['seconds']:7.2f} s  peak {res['peak_rss_mib']:6.0f} MiB  {size / 1e6:8.1f} MB")
    print(f"export megapixels={mp:.2f} seconds={res['seconds']:.2f} peak_rss_mib={res['peak_rss_mib']:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
