//! Builds a world for a scenario family from a seed: the seed picks the file, the route, the
//! placements and the agents' parameters, so the same seed always gives the same episode.

use std::sync::Arc;

use diver_geom::{P2, Polyline, Se2};
use rand::seq::{IndexedRandom, SliceRandom};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::catalog::{Catalog, CatalogError, Loaded};
use super::family::Family;
use crate::map::RoadMap;
use crate::world::agents::BrakeEvent;
use crate::world::{Agent, Behaviour, Idm, Mobil, Route, VehicleState, World, WorldConfig};

#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error(transparent)]
    Catalog(#[from] CatalogError),
    #[error("no file under {dirs:?} suits scenario family {family} (seed {seed})")]
    NoSuitableScene {
        family: &'static str,
        dirs: &'static [&'static str],
        seed: u64,
    },
}

/// No synthetic episode starts with another vehicle closer to the ego than this (m, box to
/// box): merges were drawn with the other car 0.1–1 m beside the ego at the same speed, a
/// collision 0.1–1.6 s in that no braking avoids (the expert's diagnosis found a third of its
/// merging collisions there). Recorded scenes keep their logged traffic as it is.
pub const SPAWN_CLEARANCE_M: f64 = 1.5;

/// Whether a built world may start: no overlap, the ego on the road, and (synthetic families)
/// nobody within [`SPAWN_CLEARANCE_M`].
fn startable(w: &World, family: Family) -> bool {
    w.colliding_agent().is_none()
        && !w.is_off_road(&w.ego_box())
        && (family == Family::Recorded || w.nearest_agent_gap() >= SPAWN_CLEARANCE_M)
}

/// Placement attempts per file before moving to the next file.
const TRIES_PER_FILE: usize = 40;
/// Files tried per build; a file that fits no placement is rare but exists (e.g. recorded
/// scenes whose long tracks all start inside another vehicle's box), so all are tried in turn.
const FILES_PER_BUILD: usize = usize::MAX;

/// Builds a fresh episode of `family` from `seed`.
pub fn build(
    catalog: &Catalog,
    family: Family,
    seed: u64,
    cfg: &WorldConfig,
) -> Result<World, ScenarioError> {
    let mut rng =
        ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ family.id() as u64);
    let mut files: Vec<usize> = family
        .sources()
        .iter()
        .flat_map(|d| catalog.files_in(d))
        .collect();
    files.shuffle(&mut rng);
    // The first placement that only failed the route check: used (and labelled) when no file
    // offers a drivable one, so a seed still gives an episode.
    let mut undrivable: Option<World> = None;
    for &idx in files.iter().take(FILES_PER_BUILD) {
        let loaded = match catalog.load(idx) {
            Ok(l) => l,
            Err(e) => {
                tracing::warn!(file = %catalog.name(idx), error = %e, "skipping unreadable scene");
                continue;
            }
        };
        for _ in 0..TRIES_PER_FILE {
            if let Some(mut w) = try_build(&loaded, family, &mut rng, cfg, idx, seed) {
                w.scene_name = catalog.name(idx);
                if startable(&w, family) {
                    if super::route_check::routes_drivable(&w) {
                        return Ok(w);
                    }
                    if undrivable.is_none() {
                        w.undrivable_route = true;
                        undrivable = Some(w);
                    }
                }
            }
        }
    }
    if let Some(w) = undrivable {
        tracing::warn!(
            family = family.name(),
            seed,
            "only placements whose routes exceed the bicycle's curvature: the episode is labelled impossible"
        );
        return Ok(w);
    }
    Err(ScenarioError::NoSuitableScene {
        family: family.name(),
        dirs: family.sources(),
        seed,
    })
}

/// Builds on a given map (any family except `Recorded`): used by tests on constructed roads.
pub fn build_on_map(
    map: Arc<RoadMap>,
    family: Family,
    seed: u64,
    cfg: &WorldConfig,
) -> Option<World> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let loaded = Loaded {
        scenario: Arc::new(crate::map::synthetic::straight_road(1, 1.0, 1.0, 1)),
        map,
    };
    (0..TRIES_PER_FILE).find_map(|_| {
        try_build(&loaded, family, &mut rng, cfg, 0, seed).filter(|w| startable(w, family))
    })
}

fn cruise_speed(map: &RoadMap) -> f64 {
    let n = map.name.to_lowercase();
    if n.contains("us101") || n.contains("exid") || n.contains("merging") {
        15.0
    } else {
        9.0
    }
}

