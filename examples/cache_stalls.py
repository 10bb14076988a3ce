#!/usr/bin/env python3
"""What a scene cache's expert labels say where the ego stands, per shard and scenario family.

Why (issue #12): DAgger rounds made the IL stall in give way. This reads `diver train cache`
shards with the Python `mcap` reader and the frame decoder of `recorder/tests/py/check_mcap.py`
(the exact layout of recorder/README.md) and counts, among one family's frames, those where the
ego stands (speed below --stand m/s) and whether the expert's GT then stays (last waypoint
closer than --stay m) or goes (farther than --go m).

Needs `pip install mcap numpy`.

    python3 examples/cache_stalls.py runs/recipe/cache*/shard-*.mcap --family give_way
"""
import argparse
import os
import sys

from mcap.reader import make_reader

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "recorder", "tests", "py"))
from check_mcap import decode_frame  # noqa: E402

# `Family::ALL`'s order (perception/src/scenarios/family.rs), which `info[FAMILY]` indexes.
FAMILIES = ["car_following", "merging", "overtaking", "emergency_brake", "give_way",
            "lane_change", "recorded"]
# Slots of the scene's `info` and columns of `ego` (bus/src/schema/scene.rs).
FAMILY, EPISODE, WORLD = 0, 2, 4
SPEED = 3


def shard_stats(path, family, stand, stay, go):
    frames = in_family = standing = stays = goes = 0
    episodes = set()
    with open(path, "rb") as f:
        for _, _, msg in make_reader(f).iter_messages(topics=["scene"]):
            _, t = decode_frame(msg.data)
            frames += 1
            info = t["info"]
            if info[FAMILY] != family:
                continue
            in_family += 1
            episodes.add((int(info[WORLD]), int(info[EPISODE])))
            if t["ego"][SPEED] < stand:
                standing += 1
                reach = float(t["gt"][-1, 0])
                stays += reach < stay
                goes += reach > go
    return frames, in_family, len(episodes), standing, stays, goes


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("shards", nargs="+")
    ap.add_argument("--family", default="give_way", choices=FAMILIES)
    ap.add_argument("--stand", type=float, default=0.5, help="m/s below which the ego stands")
    ap.add_argument("--stay", type=float, default=1.0, help="m: a GT ending closer stays")
    ap.add_argument("--go", type=float, default=3.0, help="m: a GT ending farther goes")
    a = ap.parse_args()
    fam = FAMILIES.index(a.family)
    print("shard | frames | family frames (episodes) | standing (share) | GT stays | GT goes")
    for path in a.shards:
        n, nf, ne, st, stay, go = shard_stats(path, fam, a.stand, a.stay, a.go)
        name = os.path.join(os.path.basename(os.path.dirname(path)), os.path.basename(path))
        print(f"{name} | {n} | {nf} ({ne}) | {st} ({st / max(nf, 1):.2f}) | "
              f"{stay} ({stay / max(st, 1):.2f}) | {go} ({go / max(st, 1):.2f})")


if __name__ == "__main__":
    main()
