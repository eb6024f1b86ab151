"""Parameters of the API's methods, declared once per method (api.py): each a check that takes the value and
returns it (or raises ParamError with the rule, in the operator's words). Unknown and missing parameters are found
from the declaration, never by hand."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

REQUIRED = object()


class ParamError(ValueError):
    pass


@dataclass(frozen=True)
class Param:
    check: Callable[[str, Any], Any]     # (name, value) -> value
    default: Any = None                  # REQUIRED: must be given

    def take(self, name: str, params: dict):
        if name not in params:
            if self.default is REQUIRED:
                raise ParamError(f"{name} is required")
            return self.default
        return self.check(name, params[name])


def checked(declared: dict[str, Param], params: dict) -> dict:
    """The parameters, every one checked, defaults filled in; ParamError for unknown, missing or wrong ones."""
    unknown = sorted(set(params) - set(declared))
    if unknown:
        listed = ", ".join(repr(k)[:40] for k in unknown[:10])
        raise ParamError(f"unknown parameters: {listed} (this method takes: {', '.join(declared) or 'none'})")
    return {name: p.take(name, params) for name, p in declared.items()}


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def text(max_len: int, non_empty: bool = False, rule: str | None = None) -> Callable:
    def check(name, v):
        if not isinstance(v, str) or len(v) > max_len or (non_empty and not v.strip()):
            raise ParamError(rule or f"{name} must be text (at most {max_len} characters)")
        return v
    return check


def number(lo: float, hi: float, rule: str | None = None) -> Callable:
    def check(name, v):
        if not _is_number(v) or not lo <= v <= hi:
            raise ParamError(rule or f"{name} must be a number in {lo}..{hi}")
        return v
    return check


def whole(lo: int, hi: int, rule: str | None = None) -> Callable:
    def check(name, v):
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise ParamError(rule or f"{name} must be a whole number {lo}..{hi}")
        return v
    return check


def boolean(name, v):
    if not isinstance(v, bool):
        raise ParamError(f"{name} must be true or false")
    return v


def choice(*values, rule: str | None = None) -> Callable:
    def check(name, v):
        if not isinstance(v, str) or v not in values:
            raise ParamError(rule or f"{name} must be one of {', '.join(map(repr, values))}")
        return v
    return check


def lamp_list(count: int) -> Callable:
    """A list of lamp numbers: whole numbers 0..count-1, each once, at most count of them."""
    def check(name, v):
        if not isinstance(v, list) or not v:
            raise ParamError(f"{name} must be a non-empty list of lamp numbers 0..{count - 1}")
        if len(v) > count:
            raise ParamError(f"{name}: {len(v)} entries, but the dome has {count} lamps (each may be listed once)")
        bad = [k for k in v if isinstance(k, bool) or not isinstance(k, int)]
        if bad:
            raise ParamError(f"{name}: {repr(bad[0])[:40]} is not a lamp number (whole numbers 0..{count - 1})")
        off = sorted({k for k in v if not 0 <= k < count})
        if off:
            raise ParamError(f"{name}: {', '.join(map(str, off[:8]))} not on the dome (lamps 0..{count - 1})")
        twice = sorted({k for k in v if v.count(k) > 1})
        if twice:
            from ..session import lamp_ranges

            raise ParamError(f"{name}: {lamp_ranges(twice)} listed more than once (each lamp is shot once a "
                             "session)")
        return v
    return check


def list_of(item: Callable, lo: int, hi: int, rule: str) -> Callable:
    def check(name, v):
        if not isinstance(v, list) or not lo <= len(v) <= hi:
            raise ParamError(rule)
        return [item(name, x) for x in v]
    return check
