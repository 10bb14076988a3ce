//! The routable lane graph: successor edges (follow the lane) and lane-change edges to
//! same-direction neighbours, searched with Dijkstra from `pathfinding`.

use std::collections::HashMap;

use crate::commonroad::Lanelet;

/// How a route moves from one lane to the next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Edge {
    Successor,
    ChangeLeft,
    ChangeRight,
}

/// Cost of a lane change in metres of driving, so routes prefer staying in lane.
pub const LANE_CHANGE_COST: f64 = 30.0;

/// Lane indices (into `RoadMap::lanes`) and their connections.
#[derive(Debug, Clone, Default)]
pub struct LaneGraph {
    pub index_of: HashMap<i64, usize>,
    pub successors: Vec<Vec<usize>>,
    pub predecessors: Vec<Vec<usize>>,
    /// Same-direction left/right neighbours.
    pub left: Vec<Option<usize>>,
    pub right: Vec<Option<usize>>,
    lengths: Vec<f64>,
}

impl LaneGraph {
    /// Builds the graph; references to lanelets that do not exist are dropped (some OSM-derived
    /// maps reference lanelets outside the cut-out) and reported by the count returned.
    pub fn build(lanelets: &[&Lanelet], lengths: Vec<f64>) -> (LaneGraph, usize) {
        let index_of: HashMap<i64, usize> = lanelets
            .iter()
            .enumerate()
            .map(|(i, l)| (l.id, i))
            .collect();
        let mut dangling = 0;
        let mut resolve = |ids: &[i64]| -> Vec<usize> {
            ids.iter()
                .filter_map(|id| {
                    let r = index_of.get(id).copied();
                    dangling += usize::from(r.is_none());
                    r
                })
                .collect()
        };
        let successors: Vec<Vec<usize>> = lanelets.iter().map(|l| resolve(&l.successors)).collect();
        let predecessors: Vec<Vec<usize>> =
            lanelets.iter().map(|l| resolve(&l.predecessors)).collect();
        let side = |a: &Option<crate::commonroad::Adjacency>| {
            a.filter(|a| a.same_direction)
                .and_then(|a| index_of.get(&a.id).copied())
        };
        let left = lanelets.iter().map(|l| side(&l.adjacent_left)).collect();
        let right = lanelets.iter().map(|l| side(&l.adjacent_right)).collect();
        (
            LaneGraph {
                index_of,
                successors,
                predecessors,
                left,
                right,
                lengths,
            },
            dangling,
        )
    }

    pub fn len(&self) -> usize {
        self.successors.len()
    }

    pub fn is_empty(&self) -> bool {
        self.successors.is_empty()
    }

    /// Outgoing edges of lane `i` with their costs.
    pub fn edges(&self, i: usize) -> Vec<(usize, Edge, f64)> {
        let mut out: Vec<(usize, Edge, f64)> = self.successors[i]
            .iter()
            .map(|&j| (j, Edge::Successor, self.lengths[i]))
            .collect();
        if let Some(j) = self.left[i] {
            out.push((j, Edge::ChangeLeft, LANE_CHANGE_COST));
        }
        if let Some(j) = self.right[i] {
            out.push((j, Edge::ChangeRight, LANE_CHANGE_COST));
        }
        out
    }

    /// Cheapest lane sequence from `from` to `to` (both lane indices), with the edge taken into
    /// each lane after the first.
    pub fn route(&self, from: usize, to: usize) -> Option<Vec<(usize, Edge)>> {
        // Costs in centimetres: pathfinding needs an `Ord` cost.
        let (path, _) = pathfinding::prelude::dijkstra(
            &from,
            |&i| {
                self.edges(i)
                    .into_iter()
                    .map(|(j, _, c)| (j, (c * 100.0) as u64))
                    .collect::<Vec<_>>()
            },
            |&i| i == to,
        )?;
        let mut out = vec![(from, Edge::Successor)];
        for w in path.windows(2) {
            let e = self
                .edges(w[0])
                .into_iter()
                .find(|(j, _, _)| *j == w[1])
                .map_or(Edge::Successor, |x| x.1);
            out.push((w[1], e));
        }
        Some(out)
    }

    /// All lanes reachable from `from` (following successors and lane changes).
    pub fn reachable(&self, from: usize) -> Vec<bool> {
        let mut seen = vec![false; self.len()];
        let mut stack = vec![from];
        while let Some(i) = stack.pop() {
            if std::mem::replace(&mut seen[i], true) {
                continue;
            }
            stack.extend(self.edges(i).into_iter().map(|e| e.0).filter(|&j| !seen[j]));
        }
        seen
    }

    /// Successor chain from `start` choosing, at each fork, the successor `pick` selects,
    /// until `min_len` metres are covered or the chain ends or loops.
    pub fn follow(
        &self,
        start: usize,
        min_len: f64,
        mut pick: impl FnMut(&[usize]) -> usize,
    ) -> Vec<usize> {
        let mut out = vec![start];
        let mut len = self.lengths[start];
        while len < min_len {
            let succ = &self.successors[*out.last().unwrap_or(&start)];
            if succ.is_empty() {
                break;
            }
            let next = succ[pick(succ).min(succ.len() - 1)];
            if out.contains(&next) {
                break;
            }
            len += self.lengths[next];
            out.push(next);
        }
        out
    }
}
