//! Deterministic replay: feed every recorded scene to a planner loaded with the weights
//! version and seed that produced the recorded plan, and compare the plans bit for bit.
//!
//! This crate cannot depend on the planner (process crates never depend on each other), so the
//! planner comes in as a [`PlanOracle`]; the `diver` binary wires the real one.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use diver_bus::{OwnedFrame, schema, topics};

use crate::error::{RecorderError, Result};
use crate::session::{Frames, Recorded};

/// One recorded scene with everything needed to plan it again exactly.
#[derive(Debug)]
pub struct RecordedScene<'a> {
    /// The scene frame exactly as the planner received it.
    pub scene: &'a OwnedFrame,
    /// Weights version of the recorded plan.
    pub weights_version: u64,
    /// That version's safetensors bytes (attachment `weights/v<N>.safetensors`), if recorded.
    pub weights: Option<&'a [u8]>,
    /// `plan_info` of the recorded plan: seed, stochastic (0/1), weights version, scene sequence.
    pub plan_info: [i64; schema::plan::info::LEN],
    /// Whether the recorded plan started from noised anchors (`plan_anchor_noise`); `None` for
    /// a plan recorded before the tensor existed, whose planner always noised them.
    pub anchor_noise: Option<bool>,
    /// How the recorded plan's selection checked for collisions (`plan_selection_check`);
    /// `None` for a plan recorded before the tensor existed (checked at the waypoints only).
    pub selection_check: Option<schema::plan::SelectionCheck>,
    /// Whether the recorded plan's compliance skipped the edge clearance inside lanes
    /// (`plan_edge_check`); `None` for a plan recorded before the tensor existed (edges
    /// checked at every waypoint).
    pub edge_check: Option<bool>,
    /// Whether the recorded world drove the deterministic plan of the scene while the plan's
    /// modes are the stochastic group (`plan_executed`); `None` for a plan recorded before the
    /// tensor existed (it drove a mode of the plan).
    pub executed: Option<bool>,
    /// Every metadata record of the session (launch file, seeds, model config, ...).
    pub metadata: &'a BTreeMap<String, BTreeMap<String, String>>,
}

