"""``navintent fit-model``: arguments for :func:`~navintent_torch.workflows.fit_model.fit_model_command`."""

from __future__ import annotations

import json

from ..workflows.fit_model import fit_model_command

__all__ = ["add_fit_model"]


def add_fit_model(sub) -> None:
    """Register ``navintent fit-model`` on an ``argparse`` subparsers object."""
    p = sub.add_parser(
        "fit-model", help="fit the human model (habit prior, goals, grids, priors, spread) to training tracks"
    )
    p.add_argument("--dataset", required=True, choices=["sfu-store-nav", "eth-ucy"])
    p.add_argument(
        "--data",
        default=None,
        help="SFU: file or folder; ETH/UCY: the folder with train/ and val/ (default ../shared/data/<dataset>)",
    )
    p.add_argument("--out", default="results/model.pt", help="model file to write (.pt; a summary .json beside it)")
    p.add_argument("--holdout", default=None, help="ETH/UCY: the scene left out (eth, hotel, univ, zara1, zara2)")
    p.add_argument("--split", type=float, default=0.7, help="SFU: fit on the first SPLIT of the recording")
    p.add_argument("--preset", default="default", choices=["small", "coarse", "default", "fine"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="a smaller search")
    p.add_argument(
        "--fit-overrides",
        default=None,
        metavar="JSON",
        help="FitModelConfig fields over the search, a JSON object, e.g. "
        "'{\"habit_speed_quantiles\": [[0.25, 0.5, 0.75]]}'",
    )
    p.add_argument("--force", action="store_true", help="replace an existing output file")
    p.add_argument("--quiet", action="store_true")

    def run(args):
        overrides = None
        if args.fit_overrides:
            try:
                overrides = json.loads(args.fit_overrides)
            except json.JSONDecodeError as e:
                raise ValueError(f"--fit-overrides is not JSON: {e}") from None
        res = fit_model_command(
            args.dataset,
            args.data,
            args.out,
            args.holdout,
            args.split,
            args.preset,
            args.seed,
            quick=args.quick,
            force=args.force,
            progress=not args.quiet,
            overrides=overrides,
        )
        print(json.dumps({k: res[k] for k in ("out", "chosen", "validation", "seconds")}, indent=2, default=str))
        return 0

    p.set_defaults(func=run)
