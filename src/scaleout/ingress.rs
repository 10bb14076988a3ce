//! `diver ingress`: the learner host's door for remote rollouts, and its weights egress.
//!
//! Rollouts from `diver/<session>/rollout/*` are validated with the bus contract (a bad sample is
//! counted by reason and dropped), paired per actor (a plan with the scene it answers), checked
//! for staleness against the newest weights this host published (plans made with weights more
//! than `--max-staleness` versions behind are dropped and counted, their scene with them) and
//! republished onto the local `scene` and `plan` topics, byte for byte, so the rewarder and the
//! recorder take remote rollouts through the path they already read. Episode outcomes
//! (`episode`) are republished as they come, after the plans before them: r_CL credits the
//! rollouts that wait for them, and the recorder keeps them. A second thread sends each
//! local `weights` frame to `diver/<session>/weights`, and re-sends the newest when an actor is
//! first heard from (zenoh puts have no history; a late joiner would otherwise wait a period).

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow};
use diver_bus::{Bus, BusError, OwnedFrame, topics};
use serde::Serialize;
use zenoh::Wait;

use super::wire::{self, Refusal};
use super::zconf::ZenohArgs;

#[derive(clap::Args, Debug, Clone)]
pub struct IngressArgs {
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// Drop rollouts planned with weights more than this many versions behind the newest.
    #[arg(long, default_value_t = 8)]
    pub max_staleness: u64,
    /// Scenes kept waiting for their plan (all actors together).
    #[arg(long, default_value_t = 256)]
    pub max_pending: usize,
    /// Seconds between two stats lines in the log.
    #[arg(long, default_value_t = 5.0)]
    pub report_every_s: f64,
    /// Do not run the weights egress (another node publishes the weights key).
    #[arg(long)]
    pub no_egress: bool,
}

/// Per-actor counters (the staleness report).
#[derive(Debug, Default, Clone, Serialize)]
pub struct ActorStats {
    pub scenes: u64,
    pub plans: u64,
    /// Episode outcomes republished onto the local bus.
    pub episodes: u64,
    /// Rollouts (scene + plan) republished onto the local bus.
    pub rollouts: u64,
    pub stale_dropped: u64,
    pub unpaired: u64,
    pub rejected: u64,
    pub bytes: u64,
    /// Versions behind at the last rollout, the most seen, the mean.
    pub staleness_last: u64,
    pub staleness_max: u64,
    pub staleness_mean: f64,
}

/// Everything the ingress counts.
#[derive(Debug, Default, Clone, Serialize)]
pub struct IngressStats {
    pub rollouts: u64,
    pub episodes: u64,
    pub rejected: u64,
    pub stale_dropped: u64,
    pub unpaired: u64,
    pub refused: BTreeMap<String, u64>,
    pub latest_weights: u64,
    pub weights_sent: u64,
    pub actors: BTreeMap<u32, ActorStats>,
}

/// Pairing and staleness, independent of the transports (unit tested below).
pub struct Door {
    max_staleness: u64,
    max_pending: usize,
    pending: HashMap<(u64, u64), OwnedFrame>,
    order: VecDeque<(u64, u64)>,
    pub stats: IngressStats,
}

/// What to do with a received sample.
pub enum Verdict {
    /// Keep waiting (a scene was stored).
    Held,
    /// Publish this scene then this plan.
    Publish(Box<(OwnedFrame, OwnedFrame)>),
    /// Publish this episode outcome.
    Outcome(Box<OwnedFrame>),
    /// Counted and dropped.
    Dropped,
}

impl Door {
    pub fn new(max_staleness: u64, max_pending: usize) -> Self {
        Door {
            max_staleness,
            max_pending: max_pending.max(1),
            pending: HashMap::new(),
            order: VecDeque::new(),
            stats: IngressStats::default(),
        }
    }

    fn refuse(&mut self, actor: Option<u32>, why: Refusal) -> Verdict {
        self.stats.rejected += 1;
        *self
            .stats
            .refused
            .entry(format!("{why:?}").to_lowercase())
            .or_default() += 1;
        if let Some(a) = actor {
            self.stats.actors.entry(a).or_default().rejected += 1;
        }
        Verdict::Dropped
    }

