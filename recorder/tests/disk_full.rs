//! A recorder whose writes start failing (here: a file size limit, `RLIMIT_FSIZE`, with
//! SIGXFSZ ignored so the write fails with EFBIG, as on a full disk with ENOSPC) exits
//! non-zero with an error naming the file and what was lost, and the file stays readable up
//! to its last flush. No root needed: the limit is set in the child before it execs.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use std::os::unix::process::CommandExt;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use diver_bus::{Bus, BusOptions, OwnedFrame, PREFIX_ENV, Publisher, topics};

fn prefix() -> String {
    format!("dvf_{}_", std::process::id())
}

fn send(p: &mut Publisher, f: &OwnedFrame) {
    // The recorder may be gone already: a failed send is what this test provokes.
    let _ = p.send_raw(f.header(), f.payload());
}

/// File size limit of the recorder process, bytes.
const LIMIT: u64 = 150_000;

#[test]
fn a_full_disk_is_a_clear_error_and_the_file_reads_up_to_the_last_flush() {
    let scratch = tmp_dir("fsize");
    let dir = scratch.path().join("session");
    let bus = Bus::with_options(
        "publisher",
        BusOptions {
            prefix: Some(prefix()),
            ..BusOptions::default()
        },
    )
    .unwrap();
    let ready = bus.ready_listener("recorder").unwrap();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_diver-recorder"));
    cmd.args([
        "record",
        "--flush-ms",
        "100",
        "--no-foxglove",
        "--session-dir",
    ])
    .arg(&dir)
    .env(PREFIX_ENV, prefix())
    .env("RUST_LOG", "warn")
    .stdout(Stdio::null())
    .stderr(Stdio::piped());
    // SAFETY: between fork and exec only async-signal-safe calls (setrlimit, signal).
    unsafe {
        cmd.pre_exec(|| {
            let lim = libc::rlimit {
                rlim_cur: LIMIT as libc::rlim_t,
                rlim_max: LIMIT as libc::rlim_t,
            };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &lim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
            Ok(())
        });
    }
    let mut rec = cmd.spawn().unwrap();
    assert!(
        ready.wait(Duration::from_secs(20)).unwrap(),
        "recorder not ready"
    );
    let mut scene_pub = bus.publisher(&topics::SCENE).unwrap();
    let mut seq = 0;
    let deadline = Instant::now() + Duration::from_secs(60);
    let status = loop {
        if let Some(st) = rec.try_wait().unwrap() {
            break st;
        }
        assert!(
            Instant::now() < deadline,
            "the recorder never hit the limit"
        );
        for world in 0..2 {
            send(&mut scene_pub, &scene(world, seq, seq / 2));
            seq += 1;
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    let mut stderr = String::new();
    std::io::Read::read_to_string(rec.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    println!("{stderr}");
    assert!(!status.success(), "exit status {status}");
    let file = dir.join("session.mcap");
    let name = file.display().to_string();
    assert!(
        stderr.contains(&format!("writing '{name}' failed")),
        "names the file: {stderr}"
    );
    assert!(
        stderr.contains("file size limit was reached (EFBIG: File too large"),
        "{stderr}"
    );
    assert!(
        stderr.contains("stays readable up to its last flush"),
        "{stderr}"
    );
    assert!(
        stderr.contains("lost: the "),
        "says what was lost: {stderr}"
    );
    // "(byte N: K messages, ..."
    let flushed: u64 = stderr
        .split("last flush (byte ")
        .nth(1)
        .and_then(|s| s.split(": ").nth(1))
        .and_then(|s| s.split(' ').next())
        .and_then(|s| s.parse().ok())
        .expect("the error says how many messages were flushed");
    assert!(flushed > 0, "{stderr}");
    let on_disk = std::fs::metadata(&file).unwrap().len();
    assert!(on_disk <= LIMIT, "{on_disk} bytes");
    let info = diver_recorder::info(&file).unwrap();
    assert!(!info.complete && info.warning.is_some());
    assert!(
        info.messages >= flushed,
        "{} messages readable, {flushed} flushed",
        info.messages
    );
    assert!(info.messages < seq, "the limit cut the recording short");
}
