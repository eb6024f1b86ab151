"""Export speed and memory: every `dome export` format of the 10 MP bench fit (make bench-fit's stack and maps,
build/bench/), each in a child process so its peak RSS is its own.
Prints one line per format, then: export megapixels=P seconds=S peak_rss_mib=R (S: all formats together; R: the
largest peak).
Usage: python bench/export.py [--formats lp,dome,relight,ptm,height]"""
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


def child(fmt: str, out: str):
    from dome.export.formats import export

    t = time.perf_counter()
    export(FIT, fmt, Path(out))
    print(json.dumps({"seconds": time.perf_counter() - t,
                      "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--formats", default="lp,dome,relight,ptm,height")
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
    total, peak = 0.0, 0.0
    with tempfile.TemporaryDirectory(prefix="bench-export-") as tmp:
        for fmt in args.formats.split(","):
            r = subprocess.run([sys.executable, __file__, "--child", fmt, str(Path(tmp) / fmt)], capture_output=True,
                               text=True)
            if r.returncode != 0:
                print(f"{fmt}: failed\n{r.stderr[-2000:]}", file=sys.stderr)
                return 1
            res = json.loads(r.stdout.strip().splitlines()[-1])
            size = sum(p.stat().st_size for p in (Path(tmp) / fmt).rglob("*") if p.is_file())
            print(f"{fmt:8s} {res['seconds']:7.2f} s  peak {res['peak_rss_mib']:6.0f} MiB  {size / 1e6:8.1f} MB")
            total += res["seconds"]
            peak = max(peak, res["peak_rss_mib"])
    print(f"export megapixels={mp:.2f} seconds={total:.2f} peak_rss_mib={peak:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
