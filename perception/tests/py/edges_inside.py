#!/usr/bin/env python3
"""Independent check of `perception/src/map/boundary.rs` (run by `tests/road_boundary.rs`).

For each CommonRoad file: the road-edge candidates as diver's `RoadMap::from_scenario` takes
them (lanelet bounds without a same-direction neighbour on that side), and how much of their
length lies more than 0.3 m inside the union of the *other* lanelets' polygons — read with
commonroad-io and measured with shapely, none of diver's code. Prints one JSON object per file:
{"file", "edges_m", "inside_m"}.
"""
import json
import sys
import warnings

warnings.filterwarnings("ignore")
from commonroad.common.file_reader import CommonRoadFileReader  # noqa: E402
from shapely.geometry import LineString, Polygon  # noqa: E402
from shapely.ops import unary_union  # noqa: E402

MARGIN = 0.3

for path in sys.argv[1:]:
    scenario, _ = CommonRoadFileReader(path).open()
    lanelets = scenario.lanelet_network.lanelets
    polys = {
        l.lanelet_id: Polygon(list(l.left_vertices) + list(l.right_vertices[::-1])).buffer(0)
        for l in lanelets
    }
    total = inside = 0.0
    for l in lanelets:
        others = unary_union([p for k, p in polys.items() if k != l.lanelet_id]).buffer(-MARGIN)
        for side, verts in (("left", l.left_vertices), ("right", l.right_vertices)):
            adj = l.adj_left if side == "left" else l.adj_right
            same = l.adj_left_same_direction if side == "left" else l.adj_right_same_direction
            if adj is not None and same:
                continue
            line = LineString(verts)
            total += line.length
            inside += line.intersection(others).length
    print(json.dumps({"file": path, "edges_m": total, "inside_m": inside}))
