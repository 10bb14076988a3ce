//! `diver train cache` and `diver train il --cache`: scene frames of `train`-split worlds into
//! MCAP shards with a manifest, read back by independent readers, streamed by the trainer
//! within its buffer, and a killed or damaged cache refused or resumed — never a panic.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use common::failure;
use sha2::{Digest, Sha256};

fn cache_cmd(data: &str, out: &Path, frames: u64, shard: u64, seed: u64) -> Command {
    let mut c = common::diver("cache");
    c.env("DIVER_DATA", data)
        .args(["train", "cache", "--split", "train", "--frames"])
        .arg(frames.to_string())
        .arg("--shard-frames")
        .arg(shard.to_string())
        .arg("--seed")
        .arg(seed.to_string())
        .arg("--out")
        .arg(out);
    c
}

fn il_cmd(data: &str, cache: &Path, out: &Path) -> Command {
    let mut c = common::diver("cache");
    c.env("DIVER_DATA", data)
        .args([
            "train",
            "il",
            "--steps",
            "6",
            "--batch",
            "4",
            "--eval-every",
            "3",
        ])
        .args([
            "--shuffle-buffer",
            "32",
            "--val-scenes",
            "16",
            "--kmeans-anchors",
        ])
        .arg("--cache")
        .arg(cache)
        .arg("--out")
        .arg(out);
    c
}

fn manifest(dir: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(dir.join("cache.json")).unwrap()).unwrap()
}

fn sha256_file(p: &Path) -> String {
    format!("{:x}", Sha256::digest(std::fs::read(p).unwrap()))
}

