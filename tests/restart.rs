//! Restarts inside a running pipeline (perception on the real data, planner, learner): a node
//! killed with SIGKILL, or stopped with SIGSTOP for longer than the plan resend timeout, rejoins
//! without stalling the lockstep worlds, and a restarted learner resumes from its checkpoints
//! with versions the running planner accepts.
//!
//! Each test runs its own launch under its own iceoryx2 prefix; they take turns (one pipeline
//! at a time) so that the timings they assert hold on a 2-core machine.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use std::sync::Mutex;
use std::time::{Duration, Instant};

use common::*;

/// One pipeline at a time.
static PIPELINE: Mutex<()> = Mutex::new(());

/// Planner (plans logged at debug), learner (checkpoints every 2 updates, weights every
/// update), one perception world paced at 10 steps/s; restarts after 100 ms.
const LAUNCH: &str = r#"
[[node]]
name = "planner"
cmd = "planner"
args = ["--stochastic", "--seed", "0", "--checkpoint", "models/padg-il.safetensors"]
env = { RAYON_NUM_THREADS = "1", RUST_LOG = "info,diver_planner::process=debug" }
restart = "on-failure"
restart_delay_ms = 100

[[node]]
name = "rewarder"
cmd = "rewarder"
args = ["--publish-every", "1", "--checkpoint-every", "2", "--batch", "2", "--init-weights", "models/padg-il.safetensors"]
env = { RAYON_NUM_THREADS = "1" }
restart = "on-failure"
restart_delay_ms = 100
depends_on = ["planner"]

[[node]]
name = "perception"
cmd = "perception"
args = ["--worlds", "1", "--scenario", "all", "--seed", "0", "--rate", "10", "--threads", "1"]
restart = "on-failure"
depends_on = ["planner", "rewarder"]
"#;

/// The launch under `test`'s prefix, its session in `dir/s`, run from the repository root.
fn pipeline(test: &str, dir: &std::path::Path) -> Running {
    let path = dir.join("launch.toml");
    std::fs::write(&path, LAUNCH).unwrap();
    let mut c = diver(test);
    c.env("DIVER_DATA", data_dir())
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .arg("launch")
        .arg(&path)
        .arg("--session-dir")
        .arg(dir.join("s"))
        .arg("--for")
        .arg("90s");
    Running::spawn(c)
}

/// The number after `key=` in a tracing line.
fn field(line: &str, key: &str) -> Option<u64> {
    line.split_whitespace()
        .find_map(|w| w.strip_prefix(&format!("{key}=")))
        .and_then(|v| v.trim_matches(|c: char| !c.is_ascii_digit()).parse().ok())
}

