//! A session is a folder: a recorder restarted after `kill -9` recovers the unfinished file in
//! place and writes the next one, `--max-file-size` splits a recording into files that each
//! stand alone, and `info`/`replay` read the folder's files in order as one session. Real
//! recorder processes on a real bus, each test under its own iceoryx2 prefix.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use common::*;
use diver_bus::{Bus, BusOptions, OwnedFrame, PREFIX_ENV, Publisher, topics};

const RECORDER: &str = env!("CARGO_BIN_EXE_diver-recorder");

fn prefix(test: &str) -> String {
    format!("dvs_{}_{test}_", std::process::id())
}

fn bus(test: &str, node: &str) -> Bus {
    Bus::with_options(
        node,
        BusOptions {
            prefix: Some(prefix(test)),
            ..BusOptions::default()
        },
    )
    .unwrap()
}

/// Starts `diver-recorder record --session-dir DIR` and waits for its ready event.
fn start_recorder(test: &str, bus: &Bus, dir: &Path, extra: &[&str]) -> Child {
    let ready = bus.ready_listener("recorder").unwrap();
    let child = Command::new(RECORDER)
        .args(["record", "--session-dir"])
        .arg(dir)
        .args(extra)
        .env(PREFIX_ENV, prefix(test))
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    assert!(
        ready.wait(Duration::from_secs(20)).unwrap(),
        "recorder not ready"
    );
    child
}

struct Publishers {
    scene: Publisher,
    plan: Publisher,
    /// Scenes sent so far (the next scene's sequence).
    sent: u64,
}

impl Publishers {
    fn new(bus: &Bus) -> Publishers {
        let mut map_pub = bus.publisher(&topics::MAP).unwrap();
        let mut weights_pub = bus.publisher(&topics::WEIGHTS).unwrap();
        let p = Publishers {
            scene: bus.publisher(&topics::SCENE).unwrap(),
            plan: bus.publisher(&topics::PLAN).unwrap(),
            sent: 0,
        };
        send(&mut map_pub, &map());
        send(&mut weights_pub, &weights(1, &weights_bytes(1)));
        p
    }

    /// Publishers are made after the recorder is up, so it sees the map and weights frames.
    /// `steps` steps of 2 worlds, `pause` apart; scene sequences continue across calls.
    fn steps(&mut self, steps: u64, pause: Duration) {
        for _ in 0..steps {
            for world in 0..2 {
                let s = scene(world, self.sent, self.sent / 2);
                send(&mut self.scene, &s);
                send(&mut self.plan, &plan_for(&s, 1, seed_of(&s)));
                self.sent += 1;
            }
            std::thread::sleep(pause);
        }
    }
}

fn send(p: &mut Publisher, f: &OwnedFrame) {
    p.send_raw(f.header(), f.payload()).unwrap();
}

fn wait_exit(child: &mut Child, timeout: Duration) -> std::process::ExitStatus {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            return st;
        }
        assert!(Instant::now() < deadline, "process did not exit");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn sigint(child: &mut Child) {
    let st = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let status = wait_exit(child, Duration::from_secs(20));
    assert!(
        status.success(),
        "recorder ended by {status:?} after SIGINT"
    );
}

fn last_json_line(child: &mut Child) -> serde_json::Value {
    let mut s = String::new();
    std::io::Read::read_to_string(child.stdout.as_mut().unwrap(), &mut s).unwrap();
    serde_json::from_str(s.lines().last().unwrap_or("null")).unwrap()
}

fn run_ok(cmd: &mut Command) -> Output {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{cmd:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn files_of(dir: &Path) -> Vec<PathBuf> {
    diver_recorder::files::inputs(dir).unwrap()
}

/// Collects scene frames published under `test`'s prefix until `quiet` passes without one.
fn collect_scenes(test: &'static str, quiet: Duration) -> mpsc::Receiver<Vec<OwnedFrame>> {
    let (ready_tx, ready_rx) = mpsc::channel();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let b = bus(test, "sub_scene");
        let mut sub = b.subscriber(&topics::SCENE).unwrap();
        ready_tx.send(()).unwrap();
        let mut got = Vec::new();
        let mut last = Instant::now() + Duration::from_secs(15);
        while Instant::now() < last + quiet {
            if let Some(f) = sub.recv_timeout(Duration::from_millis(100)).unwrap() {
                got.push(f.view().to_owned());
                last = Instant::now();
            }
        }
        let _ = tx.send(got);
    });
    ready_rx.recv().unwrap();
    rx
}

