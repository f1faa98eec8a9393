"""``navintent perf``: arguments for :func:`~navintent_torch.perf.run_perf`."""

from __future__ import annotations

import argparse
import sys

from ..perf.runner import run_perf, summary

__all__ = ["add_perf", "main_from_args"]


def _cmd_perf(args) -> int:
    res = run_perf(
        args.out,
        quick=args.quick,
        progress=not args.quiet,
        preset=args.preset,
        threads=args.threads,
        force=args.force,
        model=args.model,
    )
    print(summary(res))
    print(f"wrote {args.out} and {res['plot']}")
    return 0


def add_perf(subparsers) -> None:
    """Register ``perf`` on an ``argparse`` sub-parser collection."""
    p = subparsers.add_parser(
        "perf",
        help="measure filter throughput, latency, memory and scaling (JSON)",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--out", required=True, help="JSON file to write (the scaling plot goes beside it)")
    p.add_argument("--quick", action="store_true", help="tiny sizes on the small table (seconds)")
    p.add_argument(
        "--preset",
        default=None,
        choices=["small", "default"],
        help="TTR table (default: small with --quick, else default)",
    )
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's setting)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--force", action="store_true", help="allow overwriting files tracked by git")
    p.add_argument(
        "--model",
        default="thesis",
        help="thesis (default), or a model file from navintent fit-model: its policy, habit prior, table "
        "and grids are what the speed benchmark runs",
    )
    p.set_defaults(func=_cmd_perf)


def main_from_args(argv: list[str] | None = None) -> int:
    """``navintent perf ...`` without the rest of the command line: ``argv`` holds the perf options."""
    parser = argparse.ArgumentParser(prog="navintent")
    sub = parser.add_subparsers(dest="cmd", required=True)
    add_perf(sub)
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] != "perf":
        argv = ["perf"] + argv
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main_from_args(sys.argv[1:]))