/// Waits until `pred` holds for a line seen after index `from`; returns the line's index.
fn wait_line(
    run: &mut Running,
    from: usize,
    timeout: Duration,
    what: &str,
    pred: impl Fn(&str) -> bool,
) -> usize {
    let end = Instant::now() + timeout;
    loop {
        run.drain();
        if let Some(i) = run.seen.iter().skip(from).position(|l| pred(l)) {
            return from + i;
        }
        if Instant::now() > end {
            panic!(
                "no {what} within {timeout:?}; saw:\n{}",
                run.seen.join("\n")
            );
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// A plan the planner logged (debug: "scene N world W: mode ...").
fn is_plan(l: &str) -> bool {
    l.contains("[planner]") && l.contains(" world ") && l.contains(": mode ")
}

fn pid_of(run: &mut Running, node: &str, generation: u64) -> i32 {
    let line = run.wait_for(&format!("node={node} pid="), Duration::from_secs(60));
    if generation == 1 {
        return pid_in(&line);
    }
    let i = wait_line(run, 0, Duration::from_secs(30), "restart", |l| {
        l.contains(&format!("node={node} pid=")) && l.contains(&format!("generation={generation}"))
    });
    pid_in(&run.seen[i].clone())
}

#[test]
fn a_killed_learner_resumes_and_its_versions_are_accepted() {
    let _one = PIPELINE.lock().unwrap_or_else(|p| p.into_inner());
    let scratch = tmpdir("learner_kill");
    let mut run = pipeline("learner_kill", scratch.path());
    let pid = pid_of(&mut run, "rewarder", 1);
    // Train until a few checkpoints are on disk.
    wait_line(&mut run, 0, Duration::from_secs(60), "checkpoint", |l| {
        l.contains("[rewarder]") && l.contains("checkpoint path=") && l.contains("step-00000006")
    });
    run.drain();
    let published = |lines: &[String]| -> Vec<u64> {
        lines
            .iter()
            .filter(|l| l.contains("[rewarder]") && l.contains("published weights"))
            .filter_map(|l| field(l, "version"))
            .collect()
    };
    let before_kill = run.seen.len();
    kill(pid, 9);
    let killed = Instant::now();
    let last_before = published(&run.seen)
        .into_iter()
        .max()
        .expect("weights published");
    let _ = pid_of(&mut run, "rewarder", 2);
    let restarted = Instant::now();
    let resumed = wait_line(
        &mut run,
        before_kill,
        Duration::from_secs(30),
        "resume",
        |l| l.contains("[rewarder]") && l.contains("resumed learner"),
    );
    let step = field(&run.seen[resumed], "step").unwrap();
    assert!(step >= 2, "resumed at step {step}: {}", run.seen[resumed]);
    let first = wait_line(
        &mut run,
        resumed,
        Duration::from_secs(30),
        "new weights",
        |l| l.contains("[rewarder]") && l.contains("published weights"),
    );
    let first_after = field(&run.seen[first], "version").unwrap();
    eprintln!(
        "MEASURED learner: kill -> first new weights {:.2} s, restart -> first new weights {:.2} s \
         (v{last_before} before the kill, v{first_after} after, resumed at step {step})",
        killed.elapsed().as_secs_f64(),
        restarted.elapsed().as_secs_f64()
    );
    assert!(
        first_after > last_before,
        "first version after the restart v{first_after} <= v{last_before} before it"
    );
    // The running planner applies it and never refuses a version.
    wait_line(
        &mut run,
        before_kill,
        Duration::from_secs(30),
        "weights applied",
        |l| l.contains("[planner]") && l.contains(&format!("weights v{first_after} applied")),
    );
    // And the resumed learner keeps training past where it resumed.
    wait_line(
        &mut run,
        first,
        Duration::from_secs(60),
        "a later update",
        |l| {
            l.contains("[rewarder]")
                && l.contains(" update ")
                && field(l, "step").is_some_and(|s| s > step)
        },
    );
    assert_eq!(run.count("is not newer"), 0, "{}", run.seen.join("\n"));
    kill(run.child.id() as i32, 2);
    let status = run
        .wait_exit(Duration::from_secs(30))
        .expect("launch did not stop");
    assert!(status.success(), "{}", run.seen.join("\n"));

    // The session's newest checkpoint damaged: the next start resumes from the one before.
    let ck = scratch.path().join("s/learner/checkpoints");
    let newest = ck.join(std::fs::read_to_string(ck.join("latest")).unwrap().trim());
    let weights = newest.join("weights.safetensors");
    let mut bytes = std::fs::read(&weights).unwrap();
    let at = bytes.len() - 64;
    bytes[at] ^= 1;
    std::fs::write(&weights, bytes).unwrap();
    let out = rewarder_once("learner_kill", &scratch.path().join("s"), &[]);
    let newest_name = newest.file_name().unwrap().to_string_lossy().into_owned();
    assert!(
        out.lines()
            .any(|l| l.contains("skipping unreadable checkpoint") && l.contains(&newest_name)),
        "{out}"
    );
    let resumed = out
        .lines()
        .find(|l| l.contains("resumed learner"))
        .unwrap_or_else(|| panic!("{out}"));
    assert!(!resumed.contains(&newest_name), "{resumed}");
}

/// `diver rewarder` on `session` for no update (it publishes its weights once and checkpoints
/// on exit); returns stdout + stderr, asserting success.
fn rewarder_once(test: &str, session: &std::path::Path, extra: &[&str]) -> String {
    let out = diver(test)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args([
            "rewarder",
            "--max-updates",
            "0",
            "--init-weights",
            "models/padg-il.safetensors",
        ])
        .arg("--session-dir")
        .arg(session)
        .args(extra)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{text}");
    text
}

fn versions(out: &str) -> Vec<u64> {
    out.lines()
        .filter(|l| l.contains("published weights"))
        .filter_map(|l| field(l, "version"))
        .collect()
}

/// Without a pipeline: a second start resumes and continues the versions, an unreadable
/// checkpoint is an error that says what to do, and `--fresh` starts over at version 1.
#[test]
fn the_learner_resumes_by_default_and_fresh_starts_over() {
    let scratch = tmpdir("learner_cli");
    let session = scratch.path().join("s");
    let first = rewarder_once("learner_cli", &session, &[]);
    assert_eq!(versions(&first), [1], "{first}");
    assert!(!first.contains("resumed learner"), "{first}");
    let second = rewarder_once("learner_cli", &session, &[]);
    assert!(second.contains("resumed learner"), "{second}");
    assert_eq!(versions(&second), [2], "{second}");

    // Damaged beyond use (the only checkpoint): a clear error, no silent fresh start.
    let ck = session.join("learner/checkpoints/step-00000000/state.json");
    std::fs::write(&ck, b"{").unwrap();
    let out = diver("learner_cli")
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["rewarder", "--max-updates", "0"])
        .arg("--session-dir")
        .arg(&session)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("step-00000000") && err.contains("--fresh"),
        "{err}"
    );

    let fresh = rewarder_once("learner_cli", &session, &["--fresh"]);
    assert_eq!(versions(&fresh), [1], "{fresh}");
    let aside = std::fs::read_dir(session.join("learner"))
        .unwrap()
        .filter_map(|e| e.ok())
        .any(|e| {
            e.file_name()
                .to_string_lossy()
                .starts_with("checkpoints-replaced-")
        });
    assert!(aside, "the old checkpoints were not kept aside");
}

#[test]
fn a_killed_planner_is_answering_again_within_two_seconds() {
    let _one = PIPELINE.lock().unwrap_or_else(|p| p.into_inner());
    let scratch = tmpdir("planner_kill");
    let mut run = pipeline("planner_kill", scratch.path());
    let pid = pid_of(&mut run, "planner", 1);
    // Plans flowing, and the learner's weights reached the planner.
    wait_line(&mut run, 0, Duration::from_secs(60), "plans", is_plan);
    wait_line(
        &mut run,
        0,
        Duration::from_secs(60),
        "weights v3 applied",
        |l| l.contains("[planner]") && l.contains("weights v3 applied"),
    );
    run.drain();
    let before_kill = run.seen.len();
    kill(pid, 9);
    let restart = {
        let _ = pid_of(&mut run, "planner", 2);
        let i = run.seen.len() - 1;
        (i, Instant::now())
    };
    let first = wait_line(
        &mut run,
        restart.0,
        Duration::from_secs(10),
        "a plan after the restart",
        is_plan,
    );
    let took = restart.1.elapsed();
    // The last version the learner published before the restart (or later) is live in the
    // new planner from the start.
    let applied = |lines: &[String]| -> Vec<u64> {
        lines
            .iter()
            .filter(|l| l.contains("[planner]") && l.contains(" applied ("))
            .filter_map(|l| {
                l.split("weights v")
                    .nth(1)?
                    .split_whitespace()
                    .next()?
                    .parse()
                    .ok()
            })
            .collect()
    };
    let live_before = applied(&run.seen[..before_kill])
        .into_iter()
        .max()
        .unwrap_or(0);
    let started_with = run.seen[before_kill..first].iter().any(|l| {
        l.contains("[planner]")
            && l.split("started with the learner's newest weights v")
                .nth(1)
                .and_then(|v| v.trim().parse::<u64>().ok())
                .is_some_and(|v| v >= live_before)
    });
    // Ten plans after the restart: the worlds run again.
    let mut after = first;
    for _ in 0..10 {
        after = wait_line(
            &mut run,
            after + 1,
            Duration::from_secs(10),
            "plans after the restart",
            is_plan,
        );
    }
    eprintln!(
        "MEASURED planner: restart -> first plan {:.2} s",
        took.as_secs_f64()
    );
    assert!(
        took < Duration::from_secs(2),
        "first plan {took:?} after the restart"
    );
    assert!(
        started_with,
        "the restarted planner did not start with the learner's weights (v{live_before} or \
         newer):\n{}",
        run.seen[before_kill..].join("\n")
    );
    assert!(
        run.count("re-sent the scene") >= 1,
        "{}",
        run.seen.join("\n")
    );
    assert_eq!(run.count("is not newer"), 0, "{}", run.seen.join("\n"));
    kill(run.child.id() as i32, 2);
    let status = run
        .wait_exit(Duration::from_secs(30))
        .expect("launch did not stop");
    assert!(status.success(), "{}", run.seen.join("\n"));
}

#[test]
fn a_stopped_planner_resumes_the_pipeline_on_sigcont() {
    let _one = PIPELINE.lock().unwrap_or_else(|p| p.into_inner());
    let scratch = tmpdir("planner_stop");
    let mut run = pipeline("planner_stop", scratch.path());
    let pid = pid_of(&mut run, "planner", 1);
    wait_line(&mut run, 0, Duration::from_secs(60), "plans", is_plan);
    run.drain();
    kill(pid, 19); // SIGSTOP
    std::thread::sleep(Duration::from_millis(2500));
    run.drain();
    let stopped_at = run.seen.len();
    kill(pid, 18); // SIGCONT
    let cont = Instant::now();
    let mut after = wait_line(
        &mut run,
        stopped_at,
        Duration::from_secs(10),
        "plans after SIGCONT",
        is_plan,
    );
    let took = cont.elapsed();
    for _ in 0..10 {
        after = wait_line(
            &mut run,
            after + 1,
            Duration::from_secs(10),
            "plans after SIGCONT",
            is_plan,
        );
    }
    eprintln!(
        "MEASURED planner: SIGCONT -> first plan {:.2} s",
        took.as_secs_f64()
    );
    assert!(
        took < Duration::from_secs(2),
        "first plan {took:?} after SIGCONT"
    );
    assert!(
        run.count("re-sent the scene") >= 1,
        "{}",
        run.seen.join("\n")
    );
    assert_eq!(
        run.count("generation=2"),
        0,
        "a node was restarted: {}",
        run.seen.join("\n")
    );
    kill(run.child.id() as i32, 2);
    let status = run
        .wait_exit(Duration::from_secs(30))
        .expect("launch did not stop");
    assert!(status.success(), "{}", run.seen.join("\n"));
}
