//! `diver actor`: the zenoh side of an actor host (perception + planner run as usual on the
//! host's own bus). Every local `scene` and `plan` frame goes to `diver/<session>/rollout/<id>`
//! with the actor id in the upper half of `frame_id`; every weights frame from
//! `diver/<session>/weights` that is valid and newer than the last one goes onto the local
//! `weights` topic, where the planner swaps it in between frames (and refuses it again if its
//! tensors do not match the model: two independent checks).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow};
use diver_bus::{Bus, BusError, topics};
use zenoh::Wait;

use super::wire;
use super::zconf::ZenohArgs;

#[derive(clap::Args, Debug, Clone)]
pub struct ActorArgs {
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// This actor's id (1, 2, ...): the last key chunk and the upper 32 bits of each frame_id.
    #[arg(long)]
    pub actor_id: u32,
    /// Seconds between two stats lines in the log.
    #[arg(long, default_value_t = 5.0)]
    pub report_every_s: f64,
}

/// Counters of the weights side.
#[derive(Debug, Default, Clone, Copy, serde::Serialize)]
struct WeightsStats {
    republished: u64,
    refused_invalid: u64,
    refused_not_newer: u64,
    latest: u64,
}

pub fn run(args: ActorArgs) -> Result<()> {
    if args.actor_id == 0 {
        return Err(anyhow!(
            "--actor-id must be ≥ 1 (0 is the learner host's own frames)"
        ));
    }
    let session = args.zenoh.open()?;
    let stop = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let weights = {
        let session = session.clone();
        let key = wire::weights_key(&args.zenoh.session);
        let stop = Arc::clone(&stop);
        std::thread::Builder::new()
            .name("actor-weights".into())
            .spawn(move || {
                let r = weights_loop(&session, &key, &stop, ready_tx);
                stop.store(true, Ordering::SeqCst);
                r
            })
            .context("spawning the weights thread")?
    };
    if ready_rx.recv_timeout(Duration::from_secs(30)).is_err() {
        stop.store(true, Ordering::SeqCst);
        return match weights.join() {
            Ok(Err(e)) => Err(e.context("weights thread failed to start")),
            _ => Err(anyhow!("weights thread failed to start")),
        };
    }
    let r = rollout_loop(&args, &session, &stop);
    stop.store(true, Ordering::SeqCst);
    let w = weights
        .join()
        .map_err(|_| anyhow!("weights thread panicked"))?;
    session
        .close()
        .wait()
        .map_err(|e| anyhow!("zenoh close: {e}"))?;
    r.and(w)
}

/// Local scene/plan/episode frames → zenoh. Episode outcomes travel too: a learner with r_CL
/// holds each rollout until its episode's outcome, and the learner host records them.
fn rollout_loop(args: &ActorArgs, session: &zenoh::Session, stop: &AtomicBool) -> Result<()> {
    let bus = Bus::new("actor")?;
    let mut scenes = bus.subscriber(&topics::SCENE)?;
    let mut plans = bus.subscriber(&topics::PLAN)?;
    let mut episodes = bus.subscriber(&topics::EPISODE)?;
    let key = wire::rollout_key(&args.zenoh.session, args.actor_id);
    // Block, not Drop: a rollout is training data; zenoh's queue absorbs bursts and a learner
    // that cannot keep up drops the oldest rollouts itself (counted in its ingest stats).
    let publisher = session
        .declare_publisher(key.clone())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow!("zenoh publisher {key}: {e}"))?;
    let att_scene = wire::attachment(args.actor_id, "scene")?;
    let att_plan = wire::attachment(args.actor_id, "plan")?;
    let att_episode = wire::attachment(args.actor_id, "episode")?;
    bus.ready()?;
    tracing::info!(actor = args.actor_id, %key, connect = ?args.zenoh.connect, "actor ready");
    let (mut n_scene, mut n_plan, mut n_episode, mut bytes) = (0u64, 0u64, 0u64, 0u64);
    let every = Duration::from_secs_f64(args.report_every_s.max(0.1));
    let mut next_report = Instant::now() + every;
    while !stop.load(Ordering::SeqCst) && !bus.should_stop() {
        match bus.wait_any(&[&scenes, &plans, &episodes], Duration::from_millis(200)) {
            Ok(_) => {}
            Err(BusError::TerminationRequested) => break,
            Err(e) => return Err(e.into()),
        }
        // In this order: a plan after its scene, an episode's outcome after its last plan
        // (the ingress and the learner rely on both, as on one host).
        for (sub, att, count) in [
            (&mut scenes, &att_scene, &mut n_scene),
            (&mut plans, &att_plan, &mut n_plan),
            (&mut episodes, &att_episode, &mut n_episode),
        ] {
            loop {
                let frame = match sub.try_recv() {
                    Ok(Some(f)) => f,
                    Ok(None) => break,
                    Err(e) if e.is_frame_error() => {
                        tracing::warn!("dropping bad local frame: {e}");
                        continue;
                    }
                    Err(e) => return Err(e.into()),
                };
                let mut header = *frame.header();
                header.frame_id = wire::tag_frame_id(header.frame_id, args.actor_id);
                let buf = wire::encode(&header, frame.payload_bytes());
                bytes += buf.len() as u64;
                publisher
                    .put(buf)
                    .attachment(att.clone())
                    .wait()
                    .map_err(|e| anyhow!("zenoh put {key}: {e}"))?;
                *count += 1;
            }
        }
        if Instant::now() >= next_report {
            next_report += every;
            tracing::info!(
                actor = args.actor_id,
                scenes = n_scene,
                plans = n_plan,
                episodes = n_episode,
                bytes,
                "actor stats"
            );
        }
    }
    tracing::info!(
        actor = args.actor_id,
        scenes = n_scene,
        plans = n_plan,
        episodes = n_episode,
        bytes,
        "actor stopped"
    );
    Ok(())
}

/// zenoh weights → local bus, only valid frames with a newer version.
fn weights_loop(
    session: &zenoh::Session,
    key: &str,
    stop: &AtomicBool,
    ready: std::sync::mpsc::Sender<()>,
) -> Result<()> {
    let bus = Bus::new("actor-weights")?;
    let mut publisher = bus.publisher(&topics::WEIGHTS)?;
    let sub = session
        .declare_subscriber(key)
        .wait()
        .map_err(|e| anyhow!("zenoh subscriber {key}: {e}"))?;
    let _ = ready.send(());
    let mut stats = WeightsStats::default();
    while !stop.load(Ordering::SeqCst) && !bus.should_stop() {
        let sample = match sub.recv_timeout(Duration::from_millis(200)) {
            Ok(Some(s)) => s,
            Ok(None) => continue,
            Err(e) => return Err(anyhow!("zenoh weights subscriber: {e}")),
        };
        let bytes = wire::sample_bytes(&sample);
        let frame = match wire::decode(&bytes, &[&topics::WEIGHTS]) {
            Ok((f, _)) => f,
            Err(why) => {
                stats.refused_invalid += 1;
                tracing::warn!(?why, "refused weights from zenoh: invalid frame");
                continue;
            }
        };
        let version = frame.header().weights_version;
        if version <= stats.latest {
            stats.refused_not_newer += 1;
            tracing::warn!(
                version,
                latest = stats.latest,
                "refused weights from zenoh: version not newer"
            );
            continue;
        }
        publisher.send_raw(frame.header(), frame.payload())?;
        stats.latest = version;
        stats.republished += 1;
        tracing::info!(
            version,
            bytes = bytes.len(),
            "weights from learner republished on the local bus"
        );
    }
    tracing::info!(stats = ?stats, "actor weights stopped");
    Ok(())
}
