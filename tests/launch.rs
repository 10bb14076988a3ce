//! The launcher against real processes: config errors, restart policy, kill -9 of nodes and
//! of the launcher, clean stops.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use std::time::Duration;

use common::*;

fn write(dir: &std::path::Path, name: &str, text: &str) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// `diver launch PATH` under the test's iceoryx2 prefix, with its session in `dir/s`.
fn launch(test: &str, path: &std::path::Path, dir: &std::path::Path) -> Running {
    let mut c = diver(test);
    c.arg("launch")
        .arg(path)
        .arg("--session-dir")
        .arg(dir.join("s"));
    Running::spawn(c)
}

#[test]
fn malformed_launch_files_name_line_and_column_and_exit_2() {
    let scratch = tmpdir("malformed");
    let dir = scratch.path();
    let cases = [
        (
            "unknown.toml",
            "[[node]]\nname = 'a'\ncmd = 'true'\nbogus = 1\n",
            ":4:1:",
            "unknown field",
        ),
        (
            "type.toml",
            "[[node]]\nname = 'a'\ncmd = 'true'\nmax_restarts = 'lots'\n",
            ":4:16:",
            "invalid type",
        ),
        (
            "dup.toml",
            "[[node]]\nname = 'a'\ncmd = 'true'\n[[node]]\nname = 'a'\ncmd = 'true'\n",
            ":5:8:",
            "duplicate node name",
        ),
        (
            "cycle.toml",
            "[[node]]\nname = 'a'\ncmd = 'true'\ndepends_on = ['b']\n[[node]]\nname = 'b'\ncmd = 'true'\ndepends_on = ['a']\n",
            ":4:",
            "cycle",
        ),
        (
            "unknown_dep.toml",
            "[[node]]\nname = 'a'\ncmd = 'true'\ndepends_on = ['zz']\n",
            ":4:15:",
            "unknown node 'zz'",
        ),
        (
            "restart.toml",
            "[[node]]\nname = 'a'\ncmd = 'true'\nrestart = 'sometimes'\n",
            ":4:",
            "unknown variant",
        ),
        (
            "topic.toml",
            "[bridge]\ntopics = [{ name = 'nope' }]\n",
            ":2:",
            "unknown topic",
        ),
    ];
    for (file, text, pos, what) in cases {
        let path = write(dir, file, text);
        let out = diver("malformed")
            .arg("launch")
            .arg(&path)
            .arg("--session-dir")
            .arg(dir.join("s"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{file}: {err}");
        assert!(
            err.contains(&format!("{}{pos}", path.display())),
            "{file}: expected position {pos} in {err}"
        );
        assert!(err.contains(what), "{file}: expected '{what}' in {err}");
    }
    assert!(!dir.join("s").exists(), "nothing may start on a bad file");
}

#[test]
fn failing_node_is_restarted_with_backoff_then_given_up() {
    let scratch = tmpdir("giveup");
    let dir = scratch.path();
    let path = write(
        dir,
        "l.toml",
        "[[node]]\nname = 'flaky'\ncmd = 'sh'\nargs = ['-c', 'echo hello; exit 3']\nrestart = 'on-failure'\nmax_restarts = 2\nrestart_delay_ms = 50\n",
    );
    let mut run = launch("giveup", &path, dir);
    let status = run
        .wait_exit(Duration::from_secs(20))
        .expect("launcher did not exit");
    assert!(
        !status.success(),
        "a required node gave up: exit must be non-zero"
    );
    assert_eq!(run.count("started"), 3, "{}", run.seen.join("\n"));
    assert!(run.count("exited with status 3") >= 3);
    assert_eq!(run.count("giving up"), 1);
    assert_eq!(run.count("[flaky] hello"), 3, "prefixed output");
    let log = std::fs::read_to_string(dir.join("s/logs/flaky.log")).unwrap();
    assert_eq!(log.matches("hello").count(), 3);
}

#[test]
fn killed_node_is_restarted_and_sigint_stops_everything_cleanly() {
    let scratch = tmpdir("restart");
    let dir = scratch.path();
    let path = write(
        dir,
        "l.toml",
        "[[node]]\nname = 'a'\ncmd = 'sleep'\nargs = ['60']\nrestart = 'always'\nrestart_delay_ms = 10\n\
         [[node]]\nname = 'b'\ncmd = 'sleep'\nargs = ['60']\nstop_timeout_s = 2\nrestart = 'on-failure'\n",
    );
    let mut run = launch("restart", &path, dir);
    let first = pid_in(&run.wait_for("node=a pid=", Duration::from_secs(10)));
    let b = pid_in(&run.wait_for("node=b pid=", Duration::from_secs(10)));
    kill(first, 9);
    run.wait_for("killed by signal 9", Duration::from_secs(10));
    let line = run.wait_for("generation=2", Duration::from_secs(10));
    let second = pid_in(&line);
    assert_ne!(first, second);
    assert!(!gone(second));
    kill(run.child.id() as i32, 2); // SIGINT
    let status = run
        .wait_exit(Duration::from_secs(10))
        .expect("launcher did not stop");
    assert!(
        status.success(),
        "clean stop must exit 0: {}",
        run.seen.join("\n")
    );
    std::thread::sleep(Duration::from_millis(100));
    assert!(gone(second) && gone(b), "children survived the stop");
}

/// Ctrl-C while a `--learner-paced` perception holds its worlds for the learner (no learner
/// here: after four steps it waits for one until `--learner-quiet-s`). The gate's wait saw the
/// SIGINT and iceoryx2 cleared it, so perception held on and the launcher had to SIGTERM it
/// after its stop timeout; it now stops on the SIGINT.
#[test]
fn sigint_stops_a_perception_held_by_the_learner_gate() {
    let scratch = tmpdir("paced_sigint");
    let dir = scratch.path();
    let path = write(
        dir,
        "l.toml",
        "[[node]]\nname = 'perception'\ncmd = 'perception'\n\
         args = ['--worlds', '2', '--driver', 'expert', '--scenario', 'car_following', '--seed', '5', \
         '--learner-paced', '--learner-quiet-s', '60']\nstop_timeout_s = 5\n",
    );
    let mut run = launch("paced_sigint", &path, dir);
    run.wait_for("perception running", Duration::from_secs(60));
    // Its four free steps take well under a second; then it holds for the learner.
    std::thread::sleep(Duration::from_secs(2));
    let t0 = std::time::Instant::now();
    kill(run.child.id() as i32, 2); // SIGINT
    let status = run
        .wait_exit(Duration::from_secs(30))
        .expect("launcher did not stop");
    assert!(status.success(), "{}", run.seen.join("\n"));
    let seen = run.seen.join("\n");
    assert!(
        !seen.contains("sending SIGTERM"),
        "perception ignored the SIGINT and was sent SIGTERM after {:?}:\n{seen}",
        t0.elapsed()
    );
    assert!(
        t0.elapsed() < Duration::from_secs(10),
        "stop took {:?}",
        t0.elapsed()
    );
}

#[test]
fn kill_9_of_the_launcher_leaves_no_child() {
    let scratch = tmpdir("orphans");
    let dir = scratch.path();
    let path = write(
        dir,
        "l.toml",
        "[[node]]\nname = 'a'\ncmd = 'sleep'\nargs = ['60']\n[[node]]\nname = 'b'\ncmd = 'sh'\nargs = ['-c', 'sleep 60']\n",
    );
    let mut run = launch("orphans", &path, dir);
    let a = pid_in(&run.wait_for("node=a pid=", Duration::from_secs(10)));
    let b = pid_in(&run.wait_for("node=b pid=", Duration::from_secs(10)));
    assert!(!gone(a) && !gone(b));
    kill(run.child.id() as i32, 9);
    let _ = run.child.wait();
    let end = std::time::Instant::now() + Duration::from_secs(5);
    while !(gone(a) && gone(b)) && std::time::Instant::now() < end {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(gone(a), "node a (pid {a}) outlived the launcher");
    assert!(gone(b), "node b (pid {b}) outlived the launcher");
}

#[test]
fn dry_run_prints_the_graph() {
    let out = diver("dry")
        .args([
            "launch",
            concat!(env!("CARGO_MANIFEST_DIR"), "/examples/launch/bench.toml"),
            "--dry-run",
        ])
        .output()
        .unwrap();
    let s = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{s}");
    assert!(
        s.contains("1. source") && s.contains("after: source") && s.contains("publishes: [scene]"),
        "{s}"
    );
}

/// A planner (or learner) loading weights trained on another road-edge set than perception
/// publishes is said before anything starts; the matching flag silences it.
#[test]
fn weights_on_other_road_edges_are_said_at_launch() {
    let scratch = tmpdir("edges");
    let ck = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/models/candidates/padg-il-drivable-r8.safetensors"
    );
    let dry = |perception_args: &str| {
        let path = write(
            scratch.path(),
            "l.toml",
            &format!(
                "[[node]]\nname = 'planner'\ncmd = 'planner'\nargs = ['--checkpoint', '{ck}']\n\
                 [[node]]\nname = 'perception'\ncmd = 'perception'\nargs = [{perception_args}]\n\
                 depends_on = ['planner']\n"
            ),
        );
        let out = diver("edges")
            .args(["launch"])
            .arg(&path)
            .arg("--dry-run")
            .output()
            .unwrap();
        assert!(out.status.success(), "{out:?}");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let err = dry("'--worlds', '1'");
    assert!(
        err.contains("node planner")
            && err.contains("trained on road edges drivable")
            && err.contains("publishes lane-bounds"),
        "{err}"
    );
    assert!(!dry("'--map-edges', 'drivable'").contains("trained on road edges"));
}

#[test]
fn required_dependency_failing_at_startup_fails_the_launch() {
    let scratch = tmpdir("startfail");
    let dir = scratch.path();
    let path = write(
        dir,
        "l.toml",
        "[[node]]\nname = 'dep'\ncmd = 'sh'\nargs = ['-c', 'exit 4']\nwait_ready = true\n\
         [[node]]\nname = 'after'\ncmd = 'sleep'\nargs = ['60']\ndepends_on = ['dep']\n",
    );
    let mut run = launch("startfail", &path, dir);
    let status = run
        .wait_exit(Duration::from_secs(20))
        .expect("launcher did not exit");
    assert!(!status.success(), "{}", run.seen.join("\n"));
    assert_eq!(
        run.count("node=after"),
        0,
        "a dependent started after its dependency failed"
    );
    assert_eq!(
        run.count("required node 'dep' exited with status 4"),
        1,
        "{}",
        run.seen.join("\n")
    );
}

/// A planner whose checkpoint does not exist exits 66 (missing input), and the launcher fails it
/// at once instead of restarting it into the same error `max_restarts` times.
#[test]
fn a_missing_checkpoint_is_not_restarted() {
    let scratch = tmpdir("noinput");
    let dir = scratch.path();
    let path = write(
        dir,
        "l.toml",
        "[[node]]\nname = 'planner'\ncmd = 'planner'\nargs = ['--checkpoint', 'missing.safetensors']\n\
         restart = 'always'\nrestart_delay_ms = 10\n",
    );
    let mut run = launch("noinput", &path, dir);
    let status = run
        .wait_exit(Duration::from_secs(30))
        .expect("launcher did not exit");
    let seen = run.seen.join("\n");
    assert!(!status.success(), "{seen}");
    assert_eq!(run.count("started"), 1, "restarted: {seen}");
    assert_eq!(run.count("generation=2"), 0, "restarted: {seen}");
    assert_eq!(
        run.count("exited with status 66, which says a restart cannot help"),
        1,
        "{seen}"
    );
    assert_eq!(
        run.count("required node 'planner' exited with status 66"),
        1,
        "{seen}"
    );
    assert!(seen.contains("missing.safetensors"), "{seen}");
}

/// A rebuilt (replaced or deleted) `diver` binary under a running launch: the launcher still
/// restarts its diver nodes, running the image it runs itself. (It used to spawn
/// `…/diver (deleted)` and every restart failed with "No such file or directory".)
#[test]
fn nodes_restart_after_the_binary_file_is_deleted() {
    let scratch = tmpdir("deleted_exe");
    let dir = scratch.path();
    let exe = dir.join("diver-copy");
    // Copied by a `cp` child, not `std::fs::copy`: the copy's write descriptor must never be
    // open in this test process, where another test thread's fork (before its exec) can inherit
    // it and make our exec of the copy fail with ETXTBSY ("Text file busy"), as in CI at d132239.
    let copied = std::process::Command::new("cp")
        .arg(env!("CARGO_BIN_EXE_diver"))
        .arg(&exe)
        .status()
        .unwrap();
    assert!(copied.success(), "cp failed: {copied}");
    let path = write(
        dir,
        "l.toml",
        "[[node]]\nname = 'src'\ncmd = 'bench'\nargs = ['source', '--topic', 'scene', '--hz', '5']\n\
         restart = 'always'\nrestart_delay_ms = 10\npublishes = ['scene']\nsubscribes = []\n",
    );
    let mut c = std::process::Command::new(&exe);
    c.env("DIVER_IPC_PREFIX", prefix("deleted_exe"))
        .env("RUST_LOG", "info")
        .env_remove("DIVER_NODE_NAME")
        .stdin(std::process::Stdio::null())
        .arg("launch")
        .arg(&path)
        .arg("--session-dir")
        .arg(dir.join("s"));
    let mut run = Running::spawn(c);
    let first = pid_in(&run.wait_for("node=src pid=", Duration::from_secs(20)));
    std::fs::remove_file(&exe).unwrap();
    kill(first, 9);
    let line = run.wait_for("generation=2", Duration::from_secs(20));
    let second = pid_in(&line);
    std::thread::sleep(Duration::from_millis(500));
    assert!(
        !gone(second),
        "the restarted node died: {}",
        run.seen.join("\n")
    );
    kill(run.child.id() as i32, 2);
    let status = run
        .wait_exit(Duration::from_secs(10))
        .expect("launcher did not stop");
    assert!(status.success(), "{}", run.seen.join("\n"));
}
