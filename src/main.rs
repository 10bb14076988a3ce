//! `diver`: one binary for every diver process and tool (launch, perception, planner, rewarder,
//! recorder, replay, bridge, monitor, bench, train, ...). Each subcommand is a thin wrapper
//! over the crate that owns the work.

use clap::{Parser, Subcommand};

mod bench;
mod bridge;
mod cache;
mod eval;
mod exit_code;
mod launch;
mod monitor;
mod provenance;
mod recipe;
mod scaleout;
mod self_exe;
mod sessions;
mod topics_cmd;
mod verify;
mod viz_live;
mod weights_cmd;
mod wire;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// DIVER: reinforced diffusion planning as a pipeline of cooperating processes.
#[derive(Parser)]
#[command(name = "diver", version = concat!(env!("CARGO_PKG_VERSION"), " (", env!("DIVER_GIT_HEAD"), ")"), about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Start the pipeline of a launch file and supervise it.
    Launch(launch::LaunchArgs),
    /// Benchmarks (IPC, planner, learner) and synthetic bus sources/sinks.
    Bench(bench::BenchArgs),
    /// List the bus topic table (names, schema ids, QoS, sizes).
    Topics(topics_cmd::TopicsArgs),
    /// The perception process: closed-loop worlds on CommonRoad maps, publishing scene frames.
    Perception(diver_perception::PerceptionArgs),
    /// List the scenario families, or show what was read from one CommonRoad file.
    Scenarios(diver_perception::scenarios_cli::ScenariosArgs),
    /// The planner process: PADG on every scene frame, weights hot-swapped between frames.
    Planner(diver_planner::PlannerArgs),
    /// The learner process: rewards, matching loss and GRPO on the live rollouts; publishes weights.
    Rewarder(diver_rewarder::RewarderArgs),
    /// Evaluate checkpoints (and the expert) on a held-out split: closed and open loop.
    Eval(eval::EvalArgs),
    /// Offline training: imitation, anchors, GRPO on a recorded session.
    Train(TrainArgs),
    /// The recorder process: every bus topic into the next file of <session dir> (session.mcap, session-001.mcap, ...).
    Recorder(diver_recorder::RecorderArgs),
    /// Record standalone (same as `recorder`).
    Record(diver_recorder::RecorderArgs),
    /// Describe a session file or folder: channels, schemas, counts, duration, metadata, attachments.
    Info(diver_recorder::InfoArgs),
    /// Rebuild an indexed MCAP file from an unfinished (kill -9) or damaged one.
    Recover(diver_recorder::RecoverArgs),
    /// Republish a recorded session onto the bus (or verify the planner against it).
    Replay(diver_recorder::ReplayArgs),
    /// List the weights versions of a session, or extract one (`-o FILE.safetensors`).
    Weights(weights_cmd::WeightsArgs),
    /// Serve the running pipeline to Foxglove over WebSocket (ws://127.0.0.1:8765).
    Viz(viz_live::VizArgs),
    /// Mirror bus topics to zenoh (read-only) with liveliness per live node.
    Bridge(bridge::BridgeArgs),
    /// Watch a running pipeline over zenoh.
    Monitor(monitor::MonitorArgs),
    /// Actor host: local scene/plan frames to the learner over zenoh, its weights onto the bus.
    Actor(scaleout::actor::ActorArgs),
    /// Learner host: validated remote rollouts onto the local bus; local weights out to zenoh.
    Ingress(scaleout::ingress::IngressArgs),
    /// (internal) a foreign zenoh peer for the scale-out security tests.
    #[command(hide = true)]
    ScaleProbe(scaleout::probe::ProbeArgs),
    /// (internal) the subscriber side of `diver bench ipc`.
    #[command(hide = true)]
    BenchIpcPeer(bench::ipc::PeerArgs),
}

#[derive(clap::Args)]
struct TrainArgs {
    #[command(subcommand)]
    what: Train,
}

#[derive(Subcommand)]
enum Train {
    /// Imitation learning (matching loss or the L1 baseline) from recorded expert sessions.
    Il(diver_rewarder::TrainIlArgs),
    /// Expert scene frames of a split's worlds into MCAP shards on disk (for `train il --cache`).
    Cache(cache::CacheArgs),
    /// k-means anchors over the expert trajectories of recorded sessions.
    Anchors(diver_rewarder::TrainAnchorsArgs),
    /// Offline GRPO on a recorded session.
    Grpo(diver_rewarder::TrainGrpoArgs),
    /// Both shipped checkpoints from one seed: IL (k-means anchors) → closed-loop GRPO → eval on val.
    Recipe(recipe::RecipeArgs),
}

