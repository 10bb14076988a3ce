//! CommonRoad XML (2020a) reader: lanelets, dynamic and static obstacles, planning problems.
//!
//! Every failure names the file and the element (with its line) so a broken scenario can be
//! found without a debugger; nothing here panics on outside input.

use std::path::{Path, PathBuf};

use diver_geom::P2;
use roxmltree::Node;

use super::model::*;

/// A CommonRoad file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum CommonRoadError {
    #[error("{file}: cannot read: {source}")]
    Io {
        file: PathBuf,
        source: std::io::Error,
    },
    #[error("{file}: malformed XML: {source}")]
    Xml {
        file: PathBuf,
        source: roxmltree::Error,
    },
    #[error("{file}:{line}: <{element}>: {msg}")]
    Element {
        file: PathBuf,
        line: u32,
        element: String,
        msg: String,
    },
}

/// The largest time step accepted (10⁹ steps of 0.1 s are three years).
const MAX_TIME_STEP: f64 = 1e9;

/// Reads one scenario file.
pub fn read_scenario(path: &Path) -> Result<Scenario, CommonRoadError> {
    let text = std::fs::read_to_string(path).map_err(|source| CommonRoadError::Io {
        file: path.into(),
        source,
    })?;
    parse_scenario(&text, path)
}

/// Parses scenario text; `path` is only used in errors and kept in the result.
pub fn parse_scenario(text: &str, path: &Path) -> Result<Scenario, CommonRoadError> {
    let doc = roxmltree::Document::parse(text).map_err(|source| CommonRoadError::Xml {
        file: path.into(),
        source,
    })?;
    let cx = Cx {
        doc: &doc,
        file: path,
    };
    let root = doc.root_element();
    if root.tag_name().name() != "commonRoad" {
        return Err(cx.err(root, "root element is not <commonRoad>"));
    }
    let dt = match root.attribute("timeStepSize") {
        Some(s) => s
            .trim()
            .parse::<f64>()
            .map_err(|_| cx.err(root, "timeStepSize is not a number"))?,
        None => return Err(cx.err(root, "missing attribute timeStepSize")),
    };
    if dt <= 0.0 || !dt.is_finite() {
        return Err(cx.err(root, "timeStepSize must be positive"));
    }
    let mut sc = Scenario {
        file: path.to_path_buf(),
        benchmark_id: root
            .attribute("benchmarkID")
            .unwrap_or_default()
            .to_string(),
        dt,
        tags: Vec::new(),
        lanelets: Vec::new(),
        dynamic_obstacles: Vec::new(),
        static_obstacles: Vec::new(),
        planning_problems: Vec::new(),
        ignored: Vec::new(),
    };
    let mut unmodelled: std::collections::BTreeMap<&str, usize> = Default::default();
    for n in root.children().filter(Node::is_element) {
        match n.tag_name().name() {
            "lanelet" => sc.lanelets.push(cx.lanelet(n)?),
            // An obstacle diver cannot use is skipped and said so, not a reason to drop the file.
            "dynamicObstacle" => match cx.dynamic_obstacle(n, &mut sc.ignored) {
                Ok(o) => sc.dynamic_obstacles.push(o),
                Err(e) => sc.ignored.push(format!("{e}: obstacle skipped")),
            },
            "staticObstacle" => match cx.static_obstacle(n, &mut sc.ignored) {
                Ok(o) => sc.static_obstacles.push(o),
                Err(e) => sc.ignored.push(format!("{e}: obstacle skipped")),
            },
            "planningProblem" => sc.planning_problems.push(cx.planning_problem(n)?),
            name @ ("trafficSign"
            | "trafficLight"
            | "intersection"
            | "environmentObstacle"
            | "phantomObstacle"
            | "area") => *unmodelled.entry(name).or_default() += 1,
            "scenarioTags" => {
                sc.tags = n
                    .children()
                    .filter(Node::is_element)
                    .map(|t| t.tag_name().name().to_string())
                    .collect()
            }
            _ => {}
        }
    }
    for (name, count) in unmodelled {
        sc.ignored.push(format!(
            "{}: {count} <{name}> element(s) not modelled by diver (ignored)",
            path.display()
        ));
    }
    Ok(sc)
}

