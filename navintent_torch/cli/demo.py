"""``navintent demo``: arguments for :func:`~navintent_torch.workflows.demo.demo_command`."""

from __future__ import annotations

from ..workflows.demo import demo_command

__all__ = ["add_demo"]


def add_demo(sub) -> None:
    p = sub.add_parser("demo", help="the main job: synthetic evaluation, plus real data where found")
    p.add_argument("--out", default="results/demo")
    p.add_argument("--data", default=None, help="folder holding sfu_store_nav/ (default ../shared/data)")
    p.add_argument("--preset", default="default", choices=["small", "coarse", "default", "fine"])
    p.add_argument("--quick", action="store_true", help="smaller sizes")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--force", action="store_true", help="allow overwriting files tracked by git in --out")

    def run(args):
        demo_command(args.out, args.preset, args.data, args.quick, progress=not args.quiet, force=args.force)
        return 0

    p.set_defaults(func=run)
