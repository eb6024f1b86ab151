"""Notifications for an operator who is not watching (an overnight queue): a session finished or needing attention,
a calibration failed, the disk running low, the controller lost, sessions interrupted by a crash.

Sent by the daemon from its events, in a thread of their own (a slow mail server never holds a capture up), to a
command hook (the notification as JSON on its standard input, and DOME_* variables) and to any number of apprise
URLs (e-mail, chat, web hooks: https://github.com/caronc/apprise/wiki). A notification that cannot be sent is
logged and dropped: it never stops the daemon.
"""
from __future__ import annotations

import json
import logging
import os
import queue
import subprocess
import threading
from dataclasses import dataclass, field

log = logging.getLogger("domed")

# What the operator can be told, by kind ([notify] on = [...] picks some; default all).
KINDS = ("session_done", "session_needs_attention", "calibration_failed", "disk_low", "controller_lost",
         "sessions_interrupted")


@dataclass(frozen=True)
class Notification:
    kind: str             # one of KINDS
    title: str
    body: str
    session: str | None = None

    def as_dict(self) -> dict:
        return {"kind": self.kind, "title": self.title, "body": self.body, "session": self.session}


@dataclass
class NotifyConfig:
    command: list[str] | None = None      # argv of a hook, run once per notification
    urls: list[str] = field(default_factory=list)   # apprise URLs
    on: tuple[str, ...] = KINDS           # the kinds to send
    timeout_s: float = 30.0               # for the command hook (apprise has its own per service)

    @classmethod
    def from_dict(cls, d: dict) -> "NotifyConfig":
        unknown = set(d) - {"command", "urls", "on", "timeout_s"}
        if unknown:
            raise ValueError(f"unknown keys {sorted(unknown)} (command, urls, on, timeout_s)")
        cfg = cls()
        if "command" in d:
            c = d["command"]
            if not isinstance(c, list) or not c or not all(isinstance(x, str) for x in c):
                raise ValueError("command must be a list of strings, the program first: [\"/usr/local/bin/tell\"]")
            cfg.command = c
        if "urls" in d:
            if not isinstance(d["urls"], list) or not all(isinstance(x, str) for x in d["urls"]):
                raise ValueError("urls must be a list of apprise URLs (\"mailto://…\", \"json://…\")")
            cfg.urls = list(d["urls"])
        if "on" in d:
            bad = [k for k in d["on"] if k not in KINDS] if isinstance(d["on"], list) else [d["on"]]
            if bad:
                raise ValueError(f"on: {bad!r}: the kinds are {', '.join(KINDS)}")
            cfg.on = tuple(d["on"])
        if "timeout_s" in d:
            t = d["timeout_s"]
            if isinstance(t, bool) or not isinstance(t, (int, float)) or not 0 < t <= 600:
                raise ValueError("timeout_s must be a number of seconds, 0 to 600")
            cfg.timeout_s = float(t)
        return cfg

    @property
    def active(self) -> bool:
        return bool(self.command or self.urls)


def notification_for(event: dict) -> Notification | None:
    """The notification a daemon event calls for, if any."""
    ev, sid = event.get("ev"), event.get("session")
    what = event.get("object") or sid
    if ev == "session_finished":
        if event.get("state") == "done":
            return Notification("session_done", f"dome: {what} captured",
                                f"Session {sid} is done.\n{event.get('reason') or ''}\nFolder: {event.get('folder')}"
                                .replace("\n\n", "\n"), sid)
        return Notification("session_needs_attention", f"dome: {what} needs attention ({event.get('state')})",
                            f"Session {sid}: {event.get('reason') or event.get('state')}", sid)
    if ev == "fault" and event.get("what") == "job_failed":
        return Notification("session_needs_attention", f"dome: job {event.get('job')} failed",
                            str(event.get("reason")), sid)
    if ev == "calibration_failed":
        return Notification("calibration_failed", "dome: the lamp calibration failed",
                            f"{event.get('reason')}\n" + "\n".join(event.get("problems") or []), sid)
    if ev == "warning" and event.get("what") == "disk_space_low":
        return Notification("disk_low", "dome: the disk is running low", str(event.get("reason")), sid)
    if ev == "fault" and event.get("what") == "controller_lost":
        return Notification("controller_lost", "dome: the controller was lost",
                            f"Session {sid}: {event.get('reason')}. The daemon is trying to find it again.", sid)
    if ev == "warning" and event.get("what") == "sessions_interrupted":
        return Notification("sessions_interrupted", "dome: sessions were interrupted", str(event.get("reason")))
    return None


class Notifier:
    """Takes daemon events (event()), sends the notifications they call for in its own thread."""

    def __init__(self, cfg: NotifyConfig):
        self.cfg = cfg
        self.sent: list[Notification] = []       # (what was handed on, for status and tests)
        self._queue: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None
        self._apprise = None
        if cfg.active:
            self._thread = threading.Thread(target=self._run, name="notify", daemon=True)
            self._thread.start()

    def event(self, event: dict):
        if self._thread is None:
            return
        n = notification_for(event)
        if n is not None and n.kind in self.cfg.on:
            self._queue.put(n)

    def close(self, wait_s: float = 5.0):
        """Send what is queued (up to wait_s), then stop."""
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join(timeout=wait_s)

    def _run(self):
        while (n := self._queue.get()) is not None:
            if self.cfg.command:
                self._run_hook(n)
            if self.cfg.urls:
                self._send_urls(n)
            self.sent.append(n)

    def _run_hook(self, n: Notification):
        env = dict(os.environ, DOME_KIND=n.kind, DOME_TITLE=n.title, DOME_BODY=n.body, DOME_SESSION=n.session or "")
        try:
            r = subprocess.run(self.cfg.command, input=json.dumps(n.as_dict()), text=True, env=env,
                               capture_output=True, timeout=self.cfg.timeout_s)
        except (OSError, subprocess.TimeoutExpired) as exc:
            log.warning("notify: the command %s failed: %s", self.cfg.command[0], exc)
            return
        if r.returncode != 0:
            log.warning("notify: the command %s exited %d: %s", self.cfg.command[0], r.returncode,
                        r.stderr.strip()[-300:])

    def _send_urls(self, n: Notification):
        import apprise

        if self._apprise is None:
            asset = apprise.AppriseAsset(async_mode=False)
            self._apprise = apprise.Apprise(asset=asset)
            for url in self.cfg.urls:
                if not self._apprise.add(url):
                    log.warning("notify: %s is not a URL apprise can send to", url.split("://")[0] + "://…")
        try:
            ok = self._apprise.notify(title=n.title, body=n.body)
        except Exception as exc:   # a plugin's own failure: logged, never the daemon's
            log.warning("notify: sending %r failed: %s", n.title, exc)
            return
        if not ok:
            log.warning("notify: %r could not be delivered to every URL", n.title)
