//! Why the expert fails: drives the expert through a split's family episodes (the seeds `diver
//! eval` uses) and prints, for each failed episode, what happened at its end — the other vehicle
//! involved, where it was relative to the ego, whether it is reactive, how many feasible
//! references the lattice found over the last frames.
//!
//! `cargo run -p diver-perception --example expert_diag -- [SPLIT] [EPISODES] [FAMILIES] [FIRST]`
//! (`DIAG_VERBOSE=1` prints the last frames of each failed episode, `DIAG_LAST=N` how many).

use diver_geom::{OrientedBox, P2};
use diver_perception::expert::{ExpertConfig, plan};
use diver_perception::scenarios::{Family, build};
use diver_perception::splits::SplitSet;
use diver_perception::world::{Behaviour, EndReason, World, WorldConfig};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let split_name = args.get(1).map_or("val", String::as_str);
    let episodes: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(20);
    let fams: Vec<Family> = match args.get(3).map(String::as_str) {
        None | Some("all") => Family::ALL.to_vec(),
        Some(list) => Family::ALL
            .iter()
            .copied()
            .filter(|f| list.split(',').any(|n| n == f.name()))
            .collect(),
    };
    let data = diver_perception::data_root(None);
    let splits = SplitSet::load(None)?;
    let split = splits.get(split_name)?;
    let catalog = split.catalog(&data)?;
    let first: u64 = args
        .get(4)
        .and_then(|s| s.parse().ok())
        .unwrap_or(split.seeds.0);
    let cfg = WorldConfig::default();
    let ecfg = ExpertConfig::default();
    let verbose = std::env::var_os("DIAG_VERBOSE").is_some();
    // With DIAG_VERBOSE: how many of a failed episode's last frames to print.
    let keep: usize = std::env::var("DIAG_LAST")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(8);
    let started = std::time::Instant::now();
    let mut frames = 0u64;
    for family in fams {
        let mut tally = std::collections::BTreeMap::<String, u32>::new();
        let mut ok = 0;
        let mut possible_n = episodes as i64;
        for seed in first..first + episodes {
            let mut w = build(&catalog, family, seed, &cfg)?;
            let mut log: Vec<String> = Vec::new();
            let mut infeasible = 0;
            while w.stats.end.is_none() {
                let out = plan(&w, &ecfg);
                frames += 1;
                if !out.gt_feasible {
                    infeasible += 1;
                }
                let moving = out.candidates.iter().filter(|c| c.manoeuvre.speed >= 2);
                let (mut col, mut off, mut kin) = (0, 0, 0);
                for c in moving {
                    col += usize::from(c.collision);
                    off += usize::from(c.off_road);
                    kin += usize::from(!c.kinematic_ok);
                }
                let path = &w.route.path;
                let pr = path.project(w.ego.pose.position());
                let herr = diver_geom::wrap_angle(w.ego.pose.yaw - path.heading_at(pr.s));
                let (kmax, kat) = (0..40)
                    .map(|i| {
                        let s = pr.s + 0.5 * i as f64;
                        (path.curvature_at(s, 0.75).abs(), s - pr.s)
                    })
                    .fold((0.0, 0.0), |a, b| if b.0 > a.0 { b } else { a });
                log.push(format!(
                    "herr={herr:.2} lat={:.2} kmax={kmax:.2}@{kat:.1} t={:4.1} v={:4.1} n_valid={} gt_ok={} moving: col={col} off={off} kin={kin} of {} {}",
                    pr.lateral,
                    w.t,
                    w.ego.speed,
                    out.n_valid,
                    out.gt_feasible,
                    out.candidates.len(),
                    near_agents(&w)
                ));
                w.set_plan(&out.gt);
                w.advance();
            }
            if verbose {
                // The route's heading (rad) every 0.5 m from 2 m behind the ego to 10 m ahead:
                // a kink (one vertex) reads as one jump, a tight curve as a steady ramp.
                let path = &w.route.path;
                let s0 = path.project(w.ego.pose.position()).s;
                let hs: Vec<String> = (-4..=20)
                    .map(|i| format!("{:.2}", path.heading_at(s0 + 0.5 * i as f64)))
                    .collect();
                log.push(format!(
                    "route heading from -2 m by 0.5 m: {}",
                    hs.join(" ")
                ));
            }
            let s = w.summary(0, "expert");
            *tally.entry(format!("{:?}", s.end)).or_default() += 1;
            if let Some(why) = s.impossible {
                *tally.entry(format!("impossible:{why:?}")).or_default() += 1;
                possible_n -= 1;
            }
            if s.success {
                ok += 1;
                continue;
            }
            let detail = match s.end {
                EndReason::Collision => w
                    .colliding_agent()
                    .map(|i| describe(&w, i))
                    .unwrap_or_default(),
                _ => String::new(),
            };
            println!(
                "{:>16} seed {seed} {:<50} {:?} t={:.1} prog={:.0}/{:.0} infeasible_frames={infeasible} {detail}",
                family.name(),
                s.scene,
                s.end,
                s.duration_s,
                s.progress_m,
                w.stats.route_length_m,
            );
            if verbose {
                for l in log.iter().rev().take(keep).rev() {
                    println!("      {l}");
                }
            }
        }
        println!(
            "== {} success {ok}/{episodes} (of possible {ok}/{possible_n}) {:?}",
            family.name(),
            tally
        );
    }
    println!(
        "{frames} expert frames in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

fn rel(w: &World, p: P2) -> P2 {
    w.ego.pose.to_local(p)
}

fn describe(w: &World, i: usize) -> String {
    let a = &w.agents[i];
    let r = rel(w, a.pose.position());
    let kind = match &a.behaviour {
        Behaviour::Replay { .. } => "replay",
        Behaviour::Reactive { .. } => "reactive",
    };
    let dyaw = diver_geom::wrap_angle(a.pose.yaw - w.ego.pose.yaw);
    format!(
        "with agent {} ({kind}) at ego-frame ({:.1},{:.1}) dyaw={:.2} v_agent={:.1} v_ego={:.1}",
        a.id, r.x, r.y, dyaw, a.speed, w.ego.speed
    )
}

fn near_agents(w: &World) -> String {
    let eb: OrientedBox = w.ego_box();
    let mut v: Vec<(f64, String)> = w
        .agents
        .iter()
        .filter(|a| a.active)
        .map(|a| {
            let r = rel(w, a.pose.position());
            let d = eb.distance_to_box(&a.bbox());
            (
                d,
                format!(
                    "[{} ({:.1},{:.1}) v={:.1} gap={:.1}]",
                    a.id, r.x, r.y, a.speed, d
                ),
            )
        })
        .filter(|(d, _)| *d < 15.0)
        .collect();
    v.sort_by(|a, b| a.0.total_cmp(&b.0));
    v.into_iter()
        .take(3)
        .map(|(_, s)| s)
        .collect::<Vec<_>>()
        .join(" ")
}