    /// One sample from `key` with the learner's newest weights version `latest` (0: none yet).
    pub fn receive(&mut self, key: &str, bytes: &[u8], latest: u64) -> Verdict {
        self.stats.latest_weights = latest;
        let Some(actor) = wire::actor_of_key(key).filter(|a| *a > 0) else {
            return self.refuse(None, Refusal::ActorMismatch);
        };
        let allowed = [&topics::SCENE, &topics::PLAN, &topics::EPISODE];
        let (frame, spec) = match wire::decode(bytes, &allowed) {
            Ok(x) => x,
            Err(why) => return self.refuse(Some(actor), why),
        };
        let h = *frame.header();
        if wire::actor_of_frame_id(h.frame_id) != actor {
            return self.refuse(Some(actor), Refusal::ActorMismatch);
        }
        let a = self.stats.actors.entry(actor).or_default();
        a.bytes += bytes.len() as u64;
        if spec.name == topics::EPISODE.name {
            // No weights made it: an outcome is never stale, and it pairs in the learner.
            a.episodes += 1;
            self.stats.episodes += 1;
            return Verdict::Outcome(Box::new(frame));
        }
        if spec.name == topics::SCENE.name {
            a.scenes += 1;
            let k = (h.frame_id, h.sequence);
            if self.pending.insert(k, frame).is_none() {
                self.order.push_back(k);
            }
            while self.pending.len() > self.max_pending {
                match self.order.pop_front() {
                    Some(old) => {
                        self.pending.remove(&old);
                    }
                    None => break,
                }
            }
            return Verdict::Held;
        }
        a.plans += 1;
        let Some(scene) = self.pending.remove(&(h.frame_id, h.reply_to)) else {
            a.unpaired += 1;
            self.stats.unpaired += 1;
            return Verdict::Dropped;
        };
        let staleness = latest.saturating_sub(h.weights_version);
        if staleness > self.max_staleness {
            a.stale_dropped += 1;
            self.stats.stale_dropped += 1;
            return Verdict::Dropped;
        }
        a.staleness_mean =
            (a.staleness_mean * a.rollouts as f64 + staleness as f64) / (a.rollouts + 1) as f64;
        a.rollouts += 1;
        a.staleness_last = staleness;
        a.staleness_max = a.staleness_max.max(staleness);
        self.stats.rollouts += 1;
        Verdict::Publish(Box::new((scene, frame)))
    }

    /// Drops pending keys whose scene was taken (keeps `order` from growing without bound).
    fn compact(&mut self) {
        if self.order.len() > 2 * self.max_pending {
            let pending = &self.pending;
            self.order.retain(|k| pending.contains_key(k));
        }
    }
}

/// Shared between the rollout loop and the egress thread.
struct Egress {
    latest: AtomicU64,
    sent: AtomicU64,
    resend: AtomicBool,
    stop: AtomicBool,
}

pub fn run(args: IngressArgs) -> Result<()> {
    let session = args.zenoh.open()?;
    let shared = Arc::new(Egress {
        latest: AtomicU64::new(0),
        sent: AtomicU64::new(0),
        resend: AtomicBool::new(false),
        stop: AtomicBool::new(false),
    });
    let egress = if args.no_egress {
        None
    } else {
        let session = session.clone();
        let key = wire::weights_key(&args.zenoh.session);
        let mine = Arc::clone(&shared);
        let (tx, rx) = std::sync::mpsc::channel();
        let h = std::thread::Builder::new()
            .name("weights-egress".into())
            .spawn(move || {
                let r = egress_loop(&session, &key, &mine, tx);
                mine.stop.store(true, Ordering::SeqCst);
                r
            })
            .context("spawning the weights egress")?;
        if rx.recv_timeout(Duration::from_secs(30)).is_err() {
            shared.stop.store(true, Ordering::SeqCst);
            return match h.join() {
                Ok(Err(e)) => Err(e.context("weights egress failed to start")),
                _ => Err(anyhow!("weights egress failed to start")),
            };
        }
        Some(h)
    };
    let r = rollout_loop(&args, &session, &shared);
    shared.stop.store(true, Ordering::SeqCst);
    let e = match egress {
        Some(h) => h.join().map_err(|_| anyhow!("weights egress panicked"))?,
        None => Ok(()),
    };
    session
        .close()
        .wait()
        .map_err(|e| anyhow!("zenoh close: {e}"))?;
    r.and(e)
}

