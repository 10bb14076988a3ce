//! CommonRoad 2020a writer for episodes diver drove, so that tools diver did not write
//! (`commonroad-io`, `commonroad-drivability-checker`) can re-check them. Ids are renumbered
//! (lanelets first, then obstacles) because source maps and simulated agents draw ids from
//! different pools and CommonRoad wants them unique across the whole file.

use std::collections::HashMap;
use std::fmt::Write as _;

use diver_geom::Se2;

use super::model::Lanelet;

/// CommonRoad obstacle types a file may name; anything else is written as `unknown`.
const OBSTACLE_TYPES: [&str; 16] = [
    "unknown",
    "car",
    "truck",
    "bus",
    "bicycle",
    "pedestrian",
    "priorityVehicle",
    "parkedVehicle",
    "constructionZone",
    "train",
    "roadBoundary",
    "motorcycle",
    "taxi",
    "building",
    "pillar",
    "median_strip",
];

/// One dynamic obstacle: consecutive time steps from `first_step`, each a pose and a speed.
#[derive(Debug, Clone)]
pub struct ExportObstacle {
    pub kind: String,
    pub length: f64,
    pub width: f64,
    pub first_step: i64,
    pub states: Vec<(Se2, f64)>,
}

/// The written file and the ids the obstacles got (same order as given).
#[derive(Debug, Clone)]
pub struct ExportedScenario {
    pub xml: String,
    pub obstacle_ids: Vec<i64>,
}

fn num(v: f64) -> String {
    // Fixed precision keeps the file byte-identical across runs and platforms.
    let s = format!("{v:.6}");
    if s == "-0.000000" {
        "0.000000".into()
    } else {
        s
    }
}

fn point(out: &mut String, indent: &str, x: f64, y: f64) {
    let _ = writeln!(
        out,
        "{indent}<point><x>{}</x><y>{}</y></point>",
        num(x),
        num(y)
    );
}

fn state(out: &mut String, tag: &str, step: i64, pose: &Se2, speed: f64, initial: bool) {
    let _ = writeln!(out, "      <{tag}>");
    out.push_str("        <position>\n");
    point(out, "          ", pose.x, pose.y);
    out.push_str("        </position>\n");
    let _ = writeln!(
        out,
        "        <orientation><exact>{}</exact></orientation>",
        num(diver_geom::wrap_angle(pose.yaw))
    );
    let _ = writeln!(out, "        <time><exact>{step}</exact></time>");
    let _ = writeln!(
        out,
        "        <velocity><exact>{}</exact></velocity>",
        num(speed)
    );
    if initial {
        // The 2020a initial state also carries yaw rate and slip angle.
        out.push_str("        <yawRate><exact>0.000000</exact></yawRate>\n");
        out.push_str("        <slipAngle><exact>0.000000</exact></slipAngle>\n");
    }
    let _ = writeln!(out, "      </{tag}>");
}

/// Writes a scenario: `lanelets` (their references to lanelets not given are dropped) and
/// `obstacles` (empty ones are skipped and get id 0).
pub fn scenario_xml(
    benchmark_id: &str,
    dt: f64,
    lanelets: &[&Lanelet],
    obstacles: &[ExportObstacle],
) -> ExportedScenario {
    let ids: HashMap<i64, i64> = lanelets
        .iter()
        .enumerate()
        .map(|(i, l)| (l.id, i as i64 + 1))
        .collect();
    let mut out = String::new();
    out.push_str("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n");
    let _ = writeln!(
        out,
        "<commonRoad timeStepSize=\"{dt}\" commonRoadVersion=\"2020a\" author=\"diver eval\" \
         affiliation=\"diver\" source=\"diver closed-loop episode\" benchmarkID=\"{benchmark_id}\" \
         date=\"2026-01-01\">"
    );
    out.push_str(
        "  <location>\n    <geoNameId>-999</geoNameId>\n    <gpsLatitude>999</gpsLatitude>\n    \
         <gpsLongitude>999</gpsLongitude>\n  </location>\n  <scenarioTags>\n    <simulated/>\n  </scenarioTags>\n",
    );
    for l in lanelets {
        let _ = writeln!(out, "  <lanelet id=\"{}\">", ids[&l.id]);
        for (tag, b) in [("leftBound", &l.left), ("rightBound", &l.right)] {
            let _ = writeln!(out, "    <{tag}>");
            for p in &b.points {
                point(&mut out, "      ", p.x, p.y);
            }
            let _ = writeln!(out, "    </{tag}>");
        }
        for (tag, refs) in [
            ("predecessor", &l.predecessors),
            ("successor", &l.successors),
        ] {
            for r in refs.iter().filter_map(|r| ids.get(r)) {
                let _ = writeln!(out, "    <{tag} ref=\"{r}\"/>");
            }
        }
        for (tag, adj) in [
            ("adjacentLeft", &l.adjacent_left),
            ("adjacentRight", &l.adjacent_right),
        ] {
            if let Some(a) = adj
                && let Some(r) = ids.get(&a.id)
            {
                let dir = if a.same_direction { "same" } else { "opposite" };
                let _ = writeln!(out, "    <{tag} ref=\"{r}\" drivingDir=\"{dir}\"/>");
            }
        }
        let _ = writeln!(out, "    <laneletType>unknown</laneletType>");
        out.push_str("  </lanelet>\n");
    }
    let mut next = lanelets.len() as i64 + 1;
    let mut obstacle_ids = Vec::with_capacity(obstacles.len());
    for o in obstacles {
        let Some(((p0, v0), rest)) = o.states.split_first() else {
            obstacle_ids.push(0);
            continue;
        };
        let id = next;
        next += 1;
        obstacle_ids.push(id);
        let kind = if OBSTACLE_TYPES.contains(&o.kind.as_str()) {
            o.kind.as_str()
        } else {
            "unknown"
        };
        let _ = writeln!(out, "  <dynamicObstacle id=\"{id}\">");
        let _ = writeln!(out, "    <type>{kind}</type>");
        let _ = writeln!(
            out,
            "    <shape><rectangle><length>{}</length><width>{}</width></rectangle></shape>",
            num(o.length),
            num(o.width)
        );
        state(&mut out, "initialState", o.first_step, p0, *v0, true);
        if !rest.is_empty() {
            out.push_str("    <trajectory>\n");
            for (k, (p, v)) in rest.iter().enumerate() {
                state(&mut out, "state", o.first_step + 1 + k as i64, p, *v, false);
            }
            out.push_str("    </trajectory>\n");
        }
        out.push_str("  </dynamicObstacle>\n");
    }
    out.push_str("</commonRoad>\n");
    ExportedScenario {
        xml: out,
        obstacle_ids,
    }
}
