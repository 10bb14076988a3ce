//! `diver bench scale-out`: what one learner host can take from actors over zenoh.
//!
//! Everything is real processes and real transports on this host: a `diver ingress` child
//! (behind the shipped authentication + ACL config) republishes rollouts onto its iceoryx2 bus,
//! where a subscriber thread copies them out as the rewarder's receive thread does; the same
//! rollouts are also sent through iceoryx2 alone, for comparison. Rollouts are real scene frames
//! from perception's expert-driven worlds paired with plan frames of the planner's layout
//! (M = 20, T = 6, S = 2, seeded random values). Wire bytes are the TCP payload the ingress
//! socket received (`ss -ti`), with and without zenoh's lz4 batch compression. Weights fan-out
//! latency is the time from the learner bus publish to the weights frame on each actor's bus,
//! through the egress, zenoh and `diver actor` (N real actor processes, one iceoryx2 prefix
//! each).

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow};
use diver_bus::{
    Bus, BusOptions, FrameHeader, FrameLayout, OwnedFrame, TensorsMut, schema, topics,
};
use zenoh::Wait;

use crate::scaleout::wire;

#[derive(clap::Args)]
pub struct ScaleOutArgs {
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Rollouts per throughput run.
    #[arg(long, default_value_t = 400)]
    pub rollouts: usize,
    /// Actor counts for the weights fan-out.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4")]
    pub actors: Vec<usize>,
    /// Weights versions sent per fan-out run.
    #[arg(long, default_value_t = 20)]
    pub weights_rounds: usize,
    /// Rollouts/s one actor host makes (default launch: 2 worlds × 10 planning steps/s).
    #[arg(long, default_value_t = 20.0)]
    pub actor_rollouts_per_s: f64,
    /// The learner's GRPO updates/s; measured with `bench learner` when absent.
    #[arg(long)]
    pub learner_updates_per_s: Option<f64>,
    /// Rollouts per GRPO update.
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
}

fn now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// Pre-encoded rollouts: (scene wire bytes, plan wire bytes) from actor 1.
struct Rollouts {
    pairs: Vec<(Vec<u8>, Vec<u8>)>,
}

fn make_rollouts(n: usize) -> Result<Rollouts> {
    let args = diver_perception::process::args_from([
        "--worlds",
        "2",
        "--scenario",
        "all",
        "--seed",
        "0",
    ])?;
    let scenes = diver_perception::process::expert_frames(&args, 16, |_| {})
        .context("expert scene frames (is DIVER_DATA set?)")?;
    let layout = FrameLayout::new(&diver_planner::process::plan_layout(20, 6, 2)?)?;
    let mut rng = 0x2545_f491_4f6c_dd1du64;
    let mut pairs = Vec::with_capacity(n);
    for i in 0..n {
        let scene = &scenes[i % scenes.len()];
        let mut sh: FrameHeader = *scene.header();
        sh.schema_id = topics::SCENE.schema_id;
        sh.sequence = i as u64;
        sh.frame_id = wire::tag_frame_id(i as u64 % 2, 1);
        sh.weights_version = 1;
        let mut plan = OwnedFrame::with_layout(&layout);
        for name in [
            "modes",
            "scores",
            "trajectory",
            "selection",
            "chain",
            schema::plan::LOG_PROBS.name,
        ] {
            for v in plan.f32_mut(name)? {
                rng ^= rng << 13;
                rng ^= rng >> 7;
                rng ^= rng << 17;
                *v = (rng >> 40) as f32 / (1u64 << 24) as f32 * 10.0 - 5.0;
            }
        }
        plan.i32_mut(schema::plan::TIMESTEPS.name)?
            .copy_from_slice(&[10, 5, 0]);
        let ph = plan.header_mut();
        ph.schema_id = topics::PLAN.schema_id;
        ph.sequence = i as u64;
        ph.frame_id = sh.frame_id;
        ph.reply_to = sh.sequence;
        ph.weights_version = 1;
        pairs.push((
            wire::encode(&sh, scene.payload()),
            wire::encode(plan.header(), plan.payload()),
        ));
    }
    Ok(Rollouts { pairs })
}

