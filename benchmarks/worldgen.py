"""Worlds/s of world generation and of world + POMDP tables, on one core.

    python benchmarks/worldgen.py [--n 2000] [--out bench_worldgen.json]

Claim: a 10,000-world split (world + POMDP tables) takes well under a minute on
one core. Prints the measured rates and the extrapolated 10k wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import time

from dan.sim import NavPOMDP
from dan.worldgen import world_for


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core
    world_for("train", 0)  # warm imports
    t0 = time.perf_counter()
    worlds = [world_for("train", i) for i in range(args.n)]
    t_world = time.perf_counter() - t0
    t0 = time.perf_counter()
    for w in worlds:
        NavPOMDP.from_world(w)
    t_pomdp = time.perf_counter() - t0
    per = (t_world + t_pomdp) / args.n
    res = {"n": args.n, "worlds_per_s": args.n / t_world, "pomdp_per_s": args.n / t_pomdp,
           "world_plus_pomdp_per_s": 1 / per, "extrapolated_10k_s": 10_000 * per}
    print(f"worlds only:        {res['worlds_per_s']:8.0f} /s")
    print(f"POMDP tables only:  {res['pomdp_per_s']:8.0f} /s")
    print(f"world + POMDP:      {res['world_plus_pomdp_per_s']:8.0f} /s  -> 10,000 worlds in "
          f"{res['extrapolated_10k_s']:.1f} s on one core")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
