"""The operator's command line, `dome`. Controller commands talk to the controller directly over its serial port."""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from . import __version__
from .console import DEFAULT_SOCKET, bar, check_covers, client_for, follow
from .ports import BAUD
from .protocol import ControllerError, LinkError, RangeError, messages


def _open_link(args):
    from .ports import PortError, PortSpec, open_controller  # (here so `dome --help` works without a serial stack)

    try:
        link, ident, _ = open_controller(PortSpec.parse(args.port), baud=args.baud)
    except PortError as exc:
        raise SystemExit(f"dome: {exc}\nCheck the cable and that no other program (a daemon?) holds the port."
                         ) from None
    return link, ident


def _enum_name(enum: str, value: int) -> str:
    return {v: k for k, v in messages.ENUMS[enum].items()}.get(value, str(value))


def cmd_identify(args):
    link, ident = _open_link(args)
    try:
        causes = messages.flag_names("reset_cause", ident["reset_cause"])
        ident = dict(ident, reset_cause_names=causes, firmware=f"{ident['fw_major']}.{ident['fw_minor']}."
                     f"{ident['fw_patch']}", build_id=f"{ident['build_id']:08x}")
        print(json.dumps(ident, indent=2) if args.json else
              "\n".join(f"{k:>16}: {v}" for k, v in ident.items()))
    finally:
        link.close()


def cmd_controller_status(args):
    link, _ = _open_link(args)
    try:
        st = link.call("STATUS")
        st = dict(st, state=_enum_name("state", st["state"]), alarm=_enum_name("alarm", st["alarm"]),
                  phase=_enum_name("phase", st["phase"]))
        print(json.dumps(st, indent=2) if args.json else "\n".join(f"{k:>16}: {v}" for k, v in st.items()))
    finally:
        link.close()


def cmd_test_fire(args):
    link, _ = _open_link(args)
    try:
        link.call("TEST_FIRE", lamp=args.lamp, pulse_us=args.pulse_us, confirm_us=args.confirm_us)
        while True:
            ev = link.next_event(timeout=2.0)
            if ev is None:
                raise SystemExit("dome: no result from the controller within 2 s")
            if ev.name == "FRAME" and ev.fields["frame"] == messages.PROTOCOL["test_fire_frame"]:
                status = _enum_name("frame_status", ev.fields["status"])
                print(f"lamp {args.lamp}: {status}")
                if status != "OK":
                    doc = messages.TABLE["enum"]["frame_status"][status].get("doc", "")
                    print(f"  {doc}")
                    return 1
                return 0
    finally:
        link.close()


def cmd_settings(args):
    link, _ = _open_link(args)
    try:
        for name, spec in messages.SETTINGS.items():
            if args.set and name in dict(args.set):
                link.call("SET_SETTING", key=name, value=int(dict(args.set)[name]))
        if args.set and args.save:
            link.call("SAVE_SETTINGS")
        for name, spec in messages.SETTINGS.items():
            value = link.call("GET_SETTING", key=name)["value"]
            print(f"{name:>16} = {value:<10} (default {spec['default']}, {spec['min']}..{spec['max']}): {spec['doc']}")
    finally:
        link.close()


def cmd_sim(args):
    import signal
    import threading

    from .sim import DomeSim
    from .sim.faults import FaultSpecError
    from .stack import StackError, open_stack

    if args.stack:
        try:
            stack = open_stack(args.stack)
        except StackError as exc:
            raise SystemExit(f"dome sim: {exc}") from None
        print(f"replaying {stack.name}: {len(stack.images)} lamps, {stack.shape()[1]}x{stack.shape()[0]} px"
              + "".join(f"\n  note: {w}" for w in stack.warnings))
    try:
        sim = DomeSim(camera=args.camera, time_scale=args.time_scale, faults=args.fault, stack=args.stack,
                      workdir=args.workdir)
    except FaultSpecError as exc:
        raise SystemExit(f"dome sim: {exc}") from None
    # Ctrl-C and SIGTERM set a flag rather than raise: an exception thrown into subprocess's poll() can leave its
    # wait lock held, and the simulator's stop then waits for it for ever.
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *a: stop.set())
    with sim:
        print(f"controller: {sim.port} ({BAUD} baud; use it like /dev/ttyACM0)")
        print(f"camera: sim:{sim.endpoint}" + ("" if args.stack else "  (no --stack: exposures only, no images)"))
        print(f"trace: {sim.trace_path}")
        print("Ctrl-C to stop.", flush=True)
        while not stop.wait(0.2) and sim.proc.poll() is None:
            pass
    return 0


