//! The contract between real processes: every test runs a `bus-peer` child under its own
//! iceoryx2 prefix, so tests run in parallel without seeing each other.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use std::io::{BufRead, BufReader};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::time::{Duration, Instant};

use diver_bus::{Bus, BusError, BusOptions, DType, PREFIX_ENV, TensorSpec, TensorsMut, topics};

fn prefix(test: &str) -> String {
    format!("dvt_{}_{test}_", std::process::id())
}

fn bus(test: &str) -> Bus {
    Bus::with_options(
        &format!("test_{test}"),
        BusOptions {
            prefix: Some(prefix(test)),
            ..BusOptions::default()
        },
    )
    .unwrap()
}

struct Peer {
    child: Child,
    out: BufReader<ChildStdout>,
}

impl Peer {
    fn spawn(test: &str, args: &[&str]) -> Peer {
        let mut child = Command::new(env!("CARGO_BIN_EXE_bus-peer"))
            .args(args)
            .env(PREFIX_ENV, prefix(test))
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let out = BufReader::new(child.stdout.take().unwrap());
        Peer { child, out }
    }
    fn line(&mut self) -> String {
        let mut s = String::new();
        self.out.read_line(&mut s).unwrap();
        s.trim().to_string()
    }
    fn wait_ready(&mut self) {
        assert_eq!(self.line(), "ready");
    }
    /// All JSON lines until the final stats line.
    fn results(mut self) -> (Vec<serde_json::Value>, serde_json::Value) {
        let mut frames = Vec::new();
        loop {
            let l = self.line();
            assert!(!l.is_empty(), "peer ended without stats");
            let v: serde_json::Value = serde_json::from_str(&l).unwrap();
            if v.get("stats").is_some() {
                let _ = self.child.wait();
                return (frames, v["stats"].clone());
            }
            frames.push(v);
        }
    }
}

#[test]
fn every_dtype_round_trips_between_processes() {
    let b = bus("dtypes");
    let mut p = b.publisher(&topics::TEST_LOSSLESS).unwrap();
    let mut peer = Peer::spawn(
        "dtypes",
        &["sub", "--topic", "test_lossless", "--count", "1"],
    );
    peer.wait_ready();
    let mut loan = p
        .loan(&[
            TensorSpec::f32("a_f32", &[2, 3]),
            TensorSpec::f64("a_f64", &[2]),
            TensorSpec::i32("a_i32", &[1, 1, 3]),
            TensorSpec::i64("a_i64", &[2, 1, 1, 1]),
            TensorSpec::u8("a_u8", &[5]),
        ])
        .unwrap();
    loan.header_mut().frame_id = 9;
    loan.f32_mut("a_f32")
        .unwrap()
        .copy_from_slice(&[0.5, -1.25, 3.0, 4.0, 1e-3, -7.0]);
    loan.f64_mut("a_f64")
        .unwrap()
        .copy_from_slice(&[1e100, -2.5]);
    loan.i32_mut("a_i32")
        .unwrap()
        .copy_from_slice(&[-1, 0, i32::MAX]);
    loan.i64_mut("a_i64")
        .unwrap()
        .copy_from_slice(&[i64::MIN, 1 << 40]);
    loan.u8_mut("a_u8")
        .unwrap()
        .copy_from_slice(&[0, 1, 127, 128, 255]);
    loan.send().unwrap();
    let (frames, stats) = peer.results();
    assert_eq!(stats["received"], 1);
    let t = &frames[0]["tensors"];
    assert_eq!(frames[0]["frame_id"], 9);
    assert_eq!(t["a_f32"]["shape"], serde_json::json!([2, 3]));
    assert_eq!(
        t["a_f32"]["values"],
        serde_json::json!([0.5, -1.25, 3.0, 4.0, 0.0010000000474974513, -7.0])
    );
    assert_eq!(t["a_f64"]["values"], serde_json::json!([1e100, -2.5]));
    assert_eq!(t["a_i32"]["values"], serde_json::json!([-1, 0, i32::MAX]));
    assert_eq!(
        t["a_i64"]["values"],
        serde_json::json!([i64::MIN, 1i64 << 40])
    );
    assert_eq!(
        t["a_u8"]["values"],
        serde_json::json!([0, 1, 127, 128, 255])
    );
    assert_eq!(t["a_i64"]["dtype"], format!("{:?}", DType::I64));
}

