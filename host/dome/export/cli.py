"""`dome export SOURCE --format F[,F...] [--out DIR] [--tiles]` (added to the `dome` CLI's parser): docs/exports.md."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..console import bar
from .formats import FORMATS
from .height import METHODS


def _bar(label: str, quiet: bool):
    def progress(done, total):
        if not quiet:
            print(f"\r{label} {bar(done, total)}", end="" if done < total else "\n", file=sys.stderr, flush=True)
    return progress


def _formats(text: str) -> list[str]:
    names = [f.strip() for f in text.split(",") if f.strip()]
    unknown = [f for f in names if f not in FORMATS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown format {', '.join(unknown) or text!r} (formats: "
                                         f"{', '.join(FORMATS)})")
    return names


def cmd_export(args) -> int:
    from ..fit.strips import FitError
    from ..stack import StackError
    from .formats import export, plan
    from .sources import open_source

    fmts = args.format
    name = f"export-{Path(args.source).resolve().name}"
    try:
        with plan(open_source(args.source), fmts) as src:     # (one reading of the stack for the RTI fits)
            for fmt in fmts:
                if len(fmts) == 1:
                    out = Path(args.out) if args.out else Path(f"{name}-{fmt}")
                else:
                    out = Path(args.out or name) / fmt
                print(export(src, fmt, out, _bar(f"export {fmt}", args.quiet), tiles=args.tiles,
                             height_method=args.height_method))
    except (FitError, StackError, OSError, ValueError) as exc:
        print(f"dome export: {exc}", file=sys.stderr)
        return 2
    return 0


def add_commands(sub):
    c = sub.add_parser("export", help="a session, stack or fit in another RTI tool's format (docs/exports.md)")
    c.add_argument("source", help="session folder, stack folder, .lp folder, or fit folder")
    c.add_argument("--format", required=True, type=_formats, metavar="F[,F...]",
                   help="; ".join(f"{k}: {f.doc}" for k, f in FORMATS.items()))
    c.add_argument("--out", help="where it goes (default ./export-SOURCE-FORMAT; with several formats "
                                 "OUT/FORMAT each)")
    c.add_argument("--tiles", action="store_true",
                   help="also a Deep Zoom pyramid of every image (formats " +
                        ", ".join(k for k, f in FORMATS.items() if f.tiles) + ")")
    c.add_argument("--height-method", choices=METHODS, default="poisson",
                   help="the height map's integration: poisson (smooth reliefs) or robust (reliefs with steps; "
                        "slow: about a minute a megapixel)")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=cmd_export)
