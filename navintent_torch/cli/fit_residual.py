"""``navintent fit-residual``: arguments for :func:`~navintent_torch.learn.fit.fit_residual_command`."""

from __future__ import annotations

import json

from ..learn.fit import fit_residual_command

__all__ = ["add_fit_residual"]


def add_fit_residual(sub) -> None:
    """Register ``navintent fit-residual`` on an ``argparse`` subparsers object."""
    p = sub.add_parser("fit-residual", help="fit a learned residual on the TTR value from real tracks")
    p.add_argument("--dataset", default="sfu-store-nav", choices=["sfu-store-nav", "eth-ucy"])
    p.add_argument("--data", default=None, help="file or directory (default ../shared/data/<dataset>)")
    p.add_argument(
        "--out",
        default=None,
        help="checkpoint to write (.pt; default results/fit_residual/residual-<dataset>.pt); a file "
        "tracked by git (the committed checkpoints) only with --force",
    )
    p.add_argument("--force", action="store_true", help="allow overwriting files tracked by git")
    p.add_argument("--split", type=float, default=0.7, help="SFU: fit on the first SPLIT of each recording")
    p.add_argument("--val-fraction", type=float, default=0.2, help="last share of the fitting data for validation")
    p.add_argument(
        "--holdout",
        default=None,
        help="ETH/UCY: the scene left out of the fit (a file stem, e.g. biwi_eth; with --splits a scene, e.g. eth)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--epochs", type=int, default=600)
    p.add_argument("--preset", default="default", choices=["small", "coarse", "default", "fine"])
    p.add_argument("--window", type=int, default=25, help="states per window (goal fixed within a window)")
    p.add_argument("--hidden", default="32,32", help="hidden widths, comma-separated")
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--weight-decay", type=float, default=1e-3)
    p.add_argument("--batch-size", type=int, default=16, help="windows per step")
    p.add_argument("--patience", type=int, default=40)
    p.add_argument("--max-goals", type=int, default=32, help="goal candidates per recording")
    p.add_argument(
        "--estimate",
        default="causal",
        choices=["causal", "smoothed"],
        help="states/controls to fit on (causal: what the online filter sees)",
    )
    p.add_argument("--max-windows", type=int, default=None, help="subsample the training windows")
    p.add_argument(
        "--episode",
        type=int,
        default=None,
        help="filter pieces of EPISODE states from their own start (e.g. 20 for ETH/UCY's protocol)",
    )
    p.add_argument(
        "--goals",
        default="filter",
        choices=["filter", "stops"],
        help="goal hypotheses: the online filter's belief per step, or a window mixture over hindsight stops",
    )
    p.add_argument(
        "--base-model",
        default=None,
        metavar="FILE.pt",
        help="fit on top of a fitted human model (navintent fit-model's file): its table, habit prior "
        "and filter settings; the checkpoint records the base and loads on it only "
        "(default: the thesis policy on --preset's table)",
    )
    p.add_argument(
        "--splits",
        action="store_true",
        help="ETH/UCY: fit on the train/ files of every scene but --holdout (a scene: eth, hotel, univ, "
        "zara1, ...) and validate on their val/ files (the benchmark's split)",
    )
    p.add_argument("--quiet", action="store_true")

    def run(args):
        try:
            hidden = tuple(int(x) for x in args.hidden.split(","))
        except ValueError:
            raise ValueError(
                f"--hidden must be comma-separated layer widths (e.g. 32,32), got {args.hidden!r}"
            ) from None
        res = fit_residual_command(
            args.dataset,
            args.data,
            args.out,
            args.split,
            args.val_fraction,
            args.holdout,
            args.seed,
            args.epochs,
            args.preset,
            args.window,
            hidden,
            args.lr,
            args.weight_decay,
            args.batch_size,
            args.patience,
            args.max_goals,
            args.estimate,
            args.max_windows,
            args.goals,
            args.episode,
            progress=not args.quiet,
            force=args.force,
            base_model=args.base_model,
            splits=args.splits,
        )
        print(json.dumps(res, indent=2))
        return 0

    p.set_defaults(func=run)
