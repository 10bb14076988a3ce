//! Helpers for the multi-process tests: run `diver` under a per-test iceoryx2 prefix.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

pub fn prefix(test: &str) -> String {
    format!("dvl_{}_{test}_", std::process::id())
}

/// A scratch folder for one test, removed when it drops; set `DIVER_KEEP_TEST_DIRS=1` to keep it
/// for a post-mortem. (Each pipeline run writes ~150 MB; 100 leaked folders filled a CI disk.)
pub fn tmpdir(test: &str) -> tempfile::TempDir {
    let mut d = tempfile::Builder::new()
        .prefix(&format!("diver-test-{test}-"))
        .tempdir()
        .unwrap();
    d.disable_cleanup(std::env::var_os("DIVER_KEEP_TEST_DIRS").is_some());
    d
}

pub fn diver(test: &str) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_diver"));
    c.env("DIVER_IPC_PREFIX", prefix(test))
        .env("RUST_LOG", "info")
        .env_remove("DIVER_NODE_NAME")
        .stdin(Stdio::null());
    c
}

/// The stages of `diver train recipe --toy` (two DAgger rounds), in order.
pub const TOY_RECIPE_STAGES: [&str; 10] = [
    "cache",
    "il",
    "cache-dagger",
    "il-dagger",
    "cache-dagger-2",
    "il-dagger-2",
    "val-il",
    "grpo",
    "val-grpo",
    "eval-val",
];

pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A running process whose stdout+stderr lines are collected on threads.
pub struct Running {
    pub child: Child,
    lines: mpsc::Receiver<String>,
    pub seen: Vec<String>,
}

impl Running {
    pub fn spawn(mut cmd: Command) -> Running {
        let mut child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let (tx, rx) = mpsc::channel();
        for stream in [
            Box::new(child.stdout.take().unwrap()) as Box<dyn std::io::Read + Send>,
            Box::new(child.stderr.take().unwrap()),
        ] {
            let tx = tx.clone();
            std::thread::spawn(move || {
                for l in BufReader::new(stream).lines().map_while(Result::ok) {
                    let _ = tx.send(l);
                }
            });
        }
        Running {
            child,
            lines: rx,
            seen: Vec::new(),
        }
    }

    /// Waits for a line containing `needle`; returns it.
    pub fn wait_for(&mut self, needle: &str, timeout: Duration) -> String {
        let end = Instant::now() + timeout;
        if let Some(l) = self.seen.iter().find(|l| l.contains(needle)) {
            return l.clone();
        }
        loop {
            let left = end.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(l) => {
                    self.seen.push(l.clone());
                    if l.contains(needle) {
                        return l;
                    }
                }
                Err(_) => panic!(
                    "no line with '{needle}' within {timeout:?}; saw:\n{}",
                    self.seen.join("\n")
                ),
            }
        }
    }

    pub fn drain(&mut self) {
        while let Ok(l) = self.lines.try_recv() {
            self.seen.push(l);
        }
    }

    pub fn count(&mut self, needle: &str) -> usize {
        self.drain();
        self.seen.iter().filter(|l| l.contains(needle)).count()
    }

    pub fn wait_exit(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let end = Instant::now() + timeout;
        loop {
            if let Ok(Some(s)) = self.child.try_wait() {
                // The reader threads may not have passed on the last lines yet (a launch
                // test once saw the launcher's stderr but none of its stdout): take lines until
                // both pipes have ended, bounded, since a process the child started may hold
                // one open.
                let until = Instant::now() + Duration::from_secs(5);
                while let Ok(l) = self
                    .lines
                    .recv_timeout(until.saturating_duration_since(Instant::now()))
                {
                    self.seen.push(l);
                }
                return Some(s);
            }
            if Instant::now() > end {
                return None;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The `pid=N` field of a tracing line.
pub fn pid_in(line: &str) -> i32 {
    line.split_whitespace()
        .find_map(|w| w.strip_prefix("pid="))
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("no pid in {line}"))
}

/// Whether a process is gone (or a zombie nobody reaped).
pub fn gone(pid: i32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => true,
        Ok(s) => s
            .rsplit(')')
            .next()
            .is_some_and(|rest| rest.trim_start().starts_with('Z')),
    }
}

pub fn kill(pid: i32, sig: i32) {
    unsafe extern "C" {
        fn kill(pid: i32, sig: i32) -> i32;
    }
    unsafe { kill(pid, sig) };
}

pub fn python_has(modules: &[&str]) -> bool {
    let code = modules
        .iter()
        .map(|m| format!("import {m}"))
        .collect::<Vec<_>>()
        .join(";");
    Command::new("python3")
        .args(["-c", &code])
        .status()
        .is_ok_and(|s| s.success())
}

/// In CI missing Python packages are a failure; elsewhere the test is skipped with a reason.
pub fn require_python(modules: &[&str]) -> bool {
    if python_has(modules) {
        return true;
    }
    if std::env::var_os("CI").is_some() {
        panic!("CI must install the Python packages {modules:?} (see .ci/run)");
    }
    eprintln!("SKIP: python3 lacks {modules:?}; pip install eclipse-zenoh numpy safetensors");
    false
}

/// The CommonRoad data the data tests read: `$DIVER_DATA`, default `../shared/data` beside the
/// repository. Missing data fails the test (CI has it) with how to point at it.
pub fn data_dir() -> String {
    let data = std::env::var("DIVER_DATA")
        .unwrap_or_else(|_| concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data").to_string());
    assert!(
        std::path::Path::new(&data).join("commonroad").is_dir(),
        "this test needs the CommonRoad data at {data} (set DIVER_DATA)"
    );
    data
}

/// Runs `cmd` to the end, asserts it exited 0 (showing both streams if not), returns stdout.
/// Runs `cmd`, which must fail with an error (not a panic); returns its stderr.
pub fn failure(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "{cmd:?} should have failed");
    assert!(!err.contains("panicked"), "a panic, not an error: {err}");
    err
}

pub fn stdout_of_success(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{cmd:?} failed: {}\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// The build stamp of the `diver` under test (`diver --version`: `diver 0.1.0 (COMMIT)`).
pub fn diver_build() -> String {
    let v = stdout_of_success(Command::new(env!("CARGO_BIN_EXE_diver")).arg("--version"));
    let stamp = v
        .trim()
        .rsplit_once(" (")
        .and_then(|(_, s)| s.strip_suffix(')'))
        .unwrap_or_else(|| panic!("no build stamp in {v:?}"));
    stamp.to_string()
}

/// `diver launch LAUNCH --for DURATION --session-dir SESSION`, run from the repository root
/// with the shared data, as a user starts a pipeline.
pub fn launch_for(
    test: &str,
    launch: &std::path::Path,
    duration: &str,
    session: &std::path::Path,
) -> Running {
    let mut c = diver(test);
    c.env("DIVER_DATA", data_dir())
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .arg("launch")
        .arg(launch)
        .arg("--for")
        .arg(duration)
        .arg("--session-dir")
        .arg(session);
    Running::spawn(c)
}
