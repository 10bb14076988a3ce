//! The `diver planner` process: blocks on `scene` frames, plans each, publishes the `plan`
//! frame; between frames, drains the `weights` topic and swaps valid, newer weights in.
//!
//! Perception re-sends a scene whose plan is late (same sequence and wall time). The last
//! answer per world is kept, so a copy of the scene it answered is answered again with the
//! same plan at once (counted as a duplicate) instead of being planned a second time. On
//! start the `weights` topic's history (1) hands a (re)started planner the learner's newest
//! version before its first scene.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use anyhow::Context;
use diver_bus::schema::{self, plan, weights as weights_schema};
use diver_bus::{Bus, BusError, Frame, Publisher, TensorSpec, TensorsMut, topics};
use diver_padg::{sampler_info, scene_inputs_from_frame};
use tracing::{debug, info, warn};

use crate::planner::{PlanOutput, Planner, PlannerError};

/// The `plan` frame's tensor layout for M modes, T waypoints and S steps (the bus schema's).
pub fn plan_layout(m: usize, t: usize, s: usize) -> Result<Vec<TensorSpec>, BusError> {
    plan::layout(&plan::PlanSizes {
        modes: m,
        waypoints: t,
        steps: s,
    })
}

/// Fills the tensors of a `plan` frame (a loaned sample or an owned frame) laid out by
/// [`plan_layout`]; `scene_sequence` is the sequence of the scene it answers.
pub fn write_plan(
    t: &mut impl TensorsMut,
    plan: &PlanOutput,
    scene_sequence: u64,
) -> Result<(), diver_bus::BusError> {
    t.f32_mut(plan::MODES.name)?.copy_from_slice(&plan.modes);
    t.f32_mut(plan::SCORES.name)?.copy_from_slice(&plan.scores);
    t.i32_mut(plan::CHOSEN.name)?[0] = plan.chosen as i32;
    t.f32_mut(plan::TRAJECTORY.name)?
        .copy_from_slice(&plan.trajectory);
    let selection: Vec<f32> = plan.selection.iter().flat_map(|s| s.as_row()).collect();
    t.f32_mut(plan::SELECTION.name)?.copy_from_slice(&selection);
    t.f32_mut(plan::CHAIN.name)?.copy_from_slice(&plan.chain);
    t.f32_mut(plan::LOG_PROBS.name)?
        .copy_from_slice(&plan.log_probs);
    t.i32_mut(plan::TIMESTEPS.name)?
        .copy_from_slice(&plan.timesteps);
    t.i64_mut(plan::PLAN_INFO.name)?
        .copy_from_slice(&plan::plan_info(
            plan.seed,
            plan.stochastic,
            plan.weights_version,
            scene_sequence,
        ));
    // What the learner compares with its own sampler before training (issue #12).
    t.f32_mut(plan::SAMPLER.name)?
        .copy_from_slice(&sampler_info::encode(&plan.sampler));
    t.i32_mut(plan::ANCHOR_NOISE.name)?[0] = i32::from(plan.sampler.anchor_noise);
    t.i32_mut(plan::EDGE_CHECK.name)?[0] = i32::from(plan.limits.edges_off_centre_only);
    t.f32_mut(plan::SELECTION_CHECK.name)?
        .copy_from_slice(&plan.limits.recorded_check().row());
    t.i32_mut(plan::EXECUTED.name)?[0] = i32::from(plan.drives_deterministic);
    Ok(())
}

/// Sets the header fields that tie a plan to the scene it answers.
pub fn stamp_plan_header(
    h: &mut diver_bus::FrameHeader,
    plan: &PlanOutput,
    scene: &diver_bus::FrameHeader,
) {
    h.frame_id = scene.frame_id;
    h.sim_time_ns = scene.sim_time_ns;
    h.reply_to = scene.sequence;
    h.weights_version = plan.weights_version;
}

