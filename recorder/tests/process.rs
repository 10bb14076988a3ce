//! The recorder and replay as processes on a real bus, each test under its own iceoryx2
//! prefix: SIGINT finishes the file, `kill -9` loses only what was not flushed, replay keeps
//! time (`--rate`) and re-sends static topics after `--start-offset`.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use common::*;
use diver_bus::{Bus, BusOptions, OwnedFrame, PREFIX_ENV, Publisher, TopicSpec, topics};
use diver_recorder::{ReplayArgs, WriterOptions};

fn prefix(test: &str) -> String {
    format!("dvr_{}_{test}_", std::process::id())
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

/// Starts `diver-recorder record` and waits for its ready event.
fn start_recorder(test: &str, bus: &Bus, out: &Path, extra: &[&str]) -> Child {
    let ready = bus.ready_listener("recorder").unwrap();
    let child = Command::new(env!("CARGO_BIN_EXE_diver-recorder"))
        .args(["record", "--out"])
        .arg(out)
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

fn publish_steps(bus: &Bus, steps: u64) -> u64 {
    let mut scene_pub = bus.publisher(&topics::SCENE).unwrap();
    let mut plan_pub = bus.publisher(&topics::PLAN).unwrap();
    let mut map_pub = bus.publisher(&topics::MAP).unwrap();
    let mut weights_pub = bus.publisher(&topics::WEIGHTS).unwrap();
    send(&mut map_pub, &map());
    send(&mut weights_pub, &weights(1, &weights_bytes(1)));
    let mut n = 0;
    for step in 0..steps {
        for world in 0..2 {
            let s = scene(world, n, step);
            send(&mut scene_pub, &s);
            send(&mut plan_pub, &plan_for(&s, 1, seed_of(&s)));
            n += 1;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    n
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

fn last_json_line(child: &mut Child) -> serde_json::Value {
    let mut s = String::new();
    std::io::Read::read_to_string(child.stdout.as_mut().unwrap(), &mut s).unwrap();
    serde_json::from_str(s.lines().last().unwrap_or("null")).unwrap()
}

#[test]
fn sigint_finishes_the_file_with_every_frame_and_no_drops() {
    let scratch = tmp_dir("sigint");
    let dir = scratch.path();
    let out = dir.join("session.mcap");
    let b = bus("sigint", "publisher");
    let mut rec = start_recorder("sigint", &b, &out, &["--flush-ms", "300"]);
    let scenes = publish_steps(&b, 30);
    std::thread::sleep(Duration::from_millis(500));
    let st = Command::new("kill")
        .args(["-INT", &rec.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    assert!(wait_exit(&mut rec, Duration::from_secs(20)).success());
    let report = last_json_line(&mut rec);
    assert_eq!(
        report["stats"]["exact"]["scene"].as_u64(),
        Some(scenes),
        "{report}"
    );
    assert_eq!(
        report["stats"]["exact"]["plan"].as_u64(),
        Some(scenes),
        "{report}"
    );
    let drops: u64 = ["gaps", "rejected"]
        .iter()
        .flat_map(|k| report[k].as_object().unwrap().values())
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(drops, 0, "{report}");
    let info = diver_recorder::info(&out).unwrap();
    assert!(info.complete, "{:?}", info.warning);
    assert_eq!(info.channel("scene").unwrap().messages, scenes);
    assert!(info.attachments.is_empty(), "weights are stored once");
    assert!(
        diver_recorder::verify::weights_by_version(&out)
            .unwrap()
            .contains_key(&1)
    );
    assert!(
        info.metadata
            .iter()
            .any(|(n, f)| n == "diver.git" && f.contains_key("revision"))
    );
    if let Some(py) = python() {
        let r = run_py(py, "check_mcap.py", &[&out]);
        assert_eq!(r["exact"]["frames"].as_u64(), Some(scenes));
    }
}

#[test]
fn sigterm_also_finishes_the_file() {
    let scratch = tmp_dir("sigterm");
    let dir = scratch.path();
    let out = dir.join("session.mcap");
    let b = bus("sigterm", "publisher");
    let mut rec = start_recorder("sigterm", &b, &out, &["--no-foxglove"]);
    let scenes = publish_steps(&b, 5);
    std::thread::sleep(Duration::from_millis(300));
    Command::new("kill")
        .args(["-TERM", &rec.id().to_string()])
        .status()
        .unwrap();
    assert!(wait_exit(&mut rec, Duration::from_secs(20)).success());
    let info = diver_recorder::info(&out).unwrap();
    assert!(info.complete, "{:?}", info.warning);
    assert_eq!(info.channel("scene").unwrap().messages, scenes);
    assert!(
        info.channels.iter().all(|c| !c.topic.starts_with('/')),
        "no Foxglove channels"
    );
}

#[test]
fn kill_9_keeps_everything_up_to_the_last_flush() {
    let scratch = tmp_dir("kill9");
    let dir = scratch.path();
    let killed = dir.join("session.mcap");
    let b = bus("kill9", "publisher");
    let mut rec = start_recorder("kill9", &b, &killed, &["--flush-ms", "200"]);
    let scenes = publish_steps(&b, 20);
    // Several flush intervals pass: all of it is on disk before the kill.
    std::thread::sleep(Duration::from_millis(1200));
    rec.kill().unwrap();
    let _ = rec.wait();
    let info = diver_recorder::info(&killed).unwrap();
    assert!(!info.complete && info.warning.is_some());
    assert_eq!(info.channel("scene").unwrap().messages, scenes);
    let recovered = dir.join("recovered.mcap");
    let r = diver_recorder::recover(&killed, &recovered).unwrap();
    assert!(r.input_warning.is_some());
    let rinfo = diver_recorder::info(&recovered).unwrap();
    assert!(rinfo.complete);
    assert_eq!(rinfo.channel("scene").unwrap().messages, scenes);
    assert_eq!(rinfo.channel("plan").unwrap().messages, scenes);
    if let Some(py) = python() {
        let k = run_py(py, "check_killed.py", &[&killed]);
        assert_eq!(k["channels"]["scene"].as_u64(), Some(scenes), "{k}");
        let c = run_py(py, "check_mcap.py", &[&recovered]);
        assert_eq!(c["exact"]["frames"].as_u64(), Some(scenes), "{c}");
    }
}

/// Subscribes to `spec` in a thread (ports are not Send) and collects frames until `quiet`
/// passes without one (after the first, or after 10 s without any).
fn collect(
    test: &'static str,
    spec: &'static TopicSpec,
    quiet: Duration,
) -> mpsc::Receiver<Vec<OwnedFrame>> {
    let (ready_tx, ready_rx) = mpsc::channel();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let b = bus(test, &format!("sub_{}", spec.name));
        let mut sub = b.subscriber(spec).unwrap();
        ready_tx.send(()).unwrap();
        let mut got = Vec::new();
        // The first frame may take a while (the publisher scans its file first).
        let mut last = Instant::now() + Duration::from_secs(10);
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

fn replay_args(file: PathBuf) -> ReplayArgs {
    ReplayArgs {
        file,
        rate: 1.0,
        looping: false,
        topics: vec![],
        exclude: vec![],
        start_offset: 0.0,
        duration: None,
        start_paused: false,
        as_fast_as_possible: false,
        delay: 0.0,
        verify: None,
        node: "replay".into(),
    }
}

#[test]
fn replay_at_rate_2_takes_half_the_time_and_is_bit_exact() {
    let scratch = tmp_dir("rate");
    let dir = scratch.path();
    let file = dir.join("session.mcap");
    let scenes = write_session(&file, 20, 100, WriterOptions::default());
    let b = bus("rate", "replay");
    let got = collect("rate", &topics::SCENE, Duration::from_millis(1500));
    let one = diver_recorder::replay(&b, &replay_args(file.clone())).unwrap();
    let two = diver_recorder::replay(
        &b,
        &ReplayArgs {
            rate: 2.0,
            ..replay_args(file.clone())
        },
    )
    .unwrap();
    let ratio = one.wall_seconds / two.wall_seconds;
    println!(
        "rate 1: {:.3} s, rate 2: {:.3} s, ratio {ratio:.2}",
        one.wall_seconds, two.wall_seconds
    );
    assert!((one.wall_seconds - one.log_seconds).abs() < 0.2 * one.log_seconds);
    assert!((1.6..=2.4).contains(&ratio), "ratio {ratio}");
    let frames = got.recv().unwrap();
    assert_eq!(frames.len() as u64, 2 * scenes);
    let recorded: Vec<OwnedFrame> = diver_recorder::Frames::open(&file)
        .unwrap()
        .filter_map(|r| match r.unwrap() {
            diver_recorder::Recorded::Frame(f) if f.spec.name == "scene" => Some(f.frame),
            _ => None,
        })
        .collect();
    for (a, b) in frames.iter().zip(recorded.iter().chain(recorded.iter())) {
        assert_eq!(
            a.header().as_bytes(),
            b.header().as_bytes(),
            "header kept as recorded"
        );
        assert_eq!(a.payload(), b.payload());
    }
}

#[test]
fn start_offset_resends_static_topics_first() {
    let scratch = tmp_dir("offset");
    let dir = scratch.path();
    let file = dir.join("session.mcap");
    let scenes = write_session(&file, 20, 100, WriterOptions::default());
    let b = bus("offset", "replay");
    let maps = collect("offset", &topics::MAP, Duration::from_millis(800));
    let scene_rx = collect("offset", &topics::SCENE, Duration::from_millis(800));
    // iceoryx2 delivers to a subscriber only after the subscriber has connected to the new
    // publisher (on its next receive); until then a full buffer silently drops the rest
    // (`NoConnectedReceiverAndBufferIsFull`). An as-fast-as-possible replay of 20 frames into a
    // buffer of 8 hit that 1 time in 6 (8 received) before publishers woke their subscribers
    // and the replay gave them time to connect; no extra delay here.
    let args = ReplayArgs {
        start_offset: 1.0,
        as_fast_as_possible: true,
        delay: 0.0,
        ..replay_args(file)
    };
    let report = diver_recorder::replay(&b, &args).unwrap();
    assert_eq!(report.static_resent, 2, "map and config: {report:?}");
    let maps = maps.recv().unwrap();
    assert_eq!(maps.len(), 1);
    assert_eq!(maps[0].payload(), map().payload());
    let got = scene_rx.recv().unwrap();
    assert_eq!(
        got.len() as u64,
        scenes / 2,
        "steps 10..20 of 2 worlds; published {:?}; received sim times {:?}",
        report.published,
        got.iter()
            .map(|f| f.header().sim_time_ns / 500_000_000)
            .collect::<Vec<_>>()
    );
    assert_eq!(got[0].header().sim_time_ns, 10 * 500_000_000);
}

#[test]
fn a_bad_rate_or_delay_is_refused_before_anything_is_published() {
    let scratch = tmp_dir("badargs");
    let file = scratch.path().join("session.mcap");
    write_session(&file, 2, 100, WriterOptions::default());
    let b = bus("badargs", "replay");
    for (rate, delay) in [
        (0.0, 0.0),
        (f64::NAN, 0.0),
        (1.0, -1.0),
        (1.0, f64::INFINITY),
    ] {
        let args = ReplayArgs {
            rate,
            delay,
            ..replay_args(file.clone())
        };
        let e = diver_recorder::replay(&b, &args).unwrap_err().to_string();
        assert!(e.contains("--rate") || e.contains("--delay"), "{e}");
    }
}

/// `diver-recorder replay` as a process, stdin piped.
fn spawn_replay(test: &str, file: &Path, extra: &[&str]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_diver-recorder"))
        .arg("replay")
        .arg(file)
        .args(extra)
        .env(PREFIX_ENV, prefix(test))
        .env("RUST_LOG", "warn")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap()
}

#[test]
fn start_paused_waits_for_space_and_loop_repeats_until_sigint() {
    let scratch = tmp_dir("paused");
    let dir = scratch.path();
    let file = dir.join("session.mcap");
    write_session(&file, 10, 50, WriterOptions::default());
    let mut paused = spawn_replay(
        "paused",
        &file,
        &["--start-paused", "--as-fast-as-possible"],
    );
    std::thread::sleep(Duration::from_millis(800));
    assert!(
        paused.try_wait().unwrap().is_none(),
        "played before space was pressed"
    );
    std::io::Write::write_all(paused.stdin.as_mut().unwrap(), b" ").unwrap();
    assert!(wait_exit(&mut paused, Duration::from_secs(20)).success());
    let report = last_json_line(&mut paused);
    assert_eq!(report["published"]["scene"].as_u64(), Some(20), "{report}");

    let mut looping = spawn_replay("paused", &file, &["--loop", "--rate", "4"]);
    std::thread::sleep(Duration::from_millis(1500));
    Command::new("kill")
        .args(["-INT", &looping.id().to_string()])
        .status()
        .unwrap();
    assert!(wait_exit(&mut looping, Duration::from_secs(20)).success());
    let report = last_json_line(&mut looping);
    assert!(report["loops"].as_u64().unwrap() >= 2, "{report}");
}

#[test]
fn duration_and_topic_filters_limit_what_is_published() {
    let scratch = tmp_dir("window");
    let dir = scratch.path();
    let file = dir.join("session.mcap");
    write_session(&file, 20, 100, WriterOptions::default());
    let b = bus("window", "replay");
    let args = ReplayArgs {
        duration: Some(0.45),
        topics: vec!["scene|plan".into()],
        exclude: vec!["plan".into()],
        as_fast_as_possible: true,
        ..replay_args(file)
    };
    let report = diver_recorder::replay(&b, &args).unwrap();
    let topics: Vec<&String> = report.published.keys().collect();
    assert_eq!(topics, ["scene"]);
    assert_eq!(report.published["scene"], 10, "steps 0..=4 of 2 worlds");
}
