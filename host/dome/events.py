"""The events domed publishes, read from their one definition (events.toml): names, meanings, fields. check()
tells whether an event is declared (the daemon refuses an undeclared one in strict mode, as its tests run it);
markdown() is docs/api.md's event table.

    python -m dome.events --check docs/api.md    # exit 1 when the doc's table differs from events.toml
    python -m dome.events --write docs/api.md    # write it
"""
from __future__ import annotations

import argparse
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path

COMMON = ("ev", "session", "time")        # fields of every event
BEGIN = "<!-- events: generated from host/dome/events.toml by `python -m dome.events --write docs/api.md` -->"
END = "<!-- /events -->"


@dataclass(frozen=True)
class EventSpec:
    name: str
    doc: str
    fields: dict[str, str]


def _load() -> dict[str, EventSpec]:
    with open(Path(__file__).with_name("events.toml"), "rb") as f:
        table = tomllib.load(f)
    return {name: EventSpec(name, e["doc"], dict(e.get("fields", {}))) for name, e in table.items()}


EVENTS: dict[str, EventSpec] = _load()


class UndeclaredEvent(ValueError):
    pass


def strict() -> bool:
    """Whether publishers check their events (DOME_STRICT_EVENTS=1: the test suite, where one undeclared is a bug)."""
    return os.environ.get("DOME_STRICT_EVENTS") == "1"


def check(event: dict) -> None:
    """Raise UndeclaredEvent when the event's name or one of its fields is not in events.toml."""
    spec = EVENTS.get(event.get("ev"))
    if spec is None:
        raise UndeclaredEvent(f"event {event.get('ev')!r} is not declared in events.toml")
    extra = set(event) - set(spec.fields) - set(COMMON)
    if extra:
        raise UndeclaredEvent(f"event {spec.name!r}: fields {sorted(extra)} are not declared in events.toml")


def markdown() -> str:
    rows = ["| `ev` | meaning | fields |", "|---|---|---|"]
    for e in EVENTS.values():
        fields = "; ".join(f"`{k}`: {v}" for k, v in e.fields.items())
        rows.append(f"| `{e.name}` | {e.doc} | {fields} |")
    return "\n".join([BEGIN, *rows, END])


def _swap(text: str) -> str:
    i, j = text.index(BEGIN), text.index(END) + len(END)
    return text[:i] + markdown() + text[j:]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dome.events", description=__doc__.splitlines()[0])
    ap.add_argument("--check", metavar="DOC", help="exit 1 if DOC's event table differs from events.toml")
    ap.add_argument("--write", metavar="DOC", help="write DOC's event table from events.toml")
    args = ap.parse_args(argv)
    path = Path(args.check or args.write or "docs/api.md")
    text = path.read_text()
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{path}: no generated event table (markers {BEGIN!r} … {END!r})")
    if args.write:
        path.write_text(_swap(text))
        return 0
    if _swap(text) != text:
        print(f"{path}: the event table differs from host/dome/events.toml: run `python -m dome.events --write "
              f"{path}`")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
