"""domed's command line: options over the configuration file, then the daemon until SIGTERM."""
from __future__ import annotations

import argparse
import logging
import signal

from .config import DaemonConfig
from .server import Daemon


def main(argv=None):
    ap = argparse.ArgumentParser(prog="domed", description="The dome daemon (JSON-RPC 2.0 over a Unix socket).")
    ap.add_argument("--config", help="TOML configuration (see docs/domed.toml)")
    ap.add_argument("--socket", help="override the socket path")
    ap.add_argument("--tcp", metavar="127.0.0.1:PORT", help="also serve TCP on localhost (needs --token-file)")
    ap.add_argument("--console", metavar="HOST:PORT", help="also serve the web console (127.0.0.1:8017; another "
                    "address needs --token-file)")
    ap.add_argument("--modbus", metavar="HOST:PORT", help="also serve the Modbus TCP register map (docs/modbus.md)")
    ap.add_argument("--token-file", help="the TCP clients' token (one line, 16+ characters)")
    ap.add_argument("--sessions", help="override the sessions folder")
    ap.add_argument("--calibrations", help="override the calibrations folder (versions and the active pointer)")
    ap.add_argument("--calibration", help="use this lamp calibration file (instead of the folder's active one)")
    ap.add_argument("--camera-model", help="camera file (dome camera-calibrate)")
    ap.add_argument("--sim", metavar="STACK", help="run on a simulated dome replaying STACK (for trials and tests)")
    ap.add_argument("--fault", action="append", default=[], help="with --sim: a fault spec (see hw-sim/README.md)")
    ap.add_argument("--no-fit", action="store_true", help="do not fit sessions after capture ([fit] after_capture)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="domed: %(message)s")
    try:
        cfg = DaemonConfig.load(args.config) if args.config else DaemonConfig()
    except (OSError, ValueError) as exc:
        raise SystemExit(f"domed: {exc}") from None
    for attr, value in (("socket", args.socket), ("tcp", args.tcp), ("console", args.console), ("modbus", args.modbus), ("token_file", args.token_file),
                        ("sessions_dir", args.sessions), ("calibrations_dir", args.calibrations),
                        ("calibration_file", args.calibration), ("camera_model_file", args.camera_model)):
        if value:                                   # a command-line option overrides the config file's key
            setattr(cfg, attr, value)
    if args.sim:
        cfg.controller_port, cfg.sim_stack, cfg.sim_faults = "sim", args.sim, args.fault
    if args.no_fit:
        cfg.fit_after_capture = False
    d = Daemon(cfg)
    signal.signal(signal.SIGTERM, lambda *a: d.stop())
    try:
        d.run()
    except KeyboardInterrupt:
        d.stop()
    return 0

