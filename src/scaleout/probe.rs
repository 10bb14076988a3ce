//! `diver scale-probe` (hidden): a stand-in for a foreign peer in the security tests and
//! `examples/multihost/run.sh`. It listens on the weights key, optionally puts junk on a rollout
//! key and forged weights on the weights key, and prints what it received as one JSON line.

use std::time::{Duration, Instant};

use anyhow::{Result, anyhow};
use diver_bus::{FrameLayout, OwnedFrame, TensorSpec, TensorsMut, schema, topics};
use zenoh::Wait;

use super::wire;
use super::zconf::ZenohArgs;

#[derive(clap::Args, Debug, Clone)]
pub struct ProbeArgs {
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// Actor id used for the junk rollouts.
    #[arg(long, default_value_t = 99)]
    pub actor_id: u32,
    /// Seconds to stay connected.
    #[arg(long, default_value_t = 3.0)]
    pub seconds: f64,
    /// Junk samples to put on the rollout key (bad tables, NaN, truncated, wrong topic).
    #[arg(long, default_value_t = 0)]
    pub junk: u64,
    /// Forged weights frames (version 1 000 000) to put on the weights key.
    #[arg(long, default_value_t = 0)]
    pub forge_weights: u64,
}

#[derive(serde::Serialize)]
struct Report {
    weights_received: u64,
    junk_put: u64,
    forged_put: u64,
}

fn junk(i: u64, actor: u32) -> Vec<u8> {
    let layout = match FrameLayout::new(&[TensorSpec::f32(schema::scene::EGO.name, &[8])]) {
        Ok(l) => l,
        Err(_) => return vec![0; 16],
    };
    let mut f = OwnedFrame::with_layout(&layout);
    if let Ok(ego) = f.f32_mut(schema::scene::EGO.name) {
        ego.fill(f32::NAN);
    }
    let h = f.header_mut();
    h.schema_id = topics::SCENE.schema_id;
    h.frame_id = wire::tag_frame_id(0, actor);
    h.sequence = i;
    let mut bytes = wire::encode(f.header(), f.payload());
    match i % 3 {
        // NaN values.
        0 => bytes,
        // Truncated.
        1 => {
            bytes.truncate(bytes.len() / 2);
            bytes
        }
        // A tensor table pointing past the payload.
        _ => {
            let mut h = *f.header();
            h.tensors[0].len = 1 << 30;
            wire::encode(&h, f.payload())
        }
    }
}

fn forged() -> Vec<u8> {
    let mut f = match FrameLayout::new(&[TensorSpec::u8(schema::weights::SAFETENSORS.name, &[64])])
    {
        Ok(l) => OwnedFrame::with_layout(&l),
        Err(_) => return Vec::new(),
    };
    let h = f.header_mut();
    h.schema_id = topics::WEIGHTS.schema_id;
    h.weights_version = 1_000_000;
    wire::encode(f.header(), f.payload())
}

pub fn run(args: ProbeArgs) -> Result<()> {
    let session = args.zenoh.open()?;
    let sub = session
        .declare_subscriber(wire::weights_key(&args.zenoh.session))
        .wait()
        .map_err(|e| anyhow!("zenoh subscriber: {e}"))?;
    let end = Instant::now() + Duration::from_secs_f64(args.seconds.max(0.1));
    // Give the connection a moment before putting (a put before it is up goes nowhere).
    std::thread::sleep(Duration::from_millis(500));
    let key = wire::rollout_key(&args.zenoh.session, args.actor_id);
    let mut report = Report {
        weights_received: 0,
        junk_put: 0,
        forged_put: 0,
    };
    for i in 0..args.junk {
        session
            .put(&key, junk(i, args.actor_id))
            .wait()
            .map_err(|e| anyhow!("put: {e}"))?;
        report.junk_put += 1;
    }
    for _ in 0..args.forge_weights {
        session
            .put(wire::weights_key(&args.zenoh.session), forged())
            // Not to our own subscriber: only what comes from the network counts.
            .allowed_destination(zenoh::sample::Locality::Remote)
            .wait()
            .map_err(|e| anyhow!("put: {e}"))?;
        report.forged_put += 1;
    }
    while Instant::now() < end {
        let left = end.saturating_duration_since(Instant::now());
        if let Ok(Some(_)) = sub.recv_timeout(left.min(Duration::from_millis(200))) {
            report.weights_received += 1;
        }
    }
    println!("{}", serde_json::to_string(&report)?);
    session
        .close()
        .wait()
        .map_err(|e| anyhow!("zenoh close: {e}"))?;
    Ok(())
}