/// Writes a plan into a loaned `plan` sample and sends it as the answer to `scene`.
pub fn publish_plan(
    publisher: &mut Publisher,
    plan: &PlanOutput,
    scene: &diver_bus::FrameHeader,
) -> Result<u64, diver_bus::BusError> {
    let layout = plan_layout(plan.n_modes(), plan.horizon(), plan.steps())?;
    let mut loan = publisher.loan(&layout)?;
    stamp_plan_header(loan.header_mut(), plan, scene);
    write_plan(&mut loan, plan, scene.sequence)?;
    loan.send()
}

/// Outcome of one `weights` message.
#[derive(Debug, PartialEq)]
pub enum SwapOutcome {
    Applied(u64),
    Rejected(String),
}

/// Validates and applies one `weights` frame; a rejection is logged and leaves the live weights.
pub fn handle_weights(planner: &mut Planner, frame: &Frame) -> SwapOutcome {
    let version = frame.header().weights_version;
    let bytes = match frame.u8(weights_schema::SAFETENSORS.name) {
        Ok(t) => t.data,
        Err(e) => {
            let reason = format!("weights v{version}: {e}");
            warn!("rejected {reason}; keeping v{}", planner.weights_version());
            return SwapOutcome::Rejected(reason);
        }
    };
    match planner.swap_weights(bytes, version) {
        Ok(()) => {
            info!("weights v{version} applied ({} bytes)", bytes.len());
            SwapOutcome::Applied(version)
        }
        Err(e) => {
            let reason = match &e {
                PlannerError::StaleWeights { .. } => e.to_string(),
                other => format!("weights v{version}: {other}"),
            };
            warn!("rejected {reason}; keeping v{}", planner.weights_version());
            SwapOutcome::Rejected(reason)
        }
    }
}

/// How long a starting planner waits for the learner's newest weights when a learner is up.
const INITIAL_WEIGHTS_WAIT: Duration = Duration::from_secs(1);

/// When a learner publishes weights, waits (up to [`INITIAL_WEIGHTS_WAIT`]) for the newest
/// version from the topic's history and applies it before the first scene: a restarted
/// planner must not answer scenes with its start checkpoint while the learner is far ahead.
fn initial_weights(
    planner: &mut Planner,
    weights: &mut diver_bus::Subscriber,
) -> anyhow::Result<()> {
    if weights.publishers() == 0 {
        return Ok(());
    }
    match weights.recv_timeout(INITIAL_WEIGHTS_WAIT) {
        Ok(Some(frame)) => {
            if let SwapOutcome::Applied(v) = handle_weights(planner, &frame) {
                info!("started with the learner's newest weights v{v}");
            }
        }
        Ok(None) => info!(
            "no weights from the learner within {:?}; starting with {:?}",
            INITIAL_WEIGHTS_WAIT,
            planner.origin()
        ),
        // Latched by the bus: the serve loop's `bus.should_stop()` sees it.
        Err(BusError::TerminationRequested) => {}
        Err(e) if e.is_frame_error() => warn!("bad weights frame: {e}"),
        Err(e) => return Err(e).context("receive weights"),
    }
    Ok(())
}

