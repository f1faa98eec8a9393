"""``navintent synth``: arguments for :func:`~navintent_torch.data.synthetic.synth_command`."""

from __future__ import annotations

import json

__all__ = ["add_synth"]


def add_synth(sub) -> None:
    p = sub.add_parser("synth", help="simulate synthetic people from the policy and save them to a file")
    p.add_argument("--out", required=True, help="output file (.pt)")
    p.add_argument("--n", type=int, default=200, help="number of trajectories (default %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", default="default", choices=["small", "coarse", "default", "fine"])
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--force", action="store_true", help="allow overwriting a file tracked by git")

    def run(args):
        from ..data.synthetic import synth_command
        from ..model.ttr import PRESETS, load_or_build
        from ..utils.outputs import check_output_file
        from ..utils.validation import check_int, check_seed

        check_int(args.n, "--n", 1)  # everything checked before the table is built
        check_seed(args.seed, "--seed")
        check_output_file(args.out, force=args.force, what="--out file")
        table = load_or_build(PRESETS[args.preset], progress=not args.quiet)
        print(
            json.dumps(
                synth_command(args.out, args.n, args.seed, table=table, progress=not args.quiet, force=args.force),
                indent=2,
            )
        )
        return 0

    p.set_defaults(func=run)