struct Cx<'a, 'input> {
    doc: &'a roxmltree::Document<'input>,
    file: &'a Path,
}

fn child<'a, 'i>(n: Node<'a, 'i>, name: &str) -> Option<Node<'a, 'i>> {
    n.children()
        .find(|c| c.is_element() && c.tag_name().name() == name)
}

fn children<'a, 'i>(n: Node<'a, 'i>, name: &'static str) -> impl Iterator<Item = Node<'a, 'i>> {
    n.children()
        .filter(move |c| c.is_element() && c.tag_name().name() == name)
}

impl<'a, 'i> Cx<'a, 'i> {
    fn err(&self, n: Node, msg: impl Into<String>) -> CommonRoadError {
        CommonRoadError::Element {
            file: self.file.to_path_buf(),
            line: self.doc.text_pos_at(n.range().start).row,
            element: n.tag_name().name().to_string(),
            msg: msg.into(),
        }
    }

    fn req<'b>(&self, n: Node<'b, 'i>, name: &str) -> Result<Node<'b, 'i>, CommonRoadError> {
        child(n, name).ok_or_else(|| self.err(n, format!("missing <{name}>")))
    }

    fn num(&self, n: Node) -> Result<f64, CommonRoadError> {
        let t = n.text().unwrap_or_default().trim();
        match t.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(self.err(n, format!("not a finite number: {t:?}"))),
        }
    }

    fn num_child(&self, n: Node, name: &str) -> Result<f64, CommonRoadError> {
        self.num(self.req(n, name)?)
    }

    fn id(&self, n: Node, attr: &str) -> Result<i64, CommonRoadError> {
        let v = n
            .attribute(attr)
            .ok_or_else(|| self.err(n, format!("missing attribute {attr}")))?;
        v.trim()
            .parse()
            .map_err(|_| self.err(n, format!("attribute {attr} is not an integer: {v:?}")))
    }

    fn point(&self, n: Node) -> Result<P2, CommonRoadError> {
        Ok(P2::new(self.num_child(n, "x")?, self.num_child(n, "y")?))
    }

    fn points(&self, n: Node) -> Result<Vec<P2>, CommonRoadError> {
        children(n, "point").map(|p| self.point(p)).collect()
    }

    /// A value given as `<exact>` or as `<intervalStart>/<intervalEnd>`.
    fn interval(&self, n: Node) -> Result<Interval, CommonRoadError> {
        if let Some(e) = child(n, "exact") {
            let v = self.num(e)?;
            return Ok(Interval { lo: v, hi: v });
        }
        let lo = self.num_child(n, "intervalStart")?;
        let hi = self.num_child(n, "intervalEnd")?;
        if hi < lo {
            return Err(self.err(n, "intervalEnd < intervalStart"));
        }
        Ok(Interval { lo, hi })
    }

    fn bound(&self, n: Node) -> Result<Bound, CommonRoadError> {
        let points = self.points(n)?;
        if points.len() < 2 {
            return Err(self.err(n, "a lanelet bound needs at least two points"));
        }
        let marking = child(n, "lineMarking")
            .and_then(|m| m.text())
            .map(|s| s.trim().to_string());
        Ok(Bound { points, marking })
    }

    fn adjacency(&self, n: Option<Node>) -> Result<Option<Adjacency>, CommonRoadError> {
        let Some(n) = n else { return Ok(None) };
        let same = match n.attribute("drivingDir") {
            Some("same") => true,
            Some("opposite") => false,
            other => {
                return Err(self.err(
                    n,
                    format!("drivingDir must be same|opposite, got {other:?}"),
                ));
            }
        };
        Ok(Some(Adjacency {
            id: self.id(n, "ref")?,
            same_direction: same,
        }))
    }

    fn lanelet(&self, n: Node) -> Result<Lanelet, CommonRoadError> {
        let refs = |name: &'static str| {
            children(n, name)
                .map(|c| self.id(c, "ref"))
                .collect::<Result<Vec<_>, _>>()
        };
        Ok(Lanelet {
            id: self.id(n, "id")?,
            left: self.bound(self.req(n, "leftBound")?)?,
            right: self.bound(self.req(n, "rightBound")?)?,
            predecessors: refs("predecessor")?,
            successors: refs("successor")?,
            adjacent_left: self.adjacency(child(n, "adjacentLeft"))?,
            adjacent_right: self.adjacency(child(n, "adjacentRight"))?,
            types: children(n, "laneletType")
                .filter_map(|t| t.text())
                .map(|s| s.trim().to_string())
                .collect(),
        })
    }

    /// An obstacle state; orientation and velocity may be absent in goal-like states, the
    /// position must be a point.
    fn state(&self, n: Node) -> Result<State, CommonRoadError> {
        let pos = self.req(n, "position")?;
        let position = match child(pos, "point") {
            Some(p) => self.point(p)?,
            None => return Err(self.err(pos, "state position must be a <point>")),
        };
        let time_node = self.req(n, "time")?;
        let time = self.interval(time_node)?;
        // Time steps are non-negative integers; a huge one (1e308) would saturate the cast and
        // overflow the consecutiveness check below.
        if !(0.0..=MAX_TIME_STEP).contains(&time.lo) {
            return Err(self.err(
                time_node,
                format!("time step {} is outside 0..={MAX_TIME_STEP}", time.lo),
            ));
        }
        let opt = |name: &str| {
            child(n, name)
                .map(|c| self.interval(c).map(|i| i.mid()))
                .transpose()
        };
        Ok(State {
            time_step: time.lo.round() as i64,
            position,
            orientation: opt("orientation")?.unwrap_or(0.0),
            velocity: opt("velocity")?.unwrap_or(0.0),
            acceleration: opt("acceleration")?,
        })
    }

    /// Length and width of an obstacle shape: a rectangle as is; a circle or polygon becomes its
    /// bounding box (said in `ignored`), since diver's agents are oriented boxes.
    fn shape(
        &self,
        n: Node,
        id: &str,
        ignored: &mut Vec<String>,
    ) -> Result<(f64, f64), CommonRoadError> {
        if child(n, "rectangle").is_none() {
            let line = self.doc.text_pos_at(n.range().start).row;
            if let Some(c) = child(n, "circle") {
                let r = self.num_child(c, "radius")?;
                if r <= 0.0 {
                    return Err(self.err(c, "circle radius must be positive"));
                }
                ignored.push(format!(
                    "{}:{line}: obstacle {id}: <circle> shape approximated by its bounding square",
                    self.file.display()
                ));
                return Ok((2.0 * r, 2.0 * r));
            }
            if let Some(p) = child(n, "polygon") {
                let pts = self.points(p)?;
                let (lo, hi) = diver_geom::polygon::bounds(&pts)
                    .ok_or_else(|| self.err(p, "polygon without points"))?;
                let (l, w) = (hi.x - lo.x, hi.y - lo.y);
                if l <= 0.0 || w <= 0.0 {
                    return Err(self.err(p, "degenerate polygon shape"));
                }
                ignored.push(format!(
                    "{}:{line}: obstacle {id}: <polygon> shape approximated by its axis-aligned bounding box",
                    self.file.display()
                ));
                return Ok((l, w));
            }
        }
        self.rectangle(n)
    }

    fn rectangle(&self, n: Node) -> Result<(f64, f64), CommonRoadError> {
        let r = self.req(n, "rectangle")?;
        let (l, w) = (self.num_child(r, "length")?, self.num_child(r, "width")?);
        if l <= 0.0 || w <= 0.0 {
            return Err(self.err(r, "rectangle length and width must be positive"));
        }
        Ok((l, w))
    }

    fn dynamic_obstacle(
        &self,
        n: Node,
        ignored: &mut Vec<String>,
    ) -> Result<DynamicObstacle, CommonRoadError> {
        let id_text = n.attribute("id").unwrap_or("?");
        let kind = self
            .req(n, "type")?
            .text()
            .unwrap_or_default()
            .trim()
            .to_string();
        let (length, width) = self.shape(self.req(n, "shape")?, id_text, ignored)?;
        let initial = self.state(self.req(n, "initialState")?)?;
        let trajectory = match child(n, "trajectory") {
            Some(t) => children(t, "state")
                .map(|s| self.state(s))
                .collect::<Result<Vec<_>, _>>()?,
            None => Vec::new(),
        };
        if let Some(w) = trajectory
            .windows(2)
            .find(|w| w[0].time_step.checked_add(1) != Some(w[1].time_step))
        {
            return Err(self.err(
                n,
                format!(
                    "trajectory time steps not consecutive at {}",
                    w[1].time_step
                ),
            ));
        }
        Ok(DynamicObstacle {
            id: self.id(n, "id")?,
            kind,
            length,
            width,
            initial,
            trajectory,
        })
    }

    fn static_obstacle(
        &self,
        n: Node,
        ignored: &mut Vec<String>,
    ) -> Result<StaticObstacle, CommonRoadError> {
        let id_text = n.attribute("id").unwrap_or("?");
        let kind = self
            .req(n, "type")?
            .text()
            .unwrap_or_default()
            .trim()
            .to_string();
        let (length, width) = self.shape(self.req(n, "shape")?, id_text, ignored)?;
        Ok(StaticObstacle {
            id: self.id(n, "id")?,
            kind,
            length,
            width,
            state: self.state(self.req(n, "initialState")?)?,
        })
    }

    fn goal_position(&self, n: Node) -> Result<GoalPosition, CommonRoadError> {
        if let Some(r) = child(n, "rectangle") {
            let c = self.req(r, "center")?;
            return Ok(GoalPosition::Rectangle {
                center: self.point(c)?,
                length: self.num_child(r, "length")?,
                width: self.num_child(r, "width")?,
                orientation: child(r, "orientation")
                    .map(|o| self.num(o))
                    .transpose()?
                    .unwrap_or(0.0),
            });
        }
        let lanelets: Vec<i64> = children(n, "lanelet")
            .map(|l| self.id(l, "ref"))
            .collect::<Result<_, _>>()?;
        if !lanelets.is_empty() {
            return Ok(GoalPosition::Lanelets(lanelets));
        }
        if let Some(p) = child(n, "polygon") {
            return Ok(GoalPosition::Polygon(self.points(p)?));
        }
        if let Some(c) = child(n, "circle") {
            let center = self.point(self.req(c, "center")?)?;
            return Ok(GoalPosition::Circle {
                center,
                radius: self.num_child(c, "radius")?,
            });
        }
        Err(self.err(
            n,
            "goal position must be a rectangle, lanelet list, polygon or circle",
        ))
    }

    fn planning_problem(&self, n: Node) -> Result<PlanningProblem, CommonRoadError> {
        let init = self.req(n, "initialState")?;
        let initial = self.state(init)?;
        let goals = children(n, "goalState")
            .map(|g| {
                Ok(GoalState {
                    position: child(g, "position")
                        .map(|p| self.goal_position(p))
                        .transpose()?,
                    time: self.interval(self.req(g, "time")?)?,
                    velocity: child(g, "velocity").map(|v| self.interval(v)).transpose()?,
                    orientation: child(g, "orientation")
                        .map(|v| self.interval(v))
                        .transpose()?,
                })
            })
            .collect::<Result<Vec<_>, CommonRoadError>>()?;
        if goals.is_empty() {
            return Err(self.err(n, "planning problem without <goalState>"));
        }
        Ok(PlanningProblem {
            id: self.id(n, "id")?,
            initial,
            goals,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINI: &str = r#"<commonRoad timeStepSize="0.1" benchmarkID="T">
      <lanelet id="1">
        <leftBound><point><x>0</x><y>2</y></point><point><x>10</x><y>2</y></point></leftBound>
        <rightBound><point><x>0</x><y>-2</y></point><point><x>10</x><y>-2</y></point></rightBound>
        <successor ref="2"/><adjacentLeft ref="3" drivingDir="opposite"/>
      </lanelet>
      <dynamicObstacle id="7"><type>car</type><shape><rectangle><length>4</length><width>2</width></rectangle></shape>
        <initialState><position><point><x>1</x><y>0</y></point></position><orientation><exact>0</exact></orientation>
          <time><exact>0</exact></time><velocity><exact>5</exact></velocity></initialState>
        <trajectory><state><position><point><x>1.5</x><y>0</y></point></position><orientation><exact>0</exact></orientation>
          <time><exact>1</exact></time><velocity><exact>5</exact></velocity></state></trajectory>
      </dynamicObstacle>
    </commonRoad>"#;

    #[test]
    fn parses_minimal_scenario() {
        let sc = parse_scenario(MINI, Path::new("mini.xml")).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(sc.dt, 0.1);
        assert_eq!(sc.lanelets[0].successors, vec![2]);
        assert_eq!(
            sc.lanelets[0].adjacent_left,
            Some(Adjacency {
                id: 3,
                same_direction: false
            })
        );
        assert_eq!(sc.dynamic_obstacles[0].trajectory[0].time_step, 1);
    }

    #[test]
    fn errors_name_file_and_element() {
        // A broken obstacle is skipped with a line naming file, element and obstacle.
        let broken = MINI.replace("<width>2</width>", "");
        let sc = parse_scenario(&broken, Path::new("b.xml")).unwrap_or_else(|e| panic!("{e}"));
        assert!(sc.dynamic_obstacles.is_empty());
        let e = sc.ignored.join("\n");
        assert!(
            e.contains("b.xml") && e.contains("<rectangle>") && e.contains("width"),
            "{e}"
        );
        let bad_num = MINI.replace("<x>1.5</x>", "<x>abc</x>");
        let sc = parse_scenario(&bad_num, Path::new("c.xml")).unwrap_or_else(|e| panic!("{e}"));
        let e = sc.ignored.join("\n");
        assert!(e.contains("c.xml:") && e.contains("<x>"), "{e}");
        // A circle becomes its bounding square, and says so.
        let circle = MINI.replace(
            "<rectangle><length>4</length><width>2</width></rectangle>",
            "<circle><radius>0.5</radius></circle>",
        );
        let sc = parse_scenario(&circle, Path::new("p.xml")).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(sc.dynamic_obstacles[0].length, 1.0);
        assert!(
            sc.ignored.join("\n").contains("obstacle 7: <circle>"),
            "{:?}",
            sc.ignored
        );
        // A malformed lanelet still fails the file: the map is what everything stands on.
        let bad_lane = MINI.replace("<x>10</x><y>2</y>", "<x>z</x><y>2</y>");
        assert!(parse_scenario(&bad_lane, Path::new("l.xml")).is_err());
        let xml = parse_scenario("<commonRoad>", Path::new("d.xml"))
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(xml.contains("d.xml") && xml.contains("malformed"), "{xml}");
        let no_dt = parse_scenario("<commonRoad/>", Path::new("e.xml"))
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(no_dt.contains("timeStepSize"), "{no_dt}");
    }
}