fn rollout_loop(args: &IngressArgs, session: &zenoh::Session, shared: &Egress) -> Result<()> {
    let bus = Bus::new("ingress")?;
    let mut scene_pub = bus.publisher(&topics::SCENE)?;
    let mut plan_pub = bus.publisher(&topics::PLAN)?;
    let mut episode_pub = bus.publisher(&topics::EPISODE)?;
    let keys = wire::rollout_keys(&args.zenoh.session);
    let sub = session
        .declare_subscriber(keys.clone())
        .wait()
        .map_err(|e| anyhow!("zenoh subscriber {keys}: {e}"))?;
    bus.ready()?;
    tracing::info!(%keys, listen = ?args.zenoh.listen, max_staleness = args.max_staleness, "ingress ready");
    let mut door = Door::new(args.max_staleness, args.max_pending);
    let every = Duration::from_secs_f64(args.report_every_s.max(0.1));
    let mut next_report = Instant::now() + every;
    let started = Instant::now();
    while !shared.stop.load(Ordering::SeqCst) && !bus.should_stop() {
        match sub.recv_timeout(Duration::from_millis(200)) {
            Ok(Some(sample)) => {
                let known = door.stats.actors.len();
                let bytes = wire::sample_bytes(&sample);
                let latest = shared.latest.load(Ordering::SeqCst);
                let verdict = door.receive(sample.key_expr().as_str(), &bytes, latest);
                if door.stats.actors.len() > known {
                    if let Some(a) = wire::actor_of_key(sample.key_expr().as_str()) {
                        tracing::info!(actor = a, "first frame from actor");
                    }
                    shared.resend.store(true, Ordering::SeqCst);
                }
                match verdict {
                    Verdict::Publish(pair) => {
                        let (scene, plan) = *pair;
                        publish(&mut scene_pub, &scene)?;
                        publish(&mut plan_pub, &plan)?;
                    }
                    Verdict::Outcome(episode) => publish(&mut episode_pub, &episode)?,
                    Verdict::Held | Verdict::Dropped => {}
                }
                door.compact();
            }
            Ok(None) => {}
            Err(e) => return Err(anyhow!("zenoh rollout subscriber: {e}")),
        }
        if Instant::now() >= next_report {
            next_report += every;
            door.stats.weights_sent = shared.sent.load(Ordering::SeqCst);
            report(&door.stats, started, "ingress stats");
        }
    }
    door.stats.weights_sent = shared.sent.load(Ordering::SeqCst);
    report(&door.stats, started, "ingress stopped");
    Ok(())
}

fn publish(p: &mut diver_bus::Publisher, f: &OwnedFrame) -> Result<()> {
    match p.send_raw(f.header(), f.payload()) {
        Ok(()) => Ok(()),
        // A frame the contract refuses never reaches here (decoded above); anything else is
        // the local bus failing, which ends the node (the launcher restarts it).
        Err(e) => Err(anyhow::Error::from(e).context(format!("republish {}", p.spec().name))),
    }
}

fn report(stats: &IngressStats, started: Instant, what: &str) {
    let secs = started.elapsed().as_secs_f64().max(1e-9);
    let json = serde_json::to_string(stats).unwrap_or_default();
    tracing::info!(
        rollouts = stats.rollouts,
        rejected = stats.rejected,
        stale_dropped = stats.stale_dropped,
        actors = stats.actors.len(),
        rollouts_per_s = stats.rollouts as f64 / secs,
        stats = %json,
        "{what}"
    );
}