#[test]
fn cache_round_trip_and_bounded_streaming() {
    let data = common::data_dir();
    let scratch = common::tmpdir("cache_round_trip");
    let dir = scratch.path().join("cache");
    common::stdout_of_success(&mut cache_cmd(&data, &dir, 300, 120, 3));
    let m = manifest(&dir);
    assert_eq!(m["complete"], true);
    assert_eq!(m["params"]["split"], "train");
    assert_eq!(m["params"]["seed"], 3);
    assert_eq!(m["params"]["generator_version"], 1);
    assert_eq!(m["params"]["road_edges"], "lane-bounds");
    assert!(m["command"].as_str().unwrap().contains("train cache"));
    let shards = m["shards"].as_array().unwrap();
    let frames: Vec<u64> = shards
        .iter()
        .map(|s| s["frames"].as_u64().unwrap())
        .collect();
    assert_eq!(frames, [120, 120, 60]);
    for s in shards {
        let p = dir.join(s["file"].as_str().unwrap());
        assert_eq!(
            sha256_file(&p),
            s["sha256"].as_str().unwrap(),
            "{}",
            p.display()
        );
    }

    // `diver info` reads a shard independently: 120 exact scene messages, zstd, complete.
    let info = common::stdout_of_success(
        common::diver("cache")
            .args(["info", "--json"])
            .arg(dir.join("shard-00000.mcap")),
    );
    let info: serde_json::Value = serde_json::from_str(&info).unwrap();
    assert_eq!(info["complete"], true, "{info}");
    assert_eq!(info["messages"], 120, "{info}");
    assert_eq!(info["channels"][0]["topic"], "scene", "{info}");
    assert_eq!(info["channels"][0]["messages"], 120, "{info}");
    assert!(
        info["compression"]["zstd"].is_array(),
        "zstd chunks: {info}"
    );
    // So does the Python `mcap` reader (the one the README points users at).
    if common::require_python(&["mcap"]) {
        let py = common::stdout_of_success(Command::new("python3").args([
            "-c",
            "import sys\nfrom mcap.reader import make_reader\n\
             r = make_reader(open(sys.argv[1], 'rb'))\n\
             n = sum(1 for _ in r.iter_messages(topics=['scene']))\n\
             print(n, r.get_summary().statistics.message_count)",
            dir.join("shard-00001.mcap").to_str().unwrap(),
        ]));
        assert_eq!(py.trim(), "120 120", "{py}");
    }

    // Training streams it: never more than buffer (32) + validation (16) scenes in memory,
    // though the cache holds 300; the weights name the cache by its manifest's sha256.
    let il = scratch.path().join("il");
    let out = common::stdout_of_success(&mut il_cmd(&data, &dir, &il));
    let resident: usize = out
        .split("resident_scenes: ")
        .nth(1)
        .and_then(|s| s.split(',').next())
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or_else(|| panic!("no resident_scenes in {out}"));
    assert!(resident <= 48, "{resident} scenes held at once: {out}");
    assert!(resident >= 32, "the buffer never filled: {out}");
    assert!(out.contains("scenes: 300"), "{out}");
    let bytes = std::fs::read(il.join("weights.safetensors")).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = header.metadata().clone().unwrap();
    assert_eq!(meta["diver.split"], "train");
    assert_eq!(
        meta["diver.data_sha256"],
        sha256_file(&dir.join("cache.json"))
    );
    assert!(meta["diver.command"].contains("--cache"), "{meta:?}");
    assert_eq!(meta["diver.map_edges"], "lane-bounds", "{meta:?}");
    assert_eq!(meta["diver.build"], common::diver_build(), "{meta:?}");

    // A cache of the drivable area's boundary says so, and cannot train one checkpoint with a
    // cache of the lane bounds: the weights would learn two meanings of one token.
    let drivable = scratch.path().join("cache-drivable");
    common::stdout_of_success(
        cache_cmd(&data, &drivable, 24, 24, 5).args(["--map-edges", "drivable"]),
    );
    assert_eq!(manifest(&drivable)["params"]["road_edges"], "drivable");
    let err = failure(
        il_cmd(&data, &dir, &scratch.path().join("il-mixed"))
            .arg("--cache")
            .arg(&drivable),
    );
    assert!(err.contains("different road edges"), "{err}");
    assert!(il.join("anchors.json").is_file());

    // `diver eval stalls` plans the cached frames with those weights: with every frame matching
    // (any speed "stands", GTs beyond -1 km "go"), all 40 asked for are planned and every plan
    // goes; with GTs that go 3 m, a mode goes at least as often as the executed plan does.
    let stalls = |go: &str, json: &Path| {
        common::stdout_of_success(
            common::diver("cache")
                .env("DIVER_DATA", &data)
                .args(["eval", "stalls", "--family", "all", "--stand-mps", "1000"])
                .arg(format!("--go-m={go}"))
                .args([
                    "--max-frames",
                    "40",
                    "--planner-args",
                    "--brake-fallback off",
                ])
                .arg("--checkpoint")
                .arg(il.join("weights.safetensors"))
                .arg("--cache")
                .arg(&dir)
                .arg("--json")
                .arg(json),
        );
        let rows: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
        rows[0].clone()
    };
    let all = stalls("-1000", &scratch.path().join("stalls-all.json"));
    assert_eq!(all["frames"], 40, "{all}");
    assert_eq!(all["any_mode_goes"], 1.0, "{all}");
    assert_eq!(all["executed_goes"], 1.0, "{all}");
    // The expert's own plan under selection's checks: it follows the lanes, and its compliance
    // is the share of waypoints meeting both conditions (between the union bound and either).
    let of = |k: &str| all[k].as_f64().unwrap();
    assert!(of("expert_in_lane") > 0.9, "{all}");
    // The expert's plans start where they end up going: the first waypoint short of the last.
    assert!(
        0.0 < of("expert_first_m") && of("expert_first_m") < of("expert_reach_m"),
        "{all}"
    );
    let (lane, clear, both) = (
        of("expert_in_lane"),
        of("expert_clear_of_edges"),
        of("expert_compliance"),
    );
    assert!(
        both <= lane.min(clear) + 1e-9 && both >= lane + clear - 1.0 - 1e-9,
        "{all}"
    );
    for k in [
        "executed_compliance",
        "best_going_compliance",
        "expert_collision",
    ] {
        assert!((0.0..=1.0).contains(&of(k)), "{k}: {all}");
    }
    let go = stalls("3", &scratch.path().join("stalls-go.json"));
    let share = |k: &str| go[k].as_f64().unwrap();
    assert!(go["frames"].as_u64().unwrap() <= 40, "{go}");
    assert!(share("any_mode_goes") >= share("executed_goes"), "{go}");
    assert!(
        share("executed_goes") + share("executed_stays") <= 1.0,
        "{go}"
    );
    assert!(go["frames"] == 0 || share("expert_reach_m") > 3.0, "{go}");
    let err = failure(
        common::diver("cache")
            .env("DIVER_DATA", &data)
            .args([
                "eval",
                "stalls",
                "--family",
                "nope",
                "--checkpoint",
                "x",
                "--cache",
            ])
            .arg(&dir),
    );
    assert!(err.contains("unknown scenario family"), "{err}");

    // One repeat count per cache, or the run is refused before it reads anything.
    let err = failure(
        il_cmd(&data, &dir, &scratch.path().join("il-rep")).args(["--cache-repeats", "2,1"]),
    );
    assert!(
        err.contains("--cache-repeats has 2 counts for 1 caches"),
        "{err}"
    );

    // Another run with other parameters into the same folder is refused, naming the difference.
    let err = failure(&mut cache_cmd(&data, &dir, 300, 120, 4));
    assert!(err.contains("seed"), "{err}");
    // The same parameters again: complete, nothing to do.
    let again = common::stdout_of_success(&mut cache_cmd(&data, &dir, 300, 120, 3));
    assert!(again.contains("nothing to do"), "{again}");

    // A truncated shard: refused before training (its size), and — with the manifest edited
    // to agree — by the strict reader (its ending), each with an error naming the shard.
    let bad = scratch.path().join("bad");
    std::fs::create_dir(&bad).unwrap();
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, bad.join(p.file_name().unwrap())).unwrap();
    }
    let shard = bad.join("shard-00001.mcap");
    let len = std::fs::metadata(&shard).unwrap().len();
    let f = std::fs::OpenOptions::new()
        .write(true)
        .open(&shard)
        .unwrap();
    f.set_len(len / 2).unwrap();
    drop(f);
    let err = failure(&mut il_cmd(&data, &bad, &scratch.path().join("il-bad")));
    assert!(
        err.contains("shard-00001.mcap") && err.contains("truncated"),
        "{err}"
    );
    let mut m = manifest(&bad);
    m["shards"][1]["bytes"] = serde_json::json!(len / 2);
    std::fs::write(bad.join("cache.json"), serde_json::to_vec(&m).unwrap()).unwrap();
    let err = failure(&mut il_cmd(&data, &bad, &scratch.path().join("il-bad2")));
    assert!(err.contains("shard-00001.mcap"), "{err}");
    assert!(err.contains("truncated") || err.contains("holds"), "{err}");
}

