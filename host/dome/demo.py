"""`dome demo`: the whole system on the simulated dome, as far as it is built.

Today: a synthetic metallic relief is rendered with ground truth (or a recorded stack is given); the real firmware
runs in simavr behind a pty; the host protocol Link drives a 64-lamp sequence; the simulated camera replays the
stack for each exposure and serves the files; every file is downloaded, stored atomically with its checksum,
and checked against the frame it should be. The result is a stack folder (stack.json + images) whose path is the
last line printed. The daemon, per-frame registration checks and fitting are not built yet; the demo says so.
"""
from __future__ import annotations

import shutil
import sys
import time
from pathlib import Path

import numpy as np
import serial

from . import stack as st
from .controller import Controller
from .protocol import Link
from .sim import DomeSim, synth

NOT_YET = "the daemon and its socket API, per-frame registration checks, lamp calibration, photometric fitting"


def _bar(done: int, total: int, width: int = 32) -> str:
    filled = int(width * done / total)
    return "[" + "#" * filled + "-" * (width - filled) + f"] {done:2d}/{total}"


def run(camera: str = "fast", out_root: str | Path = "out/demo", stack_dir: str | None = None, faults=(),
        out=sys.stdout) -> int:
    t0 = time.monotonic()
    folder = Path(out_root) / time.strftime("%Y%m%d-%H%M%S")
    (folder / "images").mkdir(parents=True, exist_ok=True)
    if stack_dir:
        source = st.open_stack(stack_dir)
    else:
        print("rendering a synthetic metallic relief under 64 lamps (ground truth kept) ...", file=out, flush=True)
        source = synth.generate(folder / "source", synth.Scene(camera=synth.CameraModel(width=240, height=180)),
                                name="demo-relief")
    lamps = source.lamp_indices
    with DomeSim(camera=camera, faults=faults, stack=source.root) as sim:
        port = serial.Serial(sim.port, 250000, timeout=0.05)
        with Link(port) as link, sim.simulated_camera(source) as cam:
            ident = link.identify()
            print(f"controller: firmware {ident['fw_major']}.{ident['fw_minor']}.{ident['fw_patch']} "
                  f"(build {ident['build_id']:08x}), protocol {ident['proto']}, {ident['lamp_count']} lamps, "
                  f"in simavr on {sim.port}", file=out)
            ctl = Controller(link)
            seq = ctl.load(ctl.plan(lamps, pulse_us=500, xsync_timeout_ms=2000, confirm_us=5000), release_ms=20)
            frames, images, checks = [], [], []
            tty = getattr(out, "isatty", lambda: False)()

            def on_frame(r):
                frames.append(r)
                ev = cam.wait_for_event(timeout=10)
                if ev.kind != "file_added":
                    checks.append(f"frame {r.frame}: no image from the camera ({ev.kind})")
                    return "advance"
                name = f"images/lamp{r.lamp:02d}{Path(ev.name).suffix}"
                tmp = folder / (name + ".part")
                tmp.write_bytes(cam.download(ev.folder, ev.name))
                tmp.replace(folder / name)
                img = st.read_image(folder / name)
                ref = source.read(lamps.index(r.lamp))
                # The camera adds sensor noise: the capture must match its own lamp's image, not a neighbour's.
                err = float(np.abs(img - ref).mean())
                if r.frame + 1 < len(lamps):
                    other = float(np.abs(img - source.read(lamps.index(lamps[r.frame + 1]))).mean())
                    if not err < other:
                        checks.append(f"frame {r.frame}: looks more like lamp {lamps[r.frame + 1]} than {r.lamp}")
                images.append(st.StackImage(lamp=r.lamp, file=name))
                line = (f"{_bar(len(frames), len(lamps))} lamp {r.lamp:2d} {r.status:<9} "
                        f"X-sync→fire {r.t_fire - r.t_xsync} µs, light after {r.t_confirm - r.t_fire} µs, "
                        f"image error {err:.4f}")
                print(("\r" + line) if tty else line, end="" if tty else "\n", file=out, flush=True)
                return "advance"

            outcome = ctl.run(seq, on_frame=on_frame, timeout_s=30)
            if tty:
                print(file=out)
            retrans = link.stats.retransmissions
        rc = sim.stop()
        violations = sim.violations()
    st.write_manifest(folder, f"demo capture of {source.name}", [source.lamp(k) for k in lamps], images,
                      encoding="linear", camera=source.camera,
                      extra={"frames": [vars(f) for f in frames], "source": str(source.root)})
    captured = st.open_stack(folder)
    ok = (outcome.state == "DONE" and len(frames) == len(lamps) and all(f.ok for f in frames) and not checks
          and not violations and rc == 0 and not captured.verify_checksums())
    print(f"sequence {outcome.state}: {sum(f.ok for f in frames)}/{len(lamps)} frames confirmed by the photodiode, "
          f"{len(images)} images stored with sha256, each matching its lamp: {'yes' if not checks else checks}",
          file=out)
    print(f"safety monitor: {len(violations)} violations; link retransmissions: {retrans}; "
          f"wall time {time.monotonic() - t0:.1f} s", file=out)
    print(f"not built yet: {NOT_YET}.", file=out)
    print("demo " + ("PASSED" if ok else "FAILED"), file=out)
    if not stack_dir and ok:
        shutil.rmtree(folder / "source/images", ignore_errors=True)  # keep its ground truth, drop the copies
    print(folder.resolve(), file=out)
    return 0 if ok else 1
