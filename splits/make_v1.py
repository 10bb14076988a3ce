#!/usr/bin/env python3
"""Writes splits/v1.toml from the files under $DIVER_DATA/commonroad (run once; the TOML is the
truth, this script only documents how it was made).

Files are grouped so that one group never straddles two splits: an NGSIM `_S-1`/`_T-1` pair of
the same recording window is one group, the rounD copies of one site are one group. Within each
folder the groups are sorted by name and dealt out by position: i % 5 == 4 -> test,
i % 5 == 2 -> val, else train; a folder with fewer than five groups gives its last group to
test and (with three or four) its second-to-last to val, so every folder appears in test."""
import os, re, sys
from pathlib import Path

root = Path(os.environ.get("DIVER_DATA", "../shared/data")) / "commonroad"
folders = ["maps/INTERACTION", "maps/exiD", "maps/inD", "maps/mona", "maps/rounD", "maps/sind",
           "maps/tumdot", "maps/uniD", "ngsim/US101", "ngsim/Lankershim"]

def group(name: str) -> str:
    n = name.lower()
    if n.startswith("usa_"):
        return re.sub(r"_[st]-1\.xml$", "", n)
    for site in ("kackertstrasse", "thiergarten", "neuweiler"):
        if site in n:
            return site
    return n

out = {"train": [], "val": [], "test": []}
for f in folders:
    files = sorted(p.name for p in (root / f).glob("*.xml"))
    groups = {}
    for name in files:
        groups.setdefault(group(name), []).append(f"{f}/{name}")
    keys = sorted(groups)
    n = len(keys)
    for i, k in enumerate(keys):
        if n < 5:
            split = "test" if i == n - 1 else ("val" if n >= 3 and i == n - 2 else "train")
        else:
            split = "test" if i % 5 == 4 else ("val" if i % 5 == 2 else "train")
        out[split].extend(groups[k])

seeds = {"train": (0, 1_000_000), "val": (1_000_000, 1_100_000), "test": (2_000_000, 2_100_000)}
w = sys.stdout
w.write("# diver evaluation splits, version 1 (made by splits/make_v1.py; see its docstring).\n")
w.write("# Paths are relative to $DIVER_DATA/commonroad. Seeds: [start, end) of the scenario-family\n")
w.write("# episode seeds (episode k of every family uses seed start + k).\n")
w.write('version = 1\n')
for s in ("train", "val", "test"):
    w.write(f"\n[{s}]\nseeds = [{seeds[s][0]}, {seeds[s][1]}]\nfiles = [\n")
    for p in sorted(out[s]):
        w.write(f'  "{p}",\n')
    w.write("]\n")