/// A thread on bus `prefix` that copies out `plan` frames (and drains `scene`) and reports the
/// arrival time of each plan.
fn plan_counter(prefix: String) -> Result<(mpsc::Receiver<Instant>, mpsc::Receiver<()>)> {
    let (tx, rx) = mpsc::channel();
    let (rtx, rrx) = mpsc::channel();
    std::thread::Builder::new()
        .name("bench-rx".into())
        .spawn(move || -> Result<()> {
            let bus = bus_at(&prefix, "bench-rx")?;
            let mut scenes = bus.subscriber(&topics::SCENE)?;
            let mut plans = bus.subscriber(&topics::PLAN)?;
            let _ = rtx.send(());
            loop {
                bus.wait_any(&[&scenes, &plans], Duration::from_millis(100))?;
                while let Some(f) = scenes.try_recv()? {
                    let _copy = f.view().to_owned();
                }
                while let Some(f) = plans.try_recv()? {
                    let _copy = f.view().to_owned();
                    if tx.send(Instant::now()).is_err() {
                        return Ok(());
                    }
                }
            }
        })?;
    Ok((rx, rrx))
}

fn bus_at(prefix: &str, name: &str) -> Result<Bus> {
    Ok(Bus::with_options(
        name,
        BusOptions {
            prefix: Some(prefix.to_string()),
            ..Default::default()
        },
    )?)
}

/// Waits for `n` plan arrivals; returns the last one's time.
fn wait_plans(rx: &mpsc::Receiver<Instant>, n: usize, timeout: Duration) -> Result<Instant> {
    let end = Instant::now() + timeout;
    let mut last = Instant::now();
    for k in 0..n {
        last = rx
            .recv_timeout(end.saturating_duration_since(Instant::now()))
            .map_err(|_| anyhow!("only {k} of {n} rollouts arrived"))?;
    }
    Ok(last)
}

/// A child `diver` with stderr lines forwarded to a channel.
struct Proc {
    child: Child,
    lines: mpsc::Receiver<String>,
}