fn try_build(
    loaded: &Loaded,
    family: Family,
    rng: &mut ChaCha8Rng,
    cfg: &WorldConfig,
    idx: usize,
    seed: u64,
) -> Option<World> {
    let map = loaded.map.clone();
    let mut cfg = *cfg;
    let mut ids = 1000..;
    let mut next_id = move || ids.next().unwrap_or(0);
    let v = cruise_speed(&map);
    let placed = match family {
        Family::Recorded => return recorded(loaded, rng, &mut cfg, idx, seed),
        Family::CarFollowing | Family::EmergencyBrake => {
            car_following(&map, rng, v, &mut next_id, family == Family::EmergencyBrake)?
        }
        Family::Overtaking => overtaking(&map, rng, v, &mut next_id)?,
        Family::LaneChange => lane_change(&map, rng, v, &mut next_id)?,
        Family::Merging | Family::GiveWay => {
            merging(&map, rng, v, &mut next_id, family == Family::GiveWay)?
        }
    };
    let Placement { ego, agents, route } = placed;
    Some(World::new(
        cfg, map, family, idx, seed, ego, agents, route, 0, None,
    ))
}

/// What a synthetic family places on the map: the ego, the other vehicles and the ego's
/// route (synthetic episodes start at step 0 without a recorded ego).
struct Placement {
    ego: VehicleState,
    agents: Vec<Agent>,
    route: Route,
}

/// Car following behind a slower lead; with `emergency`, the lead brakes hard or cuts in.
fn car_following(
    map: &RoadMap,
    rng: &mut ChaCha8Rng,
    v: f64,
    next_id: &mut impl FnMut() -> i64,
    emergency: bool,
) -> Option<Placement> {
    let lanes = random_chain(map, rng, 160.0)?;
    let path = map.path_centerline(&lanes)?;
    let s0 = rng.random_range(3.0..10.0);
    let ego = ego_at(&path, s0, rng.random_range(0.6..0.8) * v);
    let lead_s = s0 + rng.random_range(18.0..30.0);
    let mut lead = Agent::reactive(
        next_id(),
        map,
        lanes.clone(),
        lead_s,
        0.6 * v,
        Idm {
            v0: rng.random_range(0.45..0.7) * v,
            ..Idm::default()
        },
        None,
    )?;
    if emergency {
        if rng.random_bool(0.5) {
            set_brake(
                &mut lead,
                BrakeEvent {
                    at: rng.random_range(1.0..3.0),
                    decel: rng.random_range(5.0..7.5),
                    to_speed: 0.0,
                },
            );
            lead.speed = 0.8 * v;
        } else {
            lead = cut_in(
                map,
                &lanes,
                &path,
                s0 + rng.random_range(8.0..14.0),
                0.7 * v,
                rng,
                next_id(),
            )?;
        }
    }
    let mut agents = vec![lead];
    background(map, rng, &mut agents, &ego, 5, v, next_id);
    Some(Placement {
        ego,
        agents,
        route: Route {
            lanes,
            path,
            speed: v,
        },
    })
}

/// A slow vehicle ahead with a free neighbouring lane to pass it on.
fn overtaking(
    map: &RoadMap,
    rng: &mut ChaCha8Rng,
    v: f64,
    next_id: &mut impl FnMut() -> i64,
) -> Option<Placement> {
    let lanes = random_chain(map, rng, 180.0)?;
    let first = lanes[0];
    let has_free_neighbour = [map.graph.left[first], map.graph.right[first]]
        .iter()
        .flatten()
        .any(|&n| chain_len(map, &map.graph.follow(n, 120.0, |_| 0)) >= 100.0);
    if !has_free_neighbour {
        return None;
    }
    let path = map.path_centerline(&lanes)?;
    let s0 = rng.random_range(3.0..8.0);
    let ego = ego_at(&path, s0, 0.6 * v);
    let slow = Agent::reactive(
        next_id(),
        map,
        lanes.clone(),
        s0 + rng.random_range(22.0..32.0),
        2.5,
        Idm {
            v0: rng.random_range(2.0..3.5),
            ..Idm::default()
        },
        None,
    )?;
    let mut agents = vec![slow];
    background(map, rng, &mut agents, &ego, 3, v, next_id);
    Some(Placement {
        ego,
        agents,
        route: Route {
            lanes,
            path,
            speed: v,
        },
    })
}