/// The planner loop until SIGINT/SIGTERM (or `max_frames` plans, if set).
pub fn serve(bus: &Bus, planner: &mut Planner, max_frames: Option<u64>) -> anyhow::Result<u64> {
    let mut scenes = bus.subscriber(&topics::SCENE).context("subscribe scene")?;
    let mut weights = bus
        .subscriber(&topics::WEIGHTS)
        .context("subscribe weights")?;
    let mut plans = bus.publisher(&topics::PLAN).context("publish plan")?;
    bus.ready().context("signal readiness")?;
    info!(
        "planner ready: M = {}, {} steps from t = {}, {}, weights {:?}",
        planner.config().model.modes,
        planner.config().sampler.steps,
        planner.config().sampler.trunc_step,
        if planner.config().sampler.stochastic() {
            "stochastic"
        } else {
            "deterministic"
        },
        planner.origin()
    );
    initial_weights(planner, &mut weights)?;
    let mut planned = 0u64;
    let mut total = Duration::ZERO;
    // The last answer per world, by the (sequence, wall time) of the scene it answered.
    let mut answered: HashMap<u64, ((u64, i64), PlanOutput)> = HashMap::new();
    let mut duplicates = 0u64;
    // The scene edge set last checked against the weights' (a warning once per change).
    let mut warned_edges: Option<i32> = None;
    while !bus.should_stop() && max_frames.is_none_or(|n| planned < n) {
        // weights swap strictly between frames
        loop {
            match weights.try_recv() {
                Ok(Some(frame)) => {
                    handle_weights(planner, &frame);
                }
                Ok(None) => break,
                Err(e) if e.is_frame_error() => warn!("bad weights frame: {e}"),
                Err(e) => return Err(e).context("receive weights"),
            }
        }
        let frame = match scenes.try_recv() {
            Ok(Some(frame)) => frame,
            Ok(None) => {
                // asleep until a scene or new weights arrive (weights are applied first)
                match bus.wait_any(&[&scenes, &weights], Duration::from_millis(200)) {
                    Ok(_) => continue,
                    Err(BusError::TerminationRequested) => break,
                    Err(e) => return Err(e).context("wait for scene or weights"),
                }
            }
            Err(e) if e.is_frame_error() => {
                warn!("bad scene frame: {e}");
                continue;
            }
            Err(e) => return Err(e).context("receive scene"),
        };
        let started = Instant::now();
        let header = *frame.header();
        let key = (header.sequence, header.wall_time_ns);
        if let Some((k, plan)) = answered.get(&header.frame_id)
            && *k == key
        {
            drop(frame);
            publish_plan(&mut plans, plan, &header).context("publish plan")?;
            duplicates += 1;
            debug!(
                "scene {} world {} again (a re-sent copy): answered with the same plan",
                header.sequence, header.frame_id
            );
            continue;
        }
        let view = frame.view();
        let inputs = match scene_inputs_from_frame(&view) {
            Ok(s) => s,
            Err(e) => {
                warn!("scene {} unreadable: {e}", header.sequence);
                continue;
            }
        };
        let edges = schema::scene::map_edge_set(&view).unwrap_or(0);
        if warned_edges != Some(edges) {
            let name = usize::try_from(edges)
                .ok()
                .and_then(|c| schema::scene::EDGE_SETS.get(c))
                .copied()
                .unwrap_or("an unknown set");
            if name != planner.trained_edges() {
                // Not refused: running weights on another edge set is a measurement a user
                // may want (`diver eval --map-edges`); but it is never silent.
                warn!(
                    "the scenes' road edges are {name} (perception --map-edges), the weights \
                     trained on {}: their edge tokens mean something else to this model",
                    planner.trained_edges()
                );
            }
            warned_edges = Some(edges);
        }
        drop(frame);
        let seed = planner.frame_seed(header.sequence);
        let plan = match planner.plan(&inputs, seed) {
            Ok(p) => p,
            Err(e) => {
                warn!(
                    "scene {} (world {}) not planned: {e}",
                    header.sequence, header.frame_id
                );
                continue;
            }
        };
        publish_plan(&mut plans, &plan, &header).context("publish plan")?;
        planned += 1;
        total += started.elapsed();
        debug!(
            "scene {} world {}: mode {} of {} ({:.1} ms)",
            header.sequence,
            header.frame_id,
            plan.chosen,
            plan.n_modes(),
            started.elapsed().as_secs_f64() * 1e3
        );
        answered.insert(header.frame_id, (key, plan));
    }
    info!(
        "planner stopping after {planned} plans (mean {:.2} ms) and {duplicates} duplicate \
         scenes answered again, weights v{}",
        total.as_secs_f64() * 1e3 / planned.max(1) as f64,
        planner.weights_version()
    );
    Ok(planned)
}
