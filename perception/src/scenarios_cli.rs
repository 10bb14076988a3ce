//! `diver scenarios list | show FILE`: what the CommonRoad reader and the families see.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context;

use crate::commonroad::{GoalPosition, read_scenario};
use crate::map::RoadMap;
use crate::scenarios::{Catalog, Family};

#[derive(Debug, Clone, clap::Args)]
pub struct ScenariosArgs {
    #[command(subcommand)]
    pub cmd: ScenariosCmd,
}

#[derive(Debug, Clone, clap::Subcommand)]
pub enum ScenariosCmd {
    /// The scenario families and the data files each draws from.
    List {
        #[arg(long)]
        data: Option<PathBuf>,
    },
    /// Everything read from one CommonRoad file.
    Show { file: PathBuf },
}

pub fn run(args: ScenariosArgs) -> anyhow::Result<()> {
    match args.cmd {
        ScenariosCmd::List { data } => list(data),
        ScenariosCmd::Show { file } => show(&file),
    }
}

fn list(data: Option<PathBuf>) -> anyhow::Result<()> {
    let root = crate::data_root(data.as_deref());
    let catalog = Catalog::open(&root).with_context(|| format!("data root {}", root.display()))?;
    println!(
        "{} CommonRoad files under {}",
        catalog.files.len(),
        catalog.root.display()
    );
    for f in Family::ALL {
        let n: usize = f.sources().iter().map(|d| catalog.files_in(d).len()).sum();
        println!(
            "{:<16} (id {}) {:<72} {n:>3} files in {}",
            f.name(),
            f.id(),
            f.description(),
            f.sources().join(", ")
        );
    }
    Ok(())
}

fn show(file: &std::path::Path) -> anyhow::Result<()> {
    let sc = read_scenario(file)?;
    let map = RoadMap::from_scenario(&sc)?;
    let (lo, hi) = map.bounds();
    println!(
        "{}: benchmark {} (dt {} s), tags [{}]",
        file.display(),
        sc.benchmark_id,
        sc.dt,
        sc.tags.join(", ")
    );
    let total: f64 = map.lanes.iter().map(|l| l.length()).sum();
    let changes = (0..map.graph.len())
        .filter(|&i| map.graph.left[i].is_some() || map.graph.right[i].is_some())
        .count();
    println!(
        "lanelets {} ({:.0} m of lanes, mean width {:.2} m), {} with same-direction neighbours, {} road edges, {} dangling refs",
        map.lanes.len(),
        total,
        map.lanes.iter().map(|l| l.mean_width()).sum::<f64>() / map.lanes.len() as f64,
        changes,
        map.edges.len(),
        map.dangling_refs
    );
    let length = |pls: &[diver_geom::Polyline]| pls.iter().map(|p| p.length()).sum::<f64>();
    let (edges_m, boundary_m) = (length(&map.edges), length(&map.boundary));
    println!(
        "road edges {edges_m:.0} m; drivable boundary {boundary_m:.0} m in {} pieces \
         ({:.1} % of the edges' length runs inside another lane)",
        map.boundary.len(),
        100.0 * (1.0 - boundary_m / edges_m.max(1e-9))
    );
    println!(
        "drivable area bounds x [{:.1}, {:.1}] y [{:.1}, {:.1}]",
        lo.x, hi.x, lo.y, hi.y
    );
    let mut kinds: BTreeMap<&str, usize> = BTreeMap::new();
    for o in &sc.dynamic_obstacles {
        *kinds.entry(o.kind.as_str()).or_default() += 1;
    }
    let with_traj = sc
        .dynamic_obstacles
        .iter()
        .filter(|o| !o.trajectory.is_empty())
        .count();
    let span = sc
        .dynamic_obstacles
        .iter()
        .map(|o| o.last_step())
        .max()
        .unwrap_or(0);
    println!(
        "dynamic obstacles {} {:?}, {} with trajectories, last step {} ({:.1} s)",
        sc.dynamic_obstacles.len(),
        kinds,
        with_traj,
        span,
        span as f64 * sc.dt
    );
    println!("static obstacles {}", sc.static_obstacles.len());
    for p in &sc.planning_problems {
        let s = &p.initial;
        println!(
            "planning problem {}: start ({:.1}, {:.1}) yaw {:.2} v {:.1}",
            p.id, s.position.x, s.position.y, s.orientation, s.velocity
        );
        for g in &p.goals {
            let pos = match &g.position {
                Some(GoalPosition::Rectangle { center, .. }) => {
                    format!("rectangle at ({:.1}, {:.1})", center.x, center.y)
                }
                Some(GoalPosition::Lanelets(ids)) => format!("lanelets {ids:?}"),
                Some(GoalPosition::Polygon(pts)) => format!("polygon of {} points", pts.len()),
                Some(GoalPosition::Circle { center, radius }) => {
                    format!("circle r {radius:.1} at ({:.1}, {:.1})", center.x, center.y)
                }
                None => "anywhere".into(),
            };
            println!("  goal: {pos}, time steps [{}, {}]", g.time.lo, g.time.hi);
        }
    }
    Ok(())
}
