"""``navintent evaluate``: arguments for :func:`~navintent_torch.workflows.evaluate.evaluate_command`."""

from __future__ import annotations

from ..workflows.evaluate import DATASETS, evaluate_command

__all__ = ["add_evaluate"]


def add_evaluate(sub) -> None:
    p = sub.add_parser("evaluate", help="score pf, bf, waca and cv online along every track")
    p.add_argument("--dataset", default="synthetic", choices=DATASETS)
    p.add_argument("--data", default=None, help="file or directory (default: simulated / ../shared/data)")
    p.add_argument("--train", default=None, help="data to fit baselines and goal candidates on")
    p.add_argument(
        "--split",
        type=float,
        default=None,
        help="instead of --train: fit on the first SPLIT of each recording, score the rest (0 < SPLIT < 1, e.g. 0.7)",
    )
    p.add_argument("--methods", default="pf,bf,waca,cv", help="comma-separated, each once (default %(default)s)")
    p.add_argument(
        "--horizons",
        default=None,
        help="seconds, comma-separated, each a whole number of the data's steps (default: 0.2,0.6,1.2,2.4,4.8 "
        "at h = 0.2 s; 0.4,0.8,1.2,2.4,4.8 at h = 0.4 s)",
    )
    p.add_argument("--out", default="results/eval")
    p.add_argument("--force", action="store_true", help="allow overwriting files tracked by git in --out")
    p.add_argument(
        "--protocol",
        default="online",
        choices=["online", "literature"],
        help="literature: windows of 8 observed + 12 predicted steps (ETH/UCY)",
    )
    p.add_argument("--preset", default="default", choices=["small", "coarse", "default", "fine"])
    p.add_argument("--n", type=int, default=40, help="synthetic trajectories when no --data")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stride", type=int, default=5, help="score every STRIDE steps")
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--particles", type=int, default=200)
    p.add_argument("--max-tracks", type=int, default=None, help="score only the first MAX_TRACKS tracks (>= 1)")
    p.add_argument("--goal-seed", default="rings", choices=["rings", "train"])
    p.add_argument("--residual", default=None, help="checkpoint from navintent fit-residual; adds method pf+residual")
    p.add_argument(
        "--model",
        default="auto",
        help="human model of pf/bf: fit (on the training data), thesis, or a file from navintent fit-model "
        "(default: fit where training data is given, else thesis); method pf-thesis adds the thesis model",
    )
    p.add_argument("--quick-fit", action="store_true", help="with --model fit: the smaller search of fit-model --quick")
    p.add_argument("--quiet", action="store_true")

    def run(args):
        from ..evaluation.report import markdown_tables

        res = evaluate_command(
            args.dataset,
            args.data,
            args.train,
            args.methods,
            args.horizons,
            args.out,
            args.split,
            args.protocol,
            args.preset,
            args.n,
            args.seed,
            args.stride,
            args.warmup,
            args.particles,
            args.max_tracks,
            args.goal_seed,
            progress=not args.quiet,
            residual=args.residual,
            model=args.model,
            quick_fit=args.quick_fit,
            force=args.force,
        )
        print(markdown_tables(res))
        print(f"wrote {args.out}/results.json, results.md and figures")
        return 0

    p.set_defaults(func=run)
