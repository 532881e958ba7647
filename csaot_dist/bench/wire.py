"""Bytes on the wire per env step, and what it costs to save them.

    csaot bench wire [--config configs/smoke.yaml] [--maps SingleTurn Complex] [--windows 8]

Samples real env windows with a config's sampler (every role's fragment of the same T steps), encodes
them the three ways a worker could send them and reports, side by side, bytes per env step and the
ratio to the first way:
  whole         every role's fragment with its own copy of the observations (the first design);
  shared        the observations once per window (traj/obs/{worker}), the roles' fragments without them;
  shared+zlib   the same with the frames zlib-compressed (the default, ``runtime.share_observations``).
It also times a worker's encoding of one window and a learner's decode + join of its fragment. With a
frozen shared encoder (``runtime.ship_features``) the features travel instead of the frames.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from csaot_dist.config import load_config
from csaot_dist.fragment import Fragment, join, observations_payload, stripped_payload
from csaot_dist.runtime.messages import window_messages
from csaot_dist.runtime.sampler import Sampler
from csaot_dist.transport.codec import decode, encode

LIMIT = 1 << 28


# way -> (share, compress) of runtime.messages.window_messages, what a worker sends
WAYS = {"whole": (False, False), "shared": (True, False), "shared+zlib": (True, True)}


def measure(cfg_path: str, map_name: str, n_windows: int, overrides: list[str]) -> dict:
    cfg = load_config(cfg_path, [f"env.map={map_name}", *overrides])
    sampler = Sampler(cfg, "wbench-00000000", seed=0)
    windows: list[list[Fragment]] = []
    try:
        while len(windows) < n_windows:
            windows.extend(sampler.sample().windows)
    finally:
        sampler.close()
    windows = windows[:n_windows]
    steps = sum(w[0].length for w in windows)
    sizes = {k: 0 for k in WAYS}
    enc_s = {k: 0.0 for k in sizes}
    join_s = 0.0
    for ref, window in enumerate(windows):
        for way in sizes:
            t = time.perf_counter()
            payloads = [encode(a, m) for _, a, m in window_messages(window, ref, *WAYS[way])]
            enc_s[way] += time.perf_counter() - t
            sizes[way] += sum(len(p) for p in payloads)
        obs, frag = encode(*observations_payload(window[0], ref)), encode(*stripped_payload(window[-1], ref))
        t = time.perf_counter()
        o, f = decode(obs, max_bytes=LIMIT), decode(frag, max_bytes=LIMIT)
        joined = join((f.arrays, f.meta), (o.arrays, o.meta))
        join_s += time.perf_counter() - t
        np.testing.assert_array_equal(joined.frame, window[-1].frame)  # the learner gets what the worker had
    return {
        "map": map_name,
        "roles": len(windows[0]),
        "steps": steps,
        "bytes_per_step": {k: v / steps for k, v in sizes.items()},
        "encode_ms_per_window": {k: 1e3 * v / len(windows) for k, v in enc_s.items()},
        "join_ms_per_fragment": 1e3 * join_s / len(windows),
        "frames": bool(windows[0][0].frame.size),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="csaot bench wire", description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="configs/smoke.yaml")
    ap.add_argument("--maps", nargs="+", default=["SingleTurn", "Complex"])
    ap.add_argument("--windows", type=int, default=8, help="env windows sampled per map")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    print(f"config {args.config} {' '.join(args.overrides)}")
    print(
        "| map | observations | whole (B/step) | shared | shared+zlib | ratio shared+zlib / whole "
        "| worker encode ms/window (whole / shared+zlib) | learner decode+join ms/fragment |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for m in args.maps:
        r = measure(args.config, m, args.windows, args.overrides)
        b, e = r["bytes_per_step"], r["encode_ms_per_window"]
        print(
            f"| {m} | {'frames' if r['frames'] else 'features'}, {r['roles']} roles | {b['whole']:,.0f} | "
            f"{b['shared']:,.0f} | {b['shared+zlib']:,.0f} | {b['shared+zlib'] / b['whole']:.3f} | "
            f"{e['whole']:.2f} / {e['shared+zlib']:.2f} | {r['join_ms_per_fragment']:.2f} |"
        )


if __name__ == "__main__":
    main()
