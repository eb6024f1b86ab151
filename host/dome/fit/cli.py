"""The `dome fit`, `dome relight` and `dome flyover` commands (added to the `dome` CLI's parser)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..console import bar
from ..stack import StackError, open_stack
from .folders import default_out, export_folder


def _progress(label: str, quiet: bool):
    shown = [-1]

    def progress(done, total):
        pct = 100 * done // max(total, 1)
        if not quiet and (pct != shown[0] or done == total):
            shown[0] = pct
            print(f"\r{label} {bar(done, total)}", end="" if done < total else "\n", file=sys.stderr, flush=True)
    return progress


def parse_param(text: str):
    """One --param NAME=VALUE: (NAME, the value as JSON, or as the text where it is not JSON)."""
    k, _, v = text.partition("=")
    if not v:
        raise SystemExit(f"--param {text!r}: expected NAME=VALUE")
    try:
        return k, json.loads(v)
    except json.JSONDecodeError:
        return k, v


def _params(args) -> dict:
    d = dict(parse_param(p) for p in args.param)
    d.update({k: v for k, v in (("selection", args.selection), ("pool", args.pool)) if v is not None})
    if args.quotients:
        d["write_quotients"] = True
    return d


def cmd_fit(args) -> int:
    if args.scheduler or args.sessions_dir or len(args.source) > 1:
        return cmd_fit_many(args)
    if not args.source:
        print("dome fit: name a session, stack or .lp folder (or --sessions-dir DIR)", file=sys.stderr)
        return 2
    from .finish import finish
    from .params import FitParams
    from .pipeline import fit_stack
    from .strips import FitError

    src = Path(args.source[0])
    out = Path(args.out) if args.out else default_out(src)
    try:
        params = FitParams.from_dict(_params(args))
        exclude = [int(x) for x in args.exclude.split(",")] if args.exclude else None
        res = fit_stack(src, out, params, mask=args.mask, exclude=exclude, far=args.far,
                        progress=_progress("fitting", args.quiet))
        moved = finish(out, report=not args.no_report, check_lamps=args.check_lamps)
    except (FitError, StackError, ValueError, TypeError) as exc:
        print(f"dome fit: {exc}", file=sys.stderr)
        return 2
    s = res.stats
    print(f"fitted {res.width}x{res.height} x {res.lamps} lamps in {res.seconds:.1f} s "
          f"({s['megapixels_per_second']:.2f} MP/s); {100 * s['valid_fraction']:.1f} % of pixels fitted")
    if args.score_against and _score(out, Path(args.score_against)) != 0:
        return 2
    for line in moved.messages():
        print(f"LAMP CHECK: {line}")
    print(out)
    return _exports(out, args.export, args.quiet)


ONE_STACK_ONLY = (("mask", "--mask"), ("exclude", "--exclude"), ("far", "--far"), ("score_against", "--score-against"),
                  ("quotients", "--quotients"))


def cmd_fit_many(args) -> int:
    """Many stacks at once (several folders, --sessions-dir), each into its own fit folder; on the Dask cluster of
    --scheduler, else one after the other here. A summary of the failures at the end; exit 2 if any."""
    from ..export.formats import FORMATS
    from .batch import ClusterError, FitTask, connect, fit_many, fit_one
    from .campaign import choose, parse_date
    from .params import FitParams

    def refuse(text: str) -> int:
        print(f"dome fit: {text}", file=sys.stderr)
        return 2
    given = [flag for name, flag in ONE_STACK_ONLY if getattr(args, name)]
    if given:
        return refuse(f"{', '.join(given)} apply to one stack's fit: fit that one alone")
    if args.since and not args.sessions_dir:
        return refuse("--since chooses among --sessions-dir's sessions")
    sources = [Path(p) for p in args.source]
    if args.sessions_dir:
        try:
            choices = choose(Path(args.sessions_dir), parse_date(args.since) if args.since else None)
        except ValueError as exc:
            return refuse(str(exc))
        passed = [c for c in choices if not c.taken]
        if passed and not args.quiet:
            print(f"{len(passed)} session(s) of {args.sessions_dir} passed over:", file=sys.stderr)
            for c in passed:
                print(f"  {c.folder.name}: {c.reason}", file=sys.stderr)
        sources += [c.folder for c in choices if c.taken]
    if not sources:
        return refuse("no stack to fit" + (f" in {args.sessions_dir}" + (f" since {args.since}" if args.since else "")
                                            if args.sessions_dir else ""))
    missing = [str(p) for p in sources if not p.is_dir()]
    if missing:
        return refuse(f"not a folder: {', '.join(missing)}")
    names = [p.resolve().name for p in sources]
    if args.out and len(set(names)) < len(names):
        return refuse("--out OUT puts each fit in OUT/NAME, and two of these folders have the same name")
    tasks = [FitTask(str(p.resolve()), str((Path(args.out) / p.resolve().name if args.out else default_out(p)).resolve()))
             for p in sources]
    exports = tuple(f.strip() for f in args.export.split(",") if f.strip() and f.strip() != "none")
    unknown = [f for f in exports if f not in FORMATS]
    if unknown:
        return refuse(f"--export {', '.join(unknown)} unknown (formats: {', '.join(FORMATS)})")
    try:
        params = FitParams.from_dict(_params(args)).as_dict()
    except (ValueError, TypeError) as exc:
        return refuse(str(exc))
    progress = _progress(f"fitting {len(tasks)} stacks", args.quiet)
    report = not args.no_report
    if args.scheduler:
        try:
            client = connect(args.scheduler)
        except ClusterError as exc:
            return refuse(str(exc))
        with client:
            workers = len(client.scheduler_info().get("workers", {}))
            if not workers and not args.quiet:
                print(f"the scheduler at {args.scheduler} has no worker yet: the fits wait for one "
                      "(`dask worker " + args.scheduler + "`)", file=sys.stderr)
            outcomes = fit_many(client, tasks, params, report, exports, progress, check_lamps=args.check_lamps)
    else:
        progress(0, len(tasks))
        outcomes = []
        for i, t in enumerate(tasks, 1):
            outcomes.append(fit_one(t, params, report, exports, check_lamps=args.check_lamps))
            progress(i, len(tasks))
    return _summary(outcomes)


def _summary(outcomes) -> int:
    ok = [o for o in outcomes if o.ok]
    where = sorted({o.worker for o in ok})
    seconds = sum(o.seconds for o in ok)
    print(f"fitted {len(ok)} of {len(outcomes)} stacks ({seconds:.1f} s of fitting on {len(where)} "
          f"worker{'s' if len(where) != 1 else ''})")
    for o in ok:
        notes = [f"{fmt} {v}" for fmt, v in o.exports.items() if v.startswith(("skipped", "failed"))]
        print(f"  {o.out}" + (f"  ({'; '.join(notes)})" if notes else ""))
        for line in o.lamps_moved:
            print(f"    LAMP CHECK: {line}")
    failed = [o for o in outcomes if not o.ok]
    for o in failed:
        print(f"FAILED {o.source}: {o.error}" + (f" (on {o.worker})" if o.worker else ""), file=sys.stderr)
    if failed:
        print(f"{len(failed)} failed: fix what each says and run `dome fit` on those again", file=sys.stderr)
    return 2 if failed else 0


def _score(fit: Path, truth: Path) -> int:
    """Print the fit's mean angular error against `truth`: a folder with ground truth (a synthetic stack, a
    DiLiGenT object) or a normal-map file (Normal_gt.txt or .png, an EXR of normals)."""
    from .report import truth_errors

    try:
        if truth.is_dir():
            errors = truth_errors(fit, truth_stack=open_stack(truth))
        else:
            errors = truth_errors(fit, normals=truth)
    except (StackError, ValueError, OSError) as exc:
        print(f"dome fit: --score-against {truth}: {exc}", file=sys.stderr)
        return 2
    if errors is None:
        print(f"dome fit: --score-against {truth}: no ground-truth normals there", file=sys.stderr)
        return 2
    n, ls = errors["normals"], errors["normals_ls"]
    print(f"against {truth}: mean angular error {n['mean']:.2f}° (median {n['median']:.2f}°, p95 {n['p95']:.2f}°) "
          f"over {errors['pixels']} pixels; least squares {ls['mean']:.2f}°")
    return 0


DEFAULT_EXPORTS = "lp,dome"


def _exports(fit: Path, formats: str, quiet: bool) -> int:
    """The fit's default exports (`--export`), each in export_folder/FORMAT; a format the stack cannot give (a dome
    file without lamp positions) is skipped with a note; any other failure exits 2, the fit standing."""
    from ..export.formats import FORMATS, export, plan
    from ..export.sources import ExportError, open_source

    names = [f.strip() for f in formats.split(",") if f.strip() and f.strip() != "none"]
    unknown = [f for f in names if f not in FORMATS]
    if unknown:
        print(f"dome fit: --export {', '.join(unknown)} unknown (formats: {', '.join(FORMATS)}); the fit is in {fit}",
              file=sys.stderr)
        return 2
    if not names:
        return 0
    try:
        with plan(open_source(fit), names) as src:
            for fmt in names:
                try:
                    print(export(src, fmt, export_folder(fit) / fmt, _progress(f"export {fmt}", quiet)))
                except ExportError as exc:
                    print(f"dome fit: export {fmt} skipped: {exc}", file=sys.stderr)
    except (OSError, ValueError) as exc:
        print(f"dome fit: the fit is in {fit}, but its exports failed: {exc} — `dome export {fit} --format "
              f"{','.join(names)}`", file=sys.stderr)
        return 2
    return 0


def cmd_relight(args) -> int:
    from .. import stack as st
    from .relight import load_maps, parse_lights, relight
    from .strips import FitError

    try:
        maps = load_maps(args.fit)
        lights, near = parse_lights(args.light)
        img = relight(maps, lights, near, shadows=not args.no_shadows, ambient=not args.no_ambient) * args.exposure
        out = Path(args.out)
        if out.suffix.lower() == ".exr":
            st.write_image(out, img, "float")
        elif out.suffix.lower() in (".png", ".tif", ".tiff"):
            st.write_image(out, st.linear_to_srgb(img), "uint16")
        elif out.suffix.lower() in (".jpg", ".jpeg"):
            st.write_image(out, st.linear_to_srgb(img), "uint8")
        else:
            raise FitError(f"{out}: write .exr (linear), .png/.tif (16-bit sRGB) or .jpg")
    except (FitError, StackError) as exc:
        print(f"dome relight: {exc}", file=sys.stderr)
        return 2
    print(out)
    return 0


def cmd_flyover(args) -> int:
    from .flyover import parse_keys, write_flyover
    from .relight import load_maps
    from .strips import FitError

    try:
        w, _, h = args.size.partition("x")
        maps = load_maps(args.fit)
        info = write_flyover(maps, parse_keys(args.keys), Path(args.out), width=int(w), height=int(h), fps=args.fps,
                             step_deg=args.step, crf=args.crf, preset=args.preset, shadows=not args.no_shadows,
                             ambient=not args.no_ambient,
                             progress=_progress("rendering", args.quiet))
    except (FitError, StackError, ValueError) as exc:
        print(f"dome flyover: {exc}", file=sys.stderr)
        return 2
    print(f"{info['frames']} frames in {info['seconds']} s ({info['fps']} frames/s)")
    print(info["file"])
    return 0


def _lighting_options(c) -> None:
    """The switches relight and flyover share: what of the fit's measured light to leave out."""
    c.add_argument("--no-shadows", action="store_true",
                   help="leave out the cast shadows the fit measured (visibility.tif): the model's light alone")
    c.add_argument("--no-ambient", action="store_true",
                   help="no ambient floor (ambient.exr): surfaces a light does not reach relight black")


