"""The web console's transport (tornado, on the daemon's own event loop): the pages in host/dome/console/, and a
WebSocket carrying the same JSON-RPC methods and events as the Unix socket — one implementation of the methods
(api.dispatch), one more way in. A page that connects gets a snapshot of the state first, then the events.

Security: the console binds 127.0.0.1 by default, and there it answers only requests whose Host is this
computer's (a page elsewhere cannot reach it by a name that resolves here). Any other bind needs the token file:
a login page sets an HttpOnly, SameSite=Strict session cookie, without which no page, file or socket is served.
Every WebSocket upgrade must come from a page of this console (its Origin is the Host asked for).
"""
from __future__ import annotations

import asyncio
import hmac
import json
import logging
import secrets
import shutil
import tempfile
import time
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import tornado.web
import tornado.websocket

from .. import stack as st
from ..nominal import DomeGeometry
from ..session import Session
from . import api
from .errors import NOT_FOUND, RpcError
from .params import ParamError
from .transport import Limits, RequestError, error, parse_request

log = logging.getLogger("domed")

PAGES = Path(__file__).resolve().parent.parent / "console"
COOKIE = "dome_console"
LOCAL = ("127.0.0.1", "localhost", "::1")
THUMB_WIDTH = 160              # px: a frame's thumbnail on the capture page


