"""``navintent ttr build`` / ``navintent ttr query``: build, load and query TTR tables."""

from __future__ import annotations

import json
import sys


def _ttr_settings(args):
    from ..model.ttr import PRESETS

    return PRESETS[args.preset]


def _check_cache_dir(args) -> None:
    """The cache folder, checked before a table is loaded or solved."""
    from ..model.ttr import default_cache_dir
    from ..utils.outputs import check_output_dir

    check_output_dir(args.cache_dir or default_cache_dir(), what="--cache-dir", tracked_ok=True)


def _cmd_ttr_build(args) -> int:
    from ..model.ttr import cache_path, load_or_build
    from ..model.ttr_reference import reference_errors

    _check_cache_dir(args)
    settings = _ttr_settings(args)
    path = cache_path(settings, args.cache_dir)
    existed = path.exists()
    table = load_or_build(settings, cache_dir=args.cache_dir, rebuild=args.rebuild, progress=not args.quiet)
    out = {
        "preset": args.preset,
        "path": str(path),
        "key": settings.key(),
        "shape": list(settings.shape),
        "loaded_from_cache": existed and not args.rebuild,
        "build_info": getattr(table, "build_info", {}),
    }
    try:
        errs = reference_errors(table)
        errs.pop("per_state")
        out["reference_errors"] = errs
    except FileNotFoundError as exc:
        out["reference_errors"] = f"skipped: {exc}"
    print(json.dumps(out, indent=2))
    return 0


def _cmd_ttr_query(args) -> int:
    import torch

    from ..model.ttr import cache_path, load_or_build

    try:
        states = json.loads(args.states)
        t = torch.tensor(states, dtype=torch.float64)
    except (json.JSONDecodeError, TypeError, ValueError) as exc:
        raise SystemExit(f"--states must be a JSON list of [x, y, theta, v] lists: {exc}") from None
    if t.dim() == 1:
        t = t[None]
    _check_cache_dir(args)
    settings = _ttr_settings(args)
    if not cache_path(settings, args.cache_dir).exists():
        print(f"building the {args.preset} TTR table (first use)...", file=sys.stderr)
    table = load_or_build(settings, cache_dir=args.cache_dir, progress=not args.quiet).double()
    with torch.no_grad():
        vals = table(t)
    print(json.dumps([round(float(v), 6) for v in vals]))
    return 0


def add_ttr(sub) -> None:
    p = sub.add_parser("ttr", help="build or query the Time-To-Reach table")
    tsub = p.add_subparsers(dest="ttr_cmd", required=True)
    for name, fn, hlp in (
        ("build", _cmd_ttr_build, "build (or load) the table and report its accuracy"),
        ("query", _cmd_ttr_query, "print TTR values (s) of goal-frame states as JSON"),
    ):
        q = tsub.add_parser(name, help=hlp)
        q.add_argument(
            "--preset",
            default="default",
            choices=["small", "coarse", "default", "fine"],
            help="table settings (default: %(default)s)",
        )
        q.add_argument("--cache-dir", default=None, help="where tables are cached (default: checkpoints/)")
        q.add_argument("--quiet", action="store_true", help="no progress bar")
        if name == "build":
            q.add_argument("--rebuild", action="store_true", help="solve again even if a cached table exists")
        else:
            q.add_argument("--states", required=True, help="JSON list of [x, y, theta, v] goal-frame states")
        q.set_defaults(func=fn)