/// A planner that answers a recorded scene with a plan frame.
pub trait PlanOracle {
    fn plan(&mut self, scene: &RecordedScene<'_>) -> anyhow::Result<OwnedFrame>;
}

impl<F> PlanOracle for F
where
    F: FnMut(&RecordedScene<'_>) -> anyhow::Result<OwnedFrame>,
{
    fn plan(&mut self, scene: &RecordedScene<'_>) -> anyhow::Result<OwnedFrame> {
        self(scene)
    }
}

/// The outcome of a verification.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct VerifyReport {
    /// Scenes whose recorded plan was compared with a fresh one.
    pub frames_compared: u64,
    /// Of those, plans that differ in any bit of any tensor (or in weights version).
    pub mismatches: u64,
    /// Recorded scenes without a recorded plan (not compared).
    pub unanswered: u64,
    /// The first few mismatches, described.
    pub details: Vec<String>,
    /// Weights versions used.
    pub weights_versions: Vec<u64>,
}

/// Mismatch descriptions kept in the report.
const MAX_DETAILS: usize = 10;

/// The weights of a session (file or folder) by version: the frames of its exact `weights`
/// channel, and the attachments older sessions and split continuations carry.
pub fn weights_by_version(path: &Path) -> Result<BTreeMap<u64, Vec<u8>>> {
    let mut out = BTreeMap::new();
    for r in Frames::open(path)? {
        if let Some((v, data)) = weights_of(r?) {
            out.entry(v).or_insert(data);
        }
    }
    Ok(out)
}

/// Version and safetensors bytes when `record` holds a weights version (a `weights` frame or a
/// `weights/v<N>.safetensors` attachment).
pub fn weights_of(record: Recorded) -> Option<(u64, Vec<u8>)> {
    match record {
        Recorded::Frame(f) if f.spec.name == topics::WEIGHTS.name => {
            let version = f.frame.header().weights_version;
            let view = f.frame.view(false).ok()?;
            Some((
                version,
                view.u8(schema::weights::SAFETENSORS.name)
                    .ok()?
                    .data
                    .to_vec(),
            ))
        }
        Recorded::Attachment { name, data, .. } => Some((parse_weights_name(&name)?, data)),
        _ => None,
    }
}

/// `weights/v<N>.safetensors` → N.
pub fn parse_weights_name(name: &str) -> Option<u64> {
    name.strip_prefix("weights/v")?
        .strip_suffix(".safetensors")?
        .parse()
        .ok()
}

/// Re-plans every recorded scene that has a recorded plan and compares the two.
pub fn verify(path: &Path, oracle: &mut impl PlanOracle) -> Result<VerifyReport> {
    // Pass 1: recorded plans keyed by (world, scene sequence), weights, metadata.
    let mut plans: HashMap<(u64, u64), OwnedFrame> = HashMap::new();
    let mut weights: BTreeMap<u64, Vec<u8>> = BTreeMap::new();
    let mut metadata: BTreeMap<String, BTreeMap<String, String>> = BTreeMap::new();
    for r in Frames::open(path)? {
        match r? {
            Recorded::Frame(f) if f.spec.name == topics::PLAN.name => {
                let h = f.frame.header();
                plans.insert((h.frame_id, h.reply_to), f.frame);
            }
            Recorded::Metadata { name, fields } => {
                metadata.entry(name).or_default().extend(fields);
            }
            other => {
                if let Some((v, data)) = weights_of(other) {
                    weights.entry(v).or_insert(data);
                }
            }
        }
    }
    // Pass 2: each scene in file order through the oracle.
    let mut report = VerifyReport::default();
    let mut versions = std::collections::BTreeSet::new();
    for r in Frames::open(path)? {
        let Recorded::Frame(f) = r? else { continue };
        if f.spec.name != topics::SCENE.name {
            continue;
        }
        let h = f.frame.header();
        let Some(recorded) = plans.get(&(h.frame_id, h.sequence)) else {
            report.unanswered += 1;
            continue;
        };
        let rec_view = recorded
            .view(false)
            .map_err(|source| RecorderError::BadFrame {
                topic: topics::PLAN.name.into(),
                log_time: f.log_time,
                source,
            })?;
        let mut plan_info = [0i64; schema::plan::info::LEN];
        if let Ok(info) = rec_view.i64(schema::plan::PLAN_INFO.name) {
            for (d, s) in plan_info.iter_mut().zip(info.data) {
                *d = *s;
            }
        }
        let version = recorded.header().weights_version;
        versions.insert(version);
        let bad_plan = |source| RecorderError::BadFrame {
            topic: topics::PLAN.name.into(),
            log_time: f.log_time,
            source,
        };
        let scene = RecordedScene {
            scene: &f.frame,
            weights_version: version,
            weights: weights.get(&version).map(Vec::as_slice),
            plan_info,
            anchor_noise: schema::plan::anchor_noise(&rec_view).map_err(bad_plan)?,
            selection_check: schema::plan::selection_check(&rec_view).map_err(bad_plan)?,
            edge_check: schema::plan::edge_check(&rec_view).map_err(bad_plan)?,
            executed: schema::plan::executed(&rec_view).map_err(bad_plan)?,
            metadata: &metadata,
        };
        let fresh = oracle.plan(&scene).map_err(|e| {
            RecorderError::Invalid(format!(
                "planner failed on scene {} of world {}: {e:#}",
                h.sequence, h.frame_id
            ))
        })?;
        report.frames_compared += 1;
        if let Some(why) = compare(recorded, &fresh) {
            report.mismatches += 1;
            if report.details.len() < MAX_DETAILS {
                report.details.push(format!(
                    "scene {} (world {}): {why}",
                    h.sequence, h.frame_id
                ));
            }
        }
    }
    report.weights_versions = versions.into_iter().collect();
    Ok(report)
}

/// Compares two plan frames tensor by tensor, bit for bit; `None` when identical. A tensor of
/// `schema::plan::ADDED_LATER` that only the fresh plan has is no difference.
pub fn compare(recorded: &OwnedFrame, fresh: &OwnedFrame) -> Option<String> {
    if recorded.header().weights_version != fresh.header().weights_version {
        return Some(format!(
            "weights version {} vs {}",
            recorded.header().weights_version,
            fresh.header().weights_version
        ));
    }
    let (a, b) = match (recorded.view(false), fresh.view(false)) {
        (Ok(a), Ok(b)) => (a, b),
        (_, Err(e)) => return Some(format!("fresh plan is not a valid frame: {e}")),
        (Err(e), _) => return Some(format!("recorded plan is not a valid frame: {e}")),
    };
    for ta in a.tensors() {
        let Some(tb) = b.tensors().find(|t| t.name == ta.name) else {
            return Some(format!("tensor '{}' missing from the fresh plan", ta.name));
        };
        if ta.dtype != tb.dtype || ta.shape != tb.shape {
            return Some(format!(
                "tensor '{}': {:?}{:?} vs {:?}{:?}",
                ta.name, ta.dtype, ta.shape, tb.dtype, tb.shape
            ));
        }
        if let Some(i) = ta.bytes.iter().zip(tb.bytes).position(|(x, y)| x != y) {
            let elem = i / ta.dtype.size();
            return Some(format!(
                "tensor '{}' differs first at element {elem}",
                ta.name
            ));
        }
    }
    // A tensor the schema gained after the recording was made is not a difference in the
    // plan itself (the recorded value it stands for is the one from before it existed).
    if let Some(extra) = b
        .tensors()
        .find(|t| !a.has(t.name) && !schema::plan::ADDED_LATER.contains(&t.name))
    {
        return Some(format!("fresh plan has an extra tensor '{}'", extra.name));
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use diver_bus::{FrameLayout, TensorsMut};

    fn plan(without: &[&str]) -> OwnedFrame {
        let sizes = schema::plan::PlanSizes {
            modes: 2,
            waypoints: 3,
            steps: 1,
        };
        let mut specs = schema::plan::layout(&sizes).unwrap();
        specs.retain(|s| !without.contains(&s.name.as_str()));
        let mut f = OwnedFrame::with_layout(&FrameLayout::new(&specs).unwrap());
        if !without.contains(&schema::plan::ANCHOR_NOISE.name) {
            f.i32_mut(schema::plan::ANCHOR_NOISE.name).unwrap()[0] = 1;
        }
        f
    }

    #[test]
    fn a_tensor_added_later_is_no_difference_but_any_other_is() {
        let noise = schema::plan::ANCHOR_NOISE.name;
        let check = schema::plan::SELECTION_CHECK.name;
        let edges = schema::plan::EDGE_CHECK.name;
        let executed = schema::plan::EXECUTED.name;
        assert_eq!(compare(&plan(&[executed]), &plan(&[])), None);
        assert_eq!(compare(&plan(&[noise]), &plan(&[])), None);
        assert_eq!(compare(&plan(&[check]), &plan(&[])), None);
        assert_eq!(compare(&plan(&[edges]), &plan(&[])), None);
        assert_eq!(compare(&plan(&[noise, check, edges]), &plan(&[])), None);
        assert!(compare(&plan(&[]), &plan(&[edges])).is_some());
        assert!(compare(&plan(&[]), &plan(&[check])).is_some());
        assert_eq!(compare(&plan(&[]), &plan(&[])), None);
        let missing = compare(&plan(&[]), &plan(&[noise])).unwrap();
        assert!(missing.contains("missing"), "{missing}");
        let extra = compare(&plan(&[schema::plan::SELECTION.name]), &plan(&[])).unwrap();
        assert!(extra.contains("extra tensor 'selection'"), "{extra}");
    }
}