/// Local `weights` → zenoh; re-sends the newest when asked (a new actor appeared).
fn egress_loop(
    session: &zenoh::Session,
    key: &str,
    shared: &Egress,
    ready: std::sync::mpsc::Sender<()>,
) -> Result<()> {
    let bus = Bus::new("egress")?;
    let mut sub = bus.subscriber(&topics::WEIGHTS)?;
    let publisher = session
        .declare_publisher(key.to_string())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow!("zenoh publisher {key}: {e}"))?;
    let _ = ready.send(());
    let last: Mutex<Option<Vec<u8>>> = Mutex::new(None);
    let put = |buf: Vec<u8>| -> Result<()> {
        publisher
            .put(buf)
            .wait()
            .map_err(|e| anyhow!("zenoh put {key}: {e}"))?;
        shared.sent.fetch_add(1, Ordering::SeqCst);
        Ok(())
    };
    while !shared.stop.load(Ordering::SeqCst) && !bus.should_stop() {
        match bus.wait_any(&[&sub], Duration::from_millis(100)) {
            Ok(_) => {}
            Err(BusError::TerminationRequested) => break,
            Err(e) => return Err(e.into()),
        }
        loop {
            let frame = match sub.try_recv() {
                Ok(Some(f)) => f,
                Ok(None) => break,
                Err(e) if e.is_frame_error() => {
                    tracing::warn!("dropping bad local weights frame: {e}");
                    continue;
                }
                Err(e) => return Err(e.into()),
            };
            let version = frame.header().weights_version;
            let buf = wire::encode(frame.header(), frame.payload_bytes());
            put(buf.clone())?;
            shared.latest.store(version, Ordering::SeqCst);
            tracing::info!(version, bytes = buf.len(), "weights egressed");
            if let Ok(mut l) = last.lock() {
                *l = Some(buf);
            }
        }
        if shared.resend.swap(false, Ordering::SeqCst) {
            let again = last.lock().ok().and_then(|l| l.clone());
            if let Some(buf) = again {
                put(buf)?;
                tracing::info!(
                    version = shared.latest.load(Ordering::SeqCst),
                    "weights re-sent for a new actor"
                );
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use diver_bus::{FrameLayout, TensorSpec, TensorsMut};

    fn frame(schema: u32, actor: u32, seq: u64, reply_to: u64, version: u64) -> Vec<u8> {
        let layout = FrameLayout::new(&[TensorSpec::f32("x", &[4])]).unwrap();
        let mut f = OwnedFrame::with_layout(&layout);
        f.f32_mut("x").unwrap().copy_from_slice(&[0.5; 4]);
        let h = f.header_mut();
        h.schema_id = schema;
        h.frame_id = wire::tag_frame_id(1, actor);
        h.sequence = seq;
        h.reply_to = reply_to;
        h.weights_version = version;
        wire::encode(f.header(), f.payload())
    }

    #[test]
    fn pairs_per_actor_and_drops_stale_and_bad() {
        let mut d = Door::new(2, 16);
        let (s, p) = (topics::SCENE.schema_id, topics::PLAN.schema_id);
        // Two actors with the same world index and sequence do not collide.
        assert!(matches!(
            d.receive("diver/x/rollout/1", &frame(s, 1, 0, u64::MAX, 5), 5),
            Verdict::Held
        ));
        assert!(matches!(
            d.receive("diver/x/rollout/2", &frame(s, 2, 0, u64::MAX, 5), 5),
            Verdict::Held
        ));
        let Verdict::Publish(pair) = d.receive("diver/x/rollout/2", &frame(p, 2, 0, 0, 4), 5)
        else {
            panic!("actor 2's plan should pair");
        };
        assert_eq!(wire::actor_of_frame_id(pair.0.header().frame_id), 2);
        // Actor 1's plan, 3 versions behind with max 2: dropped as stale.
        assert!(matches!(
            d.receive("diver/x/rollout/1", &frame(p, 1, 0, 0, 2), 5),
            Verdict::Dropped
        ));
        assert_eq!(d.stats.stale_dropped, 1);
        // A frame claiming another actor than its key: refused.
        assert!(matches!(
            d.receive("diver/x/rollout/1", &frame(s, 3, 1, u64::MAX, 5), 5),
            Verdict::Dropped
        ));
        // Garbage: refused, counted, no panic.
        assert!(matches!(
            d.receive("diver/x/rollout/1", &[1, 2, 3], 5),
            Verdict::Dropped
        ));
        // Weights on a rollout key: refused.
        let w = frame(topics::WEIGHTS.schema_id, 1, 0, u64::MAX, 9);
        assert!(matches!(
            d.receive("diver/x/rollout/1", &w, 5),
            Verdict::Dropped
        ));
        assert_eq!(d.stats.rejected, 3);
        assert_eq!(d.stats.rollouts, 1);
        assert_eq!(d.stats.actors[&2].staleness_last, 1);
        assert_eq!(d.stats.actors[&1].rejected, 3);
    }

    /// An episode outcome goes straight through (no weights made it, so it is never stale),
    /// tagged with its actor; one claiming another actor is refused like any frame.
    #[test]
    fn episode_outcomes_pass_through_per_actor() {
        let mut d = Door::new(2, 16);
        let e = topics::EPISODE.schema_id;
        let Verdict::Outcome(f) = d.receive("diver/x/rollout/4", &frame(e, 4, 0, u64::MAX, 0), 9)
        else {
            panic!("an episode outcome should be republished");
        };
        assert_eq!(wire::actor_of_frame_id(f.header().frame_id), 4);
        assert!(matches!(
            d.receive("diver/x/rollout/4", &frame(e, 5, 1, u64::MAX, 0), 9),
            Verdict::Dropped
        ));
        assert_eq!((d.stats.episodes, d.stats.rollouts), (1, 0));
        assert_eq!(
            (d.stats.actors[&4].episodes, d.stats.actors[&4].rejected),
            (1, 1)
        );
    }
}
