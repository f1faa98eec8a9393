"""The ``navintent`` command line.

One small module per command (``cli/<command>.py``), each with an ``add_*`` function that
registers its arguments and runs one function of the library, so everything the CLI does can
also be done from Python. This package is the top layer: nothing in the library imports it.
"""

from __future__ import annotations

import argparse
import sys

from .ttr import add_ttr

__all__ = ["main", "build_parser"]


def _registry():
    """The ``add_*`` function of every command module, in the order of ``navintent --help``."""
    from .benchmark import add_benchmark
    from .demo import add_demo
    from .evaluate import add_evaluate
    from .fit_model import add_fit_model
    from .fit_residual import add_fit_residual
    from .perf import add_perf
    from .posterior_check import add_posterior_check
    from .replay import add_replay
    from .synth import add_synth

    return [
        add_ttr,
        add_synth,
        add_evaluate,
        add_demo,
        add_posterior_check,
        add_perf,
        add_benchmark,
        add_fit_model,
        add_fit_residual,
        add_replay,
    ]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="navintent", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    for add in _registry():
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from ..utils.checkpoints import CheckpointError

    try:
        return int(args.func(args) or 0)
    except (CheckpointError, OSError, ValueError) as exc:  # OSError: missing files, permissions, full disks
        print(f"navintent: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