/// A route that changes into the neighbouring lane a third of the way along.
fn lane_change(
    map: &RoadMap,
    rng: &mut ChaCha8Rng,
    v: f64,
    next_id: &mut impl FnMut() -> i64,
) -> Option<Placement> {
    let start = rng.random_range(0..map.lanes.len());
    let neighbour = match (
        map.graph.left[start],
        map.graph.right[start],
        rng.random_bool(0.5),
    ) {
        (Some(l), _, true) | (Some(l), None, false) => l,
        (_, Some(r), _) => r,
        _ => return None,
    };
    let tail = map.graph.follow(neighbour, 140.0, |s| s.len() / 2);
    if map.lanes[start].length() < 40.0 || chain_len(map, &tail) < 120.0 {
        return None;
    }
    let a = &map.lanes[start].centerline;
    let b = map.path_centerline(&tail)?;
    let s_change = 0.35 * a.length();
    let s_b = b.project(a.point_at(s_change)).s + 25.0;
    let head = a.slice(0.0, s_change)?;
    let rest = b.slice(s_b, b.length())?;
    let path = head.concat(&rest);
    let ego = ego_at(&path, rng.random_range(2.0..5.0), 0.7 * v);
    let mut lanes = vec![start];
    lanes.extend(tail);
    let mut agents = Vec::new();
    background(map, rng, &mut agents, &ego, 5, v, next_id);
    Some(Placement {
        ego,
        agents,
        route: Route {
            lanes,
            path,
            speed: v,
        },
    })
}

/// Another vehicle reaching a merge (or, with `crossing`, a crossing) at the ego's time.
fn merging(
    map: &RoadMap,
    rng: &mut ChaCha8Rng,
    v: f64,
    next_id: &mut impl FnMut() -> i64,
    crossing: bool,
) -> Option<Placement> {
    let (ego_lanes, ego_s, other_lanes, mut other_s) = conflict(map, rng, crossing)?;
    let path = map.path_centerline(&ego_lanes)?;
    let speed = 0.7 * v;
    if !crossing {
        // Merging lanes often run side by side before they join: two cars the same distance
        // from the join at the same speed drove abreast into it, a tie that nobody's braking
        // resolved in time. The other car arrives 0.8–2 s before or after the ego instead, so
        // one of them is clearly first and the other has to fit in behind.
        let lead_s = rng.random_range(0.8..2.0) * speed;
        other_s += if rng.random_bool(0.5) {
            lead_s
        } else {
            -lead_s
        };
        if other_s < 0.0 {
            return None;
        }
    }
    let ego = ego_at(&path, ego_s, speed);
    let other = Agent::reactive(
        next_id(),
        map,
        other_lanes,
        other_s,
        speed,
        Idm {
            v0: speed,
            ..Idm::default()
        },
        None,
    )?;
    let mut agents = vec![other];
    background(map, rng, &mut agents, &ego, 3, v, next_id);
    Some(Placement {
        ego,
        agents,
        route: Route {
            lanes: ego_lanes,
            path,
            speed: v,
        },
    })
}

/// A recorded track taken over as the ego at step `t0`: its state there, and its logged future
/// as the route (`None` if the track has a gap at `t0` or does not move afterwards).
pub(crate) fn ego_on_track(
    track: &crate::commonroad::DynamicObstacle,
    t0: i64,
) -> Option<(VehicleState, Polyline)> {
    let st = track.state_at(t0)?;
    let ego = VehicleState {
        pose: Se2::new(st.position.x, st.position.y, st.orientation),
        speed: st.velocity,
        ..Default::default()
    };
    let future: Vec<P2> = (t0..=track.last_step())
        .filter_map(|k| track.state_at(k))
        .map(|s| s.position)
        .collect();
    Some((ego, Polyline::new(future)?))
}

fn ego_at(path: &Polyline, s: f64, speed: f64) -> VehicleState {
    let p = path.point_at(s);
    VehicleState {
        pose: Se2::new(p.x, p.y, path.heading_at(s)),
        speed,
        ..Default::default()
    }
}

fn chain_len(map: &RoadMap, seq: &[usize]) -> f64 {
    seq.iter().map(|&i| map.lanes[i].length()).sum()
}

/// A successor chain of at least `min_len` metres from a random lane.
fn random_chain(map: &RoadMap, rng: &mut ChaCha8Rng, min_len: f64) -> Option<Vec<usize>> {
    let start = rng.random_range(0..map.lanes.len());
    let mut r = rng.clone();
    let seq = map
        .graph
        .follow(start, min_len, |s| r.random_range(0..s.len()));
    *rng = r;
    (chain_len(map, &seq) >= min_len).then_some(seq)
}

fn set_brake(a: &mut Agent, ev: BrakeEvent) {
    if let Behaviour::Reactive { brake, .. } = &mut a.behaviour {
        *brake = Some(ev);
    }
}

