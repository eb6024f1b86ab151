"""Export speed and memory: every `dome export` format of the 10 MP bench fit (make bench-fit's stack and maps,
build/bench/), each alone in a child process (its own fits, its own peak RSS), then all of them in one process
as `dome export --format ALL --tiles` and domed run them (one PTM and one HSH fit shared, Deep Zoom pyramids of
the web formats).
Prints one line per format, then: export megapixels=P seconds=S peak_rss_mib=R (all formats together, tiles
included).
Usage: python bench/export.py [--formats lp,dome,...]"""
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


def main():
    ap = argparse.ArgumentParser()
    from dome.export.formats import FORMATS

    ap.add_argument("--formats", default=",".join(FORMATS))
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(*args.child)
        return 0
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
