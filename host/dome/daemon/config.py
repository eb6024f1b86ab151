"""domed's configuration: the TOML file (docs/domed.toml) read against one declared schema. Every section and key
is known; an unknown one, or a value of the wrong type, is refused naming the key."""
from __future__ import annotations

import dataclasses
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from ..capture import CapturePolicy

ON_RESTART = ("hold", "resume")


@dataclass
class DaemonConfig:
    socket: str = "/run/dome/domed.sock"
    tcp: str | None = None                # "127.0.0.1:PORT": also serve TCP on localhost, token required
    token_file: str | None = None         # the token for TCP clients (one line)
    on_restart: str = "hold"              # a session interrupted by a crash: "hold" the queue for the operator,
                                          # or "resume" it first thing
    sessions_dir: str = "/var/lib/dome/sessions"
    controller_port: str = "/dev/dome"    # a path, "usb" (a known board's USB id), "usb:VID:PID[:SERIAL]", "sim"
    controller_board_id: int | None = None  # with several domes on one computer: the controller's BOARD_ID
    reconnect_s: float = 30.0             # how long to wait for a controller whose port went away to come back
    camera: str = "gphoto2"               # or "sim:ENDPOINT" (a simulated dome's camera)
    camera_model_file: str | None = None  # camera intrinsics and pose (dome camera-calibrate)
    camera_presets: dict = field(default_factory=dict)   # [camera.presets.NAME]: {setting: value} each
    sim_stack: str | None = None          # with controller_port = "sim": start a simulated dome replaying this
    sim_faults: list = field(default_factory=list)
    calibration_file: str | None = None   # the lamp calibration in force (default: the calibrations folder's)
    calibrations_dir: str = "/var/lib/dome/calibrations"
    policy: CapturePolicy = field(default_factory=CapturePolicy)   # [capture], with [verify] as policy.verify
    fit_after_capture: bool = True        # fit every completed session into SESSION/fit (maps, previews, report)
    fit_params: dict = field(default_factory=dict)                 # [fit] (dome.fit.params.FitParams)
    fit_scheduler: str = ""               # [fit] scheduler: "tcp://HOST:PORT" of a Dask cluster for those fits
    console: str | None = None            # "HOST:PORT": serve the web console there (127.0.0.1 unless a token)
    modbus: str | None = None             # "HOST:PORT": serve the Modbus TCP register map there (docs/modbus.md)
    modbus_allow_remote: bool = False     # Modbus has no authentication: non-local addresses only if set
    gpio: dict | None = None              # [gpio]: host lines (dome.gpio.GpioConfig), on an SBC host
    footswitch: dict | None = None        # [footswitch]: a USB HID pedal (dome.footswitch.FootswitchConfig)
    notify: dict = field(default_factory=dict)                     # [notify] (dome.daemon.notify.NotifyConfig)
    export_formats: list = field(default_factory=lambda: ["lp"])   # [export] formats: SESSION/export/FORMAT after
                                                                   # the fit (dome.export.formats.FORMATS)

    @classmethod
    def load(cls, path: str | Path) -> "DaemonConfig":
        """A TOML file; see docs/domed.toml for every key with its default."""
        with open(path, "rb") as f:
            doc = tomllib.load(f)
        cfg = cls()
        try:
            for section, value in doc.items():
                if section not in SECTIONS:
                    raise ValueError(f"unknown section [{section}] (sections: {', '.join(SECTIONS)})")
                if not isinstance(value, dict):
                    raise ValueError(f"{section} must be a section [{section}]")
                SECTIONS[section](cfg, value)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
        return cfg


# ---------------------------------------------------------------------------------------------- the schema
@dataclass(frozen=True)
class Key:
    """One key of a plain section: the DaemonConfig attribute it sets, its type, and how its value is taken."""

    attr: str
    kind: type | tuple
    convert: Callable[[Any], Any] = lambda v: v
    choices: tuple = ()


def _or_none(v):          # "" in the file: not set
    return v or None


def _strings(v):
    if not all(isinstance(x, str) for x in v):
        raise ValueError("a list of strings")
    return list(v)


