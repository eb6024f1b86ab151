"""The real relight tools (../shared/tools/relight, built from cnr-isti-vclab/relight's source) run on our exports:
what relight itself parses from them."""
import signal
import subprocess

import numpy as np

from dome import paths


def run(tool: str, *args, timeout: float = 600, signals_ok: tuple = ()) -> subprocess.CompletedProcess:
    """Run one of the tools; it must exit 0 (or die of one of `signals_ok`, a known fault of the tool)."""
    exe = paths.relight_tools() / tool
    assert exe.exists(), f"{exe} is missing: the relight tools are expected in {paths.relight_tools()}"
    r = subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True, timeout=timeout)
    if r.returncode < 0 and signal.Signals(-r.returncode).name in signals_ok:
        return r
    assert r.returncode == 0, f"{tool} {' '.join(map(str, args))}: exit {r.returncode}\n{r.stdout[-2000:]}{r.stderr[-2000:]}"
    return r


def domeprobe(path) -> dict:
    """relight's Dome::load of `path`: {"imageWidth": float, "domeDiameter": ..., "lightConfiguration": str,
    "ledAdjust": count, and (K, 3) arrays "directions", "positionsSphere", "positions3d", "used"}."""
    out: dict = {}
    arrays: dict = {}
    for line in run("domeprobe", path).stdout.splitlines():
        if "=" in line and " " not in line.split("=", 1)[0]:
            key, value = line.split("=", 1)
            try:
                out[key] = float(value)
            except ValueError:
                out[key] = value
            continue
        parts = line.split()
        if len(parts) == 2 and parts[1].startswith("count="):
            if parts[0] == "ledAdjust":
                out["ledAdjust"] = int(parts[1][6:])
            else:
                arrays.setdefault(parts[0], [])
        elif len(parts) == 5:
            arrays.setdefault(parts[0], []).append([float(v) for v in parts[2:]])
    for name, rows in arrays.items():
        out[name] = np.array(rows, dtype=float).reshape(-1, 3)
    return out