/// A neighbour-lane vehicle that cuts into the ego lane at `s` after about a second.
fn cut_in(
    map: &RoadMap,
    lanes: &[usize],
    path: &Polyline,
    s: f64,
    speed: f64,
    rng: &mut ChaCha8Rng,
    id: i64,
) -> Option<Agent> {
    let lane = map.locate(path.point_at(s), path.heading_at(s))?.lane;
    let n = map.graph.left[lane].or(map.graph.right[lane])?;
    let nc = &map.lanes[n].centerline;
    let offset = path
        .project(nc.point_at(nc.project(path.point_at(s)).s))
        .lateral;
    let mut a = Agent::reactive(
        id,
        map,
        lanes.to_vec(),
        s,
        speed,
        Idm {
            v0: speed,
            ..Idm::default()
        },
        None,
    )?;
    if let Behaviour::Reactive {
        d,
        d_start,
        change_t,
        mobil,
        ..
    } = &mut a.behaviour
    {
        *d = offset;
        *d_start = offset;
        *change_t = rng.random_range(0.5..1.5);
        *mobil = Some(Mobil {
            duration: 2.0,
            ..Mobil::default()
        });
        a.speed = speed;
    }
    let p = path.point_at(s) + path.normal_at(s) * offset;
    a.pose = Se2::new(p.x, p.y, path.heading_at(s));
    Some(a)
}

/// Up to `n` reactive vehicles (IDM + MOBIL) on random lanes, clear of the ego and each other.
fn background(
    map: &RoadMap,
    rng: &mut ChaCha8Rng,
    agents: &mut Vec<Agent>,
    ego: &VehicleState,
    n: usize,
    v: f64,
    next_id: &mut impl FnMut() -> i64,
) {
    let mut placed = 0;
    for _ in 0..n * 6 {
        if placed >= n {
            break;
        }
        let Some(lanes) = random_chain(map, rng, 80.0) else {
            continue;
        };
        let s = rng.random_range(0.0..map.lanes[lanes[0]].length().max(1.0));
        let idm = Idm {
            v0: rng.random_range(0.6..1.0) * v,
            time_headway: rng.random_range(1.0..2.0),
            ..Idm::default()
        };
        let Some(a) = Agent::reactive(
            next_id(),
            map,
            lanes,
            s,
            idm.v0 * 0.8,
            idm,
            Some(Mobil::default()),
        ) else {
            continue;
        };
        let clear = (a.pose.position() - ego.pose.position()).norm() > 15.0
            && agents
                .iter()
                .all(|b| (b.pose.position() - a.pose.position()).norm() > 10.0);
        if clear && map.is_drivable(a.pose.position()) {
            agents.push(a);
            placed += 1;
        }
    }
}

/// Backward chain ending in `lane` of at least `min_len` metres (first predecessor each time).
fn back_chain(map: &RoadMap, lane: usize, min_len: f64) -> Vec<usize> {
    let mut seq = vec![lane];
    let mut len = 0.0;
    while len < min_len {
        let Some(&p) = map.graph.predecessors[seq[0]].first() else {
            break;
        };
        if seq.contains(&p) {
            break;
        }
        len += map.lanes[p].length();
        seq.insert(0, p);
    }
    seq
}

type Conflict = (Vec<usize>, f64, Vec<usize>, f64);