def cmd_synth(args):
    from .sim import synth

    w, _, h = args.size.partition("x")
    spheres = [((-30.0 + 60.0 * (i % 2)), -28.0 + 56.0 * (i // 2), args.sphere_radius) for i in range(args.spheres)]
    scene = synth.Scene(camera=synth.CameraModel(width=int(w), height=int(h), field_mm=args.field_mm),
                        lobe=synth.Lobe(kind=args.lobe), spheres=spheres,
                        fiducial=(22.0, -35.0, 12.0, 6) if args.fiducial else None,
                        lamp_jitter_mm=args.lamp_jitter_mm, seed=args.seed, noise=not args.no_noise)

    def progress(done, total):
        print(f"\r{bar(done, total)} lamp {done - 1}", end="" if done < total else "\n", flush=True)

    s = synth.generate(args.out, scene, name=args.name or f"synthetic-seed{args.seed}", progress=progress)
    print(f"{len(s.images)} images and ground truth in {s.root}")
    return 0


def cmd_demo(args):
    from . import demo

    if args.console:
        return demo.serve_console(out_root=args.out, port=args.console)
    return demo.run(camera=args.camera, stack_dir=args.stack, faults=args.fault, out_root=args.out,
                    calibrate=not args.no_calibrate)


def _run_job(args, method: str, describe, **params) -> int:
    """Start a job, follow it to the end; the last line printed is the session folder."""
    with client_for(args) as c:
        c.subscribe()
        job = c.call(method, **params)
        print(describe(job))
        ev = follow(c, job["job"])
    print(ev.get("folder", ""))
    return 0 if ev.get("state") == "done" else 1


def cmd_capture(args):
    params = {"object": args.object, "operator": args.operator or "", "notes": args.notes or "", "wait": args.wait}
    if args.lamps:
        params["lamps"] = [int(x) for x in args.lamps.split(",")]
    return _run_job(args, "session.start", lambda j: f"queued as job {j['job']}"
                    + (f", behind {j['position'] - 1} job(s)" if j["position"] > 1 else ""), **params)


def cmd_resume(args):
    return _run_job(args, "session.resume", lambda j: f"resuming {args.session}: {len(j['remaining'])} lamps left",
                    session_id=args.session)


def _query(args, method: str):
    """Call one method; with --json print the raw answer and return None, else return it for formatting."""
    with client_for(args) as c:
        result = c.call(method)
    if args.json:
        print(json.dumps(result, indent=2))
        return None
    return result


def cmd_status(args):
    st = _query(args, "status")
    if st is None:
        return 0
    ctl = st["controller"]
    print(f"daemon: {st['state']}" + (f", session {st['session']['id']} ({st['session']['object']})"
                                      if st["session"] else ""))
    print(f"queue: {len(st['queue'])} job(s)" + "".join(f"\n  {j['kind']} {j['object']}" for j in st["queue"]))
    if st.get("queue_held"):
        print(f"queue held: {st['queue_held']}")
    if st.get("queue_waiting"):
        print(f"waiting for the operator: {st['queue_waiting']['object']} (`dome queue next` or the foot switch)")
    for sid in st.get("interrupted") or []:
        print(f"interrupted: {sid} (`dome resume {sid}` finishes it)")
    print(f"controller: firmware {ctl.get('fw_major')}.{ctl.get('fw_minor')}.{ctl.get('fw_patch')}, "
          f"board {ctl.get('board_id')}, boot {ctl.get('boot_id')}")
    cam = st["camera"] or {}
    print("camera: " + (f"cannot be read: {cam['problem']}" if "problem" in cam
                        else ", ".join(f"{k} {v}" for k, v in cam.items()) or "none"))
    cal = st.get("calibration")
    if cal:
        print(f"calibration: {cal['id']} ({cal['date']}): {cal['lamps']} lamps, {cal['spheres']} spheres, output "
              + (f"measured for {cal['outputs']}" if cal["outputs"] else "not measured") + f"\n  {cal['file']}")
    else:
        print("calibration: none in force (`dome calibrate` with the sphere target in the dome)")
    print(f"sessions: {st['sessions_dir']}")
    return 0


def cmd_sessions(args):
    rows = _query(args, "sessions.list")
    for r in rows or []:
        print(f"{r['id']:<48} {r['state']:<16} {r['frames']:>2}/{r['lamps']}  {r['reason']}")
    return 0


def cmd_abort(args):
    with client_for(args) as c:
        r = c.call("session.abort")
    print(f"aborting {r['aborting']}" if r["aborting"] else "nothing was running",
          f"(dropped {r['dropped_jobs']} queued job(s))" if r["dropped_jobs"] else "")
    return 0


def cmd_verify(args):
    from .session import Session, SessionError, ambient_line

    path = Path(args.session)
    if args.drift and args.against_fiducial:
        raise SystemExit("dome verify: --drift and --against-fiducial are two studies: give one")
    if args.drift:
        return _verify_drift(args, path)
    if args.against_fiducial:
        return _verify_against_fiducial(args, path)
    if not (path / "session.json").exists():
        with client_for(args) as c:
            path = Path(c.call("session.get", session_id=args.session)["folder"])
    try:
        report = Session.open(path).verification_report()
    except SessionError as exc:
        raise SystemExit(f"dome verify: {exc}") from None
    listed = Session.open(path, check_files=False)
    checks = listed.check_shots
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        for r in report:
            shift = f"{r['shift_px']:.3f}" if r["shift_px"] is not None else "-"
            print(f"lamp {r['lamp']:2d} {r['status']:<8} shift {shift:>6}  {r['reason']}")
        for c in checks:
            shift = f"{c['shift_px']:.3f}" if c.get("shift_px") is not None else "-"
            print(f"check shot (lamp {c['lamp']} again) {check_covers(c):<22} {c['status']:<8} "
                  f"shift {shift:>6}  {c.get('reason', '')}")
        print(ambient_line(listed))
        if (path / "fit" / "lampcheck.json").exists():      # the lamp check after the fit: lamps that moved
            lc = json.loads((path / "fit" / "lampcheck.json").read_text())
            for line in lc["flagged"]:
                print(f"LAMP CHECK: {line}")
            if not lc["flagged"]:
                print(f"lamp check: every lamp within {lc.get('bar_mm', lc['tolerance_mm']):.1f} mm of its "
                      "calibrated position" + (f" ({lc['note']})" if lc.get("note") else ""))
    return 0 if all(r["status"] == "ok" for r in report) and not any(c["status"] in ("moved", "mismatch")
                                                                     for c in checks) else 1


def _stack_folder(args, path: Path, option: str) -> Path:
    """The folder of a session id (asked of the daemon), or `path` itself when it is a folder."""
    if not path.is_dir():
        if os.sep in args.session or path.exists():   # a path, not a session id for the daemon
            raise SystemExit(f"dome verify {option}: {path} is not a folder: give a session id, or a session, "
                             "stack or .lp folder")
        with client_for(args) as c:
            path = Path(c.call("session.get", session_id=args.session)["folder"])
    return path


def _fiducial_box(text: str) -> tuple[int, int, int, int]:
    try:
        x0, y0, x1, y1 = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected X0,Y0,X1,Y1 in pixels") from None
    if x1 - x0 < 16 or y1 - y0 < 16 or x0 < 0 or y0 < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: the box must lie in the image and be 16 px or more each way")
    return x0, y0, x1, y1


def _stack_study(args, path: Path, option: str, run, plot) -> dict:
    """A `dome verify` study over a session's or a stack folder's frames: report = run(stack, progress), its plot
    drawn by plot(report, file) for --plot, and printed as JSON for --json (the caller prints it otherwise)."""
    from .stack import StackError, open_stack

    path = _stack_folder(args, path, option)
    try:
        report = run(open_stack(path), None if args.json else _frames_read)
    except (StackError, ValueError, OSError) as exc:
        raise SystemExit(f"dome verify {option}: {exc}") from None
    if args.plot:
        plot(report, args.plot)
    if args.json:
        print(json.dumps(report, indent=1))
    return report


def _verify_against_fiducial(args, path: Path) -> int:
    """dome verify --against-fiducial: each per-frame registration method against the motion a fiducial shows."""
    from . import regstudy

    def study(stack, progress):
        x0, y0, x1, y1 = box = args.against_fiducial
        h, w = stack.shape()
        if x1 > w or y1 > h:
            raise ValueError(f"the box {x0},{y0},{x1},{y1} reaches outside the {w}x{h} frames")
        return regstudy.registration_study(stack, box, progress=progress)

    report = _stack_study(args, path, "--against-fiducial", study, regstudy.plot_study)
    if args.json:
        return 0
    span = report["span_px"]
    print(f"fiducial: the camera moved over {span[0]:.2f} px in x and {span[1]:.2f} px in y across "
          f"{report['frames']} frames")
    for method, m in report["methods"].items():
        s = m["summary"]
        print(f"  {method:<15} {s['registered']} frames registered; error median {s['error_median_px']} px, "
              f"p95 {s['error_p95_px']}, max {s['error_max_px']}; {s['flagged']} flagged, "
              f"{s['moved']} moved past the limit; false alarms: {_lamps(s['false_alarms'])}; "
              f"misses: {_lamps(s['misses'])}")
    if args.plot:
        print(f"  plot: {args.plot}")
    return 0


def _frames_read(done: int, total: int) -> None:
    """A progress bar on stderr, for the studies that read every frame of a stack."""
    print(f"\r{bar(done, total)} frames read", end="" if done < total else "\n", file=sys.stderr, flush=True)


def _lamps(lamps: list[int]) -> str:
    return ", ".join(f"lamp {k}" for k in lamps) if lamps else "none"


def _verify_drift(args, path: Path) -> int:
    """dome verify --drift: the camera's drift over a session or a stack folder, from every pair of nearby lamps."""
    from . import drift

    report = _stack_study(args, path, "--drift", lambda stack, progress: drift.stack_drift(stack, progress=progress),
                          drift.plot_drift)
    if not args.json:
        verdict = ("the camera moved during the capture: check its mount, then shoot the session again"
                   if report["moved"] else "in register")
        print(f"drift over the capture {report['drift_px']:.2f} px (x {report['dx']:+.2f}, y {report['dy']:+.2f}; "
              f"limit {report['limit_px']:.2f}): {verdict}")
        print(f"  {report['frames']} frames in the order shot, {report['pairs']} lamp pairs within "
              f"{report['max_deg']:g} deg; positions scatter {report['scatter_px']:.2f} px about the line, pair "
              f"readings {report['residual_px']:.2f} px rms about the positions")
        if args.plot:
            print(f"  plot: {args.plot}")
    return 1 if report["moved"] else 0


def _setting_pair(text: str):
    name, _, value = text.partition("=")
    if name not in messages.SETTINGS or not value:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE with NAME one of {', '.join(messages.SETTINGS)}")
    return name, value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dome", description="Control a photometric-stereo illumination dome.")
    p.add_argument("--version", action="version", version=f"dome {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    _add_controller_commands(sub)
    _add_daemon_commands(sub)
    _add_simulator_commands(sub)
    from . import footswitchcli, queuecli, shotcli
    from .calibration import cli as calibration_cli
    from .export import cli as export_cli
    from .fit import cli as fit_cli
    for commands in (queuecli, shotcli, footswitchcli, fit_cli, export_cli, calibration_cli):   # (their commands)
        commands.add_commands(sub)
    return p


def _add_controller_commands(sub):
    """dome controller …: the controller over its serial port, without the daemon."""
    ctl = sub.add_parser("controller", help="talk to the dome controller directly over its serial port")
    ctl.add_argument("--port", default="/dev/dome", help="serial device (default /dev/dome), or usb, usb:VID:PID[:SERIAL] to find it (docs/hardware.md)")
    ctl.add_argument("--baud", type=int, default=BAUD)
    ctl_sub = ctl.add_subparsers(dest="action", required=True)
    c = ctl_sub.add_parser("identify", help="firmware and protocol version, board id, reset cause")
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=cmd_identify)
    c = ctl_sub.add_parser("status", help="state, alarm, current frame")
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=cmd_controller_status)
    c = ctl_sub.add_parser("test-fire", help="fire one lamp and report whether the photodiode saw it")
    c.add_argument("lamp", type=int)
    c.add_argument("--pulse-us", type=int, default=500)
    c.add_argument("--confirm-us", type=int, default=5000)
    c.set_defaults(func=cmd_test_fire)
    c = ctl_sub.add_parser("settings", help="show (and with --set, change) the persistent settings")
    c.add_argument("--set", type=_setting_pair, action="append", metavar="NAME=VALUE")
    c.add_argument("--save", action="store_true", help="write the changed settings to EEPROM")
    c.set_defaults(func=cmd_settings)


def _add_daemon_commands(sub):
    """The commands that talk to domed through its socket."""
    def daemon_cmd(name, help_text, func):
        c = sub.add_parser(name, help=help_text)
        c.add_argument("--socket", default=DEFAULT_SOCKET, help=f"domed's socket (default {DEFAULT_SOCKET})")
        c.set_defaults(func=func)
        return c

    c = daemon_cmd("capture", "capture a session through the daemon, with live per-frame progress", cmd_capture)
    c.add_argument("--object", required=True, help="what is on the baseplate (names the session folder)")
    c.add_argument("--operator")
    c.add_argument("--notes")
    c.add_argument("--lamps", help="comma-separated lamp numbers (default: all)")
    c.add_argument("--wait", action="store_true", help="wait for the operator: `dome queue next` or the foot switch")
    c = daemon_cmd("resume", "continue a session from its first missing or failed lamp", cmd_resume)
    c.add_argument("session", help="session id (folder name)")
    c = daemon_cmd("status", "what the daemon is doing, its devices and calibration", cmd_status)
    c.add_argument("--json", action="store_true")
    c = daemon_cmd("sessions", "list sessions", cmd_sessions)
    c.add_argument("--json", action="store_true")
    daemon_cmd("abort", "stop the running session now (lamps off) and drop the queue", cmd_abort)
    c = daemon_cmd("verify", "the per-frame verification report of a session", cmd_verify)
    c.add_argument("session", help="session id, or the session folder (with --drift, any stack or .lp folder)")
    c.add_argument("--json", action="store_true")
    c.add_argument("--drift", action="store_true",
                   help="the camera's drift over the whole capture, from every pair of nearby lamps (see README)")
    c.add_argument("--against-fiducial", type=_fiducial_box, metavar="X0,Y0,X1,Y1",
                   help="a capture with a matte target in view (the box, in pixels): how each per-frame "
                        "registration method reads it against the motion the target shows (see README)")
    c.add_argument("--plot", metavar="PNG", help="with --drift or --against-fiducial: the study as a picture")


def _add_simulator_commands(sub):
    """The simulated dome, synthetic stacks and the demo."""
    c = sub.add_parser("sim", help="run the simulated dome (the real firmware in simavr) until Ctrl-C")
    c.add_argument("--stack", help="recorded stack (stack folder or .lp folder) for the camera to replay")
    c.add_argument("--camera", choices=["fast", "dslr"], default="fast", help="camera timing profile")
    c.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="NAME[:key=value,...]: drift, misfire, miswired, double-flash, late-xsync, no-xsync, "
                        "camera-busy, unplug, late-file, serial-noise, brownout, interlock (see hw-sim/README.md)")
    c.add_argument("--time-scale", type=float, default=1.0, help="simulated seconds per second (0: flat out)")
    c.add_argument("--workdir", help="folder for the pty link, trace and endpoint (default: a temporary one)")
    c.set_defaults(func=cmd_sim)
    c = sub.add_parser("synth", help="render a synthetic stack with ground truth")
    c.add_argument("out")
    c.add_argument("--seed", type=int, default=1)
    c.add_argument("--size", default="320x240", help="WxH pixels")
    c.add_argument("--field-mm", type=float, default=80.0, help="width of the view at the baseplate")
    c.add_argument("--lobe", choices=["lorentzian", "ggx", "none"], default="lorentzian")
    c.add_argument("--spheres", type=int, default=0, help="chrome balls on the baseplate (for calibration)")
    c.add_argument("--sphere-radius", type=float, default=12.7, help="mm")
    c.add_argument("--fiducial", action="store_true", help="add a matte checkerboard (for registration)")
    c.add_argument("--lamp-jitter-mm", type=float, default=0.0, help="true lamp positions off nominal by up to this")
    c.add_argument("--no-noise", action="store_true")
    c.add_argument("--name")
    c.set_defaults(func=cmd_synth)
    c = sub.add_parser("demo", help="run a capture sequence on the simulated dome and check it")
    c.add_argument("--camera", choices=["fast", "dslr"], default="fast")
    c.add_argument("--stack", help="replay this stack instead of rendering a synthetic one")
    c.add_argument("--fault", action="append", default=[], metavar="SPEC")
    c.add_argument("--out", default="out/demo", help="where the capture folder goes")
    c.add_argument("--no-calibrate", action="store_true", help="skip the lamp calibration (nominal positions); "
                                                               "also skipped with --stack or --fault")
    c.add_argument("--console", nargs="?", type=int, const=8017, metavar="PORT",
                   help="serve the simulated dome with the web console on 127.0.0.1:PORT (8017) until Ctrl-C")
    c.set_defaults(func=cmd_demo)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args) or 0
    except ControllerError as exc:
        print(f"dome: {exc}", file=sys.stderr)
        return 2
    except (RangeError, LinkError) as exc:
        print(f"dome: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:
        from .client import DaemonError

        if isinstance(exc, DaemonError):
            print(f"dome: {exc}", file=sys.stderr)
            return 2
        raise
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