#[test]
fn table_outside_payload_and_nan_are_rejected_and_counted() {
    let b = bus("reject");
    let mut p = b.publisher(&topics::TEST_LOSSLESS).unwrap();
    let mut peer = Peer::spawn(
        "reject",
        &[
            "sub",
            "--topic",
            "test_lossless",
            "--count",
            "3",
            "--finite-check",
        ],
    );
    peer.wait_ready();
    // 1: a buggy writer points its table outside the payload.
    let mut loan = p.loan(&[TensorSpec::f32("x", &[4])]).unwrap();
    loan.header_mut().tensors[0].offset = 1 << 20;
    loan.send().unwrap();
    // 2: NaN with finite-checking on.
    let mut loan = p.loan(&[TensorSpec::f32("x", &[4])]).unwrap();
    loan.f32_mut("x")
        .unwrap()
        .copy_from_slice(&[1.0, f32::NAN, 0.0, 0.0]);
    loan.send().unwrap();
    // 3: a good frame still arrives afterwards.
    let mut loan = p.loan(&[TensorSpec::f32("x", &[4])]).unwrap();
    loan.f32_mut("x")
        .unwrap()
        .copy_from_slice(&[1.0, 2.0, 3.0, 4.0]);
    loan.send().unwrap();
    let (frames, stats) = peer.results();
    assert!(
        frames[0]["error"]
            .as_str()
            .unwrap()
            .contains("outside the payload"),
        "{frames:?}"
    );
    assert!(
        frames[1]["error"].as_str().unwrap().contains("non-finite"),
        "{frames:?}"
    );
    assert_eq!(
        frames[2]["tensors"]["x"]["values"],
        serde_json::json!([1.0, 2.0, 3.0, 4.0])
    );
    assert_eq!(stats["rejected"], 2);
    assert_eq!(stats["received"], 1);
}