/// Two lane sequences that meet: a merge (two predecessors of one lane) or, for give-way, a
/// crossing of two centerlines. Returns both sequences and start arc lengths such that both
/// vehicles reach the conflict point at the same time.
fn conflict(map: &RoadMap, rng: &mut ChaCha8Rng, crossing: bool) -> Option<Conflict> {
    let approach = rng.random_range(25.0..40.0);
    if crossing {
        let a = rng.random_range(0..map.lanes.len());
        let la = &map.lanes[a];
        let others: Vec<usize> = (0..map.lanes.len())
            .filter(|&b| {
                let lb = &map.lanes[b];
                b != a
                    && lb.bbox.0.x <= la.bbox.1.x
                    && lb.bbox.1.x >= la.bbox.0.x
                    && lb.bbox.0.y <= la.bbox.1.y
                    && lb.bbox.1.y >= la.bbox.0.y
            })
            .filter(|&b| {
                !map.graph.successors[a].contains(&b)
                    && !map.graph.predecessors[a].contains(&b)
                    && map.graph.predecessors[a] != map.graph.predecessors[b]
            })
            .collect();
        for &b in others.iter() {
            let Some(&(sa, sb)) = la
                .centerline
                .intersections(&map.lanes[b].centerline)
                .first()
            else {
                continue;
            };
            let ha = la.centerline.heading_at(sa);
            let hb = map.lanes[b].centerline.heading_at(sb);
            if diver_geom::wrap_angle(ha - hb).abs() < 0.35 {
                continue;
            }
            return timed_pair(map, a, sa, b, sb, approach);
        }
        return None;
    }
    let merges: Vec<usize> = (0..map.lanes.len())
        .filter(|&i| map.graph.predecessors[i].len() >= 2)
        .collect();
    let &m = merges.choose(rng)?;
    let (p1, p2) = (map.graph.predecessors[m][0], map.graph.predecessors[m][1]);
    let (p1, p2) = if rng.random_bool(0.5) {
        (p1, p2)
    } else {
        (p2, p1)
    };
    let (l1, l2) = (map.lanes[p1].length(), map.lanes[p2].length());
    timed_pair(map, p1, l1, p2, l2, approach).map(|(mut ea, sa, mut eb, sb)| {
        let tail = map.graph.follow(m, 60.0, |_| 0);
        // timed_pair already went on past the predecessor's end (into `m` or another
        // successor): cut there, or the path ran through `m`, jumped back to its start and
        // drove it again (a reversal the ego cannot turn and the other vehicle drove head-on).
        for seq in [&mut ea, &mut eb] {
            if let Some(i) = seq.iter().rposition(|&l| l == p1 || l == p2) {
                seq.truncate(i + 1);
            }
            seq.extend(&tail);
        }
        (ea, sa, eb, sb)
    })
}

/// Sequences through lanes `a` (conflict at `sa`) and `b` (at `sb`), both starting `approach`
/// metres before the conflict and continuing 40 m past it.
fn timed_pair(
    map: &RoadMap,
    a: usize,
    sa: f64,
    b: usize,
    sb: f64,
    approach: f64,
) -> Option<Conflict> {
    let mk = |lane: usize, s_at: f64| -> Option<(Vec<usize>, f64)> {
        let back = back_chain(map, lane, approach);
        let before: f64 = back[..back.len() - 1]
            .iter()
            .map(|&i| map.lanes[i].length())
            .sum();
        let start = before + s_at - approach;
        if start < 0.0 {
            return None;
        }
        let mut seq = back;
        let fwd = map
            .graph
            .follow(lane, map.lanes[lane].length() - s_at + 40.0, |_| 0);
        seq.extend(fwd.into_iter().skip(1));
        Some((seq, start))
    };
    let (ea, s_a) = mk(a, sa)?;
    let (eb, s_b) = mk(b, sb)?;
    Some((ea, s_a, eb, s_b))
}

/// A recorded NGSIM scene around a pseudo-ego with ≥ 1 s of history and ≥ 8 s of future.
fn recorded(
    loaded: &Loaded,
    rng: &mut ChaCha8Rng,
    cfg: &mut WorldConfig,
    idx: usize,
    seed: u64,
) -> Option<World> {
    let sc = &loaded.scenario;
    let need_hist = (1.0 / sc.dt).round() as i64;
    let need_future = (8.0 / sc.dt).round() as i64;
    let eligible: Vec<usize> = sc
        .dynamic_obstacles
        .iter()
        .enumerate()
        .filter(|(_, o)| o.last_step() - o.initial.time_step >= need_hist + need_future)
        .map(|(i, _)| i)
        .collect();
    let &ei = eligible.choose(rng)?;
    let track = Arc::new(sc.dynamic_obstacles[ei].clone());
    let t0 =
        rng.random_range(track.initial.time_step + need_hist..=track.last_step() - need_future);
    let (ego, path) = ego_on_track(&track, t0)?;
    let mean_speed = (path.length() / ((track.last_step() - t0) as f64 * sc.dt)).max(1.0);
    cfg.timeout_s = cfg.timeout_s.min((track.last_step() - t0) as f64 * sc.dt);
    let agents: Vec<Agent> = sc
        .dynamic_obstacles
        .iter()
        .enumerate()
        .filter(|(i, o)| *i != ei && !o.trajectory.is_empty())
        .map(|(_, o)| Agent::replay(Arc::new(o.clone()), t0))
        .collect();
    let lanes = loaded
        .map
        .locate(ego.pose.position(), ego.pose.yaw)
        .map(|lp| vec![lp.lane])
        .unwrap_or_default();
    Some(World::new(
        *cfg,
        loaded.map.clone(),
        Family::Recorded,
        idx,
        seed,
        ego,
        agents,
        Route {
            lanes,
            path,
            speed: mean_speed,
        },
        t0,
        Some(track),
    ))
}
