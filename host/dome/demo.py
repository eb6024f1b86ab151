"""`dome demo`: the whole system on the simulated dome.

It renders a chrome-sphere calibration target and a synthetic metallic relief with ground truth, both lit by the
same lamps, which sit up to 10 mm off their nominal places (or takes a recorded stack instead of the relief), and
starts the daemon `domed` on a simulated dome (the real firmware in simavr behind a pty, the simulated camera).
With the target in the dome it calibrates the lamps through the socket API (as `dome calibrate` does) and checks
the positions against the truth; then it places the relief and captures a session exactly as `dome capture` does — every frame stored atomically, checksummed and
verified as it arrives — and exits 0 only if the session completed with every frame verified. Its last line is
the session folder. The daemon fits the session as soon as it is captured (normals, albedo, gloss and lobe maps,
previews, report in SESSION/fit); the demo then checks the normals against the synthetic ground truth and renders
the object under two new lights (SESSION/fit/relit.png) and a short flyover (SESSION/fit/flyover.mp4).
"""
from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .client import DomeClient
from .session import Session, ambient_line


def run(camera: str = "fast", out_root: str | Path = "out/demo", stack_dir: str | None = None, faults=(),
        out=sys.stdout, calibrate: bool = True) -> int:
    t0 = time.monotonic()
    root = Path(out_root).resolve()
    root.mkdir(parents=True, exist_ok=True)
    # A recorded stack has its own lamps, and faults count the simulator's shots from its start: both run on the
    # stack's geometry without the calibration step.
    calibrate = calibrate and stack_dir is None and not faults
    target = root / "sphere-target"
    true_lamps = _render_target(root, target, out) if calibrate else None
    recorded = stack_dir is not None
    if stack_dir is None:
        stack_dir = _render_relief(root, true_lamps, out)
    ev = _capture(root, target if calibrate else Path(stack_dir), Path(stack_dir), recorded, calibrate, true_lamps,
                  faults, out)
    ok = ev is not None and ev.get("state") == "done"
    folder = Path(ev.get("folder", "")) if ev else Path()
    if ok:
        ok = _verification_checks(folder, out) and _fit_checks(folder, stack_dir, out)
    print(f"wall time {time.monotonic() - t0:.1f} s", file=out)
    print(f"to see the session in the web console: dome demo --console --out {out_root} (or make console)", file=out)
    print("demo " + ("PASSED" if ok else "FAILED"), file=out)
    print(folder, file=out)
    return 0 if ok else 1


def serve_console(out_root: str | Path = "out/demo", port: int = 8017, out=sys.stdout) -> int:
    """The simulated dome with the web console, its sessions those of `dome demo` in out_root (the relief is
    rendered when missing, and placed in the dome), served on 127.0.0.1:PORT until Ctrl-C."""
    root = Path(out_root).resolve()
    stack_dir = root / "synthetic-relief"
    if not (stack_dir / "stack.json").exists():
        root.mkdir(parents=True, exist_ok=True)
        stack_dir = _render_relief(root, None, out)
    sock = Path(tempfile.mkdtemp(prefix="domed-")) / "domed.sock"
    cmd = [sys.executable, "-m", "dome.daemon", "--sim", str(stack_dir), "--socket", str(sock),
           "--sessions", str(root / "sessions"), "--calibrations", str(root / "calibrations"),
           "--console", f"127.0.0.1:{port}"]
    daemon = subprocess.Popen(cmd)
    print(f"the web console: http://127.0.0.1:{port}/ (the simulated dome, sessions in {root / 'sessions'}; "
          "Ctrl-C stops it)", file=out, flush=True)
    try:
        return daemon.wait()
    except KeyboardInterrupt:
        daemon.terminate()
        daemon.wait(timeout=30)
        return 0


def _render_target(root: Path, target: Path, out) -> list:
    """The calibration target rendered (once) under the simulated dome's true lamps; returns those lamps."""
    import shutil

    from .sim import synth
    from .sim.calibscene import CalibrationScene, generate
    from .stack import open_stack

    shutil.rmtree(root / "calibrations", ignore_errors=True)     # a first calibration, against nominal
    if not (target / "stack.json").exists():
        print("rendering the calibration target (four 2-inch chrome balls) under 64 lamps ...", file=out, flush=True)
        generate(target, CalibrationScene(camera=synth.CameraModel(width=1000, height=750, field_mm=440.0)),
                 name="demo-sphere-target")
    return open_stack(target).truth["lamp_positions_mm"]


def _render_relief(root: Path, true_lamps, out) -> Path:
    from .sim import synth

    print("rendering a synthetic metallic relief under the same lamps, ground truth kept ...", file=out, flush=True)
    stack_dir = root / "synthetic-relief"
    synth.generate(stack_dir, synth.Scene(camera=synth.CameraModel(width=320, height=240),
                                          lamp_positions_mm=true_lamps), name="demo-relief")
    return stack_dir


