"""domed: the dome daemon. Owns the controller and the camera, runs capture sessions one at a time from a
journalled queue, and serves JSON-RPC 2.0 over a Unix socket (and TCP on localhost, with a token); docs/api.md.

Its rooms: config.py (the TOML schema), devices.py (controller, camera, host lines), jobqueue.py (the queue on
disk), jobs.py (the worker: capture, fit, calibration solve), api.py with params.py (the methods and their declared
parameters), transport.py (the sockets, every input bounded), notify.py (telling the operator), server.py (the
daemon's life: start-up checks, recovery, the event loop), main.py (the command line). Imports go one way: server
→ jobs, api, transport → the rest; nothing here imports server.
"""
from .config import DaemonConfig
from .errors import (BUSY, DEVICE, INTERNAL, INVALID_PARAMS, INVALID_REQUEST, METHOD_NOT_FOUND, NOT_AVAILABLE,
                     NOT_FOUND, PARSE_ERROR, UNAUTHORIZED, RpcError)
from .main import main
from .server import Daemon

__all__ = ["DaemonConfig", "Daemon", "RpcError", "main", "BUSY", "DEVICE", "INTERNAL", "INVALID_PARAMS",
           "INVALID_REQUEST", "METHOD_NOT_FOUND", "NOT_AVAILABLE", "NOT_FOUND", "PARSE_ERROR", "UNAUTHORIZED"]