class Console:
    def __init__(self, d, host: str, port: int, token: str | None):
        if host not in LOCAL and not token:
            raise SystemExit(f"domed: the console on {host}:{port} is reachable from other computers: it needs the "
                             "token file ([daemon] token_file, --token-file); or bind it to 127.0.0.1 and use an "
                             "SSH tunnel")
        self.d, self.host, self.port, self.token = d, host, port, token
        self.keys: set[str] = set()          # session cookies given out by the login page
        self.failures: dict[str, list[float]] = {}
        self.limits = Limits()
        self._thumbs: dict[tuple, bytes] = {}
        self._fit, self._fit_key = None, None   # the viewer's fit, and which (session, fit.json's time) it is

    def application(self) -> tornado.web.Application:
        args = {"console": self}
        return tornado.web.Application([
            (r"/", Page, args), (r"/login", Login, args), (r"/ws", Socket, args), (r"/favicon\.ico", NoIcon, args),
            (r"/thumb/([^/]+)/([0-9]+)\.jpg", Thumb, args),
            (r"/calibration/([^/]+)/report\.html", CalibrationReport, args),
            (r"/files/([^/]+)/((?:fit|export)/.+|exposure\.png)", SessionFile, args),
            (r"/fit/([^/]+)/meta\.json", FitMeta, args), (r"/fit/([^/]+)/visibility\.u8", FitVisibility, args),
            (r"/fit/([^/]+)/([a-z_]+)\.f16", FitMap, args),
            (r"/static/(.*)", Static, {"path": str(PAGES), **args}),
        ], websocket_max_message_size=self.limits.max_message, xsrf_cookies=False, log_function=_no_access_log)

    def start(self):
        self.server = self.application().listen(self.port, address=self.host, max_body_size=1 << 16)
        log.info("console on http://%s:%d/%s", "127.0.0.1" if self.host in LOCAL else self.host, self.port,
                 " (token required)" if self.token else "")

    # ------------------------------------------------------------------ rules
    def host_allowed(self, host_header: str) -> bool:
        """A local bind answers only to this computer's names (no page elsewhere reaches it through DNS)."""
        if self.host not in LOCAL:
            return True
        name = urlparse(f"//{host_header}").hostname or ""
        return name in LOCAL

    def logged_in(self, handler: tornado.web.RequestHandler) -> bool:
        return not self.token or handler.get_cookie(COOKIE, "") in self.keys

    def login(self, given: str, peer: str) -> str | None:
        """A new session key for the right token; None for a wrong one (and too many wrong ones from one address
        are refused unchecked for a minute)."""
        recent = [t for t in self.failures.get(peer, []) if t > time.monotonic() - 60]
        self.failures[peer] = recent
        if len(recent) >= self.limits.failed_logins:
            return None
        if self.token and hmac.compare_digest(given.encode(), self.token.encode()):
            key = secrets.token_urlsafe(24)
            self.keys.add(key)
            return key
        recent.append(time.monotonic())
        log.warning("console: failed login from %s", peer)
        return None

    # ------------------------------------------------------------------ what a page is given
    def call(self, method: str, **params):
        """A method's result; RuntimeError with its message when it is refused or fails."""
        reply = api.dispatch(self.d, {"jsonrpc": "2.0", "id": 0, "method": method, "params": params})
        if "error" in reply:
            raise RuntimeError(f"{method}: {reply['error']['message']}")
        return reply["result"]

    def snapshot(self) -> dict:
        """The state a page starts from: the daemon's status (with the sessions disk's free space), the lamp map,
        the sessions, and the one being shot (its manifest, frames and verification so far) or, when idle, the one shot
        last (a page opened after a capture shows its result). A part that cannot be read is left out and said in
        `problems` (the page shows them): the rest still reaches the page."""
        status = self.call("status")
        disk = shutil.disk_usage(status["sessions_dir"])
        status["disk"] = {"free_bytes": disk.free, "total_bytes": disk.total}
        out = {"status": status, "lamps": self.lamp_map(), "sessions": [], "problems": []}
        try:
            out["sessions"] = self.call("sessions.list")
        except RuntimeError as exc:
            out["problems"].append(self._not_given("sessions", exc))
        shooting = status["session"] and status["session"]["id"]
        shown = shooting or (status["last_session"] or {}).get("id")
        if shown:
            try:
                out["session"] = self.call("session.get", session_id=shown)
            except RuntimeError as exc:
                if shooting:
                    out["problems"].append(self._not_given("session", exc))
                else:           # (the last one's folder may have been moved away: then the page shows none)
                    log.info("console snapshot: the last session is not shown: %s", exc)
        return out

    @staticmethod
    def _not_given(part: str, exc: Exception) -> str:
        log.warning("console snapshot: %s", exc)
        return f"the page could not be given {part}: {exc} (reload the page to try again)"

    def lamp_map(self) -> list[dict]:
        """Each lamp's azimuth and elevation (degrees), from the calibration in force or the dome's design."""
        cal = self.d.calibration
        if cal:
            pos = {r["lamp"]: np.array(r["position_mm"]) for r in cal["lamps"] if r.get("position_mm")}
        else:
            pos = dict(enumerate(DomeGeometry().nominal_positions()))
        return [{"lamp": k, "azimuth_deg": round(float(np.degrees(np.arctan2(p[1], p[0]))), 2),
                 "elevation_deg": round(float(np.degrees(np.arctan2(p[2], np.hypot(p[0], p[1])))), 2)}
                for k, p in sorted(pos.items())]

    def thumbnail(self, session: str, lamp: int) -> bytes:
        """A frame's thumbnail: its linear copy, reduced to THUMB_WIDTH by whole-pixel averaging, sRGB JPEG."""
        api.session_id("session", session)
        s = Session.open(api.session_dir(self.d, session), check_files=False)
        rec = s.frames.get(lamp)
        if rec is None:
            raise tornado.web.HTTPError(404, f"session {session} has no frame of lamp {lamp}")
        key = (session, lamp, rec.linear_sha256)
        if key not in self._thumbs:
            img = st.read_image(s.root / rec.linear)
            f = max(1, -(-img.shape[1] // THUMB_WIDTH))
            h, w = img.shape[0] // f * f, img.shape[1] // f * f
            small = img[:h, :w].reshape(h // f, f, w // f, f, 3).mean(axis=(1, 3))
            with tempfile.TemporaryDirectory() as tmp:
                path = Path(tmp) / "t.jpg"
                st.write_image(path, st.linear_to_srgb(small), "uint8", {"Compression": "jpeg:85"}, durable=False)
                self._thumbs[key] = path.read_bytes()
        return self._thumbs[key]


    # ------------------------------------------------------------------ the viewer's maps

    def pyramid(self, session: str):
        """A session's fit as fit/pyramid.Pyramid, read once per fit (its fit.json's modification time)."""
        from ..fit.pyramid import Pyramid

        api.session_id("session", session)
        fit_dir = api.session_dir(self.d, session) / "fit"
        if not (fit_dir / "fit.json").exists():
            raise RpcError(NOT_FOUND, f"session {session} has no fit yet (`dome fit {session}`)")
        key = (session, (fit_dir / "fit.json").stat().st_mtime_ns)
        if self._fit_key != key:
            self._fit, self._fit_key = Pyramid(fit_dir), key
        return self._fit

    def fit_meta(self, session: str, max_width: int) -> dict:
        pyr = self.pyramid(session)
        top = pyr.level_for(max(16, min(max_width, 8192)))
        w, h = pyr.size(0)
        g = pyr.manifest.get("geometry", {})
        lamps = np.asarray(g.get("lamps") or np.zeros((0, 3)), dtype=np.float64).reshape(-1, 3)
        if g.get("near"):          # (directions from the scene centre, as relight.FittedMaps.lamp_directions)
            lamps = lamps - np.array([0.0, 0.0, g.get("surface_height_mm", 0.0)])
        lamps = lamps / np.maximum(np.linalg.norm(lamps, axis=1, keepdims=True), 1e-12)
        return {"width": w, "height": h, "maps": list(pyr.names), "overview": top,
                "levels": [list(pyr.size(k)) for k in range(top + 1)], "near": bool(g.get("near")),
                "visibility": (pyr.fit_dir / "visibility.tif").exists(), "lamp_directions": lamps.round(6).tolist()}

    def fit_visibility(self, session: str, window: tuple | None) -> tuple[bytes, int, int]:
        """The fit's packed visibility (level 0; its window x, y, w, h), padded to 16 bytes a pixel (four RGBA
        textures): (bytes, width, height)."""
        from ..fit.pyramid import visibility_rows

        pyr = self.pyramid(session)
        W, H = pyr.size(0)
        x, y, w, h = window or (0, 0, W, H)
        x0, y0, x1, y1 = max(0, x), max(0, y), min(W, x + w), min(H, y + h)
        vis = visibility_rows(pyr.fit_dir, y0, y1)
        if vis is None:
            raise RpcError(NOT_FOUND, "this fit has no visibility map (fit it again with write_visibility on)")
        vis = vis[:, x0:x1]
        if vis.shape[2] > 16:
            raise RpcError(NOT_FOUND, f"the viewer shows cast shadows for up to 64 lamps, this fit has {4 * vis.shape[2]}")
        padded = np.zeros(vis.shape[:2] + (16,), np.uint8)
        padded[..., :vis.shape[2]] = vis
        return padded.tobytes(), vis.shape[1], vis.shape[0]

    def fit_map(self, session: str, name: str, level: int, window: tuple | None) -> tuple[bytes, int, int]:
        """One map of a level (or its window x, y, w, h) as little-endian float16, rows from the top, RGB (RGBA for
        the lobe: pa, ps, fa, fs): (bytes, width, height)."""
        pyr = self.pyramid(session)
        if name not in pyr.names:
            raise RpcError(NOT_FOUND, f"this fit has no {name!r} map (it has {', '.join(pyr.names)})")
        if not 0 <= level <= 16:
            raise RpcError(NOT_FOUND, f"level {level}: 0 (the fit) to 16")
        arr = pyr.window(name, level, *window) if window else pyr.level(level)[name]
        return np.ascontiguousarray(arr, dtype="<f2").tobytes(), arr.shape[1], arr.shape[0]


def _no_access_log(handler: tornado.web.RequestHandler) -> None:
    """No line per request in the daemon's log: a page watching a capture fetches a thumbnail per frame, and those
    lines would bury the warnings an operator reads the log for. A refused or failed request is still logged, with
    its reason, by tornado's own error logging."""


class _Guarded(tornado.web.RequestHandler):
    """Every request: this computer's Host (local bind), the login (token), and headers that keep the pages to
    themselves."""

    def initialize(self, console: Console, **_):
        self.console = console

    def set_default_headers(self):
        self.set_header("X-Frame-Options", "DENY")
        self.set_header("X-Content-Type-Options", "nosniff")
        self.set_header("Referrer-Policy", "no-referrer")
        self.set_header("Content-Security-Policy", "default-src 'self'; img-src 'self' data: blob:; "
                                                   "connect-src 'self'; frame-ancestors 'none'")

    def prepare(self):
        if not self.console.host_allowed(self.request.host):
            raise tornado.web.HTTPError(403, f"this console answers only as 127.0.0.1 or localhost, not "
                                             f"{self.request.host}")
        if not self.console.logged_in(self):
            if self.request.method == "GET" and self.request.path == "/":
                self.redirect("/login")
                return
            raise tornado.web.HTTPError(401, "log in first (/login)")

    def write_error(self, status_code, **kwargs):
        exc = kwargs.get("exc_info", (None, None))[1]
        self.set_header("Content-Type", "text/plain; charset=utf-8")
        self.finish(f"{status_code}: {getattr(exc, 'log_message', None) or self._reason}\n")


class Page(_Guarded):
    def get(self):
        self.set_header("Cache-Control", "no-store")
        self.write((PAGES / "index.html").read_bytes())
        self.set_header("Content-Type", "text/html; charset=utf-8")


class NoIcon(_Guarded):
    def get(self):
        self.set_status(204)        # (no icon: a browser asks for one with every page)


class Static(_Guarded, tornado.web.StaticFileHandler):
    def initialize(self, path, console: Console, **_):
        tornado.web.StaticFileHandler.initialize(self, path)
        self.console = console


class Thumb(_Guarded):
    async def get(self, session, lamp):
        try:
            data = await asyncio.get_running_loop().run_in_executor(None, self.console.thumbnail, session, int(lamp))
        except RpcError as exc:
            raise tornado.web.HTTPError(404, str(exc)) from None
        except ParamError as exc:
            raise tornado.web.HTTPError(400, str(exc)) from None
        self.set_header("Content-Type", "image/jpeg")
        self.write(data)


class CalibrationReport(_Guarded):
    def get(self, cal_id):
        for v in self.console.d.store.versions():
            if v["id"] == cal_id and v.get("report") and Path(v["report"]).exists():
                self.set_header("Content-Type", "text/html; charset=utf-8")
                self.set_header("Content-Security-Policy", "default-src 'self' data:; style-src 'self' 'unsafe-inline'")
                self.write(Path(v["report"]).read_bytes())
                return
        raise tornado.web.HTTPError(404, f"no calibration report {cal_id!r}")


class SessionFile(_Guarded, tornado.web.StaticFileHandler):
    """A session's fit report and exports (its fit/ and export/ folders) and an exposure check's picture, to look at
    and download; nothing else."""

    def initialize(self, console: Console, **_):
        tornado.web.StaticFileHandler.initialize(self, console.d.cfg.sessions_dir)
        self.console = console

    async def get(self, session, rest, include_body=True):
        try:
            api.session_id("session", session)
            root = api.session_dir(self.console.d, session).resolve()
        except (RpcError, ParamError) as exc:
            raise tornado.web.HTTPError(404, str(exc)) from None
        target = (root / rest).resolve()
        if not (target.is_relative_to(root / "fit") or target.is_relative_to(root / "export")
                or target == root / "exposure.png") or not target.is_file():
            raise tornado.web.HTTPError(404, f"{rest}: not a file of the session's fit, exports or exposure check")
        if target.suffix in (".html", ".htm"):      # (a report's own inline styles and images)
            self.set_header("Content-Security-Policy", "default-src 'self' data:; style-src 'self' 'unsafe-inline'")
        elif target.suffix not in (".png", ".jpg", ".json", ".mp4", ".svg"):
            self.set_header("Content-Disposition", f'attachment; filename="{target.name}"')
        return await super().get(f"{session}/{rest}", include_body)


class FitMeta(_Guarded):
    async def get(self, session):
        from ..fit.pyramid import OVERVIEW_WIDTH

        width = int(self.get_query_argument("max", str(OVERVIEW_WIDTH)) or OVERVIEW_WIDTH)
        try:
            meta = await asyncio.get_running_loop().run_in_executor(None, self.console.fit_meta, session, width)
        except (RpcError, ParamError) as exc:
            raise tornado.web.HTTPError(404, str(exc)) from None
        self.write(meta)


class _Binary(_Guarded):
    """A fit's arrays for the viewer: an optional window (x, y, w, h) in, bytes with their size out."""

    def window(self) -> tuple | None:
        box = [self.get_query_argument(k, None) for k in ("x", "y", "w", "h")]
        try:
            return tuple(int(v) for v in box) if all(v is not None for v in box) else None
        except ValueError:
            raise tornado.web.HTTPError(400, "x, y, w, h: whole numbers") from None

    async def answer(self, make, *args):
        try:
            data, w, h = await asyncio.get_running_loop().run_in_executor(None, make, *args)
        except (RpcError, ParamError) as exc:
            raise tornado.web.HTTPError(404, str(exc)) from None
        self.set_header("Content-Type", "application/octet-stream")
        self.set_header("X-Width", str(w))
        self.set_header("X-Height", str(h))
        self.write(data)


class FitMap(_Binary):
    async def get(self, session, name):
        try:
            level = int(self.get_query_argument("level", "0"))
        except ValueError:
            raise tornado.web.HTTPError(400, "level: a whole number") from None
        await self.answer(self.console.fit_map, session, name, level, self.window())


class FitVisibility(_Binary):
    async def get(self, session):
        await self.answer(self.console.fit_visibility, session, self.window())


class Login(_Guarded):
    def prepare(self):
        if not self.console.host_allowed(self.request.host):
            raise tornado.web.HTTPError(403, "not this computer's name")

    def get(self):
        self.set_header("Content-Type", "text/html; charset=utf-8")
        self.write((PAGES / "login.html").read_bytes())

    async def post(self):
        if not self.console.token:
            self.redirect("/")
            return
        origin = self.request.headers.get("Origin")
        if origin and urlparse(origin).netloc != self.request.host:
            raise tornado.web.HTTPError(403, "a login from another site's page")
        key = self.console.login(self.get_body_argument("token", ""), self.request.remote_ip or "?")
        if key is None:
            await asyncio.sleep(self.console.limits.wrong_token_delay_s)
            raise tornado.web.HTTPError(403, "wrong token (or too many wrong ones from here: wait a minute)")
        self.set_cookie(COOKIE, key, httponly=True, samesite="Strict", path="/")
        self.redirect("/")


class Socket(_Guarded, tornado.websocket.WebSocketHandler):
    """JSON-RPC over the WebSocket: the snapshot first, then replies and every event."""

    def check_origin(self, origin: str) -> bool:
        return urlparse(origin).netloc == self.request.host       # a page of this console, nobody else's

    async def open(self):
        d = self.console.d
        self.events: asyncio.Queue = asyncio.Queue(maxsize=10000)
        d.subscribers.add(self.events)            # (before the snapshot: nothing after it is missed)
        snap = await asyncio.get_running_loop().run_in_executor(None, self.console.snapshot)
        await self._send({"jsonrpc": "2.0", "method": "snapshot", "params": snap})
        self.pump = asyncio.create_task(self._pump())

    async def _pump(self):
        try:
            while True:
                await self._send(await self.events.get())
        except (tornado.websocket.WebSocketClosedError, asyncio.CancelledError):
            return

    async def _send(self, msg: dict):
        await self.write_message(json.dumps(msg))

    async def on_message(self, message):
        raw = message if isinstance(message, bytes) else message.encode()
        try:
            msg = parse_request(raw, self.console.limits)
        except RequestError as exc:
            await self._send(error(None, exc.code, str(exc)))
            return
        reply = await asyncio.get_running_loop().run_in_executor(None, self.console.d.dispatch, msg)
        if reply is not None:
            try:
                await self._send(reply)
            except tornado.websocket.WebSocketClosedError:
                pass

    def on_close(self):
        self.console.d.subscribers.discard(getattr(self, "events", None))
        if getattr(self, "pump", None):
            self.pump.cancel()