/// `diver train il --expert-frames N`: perception's expert-driven worlds in this process
/// (the binary is where the perception and rewarder crates may meet).
fn train_il_on_expert(
    args: &diver_rewarder::TrainIlArgs,
    n: u64,
) -> anyhow::Result<diver_rewarder::TrainSummary> {
    let seed = args.model.seed.to_string();
    let mut argv: Vec<String> = [
        "--worlds",
        "2",
        "--scenario",
        "all",
        "--seed",
        seed.as_str(),
    ]
    .map(String::from)
    .to_vec();
    if let Some(split) = &args.split {
        argv.extend(["--split".to_string(), split.clone()]);
    }
    if let Some(file) = &args.splits {
        argv.extend(["--splits".to_string(), file.display().to_string()]);
    }
    let perception = diver_perception::process::args_from(argv.iter().cloned())?;
    let mut args = args.clone();
    args.provenance = Some(provenance::for_perception_argv(&argv)?);
    let pb = indicatif::ProgressBar::new(n);
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "{prefix} [{elapsed_precise}] {wide_bar} {pos}/{len}",
    ) {
        pb.set_style(style);
    }
    pb.set_prefix("expert frames");
    let frames = diver_perception::process::expert_frames(&perception, n, |k| pb.set_position(k))?;
    pb.finish_and_clear();
    let frames: Vec<(String, diver_bus::OwnedFrame)> = frames
        .into_iter()
        .map(|f| ("scene".to_string(), f))
        .collect();
    let (scenes, rejected) = diver_rewarder::session::imitation_scenes(&frames);
    let mut summary = diver_rewarder::train_il_on(&args, scenes)?;
    summary.rejected_frames += rejected;
    Ok(summary)
}

fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new("info,zenoh=warn,zenoh_transport=warn")
    });
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
}

fn main() -> std::process::ExitCode {
    // candle reads /proc/cpuinfo on every op unless the thread count is fixed (10 → 24 ms/plan);
    // set it before any thread exists.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let n = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1);
        // SAFETY: first statement of main, no other thread is running yet.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", n.to_string()) };
    }
    init_tracing();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Launch(a) => match launch::run(a) {
            Ok(code) => return code,
            Err(e) => Err(e),
        },
        Command::Bench(a) => bench::run(a),
        Command::Topics(a) => topics_cmd::run(a),
        Command::Bridge(a) => bridge::run(a),
        Command::Viz(a) => viz_live::run(a),
        Command::Perception(a) => diver_perception::run(a),
        Command::Scenarios(a) => diver_perception::scenarios_cli::run(a),
        Command::Recorder(a) | Command::Record(a) => diver_recorder::run(a),
        Command::Info(a) => diver_recorder::run_info(a),
        Command::Recover(a) => diver_recorder::run_recover(a),
        Command::Replay(a) if a.verify.is_some() => verify::run(&a),
        Command::Replay(a) => diver_recorder::run_replay(a),
        Command::Weights(a) => weights_cmd::run(a),
        Command::Planner(a) => diver_planner::run(a),
        Command::Rewarder(mut a) => {
            a.provenance = Some(provenance::for_rewarder());
            // Under the launcher the learner writes into the session directory.
            if a.session_dir == std::path::Path::new("sessions/latest")
                && let Some(dir) = std::env::var_os("DIVER_SESSION_DIR")
            {
                a.session_dir = dir.into();
            }
            cache::run_rewarder(a)
        }
        Command::Train(t) => match t.what {
            Train::Il(mut a) => match (a.expert_frames, a.cache.is_empty()) {
                (Some(n), _) => train_il_on_expert(&a, n),
                (None, false) => cache::train_il(&a),
                (None, true) => provenance::for_sessions(&a.session).and_then(|p| {
                    a.provenance = Some(p);
                    diver_rewarder::train_il(&a, &sessions::RecordedSessions)
                }),
            }
            .map(|s| println!("{s:?}")),
            Train::Anchors(a) => diver_rewarder::train_anchors(&a, &sessions::RecordedSessions)
                .map(|p| println!("anchors written to {}", p.display())),
            Train::Grpo(mut a) => provenance::for_sessions(&a.session).and_then(|p| {
                a.provenance = Some(p);
                diver_rewarder::train_grpo(&a, &sessions::RecordedSessions)
                    .map(|s| println!("{s:?}"))
            }),
            Train::Recipe(a) => recipe::run(a),
            Train::Cache(a) => cache::run(a),
        },
        Command::Monitor(a) => monitor::run(a),
        Command::Eval(a) => eval::run(a),
        Command::Actor(a) => scaleout::actor::run(a),
        Command::Ingress(a) => scaleout::ingress::run(a),
        Command::ScaleProbe(a) => scaleout::probe::run(a),
        Command::BenchIpcPeer(a) => bench::ipc::run_peer(a),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            exit_code::for_error(&e)
        }
    }
}
