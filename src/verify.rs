//! `diver replay FILE|DIR --verify planner`: the recorder's verification driven by the real planner
//! (a session folder is verified across its files in order).
//! The planner is rebuilt from the planner node of the recorded launch file (same flags, so the
//! same model config, sampler and base seed), then for every recorded scene it loads the
//! weights version that produced the recorded plan and replans with the recorded seed.

use anyhow::{Context, Result, bail};
use clap::parser::ValueSource;
use clap::{CommandFactory, FromArgMatches, Parser};
use diver_bus::{FrameLayout, OwnedFrame};
use diver_planner::process::{plan_layout, stamp_plan_header, write_plan};
use diver_planner::{
    AgentPrediction, AnchorNoise, EdgeCheck, Execute, PlannerArgs, planner_from_args,
};
use diver_recorder::{RecordedScene, ReplayArgs};

#[derive(Parser)]
struct PlannerCli {
    #[command(flatten)]
    args: PlannerArgs,
}

/// The planner flags of the recorded launch file, or the defaults, and whether they name
/// `--agent-prediction` (its default changed; a plan recorded before it says so itself).
fn recorded_planner_args(scene: &RecordedScene<'_>) -> Result<(PlannerArgs, bool)> {
    let argv: Vec<String> = match scene
        .metadata
        .get("diver.launch")
        .and_then(|m| m.get("toml"))
    {
        Some(text) => {
            let launch = crate::launch::config::LaunchFile::parse(
                std::path::Path::new("recorded launch.toml"),
                text.clone(),
            )
            .map_err(|e| anyhow::anyhow!("{e}"))?;
            launch
                .nodes
                .iter()
                .find(|n| n.cmd == "planner")
                .map(|n| n.args.clone())
                .unwrap_or_default()
        }
        None => Vec::new(),
    };
    let matches = PlannerCli::command()
        .try_get_matches_from(std::iter::once("planner".to_string()).chain(argv))
        .context("planner flags of the recorded launch file")?;
    let named = matches.value_source("agent_prediction") == Some(ValueSource::CommandLine);
    let cli = PlannerCli::from_arg_matches(&matches)
        .context("planner flags of the recorded launch file")?;
    Ok((cli.args, named))
}

fn plan_frame(
    plan: &diver_planner::PlanOutput,
    scene: &diver_bus::FrameHeader,
) -> Result<OwnedFrame> {
    let layout = FrameLayout::new(&plan_layout(plan.n_modes(), plan.horizon(), plan.steps())?)?;
    let mut f = OwnedFrame::with_layout(&layout);
    f.header_mut().schema_id = diver_bus::topics::PLAN.schema_id;
    stamp_plan_header(f.header_mut(), plan, scene);
    write_plan(&mut f, plan, scene.sequence)?;
    Ok(f)
}

pub fn run(args: &ReplayArgs) -> Result<()> {
    let what = args.verify.as_deref().unwrap_or("");
    if what != "planner" {
        bail!("--verify {what}: only `planner` can be verified");
    }
    let mut planner: Option<(PlannerArgs, diver_planner::Planner)> = None;
    let mut oracle = |scene: &RecordedScene<'_>| -> Result<OwnedFrame> {
        // A planner restart in the recording goes back to the initial weights: start afresh.
        let stale = planner
            .as_ref()
            .is_some_and(|(_, p)| scene.weights_version < p.weights_version());
        if planner.is_none() || stale {
            let (mut pa, prediction_named) = recorded_planner_args(scene)?;
            pa.stochastic = scene.plan_info[diver_bus::schema::plan::info::STOCHASTIC] != 0;
            // As the recorded plan says; a plan from before the flag was always noised.
            pa.anchor_noise = if scene.anchor_noise.unwrap_or(true) {
                AnchorNoise::On
            } else {
                AnchorNoise::Off
            };
            // As the recorded plan checked; a plan from before it was recorded checked at the
            // waypoints and predicted constant velocity unless its flags said otherwise.
            match scene.selection_check {
                Some(c) => {
                    pa.collision_check_dt = c.collision_check_dt;
                    pa.collision_margin = c.collision_margin;
                    // The recorded margin is the one that frame's selection applied.
                    pa.collision_margin_below = f32::INFINITY;
                    pa.agent_prediction = if c.predict_braking {
                        AgentPrediction::Braking
                    } else {
                        AgentPrediction::ConstantVelocity
                    };
                }
                None => {
                    pa.collision_check_dt = 0.0;
                    pa.collision_margin = 0.0;
                    pa.collision_margin_below = f32::INFINITY;
                    if !prediction_named {
                        pa.agent_prediction = AgentPrediction::ConstantVelocity;
                    }
                }
            }
            // As the recorded plan's compliance checked the edges; before it was recorded, at
            // every waypoint.
            pa.edge_check = if scene.edge_check.unwrap_or(false) {
                EdgeCheck::OffCentre
            } else {
                EdgeCheck::Always
            };
            // As the recorded world drove; before it was recorded, a mode of the plan.
            pa.execute = if scene.executed.unwrap_or(false) {
                Execute::Deterministic
            } else {
                Execute::Sampled
            };
            // A relative --checkpoint was relative to the launch's working directory; when it
            // is not here, the recorded weights version replaces it anyway.
            if let Some(ck) = pa.checkpoint.as_ref()
                && !ck.exists()
            {
                if scene.weights_version == 0 {
                    bail!(
                        "the recorded planner started from {} (not found here) and the plan was made before any recorded weights version",
                        ck.display()
                    );
                }
                tracing::warn!(checkpoint = %ck.display(), "recorded checkpoint not found; the recorded weights replace it");
                pa.checkpoint = None;
            }
            let p = planner_from_args(&pa)?;
            planner = Some((pa, p));
        }
        let Some((_, p)) = planner.as_mut() else {
            bail!("planner not built");
        };
        if scene.weights_version > p.weights_version() {
            let Some(bytes) = scene.weights else {
                bail!(
                    "weights v{} are not in the recording",
                    scene.weights_version
                );
            };
            p.swap_weights(bytes, scene.weights_version)
                .with_context(|| format!("loading recorded weights v{}", scene.weights_version))?;
        }
        let view = scene.scene.view(false)?;
        let inputs = diver_padg::scene_inputs_from_frame(&view)?;
        let plan = p.plan(
            &inputs,
            scene.plan_info[diver_bus::schema::plan::info::SEED] as u64,
        )?;
        plan_frame(&plan, view.header())
    };
    let report = diver_recorder::verify(&args.file, &mut oracle)?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    println!(
        "verify planner: {} frames compared, {} mismatches{}",
        report.frames_compared,
        report.mismatches,
        if report.unanswered > 0 {
            format!(", {} scenes without a recorded plan", report.unanswered)
        } else {
            String::new()
        }
    );
    if report.mismatches > 0 || report.frames_compared == 0 {
        bail!("planner verification failed");
    }
    Ok(())
}
