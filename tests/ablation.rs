//! `diver eval ablation --toy`: the table of components end to end at toy size — two imitation
//! rows, two closed-loop GRPO launches, four `diver eval` runs on `test`, the table, the JSON and
//! both figures.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use std::collections::HashMap;
use std::path::Path;

const ROWS: [&str; 4] = [
    "IL-L1",
    "IL + matching",
    "+ GRPO (r_div + r_safe)",
    "+ r_TC + r_LK (DIVER)",
];

fn metadata(path: &Path) -> HashMap<String, String> {
    let bytes = std::fs::read(path).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    header.metadata().clone().unwrap()
}

/// Decodes a PNG and checks it is a real picture: its size, and more than a few colours (a
/// blank or single-colour canvas fails).
fn assert_png(path: &Path, min_w: u32, min_h: u32) {
    let img = image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_rgb8();
    assert!(
        img.width() >= min_w && img.height() >= min_h,
        "{}: {}×{}",
        path.display(),
        img.width(),
        img.height()
    );
    let colours: std::collections::HashSet<[u8; 3]> = img.pixels().map(|p| p.0).collect();
    assert!(
        colours.len() > 20,
        "{}: only {} colours",
        path.display(),
        colours.len()
    );
}

#[test]
fn ablation_trains_four_rows_from_one_seed_and_evaluates_them_on_test() {
    let data = common::data_dir();
    let scratch = common::tmpdir("ablation");
    let out = scratch.path().join("ablation");
    common::stdout_of_success(
        common::diver("ablation")
            .env("DIVER_DATA", &data)
            .args(["eval", "ablation", "--toy", "--seed", "5", "--out"])
            .arg(&out),
    );

    // The JSON: row name → that row's `diver eval` JSON, on test, one checkpoint each.
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("ablation.json")).unwrap()).unwrap();
    let obj = json.as_object().unwrap();
    assert_eq!(obj.len(), 4, "{json}");
    let mut shas = Vec::new();
    for row in ROWS {
        let e = &obj[row];
        assert_eq!(e["split"], "test", "{row}: {e}");
        assert_eq!(e["driver"], "planner", "{row}: {e}");
        for key in [
            "driving_score",
            "success_rate",
            "collision_rate",
            "offroad_rate",
        ] {
            assert!(e["closed_loop"][key].is_number(), "{row}: {key} in {e}");
        }
        assert!(e["closed_loop"]["episodes"].as_u64().unwrap() > 0, "{row}");
        for key in ["1s", "2s", "3s", "avg"] {
            assert!(e["open_loop"]["div"][key].is_number(), "{row}: div {key}");
        }
        assert!(e["open_loop"]["mode_feasibility"].is_number(), "{row}");
        assert!(e["open_loop"]["samples"].as_u64().unwrap() > 0, "{row}");
        shas.push(e["checkpoint_sha256"].as_str().unwrap().to_string());
    }
    let distinct: std::collections::HashSet<&String> = shas.iter().collect();
    assert_eq!(distinct.len(), 4, "every row has its own weights: {shas:?}");

    // The table names every row and has the columns the paper's table has.
    let md = std::fs::read_to_string(out.join("ablation.md")).unwrap();
    for row in ROWS {
        assert!(md.contains(&format!("| {row} |")), "{row} missing:\n{md}");
    }
    for col in [
        "Div avg",
        "mode feasibility",
        "collision",
        "off-road",
        "driving score",
    ] {
        assert!(md.contains(col), "column {col} missing:\n{md}");
    }

    // The rows differ in exactly their training configuration, as the weights files say.
    let rows = ["il-l1", "il-matching", "grpo-div-safe", "diver"]
        .map(|r| metadata(&out.join("rows").join(r).join("weights.safetensors")));
    let cmd = |i: usize| rows[i]["diver.command"].clone();
    assert!(cmd(0).contains("--loss l1"), "{}", cmd(0));
    assert!(cmd(1).contains("--loss matching"), "{}", cmd(1));
    assert!(
        cmd(2).contains("--reward-weights 0.5,0.3,0,0"),
        "{}",
        cmd(2)
    );
    assert!(
        cmd(3).contains("--reward-weights 0.5,0.3,0.1,0.1"),
        "{}",
        cmd(3)
    );
    for m in &rows {
        assert_eq!(m["diver.split"], "train", "{m:?}");
    }
    // Same seed and data: both imitation rows saw the same frames and got the same anchors,
    // and both GRPO rows start from the same IL + matching weights (so the same anchors).
    assert_eq!(rows[0]["diver.data_sha256"], rows[1]["diver.data_sha256"]);
    for m in &rows[1..] {
        assert_eq!(m["diver.anchors"], rows[0]["diver.anchors"]);
    }
    let run: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("ablation-run.json")).unwrap())
            .unwrap();
    let runs = run["rows"].as_array().unwrap();
    assert_eq!(runs.len(), 4);
    assert_eq!(
        runs[2]["reward_weights"],
        serde_json::json!([0.5, 0.3, 0.0, 0.0])
    );
    assert!(runs[2]["updates"].as_u64().unwrap() > 0, "{run}");
    assert_eq!(
        runs[2]["updates"], runs[3]["updates"],
        "same GRPO budget: {run}"
    );

    // Each GRPO row is two runs at toy size (the default is three), both evaluated on test;
    // one val evaluation chose among all their snapshots, and the row is the chosen run.
    for (i, slug) in [(2, "grpo-div-safe"), (3, "diver")] {
        let row = &runs[i];
        let grpo_runs = row["runs"].as_array().unwrap();
        assert_eq!(grpo_runs.len(), 2, "{row}");
        assert_eq!(row["val_choice"], format!("val-{slug}"), "{row}");
        let val: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.join(format!("val-{slug}.json"))).unwrap(),
        )
        .unwrap();
        let val_rows = val.as_array().unwrap();
        let snapshots: Vec<&str> = grpo_runs
            .iter()
            .flat_map(|r| r["snapshots"].as_array().unwrap().iter())
            .map(|p| p.as_str().unwrap())
            .collect();
        assert_eq!(
            val_rows.len(),
            snapshots.len(),
            "every snapshot on val: {val}"
        );
        for v in val_rows {
            assert_eq!(v["split"], "val", "{v}");
            assert!(
                snapshots.contains(&v["checkpoint"].as_str().unwrap()),
                "{v}"
            );
        }
        for (k, r) in grpo_runs.iter().enumerate() {
            assert_eq!(r["run"], k + 1);
            assert_eq!(r["seed"], 5 + k, "run seeds follow --seed: {r}");
            let e: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(r["eval_json"].as_str().unwrap()).unwrap(),
            )
            .unwrap();
            assert_eq!(e["split"], "test", "{e}");
            assert_eq!(
                e["checkpoint"], r["weights"],
                "a run's test eval is its val choice"
            );
        }
        let chosen = &grpo_runs[row["chosen_run"].as_u64().unwrap() as usize - 1];
        let row_eval = &obj[ROWS[i]];
        let chosen_eval: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(chosen["eval_json"].as_str().unwrap()).unwrap(),
        )
        .unwrap();
        assert_eq!(
            row_eval["checkpoint_sha256"], chosen_eval["checkpoint_sha256"],
            "the row is its chosen run's val choice"
        );
        assert!(
            md.contains(&format!("| {} | {} (row) |", ROWS[i], chosen["run"])),
            "{md}"
        );
    }
    assert!(md.contains("## GRPO runs"), "{md}");
    // The start of every run on the same val episodes, for reference (not a candidate).
    assert!(run["val_start"]["driving_score"].is_number(), "{run}");
    assert!(
        run["val_start"]["checkpoint"]
            .as_str()
            .unwrap()
            .ends_with("rows/il-matching/weights.safetensors"),
        "{run}"
    );
    assert!(md.contains("every run starts from score"), "{md}");

    // The figures decode and are pictures.
    assert_png(&out.join("figures/training_curves.png"), 1000, 400);
    assert_png(&out.join("figures/bev_il_vs_diver.png"), 800, 600);

    // `--replot` draws both again from the folder alone (nothing trained or evaluated).
    std::fs::remove_dir_all(out.join("figures")).unwrap();
    let replotted = common::stdout_of_success(
        common::diver("ablation")
            .env("DIVER_DATA", &data)
            .args(["eval", "ablation", "--replot", "--out"])
            .arg(&out),
    );
    assert!(replotted.contains("training_curves.png"), "{replotted}");
    assert_png(&out.join("figures/training_curves.png"), 1000, 400);
    assert_png(&out.join("figures/bev_il_vs_diver.png"), 800, 600);
    let empty = scratch.path().join("not-an-ablation");
    std::fs::create_dir_all(&empty).unwrap();
    let refused = common::diver("ablation")
        .env("DIVER_DATA", &data)
        .args(["eval", "ablation", "--replot", "--out"])
        .arg(&empty)
        .output()
        .unwrap();
    assert!(!refused.status.success());
    assert!(
        String::from_utf8_lossy(&refused.stderr).contains("finished ablation folder"),
        "{}",
        String::from_utf8_lossy(&refused.stderr)
    );

    // `--from-il`: the imitation rows of the first run (the same weights, evaluated again), the
    // GRPO rows trained anew from them; another seed is refused.
    let out2 = scratch.path().join("ablation-from-il");
    common::stdout_of_success(
        common::diver("ablation")
            .env("DIVER_DATA", &data)
            .args(["eval", "ablation", "--toy", "--seed", "5", "--from-il"])
            .arg(&out)
            .arg("--out")
            .arg(&out2)
            .args(["--grpo-learner-args", "--kl-target 2"])
            .args(["--grpo-runs", "1", "--grpo-snapshots", "1"]),
    );
    let json2: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out2.join("ablation.json")).unwrap())
            .unwrap();
    for (i, row) in ROWS.iter().enumerate().take(2) {
        assert_eq!(
            json2[row]["checkpoint_sha256"].as_str().unwrap(),
            shas[i],
            "{row}"
        );
        assert_eq!(
            json2[row]["closed_loop"], obj[*row]["closed_loop"],
            "{row}: same eval"
        );
    }
    let run2: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out2.join("ablation-run.json")).unwrap())
            .unwrap();
    assert!(run2["rows"][0]["reused_from"].is_string(), "{run2}");
    // `--grpo-learner-args` reached both GRPO rows' learner (its argv is the weights' command).
    assert_eq!(
        run2["grpo_learner_args"],
        serde_json::json!(["--kl-target", "2"])
    );
    for row in ["grpo-div-safe", "diver"] {
        let m = metadata(&out2.join("rows").join(row).join("weights.safetensors"));
        assert!(
            m["diver.command"].contains("--kl-target 2"),
            "{row}: {}",
            m["diver.command"]
        );
    }
    assert!(run2["rows"][2]["reused_from"].is_null(), "{run2}");
    // One run with one snapshot: its last weights, no val choice (and no val reference).
    assert!(run2["val_start"].is_null(), "{run2}");
    for i in [2, 3] {
        let row = &run2["rows"][i];
        assert_eq!(row["runs"].as_array().unwrap().len(), 1, "{row}");
        assert!(row["val_choice"].is_null(), "{row}");
        assert_eq!(row["chosen_step"], row["updates"], "{row}");
    }
    assert_eq!(run2["rows"][0]["command"], runs[0]["command"]);
    let names: Vec<&str> = run2["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert!(
        !names.contains(&"il-l1") && names.contains(&"diver-run-1"),
        "{names:?}"
    );
    let other_seed = common::diver("ablation")
        .env("DIVER_DATA", &data)
        .args(["eval", "ablation", "--toy", "--seed", "6", "--from-il"])
        .arg(&out)
        .arg("--out")
        .arg(scratch.path().join("ablation-seed-6"))
        .output()
        .unwrap();
    assert!(!other_seed.status.success());
    assert!(
        String::from_utf8_lossy(&other_seed.stderr).contains("seed"),
        "{}",
        String::from_utf8_lossy(&other_seed.stderr)
    );

    // An ablation cut off before its last stage (its record gone, as a kill leaves it)
    // continues: every finished stage kept, the last one run again, the rows the same.
    let run_json = |out: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(out.join("ablation-run.json")).unwrap())
            .unwrap()
    };
    let before = run_json(&out);
    let names: Vec<String> = before["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap().to_string())
        .collect();
    let last = names.last().unwrap();
    std::fs::remove_file(out.join("stages").join(format!("{last}.json"))).unwrap();
    std::fs::remove_file(out.join("ablation.json")).unwrap();
    common::stdout_of_success(
        common::diver("ablation")
            .env("DIVER_DATA", &data)
            .args([
                "eval", "ablation", "--toy", "--seed", "5", "--resume", "--out",
            ])
            .arg(&out),
    );
    let after = run_json(&out);
    let stages = after["stages"].as_array().unwrap();
    let again_names: Vec<&str> = stages.iter().map(|s| s["name"].as_str().unwrap()).collect();
    assert_eq!(again_names, names, "{after}");
    for s in stages {
        assert_eq!(s["kept"] == true, s["name"] != last.as_str(), "{s}");
    }
    assert!(out.join("ablation.json").exists());
    for (b, a) in before["rows"]
        .as_array()
        .unwrap()
        .iter()
        .zip(after["rows"].as_array().unwrap())
    {
        assert_eq!(b["weights"]["sha256"], a["weights"]["sha256"], "{a}");
    }

    // A finished run is never written over.
    let again = common::diver("ablation")
        .env("DIVER_DATA", &data)
        .args(["eval", "ablation", "--toy", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("not empty"));
}
