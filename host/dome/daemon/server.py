"""The daemon itself: what it holds (devices, queue, calibration in force, subscribers), its start-up checks (one
daemon per sessions folder and socket, nothing opened before the options are sound), its recovery after a crash,
and its event loop serving the transports."""
from __future__ import annotations

import asyncio
import logging
import os
import socket as socketlib
import stat
import threading
import time
from pathlib import Path

from .. import events
from ..focus import FocusTracker
from ..footswitch import FootswitchConfig, open_hidapi
from ..ownership import OwnedElsewhere, OwnerLock
from ..session import Session
from . import api, shotapi  # noqa: F401 (shotapi registers the shot set-up methods)
from .config import DaemonConfig
from .devices import Devices
from .footswitch import FootswitchReader
from .errors import RpcError
from .jobqueue import Job, JobQueue
from .jobs import work
from .notify import Notifier, NotifyConfig
from .transport import Limits, RpcServer, quiet_accept_errors

log = logging.getLogger("domed")

LOCAL_HOSTS = ("127.0.0.1", "::1", "localhost")
FOLDER_LOCK = ".domed.lock"    # in the sessions folder: held by the one daemon that works there
STOP_WAIT_S = 10.0             # on SIGTERM, how long the job in hand is given to end before the devices close


class Daemon:
    def __init__(self, cfg: DaemonConfig):
        self.cfg = cfg
        self.devices = Devices(cfg)
        Path(cfg.sessions_dir).mkdir(parents=True, exist_ok=True)
        try:
            self.queue = JobQueue(Path(cfg.sessions_dir))   # what was queued (and running) before a restart
        except ValueError as exc:
            raise SystemExit(f"domed: {exc}") from None
        self.current: dict | None = None       # {"session": id, "object": ..., "engine": ...}
        # {"id", "object"}: the session this daemon shot last; after a restart, the folder's newest
        newest = Session.newest(cfg.sessions_dir)
        self.last_session: dict | None = {"id": newest.id, "object": newest.manifest["object"]} if newest else None
        self.interrupted: list[str] = []       # sessions a crash left, not resumed yet (held for the operator)
        self.subscribers: set[asyncio.Queue] = set()
        self.loop: asyncio.AbstractEventLoop | None = None
        self.stopping = threading.Event()
        self._folder_lock = OwnerLock(Path(cfg.sessions_dir) / FOLDER_LOCK)
        self.modbus = None                     # the Modbus TCP view ([modbus] listen), when configured
        self.notifier = Notifier(NotifyConfig.from_dict(cfg.notify))
        self.focus = FocusTracker()            # the focus aid's best figure since the operator's last reset
        self.liveview = shotapi.LiveView(self.publish, lambda: bool(self.subscribers), lambda: bool(self.current))
        self.modlight: dict | None = None      # the modelling light as last read from the controller
        self.footswitch = None                 # the foot switch's reader ([footswitch]), once running
        self.footswitch_opener = open_hidapi   # how it opens the pedal (the tests': a replaying device)
        from ..calibration.store import CalibrationStore

        self.store = CalibrationStore(cfg.calibrations_dir)
        self.calibration, self.calibration_file = self._load_calibration()

    @property
    def pending(self) -> list[Job]:
        return self.queue.pending()

    def _load_calibration(self) -> tuple[dict | None, str | None]:
        """The calibration in force: the configured file, else the calibrations folder's active one."""
        from ..calibration.calibrate import load_calibration

        path = self.cfg.calibration_file or self.store.active_path()
        if not path:
            return None, None
        try:
            return load_calibration(path), str(path)
        except ValueError as exc:
            raise SystemExit(f"domed: {exc} — fix or remove it ([calibration] file in the config, or the "
                             f"'active' pointer in {self.store.folder})") from None

    @property
    def calibration_id(self) -> str | None:
        return self.calibration["id"] if self.calibration else None

    def publish(self, event: dict):
        """Called from any thread; fans the event out to every subscriber, and to the notifications."""
        if events.strict():
            events.check(event)
        self.notifier.event(event)
        if self.loop is None:
            return
        msg = {"jsonrpc": "2.0", "method": "event", "params": dict(event, time=round(time.time(), 3))}
        for q in list(self.subscribers):
            self.loop.call_soon_threadsafe(q.put_nowait, msg)

    def dispatch(self, msg) -> dict | None:
        return api.dispatch(self, msg)

    # ------------------------------------------------------------------ start-up
    def _modbus_address(self) -> tuple[str, int]:
        host, _, port = self.cfg.modbus.rpartition(":")
        host = host.strip("[]")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise SystemExit(f"domed: [modbus] listen = {self.cfg.modbus!r}: give HOST:PORT, e.g. 127.0.0.1:5020 "
                             "(Modbus has no authentication: listen only on a network you trust)")
        if host not in LOCAL_HOSTS and not self.cfg.modbus_allow_remote:
            raise SystemExit(f"domed: [modbus] listen = {self.cfg.modbus!r}: Modbus has no authentication, so it "
                             "listens on this computer only (127.0.0.1) unless [modbus] allow_remote = true "
                             "(docs/modbus.md)")
        return host, int(port)

    def _tcp_settings(self) -> tuple[str, int, str]:
        host, _, port = self.cfg.tcp.rpartition(":")
        host = host.strip("[]")
        if host not in LOCAL_HOSTS or not port.isdigit() or not 0 < int(port) < 65536:
            raise SystemExit(f"domed: [daemon] tcp = {self.cfg.tcp!r}: give 127.0.0.1:PORT with a port 1..65535 "
                             "(localhost only; reach it from elsewhere through an SSH tunnel)")
        return host, int(port), self._token("TCP")

    def _console_settings(self) -> tuple[str, int, str | None]:
        """The console's address, and the token it asks for: on a non-local address it needs one (web.Console)."""
        host, _, port = self.cfg.console.rpartition(":")
        host = host.strip("[]")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise SystemExit(f"domed: [console] listen = {self.cfg.console!r}: give HOST:PORT, e.g. "
                             "127.0.0.1:8017")
        return host, int(port), self._token("the console") if self.cfg.token_file else None

    def _token(self, what: str) -> str:
        path = Path(self.cfg.token_file or "")
        try:
            mode = path.stat().st_mode if self.cfg.token_file else 0
            token = path.read_text().strip() if self.cfg.token_file else ""
        except OSError as exc:
            raise SystemExit(f"domed: cannot read the token file {self.cfg.token_file}: {exc}") from None
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise SystemExit(f"domed: the token file {path} can be read by other users (mode "
                             f"{stat.S_IMODE(mode):o}): anyone could log in over TCP. `chmod 600 {path}`")
        if len(token) < 16:
            raise SystemExit(f"domed: {what} needs a token of 16 characters or more in [daemon] token_file: e.g. "
                             "`head -c 24 /dev/urandom | base64 > /etc/dome/token; chmod 600 /etc/dome/token`")
        return token

    def _claim_folder(self):
        """Be the one daemon on this sessions folder (a second would shoot the first one's sessions)."""
        try:
            self._folder_lock.acquire(f"the sessions folder {Path(self.cfg.sessions_dir).resolve()}")
        except OwnedElsewhere as exc:
            raise SystemExit(f"domed: {exc}: another domed works there. Stop it first, or give this one a "
                             "sessions folder of its own (--sessions, [sessions] dir)") from None

    def _check_socket_free(self):
        """Refuse a socket path on which a live daemon answers (only a stale socket file is replaced)."""
        sock = Path(self.cfg.socket)
        if not sock.exists() and not sock.is_symlink():
            return
        probe = socketlib.socket(socketlib.AF_UNIX, socketlib.SOCK_STREAM)
        probe.settimeout(2)
        try:
            probe.connect(str(sock))
        except (ConnectionRefusedError, FileNotFoundError):
            return                                        # stale: nobody listens (serve replaces it)
        except OSError as exc:
            raise SystemExit(f"domed: cannot check the socket {sock}: {exc}") from None
        finally:
            probe.close()
        raise SystemExit(f"domed: another domed is running on {sock}: stop it first (`systemctl stop domed`), or "
                         "give this one another --socket")

    def _recover(self):
        """After a restart: the job that was running when the daemon died, and every session left running with no
        owner, are put back ([daemon] on_restart) — nothing is shot again without being asked to."""
        job = self.queue.interrupted
        if job is not None and job.kind != "resume" and not (Path(self.cfg.sessions_dir) / str(job.session) /
                                                             "session.json").exists():
            self.queue.add([job], front=True)           # it had not begun shooting: first in the queue again,
                                                        # into the session named for it

        found = [s for s in Session.every(self.cfg.sessions_dir) if s.shown_state()[0] == "interrupted"]
        if not found:
            return
        if self.cfg.on_restart == "resume":
            self.queue.add([Job(kind="resume", session=s.id, object=s.manifest["object"]) for s in found], front=True)
            log.warning("resuming %d interrupted session(s): %s", len(found), ", ".join(s.id for s in found))
            return
        self.interrupted = [s.id for s in found]
        self.queue.hold(f"{len(found)} session(s) were interrupted ({', '.join(self.interrupted)}): `dome resume "
                        "SESSION` goes on with one, `dome queue release` starts the queue without them")
        log.warning("queue held: %s", self.queue.held)

    # ------------------------------------------------------------------ running
    async def serve(self):
        self.loop = asyncio.get_running_loop()
        quiet_accept_errors(self.loop)
        rpc = RpcServer(self.dispatch, self.subscribers, Limits())
        sock = Path(self.cfg.socket)
        sock.parent.mkdir(parents=True, exist_ok=True)
        sock.unlink(missing_ok=True)           # (stale: run() made sure no live daemon answers there)
        server = await rpc.serve_unix(str(sock))
        os.chmod(sock, 0o660)  # access by file permission: the owner and the group (e.g. "dome")
        log.info("listening on %s", sock)
        if self.cfg.tcp:
            host, port, token = self._tcp              # (checked by run(), before any device was opened)
            await rpc.serve_tcp(host, port, token)
            log.info("listening on tcp %s:%d (token required)", host, port)
        if self.cfg.console:
            from .web import Console

            Console(self, *self._console).start()
        if self.cfg.modbus:
            from .modbus import ModbusView

            host, port = self._modbus_address()
            self.modbus = ModbusView(self, refused=RpcError)
            self._modbus_task = asyncio.create_task(self.modbus.serve(host, port))
        if self.interrupted:
            self.publish({"ev": "warning", "what": "sessions_interrupted", "sessions": list(self.interrupted),
                          "reason": self.queue.held})
        async with server:
            while not self.stopping.is_set():
                await asyncio.sleep(0.2)

    def run(self):
        if self.cfg.tcp:
            self._tcp = self._tcp_settings()  # refuse a bad TCP setup before opening any device
        if self.cfg.modbus:
            self._modbus_address()
        if self.cfg.console:
            self._console = self._console_settings()
            from .web import Console

            Console(self, *self._console)         # (refuses a non-local address without a token, now)
        self._claim_folder()
        self._check_socket_free()
        _raise_open_file_limit()
        self._recover()
        self.devices.open()
        worker = threading.Thread(target=work, args=(self,), name="domed-worker", daemon=True)
        worker.start()
        if self.cfg.footswitch:
            self.footswitch = FootswitchReader(self, FootswitchConfig.from_dict(self.cfg.footswitch),
                                               self.footswitch_opener).start()
        try:
            asyncio.run(self.serve())
        finally:
            cur = self.current
            if cur and cur.get("session"):         # (the frames shot are on disk; the next start finds it)
                log.warning("stopping while session %s is being shot: its frames so far are kept, and `dome resume "
                            "%s` goes on with it after the next start", cur["session"], cur["session"])
            if cur and cur.get("engine"):
                cur["engine"].request_stop()        # at the next frame, its threads' writes finished
            # The job in hand ends before the devices close under it: a capture at its next frame; a fit or a
            # calibration is given STOP_WAIT_S, then left as a kill would leave it (`dome resume` finishes it).
            worker.join(timeout=STOP_WAIT_S)
            if worker.is_alive():
                log.warning("the job in hand did not end within %g s: stopping without it", STOP_WAIT_S)
            if self.footswitch is not None:
                self.footswitch.stop()
            self.queue.close()
            self.devices.close()
            self.notifier.close()
            self._folder_lock.release()

    def stop(self):
        self.stopping.set()
        self.queue.close()


def _raise_open_file_limit():
    """The soft limit on open files up to the hard one: connection caps, not the kernel, bound the clients."""
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < hard:
        resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