#[test]
fn a_restarted_recorder_recovers_the_killed_file_and_writes_the_next() {
    let scratch = tmp_dir("restart");
    let dir = scratch.path().join("session");
    let b = bus("restart", "publisher");
    let mut first = start_recorder("restart", &b, &dir, &["--flush-ms", "200"]);
    let mut pubs = Publishers::new(&b);
    pubs.steps(15, Duration::from_millis(5));
    let n1 = pubs.sent;
    // Several flush intervals: all of it is on disk before the kill.
    std::thread::sleep(Duration::from_millis(1200));
    first.kill().unwrap();
    let _ = first.wait();
    let killed = dir.join("session.mcap");
    assert!(!diver_recorder::files::is_finished(&killed).unwrap());

    let mut second = start_recorder("restart", &b, &dir, &["--flush-ms", "200"]);
    pubs.steps(10, Duration::from_millis(5));
    let n2 = pubs.sent - n1;
    std::thread::sleep(Duration::from_millis(600));
    sigint(&mut second);
    let report = last_json_line(&mut second);
    assert_eq!(
        report["recovered"],
        serde_json::json!([killed.display().to_string()]),
        "{report}"
    );

    let files = files_of(&dir);
    assert_eq!(files, [killed.clone(), dir.join("session-001.mcap")]);
    let a = diver_recorder::info(&files[0]).unwrap();
    assert!(a.complete, "recovered in place: {:?}", a.warning);
    assert_eq!(
        a.channel("scene").unwrap().messages,
        n1,
        "nothing of the first lost"
    );
    let b2 = diver_recorder::info(&files[1]).unwrap();
    assert!(b2.complete);
    assert_eq!(b2.channel("scene").unwrap().messages, n2);
    assert!(
        !dir.join(".session.mcap.recovering").exists(),
        "no temporary file left"
    );

    // `info DIR`: each file and the totals.
    let out = run_ok(Command::new(RECORDER).args(["info", "--json"]).arg(&dir));
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(j["files"].as_array().unwrap().len(), 2, "{j}");
    assert_eq!(
        j["topics"]["scene"]["messages"].as_u64(),
        Some(n1 + n2),
        "{j}"
    );
    let text = run_ok(Command::new(RECORDER).arg("info").arg(&dir));
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(
        text.contains("== file 2 of 2 ==") && text.contains("files:       2"),
        "{text}"
    );

    // `replay DIR`: both files' scenes, in order.
    let got = collect_scenes("restart", Duration::from_millis(1500));
    let mut replay = Command::new(RECORDER)
        .arg("replay")
        .arg(&dir)
        .args(["--topics", "scene", "--rate", "4"])
        .env(PREFIX_ENV, prefix("restart"))
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    assert!(wait_exit(&mut replay, Duration::from_secs(60)).success());
    let r = last_json_line(&mut replay);
    assert_eq!(r["published"]["scene"].as_u64(), Some(n1 + n2), "{r}");
    let frames = got.recv().unwrap();
    let seqs: Vec<u64> = frames.iter().map(|f| f.header().sequence).collect();
    assert_eq!(seqs, (0..n1 + n2).collect::<Vec<_>>());

    if let Some(py) = python() {
        for (f, n) in files.iter().zip([n1, n2]) {
            let c = run_py(py, "check_mcap.py", &[f]);
            assert_eq!(
                c["exact"]["frames"].as_u64(),
                Some(n),
                "{}: {c}",
                f.display()
            );
        }
    }
}