#[test]
fn killed_generator_is_refused_then_resumed_bit_identically() {
    let data = common::data_dir();
    let scratch = common::tmpdir("cache_resume");
    let dir = scratch.path().join("killed");
    let mut child = cache_cmd(&data, &dir, 600, 200, 6)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Kill it while the second shard is being written (the first one is finished).
    let deadline = Instant::now() + Duration::from_secs(120);
    while !dir.join("shard-00001.mcap.part").exists() {
        assert!(
            Instant::now() < deadline,
            "the generator never reached its second shard"
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "the generator ended before the kill"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let m = manifest(&dir);
    assert_eq!(m["complete"], false);
    assert_eq!(m["shards"].as_array().unwrap().len(), 1, "{m}");

    // The trainer refuses the unfinished cache and says how to finish it.
    let err = failure(&mut il_cmd(&data, &dir, &scratch.path().join("il")));
    assert!(
        err.contains("unfinished") && err.contains("resume"),
        "{err}"
    );

    // The same command resumes; the result equals an uninterrupted run's, shard for shard.
    common::stdout_of_success(&mut cache_cmd(&data, &dir, 600, 200, 6));
    assert!(!dir.join("shard-00001.mcap.part").exists());
    let whole = scratch.path().join("whole");
    common::stdout_of_success(&mut cache_cmd(&data, &whole, 600, 200, 6));
    let (a, b) = (manifest(&dir), manifest(&whole));
    assert_eq!(a["complete"], true);
    let shas = |m: &serde_json::Value| -> Vec<String> {
        m["shards"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["sha256"].as_str().unwrap().to_string())
            .collect()
    };
    assert_eq!(shas(&a).len(), 3);
    assert_eq!(
        shas(&a),
        shas(&b),
        "a resumed cache differs from an uninterrupted one"
    );
}
