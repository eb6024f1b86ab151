"""domed's foot switch ([footswitch]): a thread that reads the pedal and turns each press into the API call a client
would make (queue.next, modlight.set, session.abort), refused by the same rules (interlock, a running sequence, the
modelling light's), with a `footswitch` event saying what happened. An unplugged pedal is a warning and is tried
again; it never stops the daemon."""
from __future__ import annotations

import logging
import threading
from typing import Callable

from ..footswitch import FootswitchConfig, FootswitchError, HidDevice, PressTracker, open_hidapi
from . import api
from .errors import RpcError

log = logging.getLogger("domed")

READ_TIMEOUT_MS = 200        # how long one read waits: the thread notices a stop within this
REPORT_SIZE = 64             # the longest input report read (a full-speed interrupt packet)


class FootswitchReader:
    def __init__(self, d, cfg: FootswitchConfig, opener: Callable[[FootswitchConfig], HidDevice] = open_hidapi):
        self.d, self.cfg, self.opener = d, cfg, opener
        self.actions = cfg.action_of()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.connected = False

    def start(self) -> "FootswitchReader":
        self._thread = threading.Thread(target=self._run, name="domed-footswitch", daemon=True)
        self._thread.start()
        return self

    def stop(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def describe(self) -> dict:
        return {"device": self.cfg.device, "connected": self.connected, "actions": dict(self.actions)}

    # ------------------------------------------------------------------ the thread
    def _run(self):
        said = None                                     # the last warning given, so it is said once
        while not self._stop.is_set():
            try:
                dev = self.opener(self.cfg)
            except FootswitchError as exc:
                if str(exc) != said:
                    said = str(exc)
                    self._warn(said)
                self._stop.wait(self.cfg.reopen_s)
                continue
            said, self.connected = None, True
            log.info("foot switch %s open", self.cfg.device)
            try:
                self._read(dev)
            except (OSError, ValueError) as exc:        # hidapi's "read error": unplugged
                self.connected = False
                said = (f"the foot switch {self.cfg.device} stopped answering ({exc}): unplugged? domed opens it "
                        f"again when it is back (every {self.cfg.reopen_s:g} s)")
                self._warn(said)
            finally:
                self.connected = False
                try:
                    dev.close()
                except Exception:  # an unplugged device may refuse its close too
                    pass

    def _read(self, dev: HidDevice):
        tracker = PressTracker(self.cfg.report, self.cfg.offset)
        while not self._stop.is_set():
            data = dev.read(REPORT_SIZE, READ_TIMEOUT_MS)
            if data:
                for name in tracker.feed(data):
                    self.press(name)

    def _warn(self, reason: str):
        log.warning("%s", reason)
        self.d.publish({"ev": "warning", "what": "footswitch_unavailable", "reason": reason})

    # ------------------------------------------------------------------ one press
    def press(self, name: str):
        """Do what the input `name` is set to, as a client's call; say in a `footswitch` event how it went."""
        action = self.actions.get(name)
        ev = {"ev": "footswitch", "input": name, "action": action}
        if action is None:
            self.d.publish(dict(ev, ok=False, reason=f"input {name} has no action in [footswitch.actions]"))
            return
        try:
            result = self._call(action)
        except RpcError as exc:
            log.info("foot switch %s (%s) refused: %s", name, action, exc.message)
            self.d.publish(dict(ev, ok=False, reason=exc.message))
            return
        except Exception as exc:  # a device fault on the way: said, and the pedal stays in service
            log.exception("foot switch %s (%s) failed", name, action)
            self.d.publish(dict(ev, ok=False, reason=f"{action} failed: {exc}"))
            return
        self.d.publish(dict(ev, ok=True, result=result))

    def _call(self, action: str) -> dict:
        if action == "next":
            return api.call(self.d, "queue.next")
        if action == "abort":
            return api.call(self.d, "session.abort")
        # light: on at the configured level, or off when the controller says it is on
        on = api.call(self.d, "modlight.get")["level"] > 0
        return api.call(self.d, "modlight.set", level=0 if on else self.cfg.light_level)
