"""Message layouts from the generated table: look-ups by name and id, packing, unpacking and range checks."""
from __future__ import annotations

import struct
from dataclasses import dataclass, field

from .table import TABLE

_FMT = {"u8": "B", "u16": "H", "u32": "I"}

PROTOCOL = TABLE["protocol"]
ENUMS: dict[str, dict[str, int]] = {
    name: {member: spec["value"] for member, spec in members.items()} for name, members in TABLE["enum"].items()
}
ERROR_NAMES = {v: k for k, v in ENUMS["error"].items()}
SETTINGS = {s["name"]: s for s in TABLE["setting"]}
SETTING_KEYS = {s["key"]: s["name"] for s in TABLE["setting"]}


def flag_names(flags: str, value: int) -> list[str]:
    """The names of the bits set in `value` of a flags field (e.g. "reset_cause" → ["BROWN_OUT"])."""
    return [n for n, s in TABLE["flags"][flags].items() if value & s["value"]]


@dataclass(frozen=True)
class MessageSpec:
    """One row of the message table."""

    name: str
    id: int
    kind: str  # "command", "reply" or "event"
    fields: tuple[dict, ...]
    reply: str | None
    doc: str = ""
    struct: struct.Struct = field(repr=False, compare=False, default=None)

    @property
    def length(self) -> int:
        return self.struct.size

    @property
    def field_names(self) -> list[str]:
        return [f["name"] for f in self.fields]


BY_NAME: dict[str, MessageSpec] = {}
BY_ID: dict[int, MessageSpec] = {}
for _m in TABLE["messages"]:
    _spec = MessageSpec(
        name=_m["name"], id=_m["id"], kind=_m["kind"], fields=tuple(_m["fields"]), reply=_m.get("reply"),
        doc=_m.get("doc", ""), struct=struct.Struct("<" + "".join(_FMT[f["type"]] for f in _m["fields"])),
    )
    BY_NAME[_spec.name] = _spec
    BY_ID[_spec.id] = _spec


class RangeError(ValueError):
    """A field value outside the range the table allows (the firmware would answer ERROR RANGE)."""

    def __init__(self, message: str, field_index: int, field_name: str, value: int):
        super().__init__(f"{message}.{field_name} = {value} is out of range")
        self.code = "RANGE"
        self.field_index = field_index
        self.field_name = field_name
        self.value = value


def spec(name_or_id: str | int) -> MessageSpec:
    try:
        return BY_NAME[name_or_id] if isinstance(name_or_id, str) else BY_ID[name_or_id]
    except KeyError:
        raise KeyError(f"no message {name_or_id!r} in the protocol table") from None


def _value(message: MessageSpec, fld: dict, value) -> int:
    """Accept enum member names for enum fields, so callers can write trigger="HOST"."""
    if isinstance(value, str):
        enum = ENUMS.get(fld.get("enum", ""), {})
        if fld.get("enum") == "setting":
            enum = {s["name"]: s["key"] for s in TABLE["setting"]}
        if value not in enum:
            raise ValueError(f"{message.name}.{fld['name']}: {value!r} is not one of {sorted(enum)}")
        return enum[value]
    return int(value)


def validate(message: MessageSpec, values: dict[str, int]) -> list[int]:
    """Return the field values in table order; raise RangeError exactly where the firmware would."""
    missing = [f["name"] for f in message.fields if f["name"] not in values]
    extra = sorted(set(values) - set(message.field_names))
    if missing or extra:
        raise TypeError(f"{message.name}: missing fields {missing}, unknown fields {extra}")
    out = []
    for i, fld in enumerate(message.fields):
        v = _value(message, fld, values[fld["name"]])
        if not fld["min"] <= v <= fld["max"]:
            raise RangeError(message.name, i, fld["name"], v)
        out.append(v)
    _check_setting(message, out)
    return out


def _check_setting(message: MessageSpec, values: list[int]):
    """SET_SETTING's value range depends on the key (the firmware checks it the same way)."""
    if message.name != "SET_SETTING":
        return
    key, value = values
    setting = SETTINGS.get(SETTING_KEYS.get(key, ""))
    if setting is None or not setting["min"] <= value <= setting["max"]:
        raise RangeError(message.name, 1, "value", value)


def pack(message: MessageSpec, values: dict[str, int]) -> bytes:
    return message.struct.pack(*validate(message, values))


def unpack(message: MessageSpec, payload: bytes) -> dict[str, int]:
    """Decode a payload; raises ValueError on a length that does not match the layout."""
    if len(payload) != message.length:
        raise ValueError(f"{message.name}: payload of {len(payload)} bytes, layout needs {message.length}")
    return dict(zip(message.field_names, message.struct.unpack(payload)))


def check_command(msg_id: int, payload: bytes) -> tuple[str, int] | None:
    """What the firmware's dispatcher says of a well-framed command before executing it.

    Returns None when it would be executed, else (error name, field index or 255) — the same decision,
    in the same order (unknown id, then length, then each field's range), as firmware/core/controller.c.
    """
    message = BY_ID.get(msg_id)
    if message is None or message.kind != "command":
        return "UNKNOWN_MSG", 255
    if len(payload) != message.length:
        return "BAD_LENGTH", 255
    values = message.struct.unpack(payload)
    for i, (fld, v) in enumerate(zip(message.fields, values)):
        if not fld["min"] <= v <= fld["max"]:
            return "RANGE", i
    try:
        _check_setting(message, list(values))
    except RangeError as err:
        return "RANGE", err.field_index
    return None
