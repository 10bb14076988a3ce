//! Road maps derived from CommonRoad lanelet networks: lanes, the routable lane graph and the
//! drivable area.

pub mod boundary;
pub mod drivable;
pub mod graph;
pub mod lanes;
pub mod synthetic;

use diver_geom::{P2, Polyline, wrap_angle};

pub use drivable::DrivableArea;
pub use graph::{Edge, LaneGraph};
pub use lanes::Lane;

use crate::commonroad::Scenario;

#[derive(Debug, thiserror::Error)]
pub enum MapError {
    #[error("{0}: no usable lanelets")]
    Empty(String),
}

/// Which polylines a scene's road-edge tokens (`map_edges`) carry. The shipped checkpoints
/// were trained on [`EdgeSet::LaneBounds`], so it stays the default.
#[derive(
    Debug,
    Clone,
    Copy,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum EdgeSet {
    /// Every lane bound without a same-direction neighbour, a junction's connector bounds
    /// across it included ([`RoadMap::edges`]).
    #[default]
    LaneBounds,
    /// Those bounds where they do not run inside another lane: the drivable area's boundary
    /// ([`RoadMap::boundary`]).
    Drivable,
}

impl EdgeSet {
    /// The value the scene's `map_edge_set` tensor carries.
    pub fn code(self) -> i32 {
        match self {
            EdgeSet::LaneBounds => 0,
            EdgeSet::Drivable => 1,
        }
    }

    /// The flag that asks for this set, for a stage's command line: `--map-edges NAME`, or
    /// nothing for the default (so the command lines of runs before the option are unchanged).
    pub fn flag(self) -> Vec<String> {
        if self == EdgeSet::default() {
            Vec::new()
        } else {
            vec!["--map-edges".to_string(), self.name().to_string()]
        }
    }

    /// The set of a name (`diver.map_edges` metadata, a cache manifest), `None` for a name this
    /// build does not know.
    pub fn from_name(name: &str) -> Option<EdgeSet> {
        [EdgeSet::LaneBounds, EdgeSet::Drivable]
            .into_iter()
            .find(|s| s.name() == name)
    }

    /// The set's name (`diver_bus::schema::scene::EDGE_SETS`, what `--map-edges` takes).
    pub fn name(self) -> &'static str {
        diver_bus::schema::scene::EDGE_SETS[self.code() as usize]
    }
}

/// A lane-level road map.
#[derive(Debug, Clone)]
pub struct RoadMap {
    pub name: String,
    pub lanes: Vec<Lane>,
    pub graph: LaneGraph,
    pub drivable: DrivableArea,
    /// Road-edge candidates: lane bounds with no same-direction neighbour on that side
    /// (a junction's connector bounds among them).
    pub edges: Vec<Polyline>,
    /// The parts of [`Self::edges`] not inside another lane: where the drivable area ends
    /// (and the bound shared with an oncoming lane); see [`boundary`].
    pub boundary: Vec<Polyline>,
    /// References to lanelets missing from the file (dropped).
    pub dangling_refs: usize,
}

/// Where a pose sits on the map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LanePos {
    pub lane: usize,
    pub s: f64,
    pub lateral: f64,
    /// Heading relative to the centerline.
    pub heading_error: f64,
}

impl RoadMap {
    pub fn from_scenario(sc: &Scenario) -> Result<RoadMap, MapError> {
        let name = sc
            .file
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let pairs: Vec<_> = sc
            .lanelets
            .iter()
            .filter_map(|l| Lane::from_lanelet(l).map(|lane| (l, lane)))
            .collect();
        if pairs.is_empty() {
            return Err(MapError::Empty(name));
        }
        let lanelets: Vec<_> = pairs.iter().map(|p| p.0).collect();
        let lanes: Vec<Lane> = pairs.iter().map(|p| p.1.clone()).collect();
        let (graph, dangling_refs) =
            LaneGraph::build(&lanelets, lanes.iter().map(Lane::length).collect());
        let drivable = DrivableArea::build(&lanes);
        let mut owned = Vec::new();
        for (i, l) in lanes.iter().enumerate() {
            if graph.left[i].is_none() {
                owned.push((i, &l.left));
            }
            if graph.right[i].is_none() {
                owned.push((i, &l.right));
            }
        }
        let boundary = boundary::drivable_boundary(&lanes, &drivable, owned.iter().copied());
        let edges = owned.into_iter().map(|(_, e)| e.clone()).collect();
        Ok(RoadMap {
            name,
            lanes,
            graph,
            drivable,
            edges,
            boundary,
            dangling_refs,
        })
    }

