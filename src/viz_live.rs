//! `diver viz`: the running pipeline in Foxglove, live. A node that subscribes to the bus
//! topics the recorder records and serves, over the `foxglove` crate's WebSocket server, the
//! same Foxglove channels the recorder writes into the session file (one SceneUpdate per world
//! with ego, agents, GT and references; the M modes; RawImage per camera; FrameTransforms; the
//! map; reward / metrics / episode plots), derived by the same state machine
//! ([`diver_recorder::derive::VizDeriver`]). Open Foxglove → "Open connection" →
//! `ws://127.0.0.1:8765`, then load `docs/foxglove-layout.json`.
//!
//! Loopback by default (the server has no authentication: expose it with `--host 0.0.0.0` only
//! on a trusted network, or watch remotely over zenoh with `diver monitor`). It runs only when the
//! launch file starts it. Per world, scene and plan frames are forwarded at most `--max-hz`
//! (cameras are the bulk: three RawImages per scene); the rest of the bus is untouched, and a
//! slow viewer only loses its own oldest messages (the server's per-client queue).

use std::collections::HashMap;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context as _, Result, anyhow};
use diver_bus::{Bus, BusError, Subscriber, TopicSpec, topics};
use diver_recorder::derive::VizDeriver;
use diver_recorder::viz::{self, VizKind, VizMessage};
use foxglove::{ChannelBuilder, PartialMetadata, RawChannel};

#[derive(clap::Args)]
pub struct VizArgs {
    /// Address to listen on (loopback unless you mean to share the view).
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// TCP port (Foxglove's default is 8765; 0 picks a free one and logs it).
    #[arg(long, default_value_t = 8765)]
    port: u16,
    /// Most scene / plan frames per second forwarded per world (0 = all).
    #[arg(long, default_value_t = 10.0)]
    max_hz: f64,
    /// How often lanes, camera transforms and the map are sent again (for late viewers).
    #[arg(long, default_value = "1s", value_parser = humantime::parse_duration)]
    period: Duration,
    /// Per-client queue (messages) before the oldest are dropped for a slow viewer.
    #[arg(long, default_value_t = 1024)]
    backlog: usize,
}

/// Topics whose frames the view shows.
const VIEWED: [&TopicSpec; 6] = [
    &topics::SCENE,
    &topics::PLAN,
    &topics::MAP,
    &topics::REWARDS,
    &topics::METRICS,
    &topics::EPISODE,
];

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// The server's channels, created on first use (a world's channels appear with its first scene).
struct Channels {
    ctx: Arc<foxglove::Context>,
    open: HashMap<(String, VizKind), Arc<RawChannel>>,
}

impl Channels {
    fn log(&mut self, msg: &VizMessage, log_time: u64) -> Result<()> {
        let key = (msg.topic.clone(), msg.kind);
        let channel = match self.open.get(&key) {
            Some(c) => c,
            None => {
                let c = ChannelBuilder::new(&msg.topic)
                    .message_encoding(viz::encoding(msg.kind))
                    .schema(viz::schema(msg.kind))
                    .context(&self.ctx)
                    .build_raw()
                    .map_err(|e| anyhow!("foxglove channel {}: {e}", msg.topic))?;
                self.open.entry(key).or_insert(c)
            }
        };
        channel.log_with_meta(&msg.data, PartialMetadata::with_log_time(log_time));
        Ok(())
    }
}

/// Per (topic, world) rate limit of the heavy per-world streams.
struct Limiter {
    min_period: Option<Duration>,
    last: HashMap<(&'static str, u64), Instant>,
    skipped: u64,
}

impl Limiter {
    fn admit(&mut self, spec: &TopicSpec, world: u64) -> bool {
        let per_world = spec.name == topics::SCENE.name || spec.name == topics::PLAN.name;
        let Some(p) = self.min_period.filter(|_| per_world) else {
            return true;
        };
        let now = Instant::now();
        match self.last.get(&(spec.name, world)) {
            Some(t) if now.duration_since(*t) < p => {
                self.skipped += 1;
                false
            }
            _ => {
                self.last.insert((spec.name, world), now);
                true
            }
        }
    }
}

pub fn run(args: VizArgs) -> Result<()> {
    let bus = Bus::new("viz")?;
    let mut subs: Vec<(&'static TopicSpec, Subscriber)> = Vec::new();
    for spec in VIEWED {
        subs.push((spec, bus.subscriber(spec)?));
    }
    let ctx = foxglove::Context::new();
    let server = foxglove::WebSocketServer::new()
        .name("diver")
        .bind(args.host.clone(), args.port)
        .message_backlog_size(args.backlog)
        .context(&ctx)
        .start_blocking()
        .with_context(|| format!("cannot serve Foxglove on {}:{}", args.host, args.port))?;
    let port = server.port();
    tracing::info!(host = %args.host, port, "foxglove server listening on ws://{}:{port}", args.host);
    bus.ready()?;
    let mut channels = Channels {
        ctx,
        open: HashMap::new(),
    };
    let mut limiter = Limiter {
        min_period: (args.max_hz > 0.0).then(|| Duration::from_secs_f64(1.0 / args.max_hz)),
        last: HashMap::new(),
        skipped: 0,
    };
    let mut deriver = VizDeriver::new(args.period);
    let mut forwarded = 0u64;
    let mut next_report = Instant::now() + Duration::from_secs(10);
    loop {
        let refs: Vec<&Subscriber> = subs.iter().map(|(_, s)| s).collect();
        match bus.wait_any(&refs, Duration::from_millis(200)) {
            Ok(_) => {}
            Err(BusError::TerminationRequested) => break,
            Err(e) => return Err(e.into()),
        }
        for (spec, sub) in &mut subs {
            loop {
                let frame = match sub.try_recv() {
                    Ok(Some(f)) => f,
                    Ok(None) => break,
                    Err(e) if e.is_frame_error() => {
                        tracing::warn!(topic = spec.name, "dropping bad frame: {e}");
                        continue;
                    }
                    Err(e) => return Err(e.into()),
                };
                if !limiter.admit(spec, frame.header().frame_id) {
                    continue;
                }
                let now = now_ns();
                for msg in deriver.frame(spec, &frame.view(), now) {
                    channels.log(&msg, now)?;
                    forwarded += 1;
                }
            }
        }
        let now = now_ns();
        for msg in deriver.tick(now) {
            channels.log(&msg, now)?;
        }
        if Instant::now() >= next_report {
            next_report = Instant::now() + Duration::from_secs(10);
            tracing::info!(
                clients = server.client_count(),
                channels = channels.open.len(),
                forwarded,
                skipped = limiter.skipped,
                "viz"
            );
        }
    }
    server.stop().wait_blocking();
    Ok(())
}
