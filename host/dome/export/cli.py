"""`dome export SOURCE --format F [--out DIR]` (added to the `dome` CLI's parser): docs/exports.md."""
from __future__ import annotations

import sys
from pathlib import Path

from ..console import bar
from .formats import FORMATS


def _bar(label: str, quiet: bool):
    def progress(done, total):
        if not quiet:
            print(f"\r{label} {bar(done, total)}", end="" if done < total else "\n", file=sys.stderr, flush=True)
    return progress


def cmd_export(args) -> int:
    from ..fit.strips import FitError
    from ..stack import StackError
    from .formats import export

    out = Path(args.out) if args.out else Path(f"export-{Path(args.source).resolve().name}-{args.format}")
    try:
        written = export(args.source, args.format, out, _bar(f"export {args.format}", args.quiet))
    except (FitError, StackError, OSError, ValueError) as exc:
        print(f"dome export: {exc}", file=sys.stderr)
        return 2
    print(written)
    return 0


def add_commands(sub):
    c = sub.add_parser("export", help="a session, stack or fit in another RTI tool's format (docs/exports.md)")
    c.add_argument("source", help="session folder, stack folder, .lp folder, or fit folder")
    c.add_argument("--format", required=True, choices=sorted(FORMATS),
                   help="; ".join(f"{k}: {f.doc}" for k, f in FORMATS.items()))
    c.add_argument("--out", help="where it goes (default ./export-SOURCE-FORMAT)")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=cmd_export)
