//! `--learner-paced`: perception holds its worlds while the learner's `metrics` say its FIFO is
//! full, steps again when they say it has room, and steps freely once the learner goes quiet
//! (a dead learner never stops the worlds). The test plays the learner's side of the bus.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use std::time::{Duration, Instant};

use diver_bus::{Bus, Publisher, Subscriber, TensorSpec, TensorsMut, schema, topics};
use diver_perception::{PerceptionArgs, run};

fn args(max_frames: u64) -> PerceptionArgs {
    let data = std::env::var("DIVER_DATA")
        .unwrap_or_else(|_| concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data").into());
    let max_frames = max_frames.to_string();
    diver_perception::process::args_from([
        "--data",
        data.as_str(),
        "--worlds",
        "2",
        "--driver",
        "expert",
        "--scenario",
        "car_following",
        "--seed",
        "5",
        "--resend-timeout-ms",
        "0",
        "--max-frames",
        max_frames.as_str(),
        "--duration",
        "120",
        "--learner-paced",
        "--learner-quiet-s",
        "1.0",
    ])
    .unwrap()
}

fn say_backlog(metrics: &mut Publisher, waiting: u64) {
    let json = serde_json::to_vec(&serde_json::json!({
        "step": 1,
        "backlog": { "waiting": waiting, "capacity": 16, "batch": 4 },
    }))
    .unwrap();
    let mut loan = metrics
        .loan(&[TensorSpec::u8(schema::json::JSON.name, &[json.len()])])
        .unwrap();
    loan.u8_mut(schema::json::JSON.name)
        .unwrap()
        .copy_from_slice(&json);
    loan.send().unwrap();
}

/// Scene frames that arrive within `d` while the learner says `waiting` every 100 ms.
fn scenes_while(
    scenes: &mut Subscriber,
    metrics: &mut Publisher,
    waiting: u64,
    d: Duration,
) -> u64 {
    let end = Instant::now() + d;
    let mut n = 0;
    while Instant::now() < end {
        say_backlog(metrics, waiting);
        let tick = Instant::now() + Duration::from_millis(100);
        while let Some(left) = tick.checked_duration_since(Instant::now()) {
            if scenes.recv_timeout(left).unwrap().is_some() {
                n += 1;
            }
        }
    }
    n
}

#[test]
fn perception_holds_for_a_full_learner_and_fails_open_when_it_is_quiet() {
    // SAFETY: set before any thread of this test binary starts.
    unsafe {
        std::env::set_var(
            diver_bus::PREFIX_ENV,
            format!("diver_pace_test_{}", std::process::id()),
        )
    };
    let bus = Bus::new("test_learner").unwrap();
    let mut scenes = bus.subscriber(&topics::SCENE).unwrap();
    let mut metrics = bus.publisher(&topics::METRICS).unwrap();
    let node = std::thread::spawn(|| run(args(400)).map_err(|e| format!("{e:#}")));

    // Wait for perception to come up: its first scenes (sent under the assumed empty FIFO).
    let first = scenes.recv_timeout(Duration::from_secs(60)).unwrap();
    assert!(first.is_some(), "perception sent nothing within 60 s");
    drop(first);

    // A full FIFO: after the first metrics frame lands, no further step.
    let _settle = scenes_while(&mut scenes, &mut metrics, 16, Duration::from_millis(500));
    let held = scenes_while(&mut scenes, &mut metrics, 16, Duration::from_millis(1500));
    assert_eq!(
        held, 0,
        "perception stepped while the learner's FIFO was full"
    );

    // Room again: it steps, at most two batches ahead of each metrics frame.
    let stepped = scenes_while(&mut scenes, &mut metrics, 0, Duration::from_millis(1500));
    assert!(
        stepped > 0,
        "perception did not step when the learner had room"
    );
    assert!(
        stepped <= 15 * 8 + 8,
        "{stepped} scenes in 1.5 s: more than two batches per metrics frame"
    );

    // The learner goes quiet (say it is full, then nothing): after --learner-quiet-s the worlds
    // step freely and perception reaches --max-frames.
    say_backlog(&mut metrics, 16);
    let t0 = Instant::now();
    // Nobody reads scenes any more (a full lossless reader would hold perception instead).
    drop(scenes);
    let res = node
        .join()
        .unwrap_or_else(|_| Err("perception thread panicked".into()));
    assert!(res.is_ok(), "{res:?}");
    assert!(
        t0.elapsed() >= Duration::from_millis(900),
        "finished before the quiet timeout: the full FIFO was not honoured"
    );
}
