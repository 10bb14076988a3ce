//! `diver launch FILE`: validate a launch file and supervise its nodes.

pub mod config;
#[cfg(test)]
mod config_fuzz;
mod edges;
pub mod supervisor;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;

use config::{LaunchFile, parse_duration};

#[derive(clap::Args)]
pub struct LaunchArgs {
    /// The launch file (see the README for every key).
    pub file: PathBuf,
    /// Stop after this long ("30s", "5m"); overrides `[session].duration`.
    #[arg(long = "for", value_parser = parse_duration)]
    pub run_for: Option<std::time::Duration>,
    /// Session output directory; overrides `[session].dir`.
    #[arg(long)]
    pub session_dir: Option<PathBuf>,
    /// Validate and print the node graph without starting anything.
    #[arg(long)]
    pub dry_run: bool,
}

fn timestamp() -> String {
    // SAFETY: time/localtime_r/strftime on buffers we own.
    unsafe {
        let t = libc::time(std::ptr::null_mut());
        let mut tm: libc::tm = std::mem::zeroed();
        libc::localtime_r(&t, &mut tm);
        let mut buf = [0u8; 32];
        let n = libc::strftime(
            buf.as_mut_ptr().cast(),
            buf.len(),
            c"%Y%m%d-%H%M%S".as_ptr(),
            &tm,
        );
        String::from_utf8_lossy(&buf[..n]).into_owned()
    }
}

fn print_graph(f: &LaunchFile) {
    println!(
        "launch file {} is valid: {} nodes",
        f.path.display(),
        f.nodes.len()
    );
    println!("start order:");
    for (i, n) in f.nodes.iter().enumerate() {
        let (pubs, subs) = n.topics();
        let deps: Vec<&str> = n.depends_on.iter().map(|d| d.get_ref().as_str()).collect();
        println!(
            "  {}. {:<12} cmd={}{} restart={:?} required={}",
            i + 1,
            n.name.get_ref(),
            if n.is_diver() { "diver " } else { "" },
            n.cmd,
            n.restart,
            n.required
        );
        if !deps.is_empty() {
            println!("       after: {}", deps.join(", "));
        }
        println!(
            "       publishes: [{}]  subscribes: [{}]",
            pubs.join(", "),
            subs.join(", ")
        );
    }
    if !f.bridge.topics.is_empty() {
        let t: Vec<String> = f
            .bridge
            .topics
            .iter()
            .map(|t| format!("{}@{}Hz", t.name.get_ref(), t.max_hz))
            .collect();
        println!("bridge: {} -> zenoh {}", t.join(", "), f.bridge.endpoint);
    }
}

pub fn run(args: LaunchArgs) -> Result<ExitCode> {
    let file = match LaunchFile::load(&args.file) {
        Ok(f) => f,
        Err(e) => {
            eprintln!("error: {e}");
            return Ok(ExitCode::from(2));
        }
    };
    for m in edges::mismatches(&file) {
        tracing::warn!("{m}");
    }
    if args.dry_run {
        print_graph(&file);
        return Ok(ExitCode::SUCCESS);
    }
    let dir = args
        .session_dir
        .clone()
        .unwrap_or_else(|| PathBuf::from(file.session.dir.replace("{time}", &timestamp())));
    let run_for = args.run_for.or(file.duration);
    tracing::info!(session = %dir.display(), nodes = file.nodes.len(), "launching");
    let sup = supervisor::Supervisor::new(file, dir)?;
    match sup.run(run_for)? {
        supervisor::Outcome::Clean => Ok(ExitCode::SUCCESS),
        supervisor::Outcome::RequiredFailed(why) => {
            eprintln!("error: {why}");
            Ok(ExitCode::FAILURE)
        }
    }
}
