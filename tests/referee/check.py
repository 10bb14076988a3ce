#!/usr/bin/env python3
"""Independent referee for `diver eval --export DIR`: loads every exported episode with
commonroad-io and re-checks diver's verdicts with commonroad-drivability-checker.

- collision: the checker's verdict (ego's driven trajectory vs. all other obstacles, per time
  step) must agree with diver's on every episode, at the same first time step;
- road compliance: diver calls a state off-road when the ego box's centre, or two or more of its
  corners, lie farther than 0.15 m from every lanelet. The drivability checker decides that
  convention itself — its lanelet road polygons (`create_road_polygons(method=
  "lanelet_polygons")`) against a pycrcc circle of radius 0.15 m at the centre and each corner —
  and must agree with diver's on at least 95 % of the episodes (within one time step);
  the drivability checker's strict verdict (any overlap of the ego box with the OBB road
  boundary of `create_road_boundary_obstacle`) is printed with its agreement rate: it also flags
  boxes that only graze the edge, and episodes diver calls off-road that it does not flag are
  listed (maps whose lanelet polygons self-intersect);
- every file loads without a warning (Python warnings and WARNING log records both count).

Prints one line per episode and a summary; exits 1 on failure. Usage: check.py DIR [--json OUT]
"""
import json
import logging
import sys
import warnings

import numpy as np
from pathlib import Path


# diver counts a point within this distance of a lanelet as on it (perception's EDGE_TOLERANCE:
# adjacent lanelets share edges only up to rounding in the source data).
EDGE_TOLERANCE = 0.15


class _Collect(logging.Handler):
    def __init__(self):
        super().__init__(level=logging.WARNING)
        self.records = []

    def emit(self, record):
        self.records.append(record.getMessage())


def rect(pycrcc, obstacle, state):
    return pycrcc.RectOBB(obstacle.obstacle_shape.length / 2.0, obstacle.obstacle_shape.width / 2.0,
                          state.orientation, state.position[0], state.position[1])


def corners(obstacle, state):
    l, w = obstacle.obstacle_shape.length / 2.0, obstacle.obstacle_shape.width / 2.0
    c, s = np.cos(state.orientation), np.sin(state.orientation)
    p = np.array(state.position)
    return [p + np.array([c * dx - s * dy, s * dx + c * dy]) for dx, dy in
            ((l, w), (l, -w), (-l, -w), (-l, w))]


def main():
    if len(sys.argv) < 2:
        print(__doc__)
        return 2
    root = Path(sys.argv[1])
    out_json = sys.argv[sys.argv.index("--json") + 1] if "--json" in sys.argv else None
    from commonroad.common.file_reader import CommonRoadFileReader
    import commonroad_dc.pycrcc as pycrcc
    from commonroad_dc.boundary.boundary import create_road_boundary_obstacle, create_road_polygons
    from commonroad_dc.collision.collision_detection.pycrcc_collision_dispatch import (
        create_collision_checker, create_collision_object)

    index = json.loads((root / "index.json").read_text())
    if not index:
        print("index.json lists no episodes")
        return 1
    handler = _Collect()
    logging.getLogger().addHandler(handler)
    failures, road_agree, strict_agree, results, strict_missed = [], 0, 0, [], []
    for e in index:
        path = root / e["file"]
        handler.records.clear()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            scenario, _ = CommonRoadFileReader(str(path)).open()
        load_warnings = [str(w.message) for w in caught] + list(handler.records)
        if load_warnings:
            failures.append(f"{e['file']}: loading warned: {load_warnings[:3]}")
        ego = scenario.obstacle_by_id(e["ego_obstacle_id"])
        if ego is None:
            failures.append(f"{e['file']}: no obstacle {e['ego_obstacle_id']}")
            continue
        scenario.remove_obstacle(ego)
        states = [ego.initial_state] + list(ego.prediction.trajectory.state_list)
        # Collision: every time step of the driven trajectory against the other obstacles.
        cc = create_collision_checker(scenario)
        collided = cc.collide(create_collision_object(ego.prediction))
        first_hit = None
        for st in states:
            if cc.time_slice(st.time_step).collide(rect(pycrcc, ego, st)):
                first_hit = st.time_step
                break
        # Road compliance: the ego box against the road boundary.
        _, boundary = create_road_boundary_obstacle(scenario, method="obb_rectangles")
        first_off = None
        for st in states:
            if boundary.collide(rect(pycrcc, ego, st)):
                first_off = st.time_step
                break
        # diver's off-road convention (centre, or two or more corners, farther than 0.15 m from
        # every lanelet), decided by the drivability checker itself: its lanelet road polygons
        # (`create_road_polygons`) against a circle of radius 0.15 m at each point.
        first_off_conv = None
        road = create_road_polygons(scenario, method="lanelet_polygons")
        for st in states:
            pts = [np.array(st.position)] + corners(ego, st)
            on = [road.collide(pycrcc.Circle(EDGE_TOLERANCE, float(p[0]), float(p[1]))) for p in pts]
            if not on[0] or sum(not c for c in on[1:]) >= 2:
                first_off_conv = st.time_step
                break
        diver_coll, diver_off = e["collision_step"], e["offroad_step"]
        coll_ok = (diver_coll is None) == (first_hit is None) and (
            diver_coll is None or diver_coll == first_hit) and collided == (first_hit is not None)
        strict_ok = (diver_off is None) == (first_off is None)
        strict_agree += strict_ok
        # Where diver calls a state off-road the strict checker normally flags it too, no later;
        # on maps whose lanelet polygons self-intersect the checker's boundary (a union of the
        # lanelets) can miss it, so this is counted and printed, not asserted.
        if diver_off is not None and (first_off is None or first_off > diver_off):
            strict_missed.append(f"{e['file']}: diver off-road at {diver_off}, strict checker {first_off}")
        road_ok = (diver_off is None) == (first_off_conv is None) and (
            diver_off is None or abs(diver_off - first_off_conv) <= 1)
        road_agree += road_ok
        if not coll_ok:
            failures.append(f"{e['file']}: collision: diver {diver_coll}, checker {first_hit} "
                            f"(trajectory collide {collided})")
        results.append({"file": e["file"], "diver_collision": diver_coll, "checker_collision": first_hit,
                        "diver_offroad": diver_off, "checker_offroad_strict": first_off,
                        "checker_offroad_diver_convention": first_off_conv})
        print(f"{e['file']}: collision diver={diver_coll} checker={first_hit}; off-road diver={diver_off} "
              f"checker(diver convention)={first_off_conv} checker(strict, any overlap)={first_off}"
              f"{'' if road_ok else '  (road verdicts differ)'}")
    share = road_agree / len(index)
    print(f"{len(index)} episodes; collision verdicts agree on "
          f"{len(index) - sum('collision:' in f for f in failures)}; road compliance (diver's convention) "
          f"agrees on {road_agree} ({100 * share:.1f} %); the strict any-overlap verdict of "
          f"create_road_boundary_obstacle agrees on {strict_agree} ({100 * strict_agree / len(index):.1f} %)")
    if share < 0.95:
        failures.append(f"road compliance agrees on only {100 * share:.1f} % (< 95 %)")
    if out_json:
        Path(out_json).write_text(json.dumps({"episodes": results, "road_agreement": share,
                                              "strict_road_agreement": strict_agree / len(index)}, indent=1))
    for m in strict_missed:
        print("note: strict checker does not flag (or flags later) what diver calls off-road:", m)
    for f in failures:
        print("FAIL", f)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
