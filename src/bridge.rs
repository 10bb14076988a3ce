//! `diver bridge`: mirrors chosen bus topics to zenoh keys `diver/<topic>` (rate-limited per
//! topic) and the live bus nodes as liveliness tokens `diver/@nodes/<name>`. Read-only by
//! construction: the bridge declares no zenoh subscriber, so nothing remote reaches the bus.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow};
use diver_bus::{Bus, BusError, topics};
use zenoh::Wait;
use zenoh::bytes::Encoding;

use crate::wire::{self, WireMeta};

#[derive(clap::Args)]
pub struct BridgeArgs {
    /// zenoh endpoint to listen on (monitors connect here).
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    pub endpoint: String,
    /// Topic to mirror as NAME or NAME=MAX_HZ (repeatable; default: every pipeline topic, 10 Hz).
    #[arg(long = "topic")]
    pub topics: Vec<String>,
}

struct Mirror {
    name: &'static str,
    sub: diver_bus::Subscriber,
    publisher: zenoh::pubsub::Publisher<'static>,
    min_period: Option<Duration>,
    last_sent: Option<Instant>,
    skipped: u64,
}

fn parse_topic(s: &str) -> Result<(&'static diver_bus::TopicSpec, f64)> {
    let (name, hz) = match s.split_once('=') {
        Some((n, h)) => (
            n,
            h.parse::<f64>()
                .map_err(|_| anyhow!("bad rate in --topic {s}"))?,
        ),
        None => (s, 10.0),
    };
    Ok((topics::by_name(name)?, hz))
}

pub fn run(args: BridgeArgs) -> Result<()> {
    let wanted: Vec<(&'static diver_bus::TopicSpec, f64)> = if args.topics.is_empty() {
        topics::pipeline().map(|t| (t, 10.0)).collect()
    } else {
        args.topics
            .iter()
            .map(|s| parse_topic(s))
            .collect::<Result<_>>()?
    };
    let bus = Bus::new("bridge")?;
    let session = zenoh::open(wire::zenoh_config(&[&args.endpoint], &[])?)
        .wait()
        .map_err(|e| anyhow!("zenoh open on {}: {e}", args.endpoint))?;
    let mut mirrors = Vec::new();
    for (spec, hz) in wanted {
        let sub = bus.subscriber(spec)?;
        let publisher = session
            .declare_publisher(format!("diver/{}", spec.name))
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .wait()
            .map_err(|e| anyhow!("zenoh publisher {}: {e}", spec.name))?;
        mirrors.push(Mirror {
            name: spec.name,
            sub,
            publisher,
            min_period: (hz > 0.0).then(|| Duration::from_secs_f64(1.0 / hz)),
            last_sent: None,
            skipped: 0,
        });
    }
    tracing::info!(endpoint = %args.endpoint, topics = mirrors.len(), "bridge listening");
    bus.ready()?;
    let mut tokens: HashMap<String, zenoh::liveliness::LivelinessToken> = HashMap::new();
    let mut next_liveliness = Instant::now();
    let mut forwarded = 0u64;
    loop {
        if Instant::now() >= next_liveliness {
            sync_liveliness(&bus, &session, &mut tokens)?;
            next_liveliness = Instant::now() + Duration::from_secs(1);
        }
        let subs: Vec<&diver_bus::Subscriber> = mirrors.iter().map(|m| &m.sub).collect();
        let wait = next_liveliness.saturating_duration_since(Instant::now());
        match bus.wait_any(&subs, wait) {
            Ok(_) => {}
            Err(BusError::TerminationRequested) => break,
            Err(e) => return Err(e.into()),
        }
        for m in &mut mirrors {
            loop {
                let frame = match m.sub.try_recv() {
                    Ok(Some(f)) => f,
                    Ok(None) => break,
                    Err(e) if e.is_frame_error() => {
                        tracing::warn!(topic = m.name, "dropping bad frame: {e}");
                        continue;
                    }
                    Err(e) => return Err(e.into()),
                };
                let now = Instant::now();
                if let (Some(p), Some(last)) = (m.min_period, m.last_sent)
                    && now.duration_since(last) < p
                {
                    m.skipped += 1;
                    continue;
                }
                let h = frame.header();
                let meta = WireMeta {
                    topic: m.name.to_string(),
                    contract: h.contract_version,
                    schema_id: h.schema_id,
                    seq: h.sequence,
                    sim_time_ns: h.sim_time_ns,
                    wall_time_ns: h.wall_time_ns,
                    frame_id: h.frame_id,
                    weights_version: h.weights_version,
                    skipped: m.skipped,
                };
                let (bytes, json) = wire::encode(&frame.view(), &meta)?;
                let encoding = if json {
                    Encoding::APPLICATION_JSON.with_schema(wire::schema_json(m.name))
                } else {
                    Encoding::APPLICATION_OCTET_STREAM.with_schema(wire::schema_safetensors(m.name))
                };
                m.publisher
                    .put(bytes)
                    .encoding(encoding)
                    .attachment(serde_json::to_vec(&meta)?)
                    .wait()
                    .map_err(|e| anyhow!("zenoh put {}: {e}", m.name))?;
                m.last_sent = Some(now);
                m.skipped = 0;
                forwarded += 1;
            }
        }
        if bus.should_stop() {
            break;
        }
    }
    tracing::info!(forwarded, "bridge stopped");
    drop(tokens);
    session
        .close()
        .wait()
        .map_err(|e| anyhow!("zenoh close: {e}"))
        .context("closing")?;
    Ok(())
}

/// One liveliness token per live bus node.
fn sync_liveliness(
    bus: &Bus,
    session: &zenoh::Session,
    tokens: &mut HashMap<String, zenoh::liveliness::LivelinessToken>,
) -> Result<()> {
    let alive = bus.alive_nodes();
    tokens.retain(|name, _| alive.contains(name));
    for name in alive {
        if tokens.contains_key(&name) || name.is_empty() || name.contains(['*', '$', '#', '?']) {
            continue;
        }
        let token = session
            .liveliness()
            .declare_token(format!("diver/@nodes/{name}"))
            .wait()
            .map_err(|e| anyhow!("liveliness token {name}: {e}"))?;
        tokens.insert(name, token);
    }
    Ok(())
}