#[test]
fn max_file_size_splits_into_files_that_each_stand_alone() {
    let scratch = tmp_dir("split");
    let dir = scratch.path().join("session");
    let b = bus("split", "publisher");
    let mut rec = start_recorder(
        "split",
        &b,
        &dir,
        &["--flush-ms", "100", "--max-file-size", "30000"],
    );
    let mut pubs = Publishers::new(&b);
    pubs.steps(40, Duration::from_millis(30));
    std::thread::sleep(Duration::from_millis(400));
    sigint(&mut rec);
    let report = last_json_line(&mut rec);
    let files = files_of(&dir);
    assert!(files.len() >= 3, "{} files: {report}", files.len());
    assert_eq!(report["files"].as_array().unwrap().len(), files.len());
    assert_eq!(report["stats"]["exact"]["scene"].as_u64(), Some(pubs.sent));
    let mut scenes = 0;
    for f in &files {
        let i = diver_recorder::info(f).unwrap();
        assert!(i.complete, "{}: {:?}", f.display(), i.warning);
        // Each file carries the map view and the newest weights, so it opens alone.
        assert!(i.channel("/viz/map").is_some(), "{}: no map", f.display());
        assert!(
            diver_recorder::verify::weights_by_version(f)
                .unwrap()
                .contains_key(&1),
            "{}: no weights",
            f.display()
        );
        assert!(
            i.metadata.iter().any(|(n, _)| n == "diver.session"),
            "{}",
            f.display()
        );
        scenes += i.channel("scene").map_or(0, |c| c.messages);
    }
    assert_eq!(scenes, pubs.sent, "each frame in exactly one file");
    // The exact channels across the files hold each frame once: the weights frame too.
    let out = run_ok(Command::new(RECORDER).args(["info", "--json"]).arg(&dir));
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(j["topics"]["weights"]["messages"].as_u64(), Some(1), "{j}");
    assert_eq!(j["topics"]["map"]["messages"].as_u64(), Some(1), "{j}");
    if let Some(py) = python() {
        for f in &files {
            let n = diver_recorder::info(f)
                .unwrap()
                .channel("scene")
                .map_or(0, |c| c.messages);
            if n == 0 {
                continue;
            }
            let c = run_py(py, "check_mcap.py", &[f]);
            assert_eq!(
                c["exact"]["frames"].as_u64(),
                Some(n),
                "{}: {c}",
                f.display()
            );
        }
    }
}

#[test]
fn max_duration_starts_the_next_file_on_time() {
    let scratch = tmp_dir("duration");
    let dir = scratch.path().join("session");
    let b = bus("duration", "publisher");
    let mut rec = start_recorder(
        "duration",
        &b,
        &dir,
        &[
            "--flush-ms",
            "100",
            "--max-duration",
            "0.5",
            "--no-foxglove",
        ],
    );
    let mut pubs = Publishers::new(&b);
    let started = Instant::now();
    pubs.steps(60, Duration::from_millis(25));
    let seconds = started.elapsed().as_secs_f64();
    sigint(&mut rec);
    let files = files_of(&dir);
    // One file per 0.5 s of recording, give or take the first and the last.
    let expected = (seconds / 0.5) as usize;
    assert!(
        files.len() + 1 >= expected && files.len() <= expected + 2,
        "{} files over {seconds:.2} s",
        files.len()
    );
    let mut scenes = 0;
    let mut last_end = 0;
    for f in &files {
        let i = diver_recorder::info(f).unwrap();
        assert!(i.complete, "{}", f.display());
        if let (Some(a), Some(z)) = (i.start_ns, i.end_ns) {
            assert!(a >= last_end, "files in time order");
            last_end = z;
        }
        scenes += i.channel("scene").map_or(0, |c| c.messages);
    }
    assert_eq!(scenes, pubs.sent);
}

#[test]
fn a_second_recorder_never_writes_over_an_existing_file() {
    let scratch = tmp_dir("second");
    let dir = scratch.path().join("session");
    std::fs::create_dir_all(&dir).unwrap();
    // A finished file and an empty one that is not MCAP at all.
    let scenes = write_session(
        &dir.join("session.mcap"),
        3,
        100,
        diver_recorder::WriterOptions::default(),
    );
    let before = std::fs::read(dir.join("session.mcap")).unwrap();
    std::fs::write(dir.join("session-001.mcap"), b"").unwrap();
    let b = bus("second", "publisher");
    let mut rec = start_recorder("second", &b, &dir, &["--no-foxglove"]);
    sigint(&mut rec);
    let report = last_json_line(&mut rec);
    assert_eq!(
        report["path"].as_str(),
        Some(dir.join("session-002.mcap").to_str().unwrap()),
        "{report}"
    );
    assert_eq!(std::fs::read(dir.join("session.mcap")).unwrap(), before);
    assert_eq!(
        std::fs::read(dir.join("session-001.mcap")).unwrap(),
        b"",
        "an unrecoverable file is left as it was"
    );
    // The folder still reads: the empty file is skipped with a warning.
    let frames: Vec<_> = diver_recorder::Frames::open(&dir)
        .unwrap()
        .filter_map(|r| match r.unwrap() {
            diver_recorder::Recorded::Frame(f) if f.spec.name == "scene" => Some(f),
            _ => None,
        })
        .collect();
    assert_eq!(frames.len() as u64, scenes);
}