PLAIN: dict[str, dict[str, Key]] = {
    "daemon": {"socket": Key("socket", str), "tcp": Key("tcp", str, _or_none),
               "token_file": Key("token_file", str, _or_none),
               "on_restart": Key("on_restart", str, choices=ON_RESTART)},
    "sessions": {"dir": Key("sessions_dir", str)},
    "controller": {"port": Key("controller_port", str), "board_id": Key("controller_board_id", int),
                   "reconnect_s": Key("reconnect_s", (int, float), float)},
    "camera": {"backend": Key("camera", str), "model": Key("camera_model_file", str, _or_none)},
    "sim": {"stack": Key("sim_stack", str, _or_none), "faults": Key("sim_faults", list, _strings)},
    "calibration": {"file": Key("calibration_file", str, _or_none), "dir": Key("calibrations_dir", str)},
    "modbus": {"listen": Key("modbus", str, _or_none), "allow_remote": Key("modbus_allow_remote", bool)},
    "console": {"listen": Key("console", str, _or_none)},
}
_KIND_NAMES = {str: "text", int: "a whole number", bool: "true or false", list: "a list", (int, float): "a number"}


def _plain(section: str) -> Callable[[DaemonConfig, dict], None]:
    def read(cfg: DaemonConfig, values: dict):
        keys = PLAIN[section]
        for k, v in values.items():
            key = keys.get(k)
            if key is None:
                raise ValueError(f"unknown [{section}] key {k!r} (keys: {', '.join(keys)})")
            if isinstance(v, bool) and key.kind is not bool or not isinstance(v, key.kind):
                raise ValueError(f"[{section}] {k} = {v!r}: {_KIND_NAMES[key.kind]}")
            if key.choices and v not in key.choices:
                raise ValueError(f"[{section}] {k} = {v!r}: one of {', '.join(map(repr, key.choices))}"
                                 + (ON_RESTART_HELP if k == "on_restart" else ""))
            try:
                setattr(cfg, key.attr, key.convert(v))
            except ValueError as exc:
                raise ValueError(f"[{section}] {k}: {exc}") from None
    return read


ON_RESTART_HELP = (" (\"hold\": the queue waits for the operator after a crash; \"resume\": the interrupted session "
                   "goes on first)")

# Keys of [capture] whose values need more than their type: their own rule, said in the operator's words.
CAPTURE_RULES: dict[str, tuple[Callable[[Any], bool], str]] = {
    "check_shot_every": (lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0,
                         "a whole number of frames, 0 for none but one at the end when a frame's reading is in doubt"),
    "reserve_bytes": (lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0,
                      "bytes to keep free beyond what a session needs (a whole number, 0 or more)"),
    "hdr": (lambda v: v in ("auto", "off", "always"), 'one of "auto", "off", "always" (docs/fitting.md: HDR)'),
    "hdr_clip_share": (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v < 1,
                       "the share of a frame's pixels at full scale that has it bracketed (0 to 1, e.g. 0.002)"),
    "hdr_budget": (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= 1,
                   "the share of a session's lamps that may be bracketed (0 to 1, e.g. 0.3)"),
    "ambient_limit": (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v < 1,
                      "the room light's share of a lamp's light that is warned of (0 to 1, e.g. 0.01)"),
    "camera_cycle_s": (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0,
                       "the camera's release-to-ready time in seconds (a positive number), or leave it out"),
}


def _typed(obj, section: str, values: dict, rules: dict, skip: tuple = ()):
    """Set a dataclass's fields from a section: each key a field, each value of the field's type (or its rule)."""
    hints = typing.get_type_hints(type(obj))
    names = [f.name for f in dataclasses.fields(obj) if f.name not in skip]
    for k, v in values.items():
        if k not in names:
            raise ValueError(f"unknown [{section}] key {k!r}")
        if k in rules:
            ok, rule = rules[k]
            if not ok(v):
                raise ValueError(f"[{section}] {k} = {v!r}: {rule}")
        else:
            v = _of_type(section, k, v, hints[k])
        setattr(obj, k, v)


