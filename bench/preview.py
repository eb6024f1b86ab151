"""Live view through domed on the simulated dome: frames per second of `camera.preview` (the JPEG, and its focus
figure) at 1024x680, the simulated camera's live-view size, and the time from `camera.config.set` to the setting
read back (when the daemon has camera settings).
Prints the figures, then: preview fps=F config_set_ms=M
Usage: python bench/preview.py [--frames 100]"""
import argparse
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
STACK = ROOT / "build/bench/preview-1024x680"


def stack():
    from dome import stack as st
    from dome.sim import synth

    if not (STACK / "stack.json").exists():
        shutil.rmtree(STACK, ignore_errors=True)
        print(f"rendering the 1024x680 stack into {STACK} (once)", file=sys.stderr)
        synth.generate(STACK, synth.Scene(camera=synth.CameraModel(1024, 680)), name="preview bench")
    return st.open_stack(STACK)


def start(tmp: Path, root: Path) -> tuple[Path, subprocess.Popen]:
    sock = tmp / "domed.sock"
    proc = subprocess.Popen([sys.executable, "-m", "dome.daemon", "--sim", str(root), "--socket", str(sock),
                             "--sessions", str(tmp / "sessions"), "--calibrations", str(tmp / "cal"), "--no-fit"],
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            with socket.socket(socket.AF_UNIX) as s:
                s.connect(str(sock))
                return sock, proc
        except OSError:
            time.sleep(0.1)
    proc.kill()
    raise SystemExit("domed did not start")


def main():
    from dome.client import DaemonError, DomeClient

    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=100)
    args = ap.parse_args()
    root = stack().root
    with tempfile.TemporaryDirectory(prefix="bench-preview-") as tmp:
        sock, proc = start(Path(tmp), root)
        try:
            with DomeClient(str(sock)) as c:
                c.call("modlight.set", level=100)                     # (the object lit to frame by)
                first = c.call("camera.preview", reset=True)          # (the first frame builds the live view)
                t = time.perf_counter()
                for _ in range(args.frames):
                    frame = c.call("camera.preview")
                fps = args.frames / (time.perf_counter() - t)
                print(f"live view {frame['width']}x{frame['height']}: {fps:.1f} frames/s over {args.frames} "
                      f"(sharpness {first['sharpness']:.3g})")
                try:
                    t = time.perf_counter()
                    c.call("camera.config.set", values={"iso": "200"})
                    values = {s["name"]: s["value"] for s in c.call("camera.config.get")}
                    set_ms = 1000 * (time.perf_counter() - t)
                    assert values.get("imgsettings/iso") == "200", values.get("imgsettings/iso")
                    print(f"camera.config.set iso 200, read back: {set_ms:.1f} ms")
                    ms = f"{set_ms:.1f}"
                except DaemonError as exc:
                    print(f"camera.config.set: {exc}")
                    ms = "none"
        finally:
            proc.terminate()
            proc.wait(timeout=20)
    print(f"preview fps={fps:.1f} config_set_ms={ms}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
