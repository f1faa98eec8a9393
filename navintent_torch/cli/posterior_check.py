"""``navintent posterior-check``: arguments for :func:`~navintent_torch.offline.check.posterior_check_command`."""

from __future__ import annotations

import json

from ..offline.check import PosteriorCheckConfig, posterior_check_command

__all__ = ["add_posterior_check", "posterior_check_arguments", "posterior_check_main"]


def posterior_check_arguments(p) -> None:
    """Add the ``posterior-check`` flags to an ``argparse`` parser."""
    d = PosteriorCheckConfig()
    p.add_argument("--out", required=True, help="output folder for report.json and the plots")
    p.add_argument(
        "--data", default=None, help="SFU-Store-Nav folder or translation CSV (default: ../shared/data/sfu_store_nav)"
    )
    p.add_argument("--no-data", action="store_true", help="skip the real-data checks")
    p.add_argument("--sbc-sims", type=int, default=d.n_sbc, help="SBC simulations (default: %(default)s)")
    p.add_argument("--sbc-steps", type=int, default=d.sbc_steps, help="controls per SBC trajectory (%(default)s)")
    p.add_argument(
        "--sbc-draws",
        type=int,
        default=d.sbc_draws,
        help="posterior draws per SBC simulation; +1 must be a multiple of --sbc-bins (%(default)s)",
    )
    p.add_argument("--sbc-bins", type=int, default=d.sbc_bins, help="bins of the rank test (%(default)s)")
    p.add_argument("--window", type=int, default=d.window, help="steps per real-data window (%(default)s)")
    p.add_argument("--max-windows", type=int, default=None, help="use at most this many real-data windows")
    p.add_argument("--ppc-draws", type=int, default=d.ppc_draws, help="predictive draws per window (%(default)s)")
    p.add_argument("--seed", type=int, default=0, help="random seed (%(default)s)")
    p.add_argument(
        "--preset",
        default="default",
        choices=["small", "default"],
        help="TTR table: the default one, or the small test table (%(default)s)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--force", action="store_true", help="allow overwriting files tracked by git in --out")


def _settings_from_args(args) -> PosteriorCheckConfig:
    return PosteriorCheckConfig(
        n_sbc=args.sbc_sims,
        sbc_steps=args.sbc_steps,
        sbc_draws=args.sbc_draws,
        sbc_bins=args.sbc_bins,
        window=args.window,
        max_windows=args.max_windows,
        ppc_draws=args.ppc_draws,
    )


def posterior_check_main(args) -> int:
    """Run :func:`posterior_check_command` from parsed :func:`posterior_check_arguments` and print the headline JSON."""
    from pathlib import Path

    from ..model.ttr import PRESETS, load_or_build
    from ..offline.check import REPORT_FILES
    from ..utils.outputs import check_output_dir
    from ..utils.validation import check_seed

    settings = _settings_from_args(args)  # everything checked before the table is built
    check_seed(args.seed, "--seed")
    if args.data is not None and not args.no_data and not Path(args.data).exists():
        raise FileNotFoundError(f"--data {args.data} does not exist")
    check_output_dir(args.out, force=args.force, what="--out folder", writes=REPORT_FILES)
    table = load_or_build(PRESETS[args.preset], progress=not args.quiet)
    rep = posterior_check_command(
        args.out,
        data=False if args.no_data else args.data,
        seed=args.seed,
        table=table,
        progress=not args.quiet,
        settings=settings,
        force=args.force,
    )
    keys = (
        "filter_vs_exact_tv_max",
        "sbc_pvalues",
        "sbc_pit_pvalues",
        "coverage50",
        "coverage90",
        "real_data",
        "ppc_distances",
        "prior_predictive_distances",
        "online_vs_offline",
        "plots",
        "seconds",
    )
    print(json.dumps({k: rep.get(k) for k in keys}, indent=2))
    return 0


def add_posterior_check(subparsers) -> None:
    """Register ``navintent posterior-check`` on an ``argparse`` subparsers object."""
    p = subparsers.add_parser(
        "posterior-check",
        help="offline posterior checks (Pyro model): agreement with the filter, SBC, predictive checks on real data",
    )
    posterior_check_arguments(p)
    p.set_defaults(func=posterior_check_main)