    /// The road edges of `set`: what the scene's edge tokens carry.
    pub fn edge_polylines(&self, set: EdgeSet) -> &[Polyline] {
        match set {
            EdgeSet::LaneBounds => &self.edges,
            EdgeSet::Drivable => &self.boundary,
        }
    }

    pub fn is_drivable(&self, p: P2) -> bool {
        self.drivable.contains(&self.lanes, p)
    }

    /// The lane that best explains a pose: holds the point, heading aligned within 90°,
    /// smallest |lateral| + heading penalty; falls back to the nearest lane within 10 m.
    pub fn locate(&self, p: P2, yaw: f64) -> Option<LanePos> {
        let score = |lp: &LanePos| lp.lateral.abs() + 4.0 * lp.heading_error.abs();
        let pos = |i: usize| {
            let pr = self.lanes[i].centerline.project(p);
            let he = wrap_angle(yaw - self.lanes[i].centerline.heading_at(pr.s));
            LanePos {
                lane: i,
                s: pr.s,
                lateral: pr.lateral,
                heading_error: he,
            }
        };
        let inside = self
            .drivable
            .lanes_at(&self.lanes, p)
            .map(pos)
            .filter(|lp| lp.heading_error.abs() < std::f64::consts::FRAC_PI_2)
            .min_by(|a, b| score(a).total_cmp(&score(b)));
        inside.or_else(|| {
            self.drivable
                .candidates(p)
                .iter()
                .map(|&i| pos(i))
                .filter(|lp| {
                    lp.heading_error.abs() < std::f64::consts::FRAC_PI_2 && lp.lateral.abs() < 10.0
                })
                .min_by(|a, b| score(a).total_cmp(&score(b)))
        })
    }

    /// Whether a vehicle with these corners sits across two lanes (nuPlan's "ego in multiple
    /// lanes", which makes a lateral contact the ego's fault): two corners in lanes that share
    /// no lanelet and do not follow one another. Corners off every lane are left to the
    /// drivable-area test; lanelets joined end to end are one lane for this purpose.
    pub fn spans_lanes(&self, corners: &[P2]) -> bool {
        let sets: Vec<Vec<usize>> = corners
            .iter()
            .map(|c| self.drivable.lanes_at(&self.lanes, *c).collect::<Vec<_>>())
            .filter(|s| !s.is_empty())
            .collect();
        let linked = |a: usize, b: usize| {
            a == b
                || self.graph.successors.get(a).is_some_and(|v| v.contains(&b))
                || self
                    .graph
                    .predecessors
                    .get(a)
                    .is_some_and(|v| v.contains(&b))
        };
        sets.iter().enumerate().any(|(i, si)| {
            sets[i + 1..]
                .iter()
                .any(|sj| !si.iter().any(|&a| sj.iter().any(|&b| linked(a, b))))
        })
    }

    /// Whether a vehicle with these corners breaks the lane discipline that makes a lateral
    /// contact its fault (nuPlan): across two lanes, or a corner off the drivable area.
    pub fn lane_violation(&self, corners: &[P2]) -> bool {
        self.spans_lanes(corners) || corners.iter().any(|c| !self.is_drivable(*c))
    }

    /// Centerline of a lane sequence joined into one polyline.
    pub fn path_centerline(&self, seq: &[usize]) -> Option<Polyline> {
        let mut it = seq.iter();
        let first = self.lanes.get(*it.next()?)?.centerline.clone();
        Some(it.fold(first, |acc, &i| acc.concat(&self.lanes[i].centerline)))
    }

    /// Axis-aligned extent of the map.
    pub fn bounds(&self) -> (P2, P2) {
        self.lanes.iter().fold(
            (self.lanes[0].bbox.0, self.lanes[0].bbox.1),
            |(lo, hi), l| {
                (
                    P2::new(lo.x.min(l.bbox.0.x), lo.y.min(l.bbox.0.y)),
                    P2::new(hi.x.max(l.bbox.1.x), hi.y.max(l.bbox.1.y)),
                )
            },
        )
    }
}
