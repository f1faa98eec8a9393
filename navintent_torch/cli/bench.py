"""``navintent bench``: arguments for :func:`~navintent_torch.bench.run_bench`."""

from __future__ import annotations

import argparse
import sys

from ..bench.runner import run_bench, summary

__all__ = ["add_bench", "main_from_args"]


def _cmd_bench(args) -> int:
    res = run_bench(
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


def add_bench(subparsers) -> None:
    """Register ``bench`` on an ``argparse`` sub-parser collection."""
    p = subparsers.add_parser(
        "bench",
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
        "and grids are what the bench runs",
    )
    p.set_defaults(func=_cmd_bench)


def main_from_args(argv: list[str] | None = None) -> int:
    """``navintent bench ...`` without the rest of the command line: ``argv`` holds the bench options."""
    parser = argparse.ArgumentParser(prog="navintent")
    sub = parser.add_subparsers(dest="cmd", required=True)
    add_bench(sub)
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] != "bench":
        argv = ["bench"] + argv
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main_from_args(sys.argv[1:]))
