"""A synthetic crowd: detections of people who walk, come and go, as a robot's people tracker
would report them (for the README's example, tests and the online benchmark).

People walk in a square of side ``area`` with a randomly turning heading (a random walk of
``turn_std`` rad per sqrt(s), turned back towards the centre near the edges) at a speed that
drifts around their own preferred speed (an Ornstein-Uhlenbeck process); each person stays for an
exponentially distributed time of mean ``stay`` s and newcomers arrive at the rate that keeps
about ``n_people`` in view. Each frame reports every person present with position noise
``noise`` m, except those missed with probability ``dropout``; frame times are ``frame_dt`` apart
with a uniform jitter of ``+- jitter`` s. Vectorized over people; loops over frames only.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["synthetic_crowd"]


def synthetic_crowd(
    n_people: int = 10,
    duration: float = 60.0,
    frame_dt: float = 0.2,
    stay: float = math.inf,
    jitter: float = 0.0,
    dropout: float = 0.0,
    noise: float = 0.03,
    area: float = 20.0,
    speed: tuple[float, float] = (0.6, 1.6),
    turn_std: float = 0.4,
    start: float = 0.0,
    reuse_ids: bool = False,
    seed: int = 0,
):
    """Frames of detections of a synthetic crowd.

    Args:
        n_people: people in view at the start (and on average, with a finite ``stay``).
        duration: length (s) of the stream.
        frame_dt: nominal time (s) between frames.
        stay: mean time (s) a person stays; ``inf``: nobody leaves or arrives.
        jitter: frame times vary uniformly by up to this (s), less than ``frame_dt / 2``.
        dropout: probability that a present person is missed in a frame.
        noise: standard deviation (m) of the reported positions.
        area: side (m) of the square (centred on the origin) people walk in.
        speed: range (m/s) of the preferred walking speeds.
        turn_std: heading random walk (rad per sqrt(s)).
        start: time (s) of the first frame.
        reuse_ids: give newcomers the ids of people who left (as some trackers do), not new ones.
        seed: NumPy seed.

    Yields:
        ``(t, ids, xy)``: the frame time (s), ``(N,)`` int64 ids and ``(N, 2)`` float64 positions (m).
    """
    if n_people < 0 or not duration > 0 or not frame_dt > 0 or not 0 <= jitter < frame_dt / 2:
        raise ValueError("need n_people >= 0, duration > 0, frame_dt > 0 and 0 <= jitter < frame_dt / 2")
    if not 0 <= dropout < 1 or not stay > 0 or not noise >= 0:
        raise ValueError("need 0 <= dropout < 1, stay > 0 and noise >= 0")
    rng = np.random.default_rng(seed)
    half = area / 2

    def spawn(n):
        return dict(
            xy=rng.uniform(-0.8 * half, 0.8 * half, (n, 2)),
            th=rng.uniform(-math.pi, math.pi, n),
            pref=rng.uniform(speed[0], speed[1], n),
            v=rng.uniform(speed[0], speed[1], n),
        )

    ppl = spawn(n_people)
    ids = np.arange(n_people, dtype=np.int64)
    next_id = n_people
    free_ids: list[int] = []
    n_frames = int(math.floor(duration / frame_dt + 1e-9)) + 1
    t_prev = None
    for f in range(n_frames):
        t = start + f * frame_dt + (rng.uniform(-jitter, jitter) if jitter > 0 and f > 0 else 0.0)
        if t_prev is not None:
            dt = t - t_prev
            # leave and arrive
            if math.isfinite(stay):
                stays = rng.random(ids.size) >= dt / stay
                if reuse_ids:
                    free_ids.extend(ids[~stays].tolist())
                ids = ids[stays]
                ppl = {k: v[stays] for k, v in ppl.items()}
                n_new = rng.poisson(n_people * dt / stay)
                if n_new:
                    new = spawn(n_new)
                    if reuse_ids and free_ids:
                        take = free_ids[:n_new]
                        del free_ids[:n_new]
                        new_ids = np.array(take + list(range(next_id, next_id + n_new - len(take))), dtype=np.int64)
                    else:
                        new_ids = np.arange(next_id, next_id + n_new, dtype=np.int64)
                    next_id = max(next_id, int(new_ids.max()) + 1)
                    ids = np.concatenate([ids, new_ids])
                    ppl = {k: np.concatenate([ppl[k], new[k]]) for k in ppl}
            # walk
            n = ids.size
            toward = np.arctan2(-ppl["xy"][:, 1], -ppl["xy"][:, 0])
            out = np.abs(ppl["xy"]).max(1) > 0.9 * half
            turn = np.angle(np.exp(1j * (toward - ppl["th"])))
            ppl["th"] = (
                ppl["th"]
                + np.where(out, np.clip(turn, -1.0 * dt, 1.0 * dt), 0.0)
                + turn_std * math.sqrt(dt) * rng.standard_normal(n)
            )
            ppl["v"] = np.clip(
                ppl["v"] + 0.5 * (ppl["pref"] - ppl["v"]) * dt + 0.2 * math.sqrt(dt) * rng.standard_normal(n), 0.0, 2.0
            )
            ppl["xy"] = ppl["xy"] + dt * ppl["v"][:, None] * np.stack([np.cos(ppl["th"]), np.sin(ppl["th"])], -1)
        t_prev = t
        seen = rng.random(ids.size) >= dropout
        xy = ppl["xy"][seen] + noise * rng.standard_normal((int(seen.sum()), 2))
        yield float(t), ids[seen].copy(), xy
