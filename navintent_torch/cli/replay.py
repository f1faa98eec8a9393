"""``navintent replay``: arguments for :func:`~navintent_torch.online.replay.replay`."""

from __future__ import annotations

from ..evaluation.horizons import parse_horizons
from ..online.replay import REPLAY_DATASETS, replay

__all__ = ["add_replay"]


def add_replay(sub) -> None:
    """Register ``replay`` on an ``argparse`` sub-parser collection."""
    p = sub.add_parser(
        "replay",
        help="stream a recorded file through the online predictor; write an animation",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--dataset", required=True, choices=REPLAY_DATASETS)
    p.add_argument("--data", required=True, help="one data file (ETH/UCY .txt or SFU-Store-Nav translation .csv)")
    p.add_argument("--out", required=True, help="output folder (replay.gif, replay.json, frame PNGs)")
    p.add_argument("--start", type=float, default=0.0, help="seconds after the file's first time stamp")
    p.add_argument("--duration", type=float, default=30.0, help="seconds to replay (default 30)")
    p.add_argument("--person", type=int, default=None, help="id whose goal particles are drawn (default: most seen)")
    p.add_argument("--horizons", default=None, help="forecast horizons, seconds, comma-separated (multiples of h)")
    p.add_argument("--particles", type=int, default=None, help="forecast particles M (default 200)")
    p.add_argument("--preset", default="default", choices=["small", "coarse", "default", "fine"], help="TTR table")
    p.add_argument("--cell", type=float, default=0.25, help="map cell size (m)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--speed", type=float, default=1.0, help="playback speed (1 = real time)")
    p.add_argument("--snapshots", type=int, default=3, help="frames also written as PNG")
    p.add_argument("--dpi", type=int, default=90)
    p.add_argument("--no-mp4", action="store_true", help="no replay.mp4 even where ffmpeg is found")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's setting)")
    p.add_argument(
        "--overwrite",
        "--force",
        dest="overwrite",
        action="store_true",
        help="replace an earlier replay in --out (also files of it that git tracks)",
    )
    p.add_argument("--quiet", action="store_true")

    def run(args):
        hz = parse_horizons(args.horizons) if args.horizons else None
        if args.threads is not None and args.threads < 1:
            raise ValueError(f"--threads must be positive, got {args.threads}")
        res = replay(
            args.dataset,
            args.data,
            args.out,
            start=args.start,
            duration=args.duration,
            person=args.person,
            preset=args.preset,
            horizons=hz,
            particles=args.particles,
            cell=args.cell,
            seed=args.seed,
            speed=args.speed,
            snapshots=args.snapshots,
            dpi=args.dpi,
            mp4=not args.no_mp4,
            overwrite=args.overwrite,
            progress=not args.quiet,
            threads=args.threads,
        )
        lat = res["latency_ms"]
        print(
            f"{res['video_frames']} frames, up to {res['people']['max']} people; latency per model step "
            f"(observe + predict) median {lat['median']:.1f} ms, p95 {lat['p95']:.1f} ms"
        )
        print(f"wrote {', '.join(f'{args.out}/{o}' for o in res['outputs'])} and {args.out}/replay.json")
        return 0

    p.set_defaults(func=run)