def _capture(root: Path, first: Path, stack_dir: Path, recorded: bool, calibrate: bool, true_lamps, faults,
             out) -> dict | None:
    """domed on a simulated dome showing `first`: the calibration (when asked), then the object placed and one
    session captured through the socket API. Returns the job's last event, None when domed did not start or the
    calibration failed."""
    from .console import follow
    from .stack import open_stack

    sock = Path(tempfile.mkdtemp(prefix="domed-")) / "domed.sock"
    cmd = [sys.executable, "-m", "dome.daemon", "--sim", str(first), "--socket", str(sock),
           "--sessions", str(root / "sessions"), "--calibrations", str(root / "calibrations")] + [
        a for f in faults for a in ("--fault", f)]
    print("starting domed on a simulated dome (the real firmware in simavr) ...", file=out, flush=True)
    daemon = subprocess.Popen(cmd)
    try:
        deadline = time.monotonic() + 60
        while not _answers(sock):      # (the socket's file is there a moment before it listens)
            if daemon.poll() is not None or time.monotonic() > deadline:
                print("demo FAILED: domed did not start", file=out)
                return None
            time.sleep(0.05)
        with DomeClient(str(sock)) as c:
            ctl = c.call("status")["controller"]
            print(f"controller: firmware {ctl['fw_major']}.{ctl['fw_minor']}.{ctl['fw_patch']} "
                  f"(build {ctl['build_id']:08x}), protocol {ctl['proto']}, {ctl['lamp_count']} lamps", file=out)
            c.subscribe()
            if calibrate:
                if not _calibrate(c, true_lamps, out):
                    print("demo FAILED: the lamp calibration", file=out)
                    return None
                c.call("sim.place", stack=str(stack_dir.resolve()))
                print("the relief is in the dome", file=out)
            if recorded:
                name = open_stack(stack_dir).name or stack_dir.name
                what = f"recorded stack {stack_dir.resolve()} replayed"
            else:
                name, what = "demo relief", "synthetic metallic relief"
            job = c.call("session.start", object=name, operator="dome demo", notes=f"{what}, simulated dome")
            return follow(c, job["job"], out=out)
    finally:
        daemon.terminate()
        daemon.wait(timeout=30)


def _answers(sock: Path) -> bool:
    """Whether a domed answers on the socket."""
    from .client import DaemonError

    try:
        with DomeClient(str(sock)) as c:
            c.call("status")
        return True
    except (DaemonError, OSError):
        return False


def _verification_checks(folder: Path, out) -> bool:
    """Every frame of the session verified."""
    s = Session.open(folder)
    report = s.verification_report()
    n = len(s.manifest["lamps"])
    shifts = [r["shift_px"] for r in report if r["shift_px"] is not None]
    print(f"verified: {sum(r['status'] == 'ok' for r in report)}/{n} frames; largest measured shift "
          f"{max(shifts):.2f} px; exports: stack.json, export/dirs.lp", file=out)
    ratios = [b.ratio for b in s.brackets.values()]
    print(f"HDR: {len(ratios)} of {n} frames clipped and bracketed at a shorter pulse" +
          (f" (their light 1/{min(ratios):.2f} to 1/{max(ratios):.2f} of the frame's, measured)" if ratios else ""),
          file=out)
    print(ambient_line(s), file=out)
    return len(report) == n and all(r["status"] == "ok" for r in report)


def _calibrate(c, true_lamps, out) -> bool:
    """Calibrate the lamps from the sphere target now in the dome; check them against the truth."""
    import numpy as np

    from .console import follow

    job = c.call("calibration.run", target="spheres", sphere_diameter_mm=50.8)
    print(f"calibrating the lamps from the sphere target (job {job['job']}) ...", file=out, flush=True)
    ev = follow(c, job["job"], out=out)
    cal_ev = ev.get("calibration") or {}
    if cal_ev.get("ev") != "calibration_finished":
        return False
    cal = c.call("calibration.get")
    err = np.array([np.linalg.norm(np.array(r["position_mm"]) - true_lamps[r["lamp"]]) for r in cal["lamps"]
                    if r["ok"]])
    moved = np.array([r["change_mm"] for r in cal["lamps"] if r["ok"] and r.get("change_mm") is not None])
    print(f"calibration {cal['id']}: {len(err)} lamps, off nominal by up to {moved.max():.1f} mm; against the "
          f"truth {np.sqrt(np.mean(err ** 2)):.2f} mm rms, {err.max():.2f} mm max; report {cal_ev['report']}",
          file=out)
    return len(err) == 64 and err.max() < 3.0


def _fit_checks(folder: Path, stack_dir, out) -> bool:
    """The daemon's fit of the session: normals against the ground truth (synthetic stacks), a relit image and a
    short flyover rendered from the maps."""
    import json

    import numpy as np

    from . import stack as st
    from .fit.flyover import parse_keys, write_flyover
    from .fit.relight import load_maps, parse_lights, relight
    from .fit.report import truth_errors

    fit = folder / "fit"
    if not (fit / "normals.exr").exists():
        print("demo: the session has no fit (SESSION/fit/normals.exr missing)", file=out)
        return False
    ok = True
    t = truth_errors(fit, st.open_stack(stack_dir))
    if t:
        print(f"fit: normals {t['normals']['mean']:.2f} deg mean error on the relief (plain least squares "
              f"{t['normals_ls']['mean']:.2f} deg); maps, previews and index.html in {fit}", file=out)
        ok = t["normals"]["mean"] < 1.5
    maps = load_maps(fit)
    lights, _ = parse_lights(["30,35", "210,60"])
    img = relight(maps, lights) * 0.5 / max(float(np.percentile(maps.albedo, 99)), 1e-4)
    st.write_image(fit / "relit.png", st.linear_to_srgb(img), "uint16")
    info = write_flyover(maps, parse_keys("0,30;90,45,80,60,160,120;180,30"), fit / "flyover.mp4",
                         width=640, height=360, step_deg=1.0)
    print(f"rendered: relit.png (two lights), flyover.mp4 ({info['frames']} frames at {info['fps']} frames/s)",
          file=out)
    summary = json.loads((fit / "fit.json").read_text())["stats"]
    print(f"fit took {summary['seconds']} s ({summary['megapixels_per_second']} MP/s)", file=out)
    return ok
