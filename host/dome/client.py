"""Python client for domed's JSON-RPC 2.0 socket API (docs/api.md)."""
from __future__ import annotations

import itertools
import json
import os
import socket
from typing import Iterator


class DaemonError(RuntimeError):
    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


class DomeClient:
    """One connection to domed. call() for methods; events() after subscribe() for the event stream."""

    def __init__(self, path: str = "/run/dome/domed.sock", timeout: float | None = 30.0, token: str | None = None):
        """path: the Unix socket, or tcp://127.0.0.1:PORT (then token, default $DOME_TOKEN, is sent first)."""
        self.path, self.timeout = path, timeout
        tcp = path.startswith("tcp://")
        try:
            if tcp:
                host, _, port = path[6:].rpartition(":")
                self.sock = socket.create_connection((host.strip("[]"), int(port)), timeout=timeout)
            else:
                self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                self.sock.settimeout(timeout)
                self.sock.connect(path)
        except (FileNotFoundError, ConnectionRefusedError):
            raise DaemonError(-1, f"domed is not running (nothing at {path}): start it with `domed` or "
                                  "`systemctl start domed`") from None
        except PermissionError:
            raise DaemonError(-1, f"no permission for {path}: add yourself to the dome group") from None
        self._file = self.sock.makefile("rb")
        self._ids = itertools.count(1)
        self._backlog: list[dict] = []
        if tcp:
            token = token if token is not None else os.environ.get("DOME_TOKEN", "")
            self.call("auth", token=token)

    def close(self):
        self._file.close()
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _send(self, obj):
        self.sock.sendall((json.dumps(obj) + "\n").encode())

    def _read(self) -> dict:
        line = self._file.readline()
        if not line:
            raise DaemonError(-1, "domed closed the connection")
        return json.loads(line)

    def call(self, method: str, **params):
        rid = next(self._ids)
        self.sock.settimeout(self.timeout)
        self._send({"jsonrpc": "2.0", "id": rid, "method": method, "params": params})
        while True:
            msg = self._read()
            if msg.get("id") == rid:
                if "error" in msg:
                    raise DaemonError(msg["error"]["code"], msg["error"]["message"])
                return msg["result"]
            if msg.get("method") == "event":
                self._backlog.append(msg["params"])  # events that came while we waited

    def subscribe(self):
        return self.call("subscribe")

    def events(self, timeout: float | None = None) -> Iterator[dict]:
        """The event stream (after subscribe()). Events can be minutes apart (a fit compiling its kernels, a
        camera taking a long exposure), so by default it waits as long as the daemon is there; a daemon that goes
        away ends it with DaemonError. timeout: give up (socket.timeout) after that many seconds of silence."""
        while True:
            while self._backlog:
                yield self._backlog.pop(0)
            self.sock.settimeout(timeout)      # (a call() made between events sets its own)
            msg = self._read()
            if msg.get("method") == "event":
                yield msg["params"]