def add_commands(sub) -> None:
    c = sub.add_parser("fit", help="photometric fit of a session, stack or .lp folder: normals, albedo, gloss maps")
    c.add_argument("source", nargs="*",
                   help="session folder, stack folder (stack.json), RTIBuilder/relight .lp folder or DiLiGenT object; "
                        "several: each fitted into its own folder")
    c.add_argument("--out", help="output folder (default: SESSION/fit, or ./fit-NAME); with several stacks, the "
                                 "folder that holds OUT/NAME for each")
    c.add_argument("--sessions-dir", metavar="DIR",
                   help="fit every completed session in DIR (exposure checks and calibration captures passed over)")
    c.add_argument("--since", metavar="DATE", help="with --sessions-dir: only sessions created on or after DATE "
                                                   "(YYYY-MM-DD)")
    c.add_argument("--scheduler", metavar="tcp://HOST:8786",
                   help="fit on a Dask cluster (`dask scheduler`, `dask worker`): every worker must see the folders "
                        "under the same paths (docs/fitting.md: campaigns)")
    c.add_argument("--selection", choices=["adaptive", "cumulative", "all"],
                   help="sample selection: adaptive (default), cumulative (the paper's fixed 0.1-0.2 band), all (LS)")
    c.add_argument("--pool", type=int, choices=[1, 3], help="3: pool each 3x3 neighbourhood (noisy data)")
    c.add_argument("--mask", help="mask image (white = fit)")
    c.add_argument("--exclude", help="lamp indices to leave out, e.g. 12,13")
    c.add_argument("--far", action="store_true", help="far light (directions only) even if positions are known")
    c.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="any fit parameter (see docs/fitting.md), e.g. band_lo=0.05")
    c.add_argument("--quotients", action="store_true",
                   help="also write quotients.exr: every lamp's specular quotient per pixel (one channel per lamp)")
    c.add_argument("--no-report", action="store_true", help="maps only: no previews, plots or index.html")
    c.add_argument("--export", default=DEFAULT_EXPORTS, metavar="F[,F...]",
                   help=f"exports written after the fit into SESSION/export/F or OUT/export/F (default "
                        f"{DEFAULT_EXPORTS}; `none`: none; formats: docs/exports.md)")
    c.add_argument("--check-lamps", action=argparse.BooleanOptionalAction, default=True,
                   help="after the fit, re-estimate each lamp's position from its frame on the object's matte pixels "
                        "and name those over 3 mm (and over the object's own spread) from the calibration "
                        "(fit/lampcheck.json; default on; docs/fitting.md)")
    c.add_argument("--score-against", metavar="GT",
                   help="print the normals' mean angular error against ground truth: a folder that has it (a "
                        "synthetic stack, a DiLiGenT object) or a normal map (Normal_gt.txt, .png, .exr)")
    c.add_argument("--quiet", action="store_true")
    c.set_defaults(func=cmd_fit)
    c = sub.add_parser("relight", help="render the fitted object under new lights")
    c.add_argument("fit", help="a fit folder (from dome fit)")
    c.add_argument("--light", action="append", required=True,
                   help="AZ,EL in degrees (a far light), or @X,Y,Z in mm (a lamp position); repeat for several")
    c.add_argument("--exposure", type=float, default=1.0)
    c.add_argument("--out", default="relit.png", help=".exr (linear float), .png/.tif (16-bit sRGB) or .jpg")
    _lighting_options(c)
    c.set_defaults(func=cmd_relight)
    c = sub.add_parser("flyover", help="an MP4 of the object under a moving light, with pan and zoom")
    c.add_argument("fit", help="a fit folder (from dome fit)")
    c.add_argument("--keys", required=True,
                   help="keyframes 'AZ,EL[,X,Y,W,H];…' (degrees; optional crop window in pixels)")
    c.add_argument("--step", type=float, default=0.1, help="degrees of light travel per frame (default 0.1)")
    c.add_argument("--size", default="1920x1080")
    c.add_argument("--fps", type=int, default=30)
    c.add_argument("--crf", type=int, default=20, help="x264 quality (lower = better, larger)")
    c.add_argument("--preset", default="ultrafast",
                   help="x264 speed preset: ultrafast (default, keeps up with rendering) ... veryslow (smaller files)")
    c.add_argument("--out", default="flyover.mp4")
    _lighting_options(c)
    c.add_argument("--quiet", action="store_true")
    c.set_defaults(func=cmd_flyover)