#[test]
fn other_contract_version_is_refused_naming_both() {
    let b = bus("version");
    let _p = b.publisher(&topics::TEST_LOSSLESS).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_bus-peer"))
        .args(["sub", "--topic", "test_lossless", "--contract-version", "7"])
        .env(PREFIX_ENV, prefix("version"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("v7") && err.contains("v1"), "{err}");
    // And the other way round, in-process: a v7 node against the v1 service.
    let other = Bus::with_options(
        "test_version_v7",
        BusOptions {
            prefix: Some(prefix("version")),
            contract_version: 7,
            ..BusOptions::default()
        },
    )
    .unwrap();
    match other.publisher(&topics::TEST_LOSSLESS) {
        Err(BusError::ContractMismatch {
            ours: 7, theirs, ..
        }) => assert_eq!(theirs, "1"),
        Err(e) => panic!("wrong error {e}"),
        Ok(_) => panic!("v7 publisher connected to a v1 service"),
    }
}

#[test]
fn latest_only_overwrites_oldest() {
    let b = bus("latest");
    let mut p = b.publisher(&topics::TEST_LATEST).unwrap();
    let mut peer = Peer::spawn(
        "latest",
        &[
            "sub",
            "--topic",
            "test_latest",
            "--count",
            "10",
            "--delay-ms",
            "400",
            "--timeout-ms",
            "1500",
        ],
    );
    peer.wait_ready();
    let t0 = Instant::now();
    for i in 0..10 {
        let mut loan = p.loan(&[TensorSpec::i32("i", &[1])]).unwrap();
        loan.i32_mut("i").unwrap()[0] = i;
        loan.send().unwrap();
    }
    assert!(
        t0.elapsed() < Duration::from_millis(200),
        "latest-only must never block"
    );
    let (frames, stats) = peer.results();
    let got: Vec<i64> = frames
        .iter()
        .map(|f| f["tensors"]["i"]["values"][0].as_i64().unwrap())
        .collect();
    // Buffer of 2: only the newest two survive.
    assert_eq!(got, vec![8, 9]);
    assert_eq!(
        p.stats().blocked.load(std::sync::atomic::Ordering::Relaxed),
        0
    );
    assert_eq!(
        stats["gaps"], 0,
        "gaps are counted only between received samples"
    );
}

#[test]
fn lossless_blocks_and_counts_then_delivers_everything() {
    let b = bus("lossless");
    let mut p = b.publisher(&topics::TEST_LOSSLESS).unwrap();
    let mut peer = Peer::spawn(
        "lossless",
        &[
            "sub",
            "--topic",
            "test_lossless",
            "--count",
            "6",
            "--delay-ms",
            "150",
        ],
    );
    peer.wait_ready();
    let t0 = Instant::now();
    for i in 0..6 {
        let mut loan = p.loan(&[TensorSpec::i32("i", &[1])]).unwrap();
        loan.i32_mut("i").unwrap()[0] = i;
        loan.send().unwrap();
    }
    let blocked_for = t0.elapsed();
    let (frames, _) = peer.results();
    let got: Vec<i64> = frames
        .iter()
        .map(|f| f["tensors"]["i"]["values"][0].as_i64().unwrap())
        .collect();
    assert_eq!(got, (0..6).collect::<Vec<_>>());
    let s = p.stats();
    assert!(s.blocked.load(std::sync::atomic::Ordering::Relaxed) >= 1);
    assert_eq!(s.dropped.load(std::sync::atomic::Ordering::Relaxed), 0);
    assert!(
        blocked_for >= Duration::from_millis(100),
        "publisher waited {blocked_for:?}"
    );
}

#[test]
fn lossless_gives_up_on_a_stuck_subscriber_and_counts_the_drop() {
    let b = bus("stuck");
    let mut p = b.publisher(&topics::TEST_LOSSLESS).unwrap();
    // Subscribes but does not read for 3 s: buffer 2, so the third send waits 300 ms and drops.
    let mut peer = Peer::spawn(
        "stuck",
        &[
            "sub",
            "--topic",
            "test_lossless",
            "--count",
            "3",
            "--delay-ms",
            "3000",
            "--timeout-ms",
            "500",
        ],
    );
    peer.wait_ready();
    for i in 0..3 {
        let mut loan = p.loan(&[TensorSpec::i32("i", &[1])]).unwrap();
        loan.i32_mut("i").unwrap()[0] = i;
        loan.send().unwrap();
    }
    assert_eq!(
        p.stats().dropped.load(std::sync::atomic::Ordering::Relaxed),
        1
    );
    let (frames, _) = peer.results();
    assert_eq!(frames.len(), 2);
}

#[test]
fn late_subscriber_gets_history_and_new_frames() {
    let b = bus("late");
    let mut p = b.publisher(&topics::TEST_LATEST).unwrap();
    let mut loan = p.loan(&[TensorSpec::i32("i", &[1])]).unwrap();
    loan.i32_mut("i").unwrap()[0] = 41;
    loan.send().unwrap();
    let mut peer = Peer::spawn("late", &["sub", "--topic", "test_latest", "--count", "2"]);
    peer.wait_ready();
    std::thread::sleep(Duration::from_millis(50));
    let mut loan = p.loan(&[TensorSpec::i32("i", &[1])]).unwrap();
    loan.i32_mut("i").unwrap()[0] = 42;
    loan.send().unwrap();
    let (frames, _) = peer.results();
    let got: Vec<i64> = frames
        .iter()
        .map(|f| f["tensors"]["i"]["values"][0].as_i64().unwrap())
        .collect();
    assert_eq!(got, vec![41, 42]);
}

#[test]
fn killed_publisher_is_cleaned_on_next_start() {
    // BENCH allows one publisher: a dead one would block the slot until cleaned.
    let mut peer = Peer::spawn("killed", &["pub", "--topic", "bench"]);
    peer.wait_ready();
    let pid = peer.child.id() as i32;
    unsafe { libc_kill(pid) };
    let _ = peer.child.wait();
    let b = bus("killed");
    assert!(b.stale_cleaned() >= 1, "no dead node was cleaned");
    b.publisher(&topics::BENCH)
        .expect("publisher slot freed by cleanup");
}

/// SIGINT sent the moment a node says it is ready, before its first wait: iceoryx2 would
/// install its handlers only at that wait, so the default action killed the process (a
/// recorder test caught it on a busy CI machine). The bus arms them when the node is made: the
/// peer, still sleeping, sees the request at its first wait and ends with its stats line.
#[test]
fn sigint_right_after_ready_is_a_clean_stop() {
    let _b = bus("early_int");
    let mut peer = Peer::spawn(
        "early_int",
        &[
            "sub",
            "--topic",
            "test_lossless",
            "--delay-ms",
            "300",
            "--timeout-ms",
            "20000",
        ],
    );
    peer.wait_ready();
    let started = Instant::now();
    let st = Command::new("kill")
        .args(["-INT", &peer.child.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let mut stats_line = String::new();
    peer.out.read_line(&mut stats_line).unwrap();
    let status = peer.child.wait().unwrap();
    assert!(
        status.success(),
        "peer ended by {status:?}, not by a clean stop"
    );
    let v: serde_json::Value = serde_json::from_str(stats_line.trim()).unwrap();
    assert_eq!(v["stats"]["received"], 0, "{v}");
    assert!(
        started.elapsed() < Duration::from_secs(10),
        "the stop waited for the receive timeout"
    );
}

unsafe fn libc_kill(pid: i32) {
    unsafe extern "C" {
        fn kill(pid: i32, sig: i32) -> i32;
    }
    unsafe { kill(pid, 9) };
}

/// A subscriber SIGKILLed with a full buffer would hold a lossless publisher for
/// `block_timeout_ms` on every frame (and drop them): the publisher's wait removes dead nodes,
/// which disconnects the dead subscriber and ends the wait at once, with nothing dropped.
#[test]
fn a_killed_subscriber_does_not_hold_a_lossless_publisher() {
    let b = bus("deadsub");
    let mut p = b.publisher(&topics::TEST_LOSSLESS).unwrap();
    // Never reads: its buffer (2) is full after two frames.
    let mut peer = Peer::spawn(
        "deadsub",
        &["sub", "--topic", "test_lossless", "--delay-ms", "60000"],
    );
    peer.wait_ready();
    let send = |p: &mut diver_bus::Publisher, i: i32| {
        let mut loan = p.loan(&[TensorSpec::i32("i", &[1])]).unwrap();
        loan.i32_mut("i").unwrap()[0] = i;
        loan.send().unwrap();
    };
    send(&mut p, 0);
    send(&mut p, 1);
    unsafe { libc_kill(peer.child.id() as i32) };
    let _ = peer.child.wait();
    let t0 = Instant::now();
    for i in 2..7 {
        send(&mut p, i);
    }
    let took = t0.elapsed();
    let s = p.stats();
    let timeout = Duration::from_millis(topics::TEST_LOSSLESS.block_timeout_ms);
    assert!(
        took < timeout,
        "5 frames after the kill took {took:?} (block timeout {timeout:?})"
    );
    assert_eq!(s.dropped.load(std::sync::atomic::Ordering::Relaxed), 0);
    assert!(s.dead_removed.load(std::sync::atomic::Ordering::Relaxed) >= 1);
    // A live subscriber that joins afterwards gets every later frame.
    let mut peer = Peer::spawn(
        "deadsub",
        &["sub", "--topic", "test_lossless", "--count", "1"],
    );
    peer.wait_ready();
    std::thread::sleep(Duration::from_millis(50));
    send(&mut p, 7);
    let (frames, _) = peer.results();
    assert_eq!(frames[0]["tensors"]["i"]["values"][0], 7);
}

/// iceoryx2 hands history to a new subscriber only when the publisher updates its connections;
/// `update_connections` does that without a new send (a restarted planner gets the newest
/// weights although the learner has not published since).
#[test]
fn a_new_subscriber_gets_history_without_a_new_send() {
    let b = bus("history");
    let mut p = b.publisher(&topics::TEST_LATEST).unwrap();
    let mut loan = p.loan(&[TensorSpec::i32("i", &[1])]).unwrap();
    loan.i32_mut("i").unwrap()[0] = 41;
    loan.send().unwrap();
    let mut peer = Peer::spawn(
        "history",
        &[
            "sub",
            "--topic",
            "test_latest",
            "--count",
            "1",
            "--timeout-ms",
            "3000",
        ],
    );
    peer.wait_ready();
    for _ in 0..10 {
        p.update_connections().unwrap();
        std::thread::sleep(Duration::from_millis(20));
    }
    let (frames, stats) = peer.results();
    assert_eq!(stats["received"], 1, "no history delivered");
    assert_eq!(frames[0]["tensors"]["i"]["values"][0], 41);
}

/// A resent frame is the same frame: same sequence and wall time, and the publisher's next
/// frame continues the sequence without a gap.
#[test]
fn a_resend_repeats_sequence_and_wall_time_without_a_gap() {
    let b = bus("resend");
    let mut p = b.publisher(&topics::TEST_LOSSLESS).unwrap();
    let mut sub = b.subscriber(&topics::TEST_LOSSLESS).unwrap();
    fn loan(p: &mut diver_bus::Publisher, i: i32) -> diver_bus::Loan<'_> {
        let mut l = p.loan(&[TensorSpec::i32("i", &[1])]).unwrap();
        l.header_mut().frame_id = 3;
        l.i32_mut("i").unwrap()[0] = i;
        l
    }
    // A first frame so the subscriber is connected before the ones under test.
    loan(&mut p, -1).send().unwrap();
    assert!(sub.recv_timeout(Duration::from_secs(1)).unwrap().is_some());
    // Received one by one: the topic's buffer holds two and this thread is also the reader.
    let mut got = Vec::new();
    let mut take = |sub: &mut diver_bus::Subscriber| {
        let f = sub
            .recv_timeout(Duration::from_millis(500))
            .unwrap()
            .expect("frame");
        let h = *f.header();
        got.push((
            h.sequence,
            h.wall_time_ns,
            h.frame_id,
            f.i32("i").unwrap().data[0],
        ));
    };
    let sent = loan(&mut p, 5).send_header().unwrap();
    take(&mut sub);
    std::thread::sleep(Duration::from_millis(2));
    assert_eq!(loan(&mut p, 5).resend(&sent).unwrap(), sent.sequence);
    take(&mut sub);
    loan(&mut p, 6).send().unwrap();
    take(&mut sub);
    assert_eq!(got.len(), 3);
    assert_eq!(got[0], (sent.sequence, sent.wall_time_ns, 3, 5));
    assert_eq!(got[1], got[0], "the copy differs from the original");
    assert_eq!(got[2].0, sent.sequence + 1);
    assert_eq!(sub.stats().gaps, 0);
    // A publisher cannot "resend" what it never sent.
    let mut future = sent;
    future.sequence = 99;
    assert!(loan(&mut p, 0).resend(&future).is_err());
}