impl Proc {
    fn spawn(prefix: &str, args: &[&str]) -> Result<Proc> {
        let exe = crate::self_exe::diver_exe()?;
        let mut child = Command::new(exe)
            .args(args)
            .env("DIVER_IPC_PREFIX", prefix)
            .env("RUST_LOG", "info")
            .env_remove("DIVER_NODE_NAME")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()?;
        let (tx, lines) = mpsc::channel();
        let err = child.stderr.take().ok_or_else(|| anyhow!("no stderr"))?;
        std::thread::spawn(move || {
            for l in BufReader::new(err).lines().map_while(Result::ok) {
                if tx.send(l).is_err() {
                    break;
                }
            }
        });
        Ok(Proc { child, lines })
    }
    fn wait_for(&self, needle: &str, timeout: Duration) -> Result<()> {
        let end = Instant::now() + timeout;
        loop {
            match self
                .lines
                .recv_timeout(end.saturating_duration_since(Instant::now()))
            {
                Ok(l) if l.contains(needle) => return Ok(()),
                Ok(_) => {}
                Err(_) => return Err(anyhow!("no '{needle}' from a child within {timeout:?}")),
            }
        }
    }
    /// User + system CPU seconds so far.
    fn cpu_s(&self) -> f64 {
        let stat =
            std::fs::read_to_string(format!("/proc/{}/stat", self.child.id())).unwrap_or_default();
        let f: Vec<&str> = stat
            .rsplit(')')
            .next()
            .unwrap_or("")
            .split_whitespace()
            .collect();
        let tick = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
        let n = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
        // Fields 14 and 15 of stat (utime, stime) are 11 and 12 after the ")".
        (n(11) + n(12)) / tick
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// TCP payload bytes received so far by the established sockets on local port `port`.
fn bytes_received(port: u16) -> u64 {
    let out = Command::new("ss")
        .args([
            "-tinH",
            "state",
            "established",
            &format!("( sport = :{port} )"),
        ])
        .output();
    let Ok(out) = out else { return 0 };
    String::from_utf8_lossy(&out.stdout)
        .split_whitespace()
        .filter_map(|w| w.strip_prefix("bytes_received:"))
        .filter_map(|v| v.parse::<u64>().ok())
        .sum()
}

fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// Credentials and the shipped configs in a scratch folder.
fn configs(dir: &std::path::Path) -> Result<()> {
    std::fs::write(dir.join("credentials.txt"), "actor:bench-password\n")?;
    std::fs::write(
        dir.join("learner.json5"),
        include_str!("../../examples/multihost/learner.json5").replace(
            "\"credentials.txt\"",
            &format!("{:?}", dir.join("credentials.txt")),
        ),
    )?;
    std::fs::write(
        dir.join("actor.json5"),
        include_str!("../../examples/multihost/actor.json5").replace("CHANGE-ME", "bench-password"),
    )?;
    Ok(())
}

fn actor_session(
    endpoint: &str,
    dir: &std::path::Path,
    compression: bool,
) -> Result<zenoh::Session> {
    let z = crate::scaleout::zconf::ZenohArgs {
        session: "bench".into(),
        listen: vec![],
        connect: vec![endpoint.to_string()],
        zenoh_config: Some(dir.join("actor.json5")),
        compression,
    };
    z.open()
}

/// One throughput run through a fresh ingress: (rollouts/s, ingress CPU %, wire bytes/rollout).
fn zenoh_run(
    r: &Rollouts,
    dir: &std::path::Path,
    compression: bool,
    pace_hz: Option<f64>,
    n: usize,
    idle_cpu: &mut f64,
) -> Result<(f64, f64, f64)> {
    let prefix = format!("dvbso_{}_{}_", std::process::id(), free_port()?);
    let (plans, ready) = plan_counter(prefix.clone())?;
    ready.recv_timeout(Duration::from_secs(10))?;
    let port = free_port()?;
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let cfg = dir.join("learner.json5");
    let mut args = vec![
        "ingress",
        "--session",
        "bench",
        "--listen",
        &endpoint,
        "--zenoh-config",
        cfg.to_str().unwrap_or("learner.json5"),
        "--max-staleness",
        "1000000000",
        "--report-every-s",
        "3600",
        "--no-egress",
    ];
    if compression {
        args.push("--compression");
    }
    let ingress = Proc::spawn(&prefix, &args)?;
    ingress.wait_for("ingress ready", Duration::from_secs(30))?;
    let session = actor_session(&endpoint, dir, compression)?;
    let key = wire::rollout_key("bench", 1);
    let publisher = session
        .declare_publisher(key)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow!("publisher: {e}"))?;
    let end = Instant::now() + Duration::from_secs(15);
    while !publisher
        .matching_status()
        .wait()
        .map_err(|e| anyhow!("matching: {e}"))?
        .matching()
    {
        if Instant::now() > end {
            return Err(anyhow!("the ingress subscription never reached the actor"));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    // What the ingress costs connected but idle (zenoh's runtime, keep-alives, our wake-ups).
    if pace_hz.is_some() {
        let c = ingress.cpu_s();
        std::thread::sleep(Duration::from_secs(2));
        *idle_cpu = (ingress.cpu_s() - c) / 2.0 * 100.0;
    }
    let (cpu0, bytes0) = (ingress.cpu_s(), bytes_received(port));
    let t0 = Instant::now();
    for i in 0..n {
        let (s, p) = &r.pairs[i % r.pairs.len()];
        for b in [s, p] {
            publisher
                .put(b.clone())
                .wait()
                .map_err(|e| anyhow!("put: {e}"))?;
        }
        if let Some(hz) = pace_hz {
            let due = t0 + Duration::from_secs_f64((i + 1) as f64 / hz);
            std::thread::sleep(due.saturating_duration_since(Instant::now()));
        }
    }
    let last = wait_plans(&plans, n, Duration::from_secs(60))?;
    let secs = last.duration_since(t0).as_secs_f64().max(1e-9);
    let cpu = (ingress.cpu_s() - cpu0) / secs * 100.0;
    let wire_bytes = bytes_received(port).saturating_sub(bytes0) as f64 / n as f64;
    drop(publisher);
    let _ = session.close().wait();
    Ok((n as f64 / secs, cpu, wire_bytes))
}

/// The same rollouts through iceoryx2 alone: rollouts/s.
fn local_run(r: &Rollouts, n: usize) -> Result<f64> {
    let prefix = format!("dvbso_{}_local_", std::process::id());
    let (plans, ready) = plan_counter(prefix.clone())?;
    ready.recv_timeout(Duration::from_secs(10))?;
    let bus = bus_at(&prefix, "bench-tx")?;
    let mut sp = bus.publisher(&topics::SCENE)?;
    let mut pp = bus.publisher(&topics::PLAN)?;
    let frames: Vec<(OwnedFrame, OwnedFrame)> = r
        .pairs
        .iter()
        .map(|(s, p)| {
            let s = wire::decode(s, &[&topics::SCENE])
                .map_err(|e| anyhow!("{e:?}"))?
                .0;
            let p = wire::decode(p, &[&topics::PLAN])
                .map_err(|e| anyhow!("{e:?}"))?
                .0;
            Ok((s, p))
        })
        .collect::<Result<_>>()?;
    let t0 = Instant::now();
    for i in 0..n {
        let (s, p) = &frames[i % frames.len()];
        sp.send_raw(s.header(), s.payload())?;
        pp.send_raw(p.header(), p.payload())?;
    }
    let last = wait_plans(&plans, n, Duration::from_secs(60))?;
    Ok(n as f64 / last.duration_since(t0).as_secs_f64().max(1e-9))
}

/// Weights fan-out to `n` actors: latencies in ms (publish on the learner bus → actor bus).
fn fanout(
    n: usize,
    rounds: usize,
    dir: &std::path::Path,
    weights: &[u8],
    first_version: u64,
) -> Result<(Vec<f64>, u64)> {
    let lp = format!("dvbso_{}_fl{n}_", std::process::id());
    let port = free_port()?;
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let cfg = dir.join("learner.json5");
    let ingress = Proc::spawn(
        &lp,
        &[
            "ingress",
            "--session",
            "bench",
            "--listen",
            &endpoint,
            "--zenoh-config",
            cfg.to_str().unwrap_or(""),
            "--report-every-s",
            "3600",
        ],
    )?;
    ingress.wait_for("ingress ready", Duration::from_secs(30))?;
    let acfg = dir.join("actor.json5");
    let (tx, rx) = mpsc::channel::<(usize, u64, f64)>();
    let mut actors = Vec::new();
    for k in 0..n {
        let ap = format!("dvbso_{}_fa{n}_{k}_", std::process::id());
        let id = (k + 1).to_string();
        let a = Proc::spawn(
            &ap,
            &[
                "actor",
                "--session",
                "bench",
                "--connect",
                &endpoint,
                "--actor-id",
                &id,
                "--zenoh-config",
                acfg.to_str().unwrap_or(""),
                "--report-every-s",
                "3600",
            ],
        )?;
        a.wait_for("actor ready", Duration::from_secs(30))?;
        actors.push(a);
        let tx = tx.clone();
        let (rtx, rrx) = mpsc::channel();
        std::thread::spawn(move || -> Result<()> {
            let bus = bus_at(&ap, "bench-weights")?;
            let mut sub = bus.subscriber(&topics::WEIGHTS)?;
            let _ = rtx.send(());
            loop {
                bus.wait_any(&[&sub], Duration::from_millis(100))?;
                while let Some(f) = sub.try_recv()? {
                    let h = f.header();
                    let ms = (now_ns() - h.wall_time_ns) as f64 / 1e6;
                    if tx.send((k, h.weights_version, ms)).is_err() {
                        return Ok(());
                    }
                }
            }
        });
        rrx.recv_timeout(Duration::from_secs(10))?;
    }
    let bus = bus_at(&lp, "bench-learner")?;
    let mut wp = bus.publisher(&topics::WEIGHTS)?;
    let layout = FrameLayout::new(&[diver_bus::TensorSpec::u8(
        schema::weights::SAFETENSORS.name,
        &[weights.len()],
    )])?;
    let mut frame = OwnedFrame::with_layout(&layout);
    frame
        .u8_mut(schema::weights::SAFETENSORS.name)?
        .copy_from_slice(weights);
    let mut version = first_version;
    let mut send = |v: u64| -> Result<()> {
        let mut h = *frame.header();
        h.schema_id = topics::WEIGHTS.schema_id;
        h.weights_version = v;
        h.wall_time_ns = now_ns();
        wp.send_raw(&h, frame.payload())?;
        Ok(())
    };
    // Warm up until every actor's subscription has reached the egress.
    let end = Instant::now() + Duration::from_secs(30);
    let mut seen = vec![false; n];
    while seen.iter().any(|s| !s) {
        if Instant::now() > end {
            return Err(anyhow!("weights never reached all {n} actors"));
        }
        send(version)?;
        version += 1;
        let until = Instant::now() + Duration::from_millis(300);
        while let Ok((k, _, _)) = rx.recv_timeout(until.saturating_duration_since(Instant::now())) {
            seen[k] = true;
        }
    }
    while rx.try_recv().is_ok() {}
    let mut lat = Vec::new();
    for _ in 0..rounds {
        send(version)?;
        let until = Instant::now() + Duration::from_millis(250);
        let mut got = 0;
        while got < n {
            match rx.recv_timeout(until.saturating_duration_since(Instant::now())) {
                Ok((_, v, ms)) if v == version => {
                    lat.push(ms);
                    got += 1;
                }
                Ok(_) => {}
                Err(_) => break,
            }
        }
        version += 1;
        std::thread::sleep(until.saturating_duration_since(Instant::now()));
    }
    drop(actors);
    drop(ingress);
    Ok((lat, version))
}

pub fn run(args: ScaleOutArgs) -> Result<()> {
    let dir = tempfile_dir()?;
    configs(&dir)?;
    let r = make_rollouts(64)?;
    let raw_bytes = r
        .pairs
        .iter()
        .map(|(s, p)| (s.len() + p.len()) as f64)
        .sum::<f64>()
        / r.pairs.len() as f64;
    let local = local_run(&r, args.rollouts)?;
    let mut idle = 0.0;
    let (zrate, zcpu, zbytes) = zenoh_run(&r, &dir, false, None, args.rollouts, &mut idle)?;
    let (crate_rate, ccpu, cbytes) = zenoh_run(&r, &dir, true, None, args.rollouts, &mut idle)?;
    let (_, paced_cpu, _) = zenoh_run(&r, &dir, false, Some(100.0), 300, &mut idle)?;
    let weights =
        std::fs::read("models/padg-il.safetensors").unwrap_or_else(|_| vec![1u8; 1_150_940]);
    let mut fan = serde_json::Map::new();
    let mut version = 1;
    for &n in &args.actors {
        let (mut lat, v) = fanout(n, args.weights_rounds, &dir, &weights, version)?;
        version = v;
        let expected = n * args.weights_rounds;
        let delivered = lat.len();
        let (p50, p99) = super::percentiles(&mut lat);
        fan.insert(
            n.to_string(),
            serde_json::json!({
                "p50_ms": p50, "p99_ms": p99, "delivered": delivered, "expected": expected,
            }),
        );
    }
    let ups = match args.learner_updates_per_s {
        Some(u) => u,
        None => {
            let a = <LearnerCli as clap::Parser>::try_parse_from(["learner", "--updates", "6"])?;
            diver_rewarder::bench(&a.args)?.updates_per_s
        }
    };
    let learner_rps = ups * args.batch as f64;
    let by_learner = (learner_rps / args.actor_rollouts_per_s).floor();
    let by_ingress = (zrate / args.actor_rollouts_per_s).floor();
    let report = serde_json::json!({
        "ingress_rollouts_per_s": zrate,
        "ingress_rollouts_per_s_compressed": crate_rate,
        "local_iceoryx2_rollouts_per_s": local,
        "learner_updates_per_s": ups,
        "learner_rollouts_per_s": learner_rps,
        "batch": args.batch,
        "ingress_over_learner_updates": zrate / ups,
        "ingress_over_learner_rollouts": zrate / learner_rps,
        "frame_bytes_per_rollout": raw_bytes,
        "wire_bytes_per_rollout": zbytes,
        "wire_bytes_per_rollout_compressed": cbytes,
        "ingress_cpu_pct_at_max_rate": zcpu,
        "ingress_cpu_pct_at_max_rate_compressed": ccpu,
        "ingress_cpu_pct_per_100_rollouts_per_s": paced_cpu,
        "ingress_cpu_pct_idle": idle,
        "ingress_cpu_pct_per_100_rollouts_per_s_from_max_rate": zcpu * 100.0 / zrate,
        "weights_bytes": weights.len(),
        "weights_fanout": fan,
        "actor_rollouts_per_s": args.actor_rollouts_per_s,
        "max_actors": by_learner.min(by_ingress),
        "actors_learner_keeps_up_with": learner_rps / args.actor_rollouts_per_s,
        "max_actors_formula": "floor(min(learner_updates_per_s * batch, ingress_rollouts_per_s) / actor_rollouts_per_s)",
        "max_actors_by_learner": by_learner,
        "max_actors_by_ingress": by_ingress,
    });
    let _ = std::fs::remove_dir_all(&dir);
    if args.json {
        println!("{report}");
    } else {
        println!("{}", serde_json::to_string_pretty(&report)?);
    }
    Ok(())
}

#[derive(clap::Parser)]
struct LearnerCli {
    #[command(flatten)]
    args: diver_rewarder::BenchArgs,
}

fn tempfile_dir() -> Result<std::path::PathBuf> {
    let d = std::env::temp_dir().join(format!("diver-bench-scale-out-{}", std::process::id()));
    std::fs::create_dir_all(&d)?;
    Ok(d)
}
