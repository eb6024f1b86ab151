"""Reads protocol/vectors/frames.vec (the format is described at the top of that file)."""
from pathlib import Path

VECTORS = Path(__file__).resolve().parents[2] / "protocol" / "vectors" / "frames.vec"


def load(path: Path = VECTORS) -> list[dict]:
    out, cur = [], None
    for line in path.read_text().splitlines():
        if not line or line.startswith("#"):
            continue
        key, _, arg = line.partition(" ")
        if key == "vector":
            cur = {"name": arg, "fields": {}}
            out.append(cur)
        elif cur is None:
            continue
        elif key == "end":
            cur = None
        elif key in ("wire", "reply", "raw", "encoded", "crc_input"):
            cur[key] = bytes.fromhex(arg)
        elif key == "field":
            name, value = arg.split()
            cur["fields"][name] = int(value)
        elif key in ("seq", "msg_id", "frames", "errors"):
            cur[key] = int(arg)
        elif key == "crc":
            cur[key] = int(arg, 16)
        elif key == "error":
            code, field = arg.split()
            cur["error"] = (code, int(field))
        else:
            cur[key] = arg
    return out