def _of_type(section: str, key: str, v, hint):
    """v as the field's type (TOML has no null: an optional field takes its other type); ValueError if it is not."""
    kinds = [a for a in typing.get_args(hint) if a is not type(None)] if typing.get_args(hint) else [hint]
    for kind in kinds:
        origin = typing.get_origin(kind) or kind
        if origin is float and isinstance(v, (int, float)) and not isinstance(v, bool):
            return float(v)
        if origin is tuple and isinstance(v, list):
            return tuple(v)
        if origin in (int, str, bool) and isinstance(v, origin) and (origin is bool or not isinstance(v, bool)):
            return v
    raise ValueError(f"[{section}] {key} = {v!r}: {' or '.join(getattr(k, '__name__', str(k)) for k in kinds)} "
                     "expected")


def _capture(cfg: DaemonConfig, values: dict):
    _typed(cfg.policy, "capture", values, CAPTURE_RULES, skip=("verify",))


def _verify(cfg: DaemonConfig, values: dict):
    _typed(cfg.policy.verify, "verify", values, {})
    try:
        cfg.policy.verify.validate()
    except ValueError as exc:
        raise ValueError(f"[verify]: {exc}") from None


def _fit(cfg: DaemonConfig, values: dict):
    from ..fit.params import FitParams

    fit = dict(values)
    after = fit.pop("after_capture", cfg.fit_after_capture)
    if not isinstance(after, bool):
        raise ValueError(f"[fit] after_capture = {after!r}: true or false")
    scheduler = fit.pop("scheduler", cfg.fit_scheduler)
    if not isinstance(scheduler, str) or (scheduler and "://" not in scheduler):
        raise ValueError(f"[fit] scheduler = {scheduler!r}: a Dask scheduler's address, e.g. \"tcp://fitserver:8786\"")
    cfg.fit_scheduler = scheduler
    try:
        FitParams.from_dict(fit)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"[fit]: {exc}") from None
    cfg.fit_after_capture, cfg.fit_params = after, fit


def _gpio(cfg: DaemonConfig, values: dict):
    from ..gpio import GpioConfig

    try:
        GpioConfig.from_dict(values)
    except (ValueError, TypeError) as exc:
        raise ValueError(str(exc)) from None
    cfg.gpio = dict(values) or None


def _footswitch(cfg: DaemonConfig, values: dict):
    from ..footswitch import FootswitchConfig

    try:
        FootswitchConfig.from_dict(values)
    except (ValueError, TypeError) as exc:
        raise ValueError(str(exc)) from None
    cfg.footswitch = dict(values)


def _notify(cfg: DaemonConfig, values: dict):
    from .notify import NotifyConfig

    try:
        NotifyConfig.from_dict(values)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"[notify]: {exc}") from None
    cfg.notify = dict(values)


def _camera(cfg: DaemonConfig, values: dict):
    """[camera]: the plain keys, and [camera.presets.NAME] tables of settings (name = value)."""
    values = dict(values)
    presets = values.pop("presets", {})
    if not isinstance(presets, dict) or not all(isinstance(p, dict) for p in presets.values()):
        raise ValueError("[camera.presets.NAME] must be tables of settings (iso = \"200\", ...)")
    for name, table in presets.items():
        bad = [k for k, v in table.items() if not isinstance(v, (str, int, float)) or isinstance(v, bool)]
        if bad:
            raise ValueError(f"[camera.presets.{name}] {bad[0]}: a setting's value is text or a number")
    _plain("camera")(cfg, values)
    cfg.camera_presets = {name: dict(table) for name, table in presets.items()}


def _export(cfg: DaemonConfig, values: dict):
    from ..export.formats import FORMATS

    for k, v in values.items():
        if k != "formats":
            raise ValueError(f"unknown [export] key {k!r} (keys: formats)")
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise ValueError(f"[export] formats = {v!r}: a list of format names")
        unknown = [x for x in v if x not in FORMATS]
        if unknown:
            raise ValueError(f"[export] formats: {', '.join(map(repr, unknown))} unknown (formats: "
                             f"{', '.join(FORMATS)})")
        cfg.export_formats = list(v)


SECTIONS: dict[str, Callable[[DaemonConfig, dict], None]] = {
    **{name: _plain(name) for name in PLAIN}, "camera": _camera, "capture": _capture, "verify": _verify, "fit": _fit, "gpio": _gpio,
    "footswitch": _footswitch, "notify": _notify, "export": _export}

