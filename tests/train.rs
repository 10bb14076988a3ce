//! `diver train il` on expert-driven worlds run in the same process (no session file): the
//! imitation path from real maps and traffic to a weights file the planner can load.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

#[test]
fn imitation_from_in_process_expert_worlds_writes_loadable_weights() {
    let data = common::data_dir();
    let scratch = common::tmpdir("train_il");
    let dir = scratch.path();
    let stdout = common::stdout_of_success(
        common::diver("train_il")
            .env("DIVER_DATA", &data)
            .args([
                "train",
                "il",
                "--expert-frames",
                "24",
                "--steps",
                "3",
                "--batch",
                "4",
                "--kmeans-anchors",
                "--per-command-anchors",
            ])
            .arg("--out")
            .arg(dir.join("il")),
    );
    assert!(stdout.contains("scenes: 24"), "{stdout}");
    let weights = dir.join("il/weights.safetensors");
    assert!(std::fs::metadata(&weights).unwrap().len() > 100_000);
    assert!(dir.join("il/il_curves.csv").is_file());
    // k-means anchors of the training scenes: written next to the weights and stored in them.
    let anchors = diver_padg::Anchors::load(&dir.join("il/anchors.json")).unwrap();
    let bytes = std::fs::read(&weights).unwrap();
    let stored = diver_padg::Anchors::from_safetensors(&bytes).unwrap();
    assert_eq!(stored.as_ref(), Some(&anchors));
    let fan = diver_padg::Anchors::default_fan(anchors.modes(), anchors.horizon(), 0.5);
    assert_ne!(anchors, fan, "k-means, not the hand-made fan");
    assert!(
        anchors.per_command(),
        "one set per navigation command: {anchors:?}"
    );

    // The planner accepts them as its starting checkpoint.
    let plan = common::diver("train_il")
        .args(["planner", "--max-frames", "0", "--checkpoint"])
        .arg(&weights)
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&plan.stderr);
    assert!(log.contains("weights from checkpoint"), "{log}");
    assert!(
        log.contains("anchors from the checkpoint's metadata"),
        "{log}"
    );

    // Neither a session nor expert frames: a clear refusal, nothing trained.
    let none = common::diver("train_il")
        .args(["train", "il", "--steps", "1"])
        .output()
        .unwrap();
    assert!(!none.status.success());
    assert!(
        String::from_utf8_lossy(&none.stderr).contains("--session"),
        "{}",
        String::from_utf8_lossy(&none.stderr)
    );
}

/// `train il --split train`: the weights record their split, split file, data hash and command,
/// and `diver eval` refuses them on `train` but evaluates them on `test`.
#[test]
fn weights_trained_on_a_split_record_it_and_eval_refuses_that_split() {
    let data = common::data_dir();
    let scratch = common::tmpdir("train_split");
    let dir = scratch.path();
    common::stdout_of_success(
        common::diver("train_split")
            .env("DIVER_DATA", &data)
            .args([
                "train",
                "il",
                "--expert-frames",
                "24",
                "--split",
                "train",
                "--steps",
                "2",
                "--batch",
                "4",
            ])
            .arg("--out")
            .arg(dir.join("il")),
    );
    let weights = dir.join("il/weights.safetensors");
    let bytes = std::fs::read(&weights).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = meta.metadata().clone().unwrap_or_default();
    assert_eq!(meta.get("diver.split").map(String::as_str), Some("train"));
    assert_eq!(
        meta.get("diver.split_file").map(String::as_str),
        Some("splits/v1.toml")
    );
    let sha = meta.get("diver.data_sha256").cloned().unwrap_or_default();
    assert_eq!(sha.len(), 64, "{meta:?}");
    assert!(sha.bytes().all(|b| b.is_ascii_hexdigit()), "{sha}");
    let cmd = meta.get("diver.command").cloned().unwrap_or_default();
    assert!(
        cmd.contains("train il --expert-frames 24 --split train"),
        "{cmd}"
    );
    // The learner's checkpoint carries the same provenance.
    let ck_dir = std::fs::read_dir(dir.join("il/checkpoints"))
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| p.is_dir() && !p.to_string_lossy().contains(".tmp"))
        .unwrap();
    let ck = std::fs::read(ck_dir.join("weights.safetensors")).unwrap();
    let (_, ck_meta) = safetensors::SafeTensors::read_metadata(&ck).unwrap();
    assert_eq!(
        ck_meta
            .metadata()
            .clone()
            .unwrap_or_default()
            .get("diver.data_sha256"),
        Some(&sha)
    );

    let eval = |split: &str| {
        common::diver("train_split")
            .env("DIVER_DATA", &data)
            .args(["eval", "--split", split, "--scenario", "car_following"])
            .args([
                "--episodes",
                "1",
                "--open-loop",
                "0",
                "--episode-timeout",
                "2",
            ])
            .arg("--checkpoint")
            .arg(&weights)
            .output()
            .unwrap()
    };
    let refused = eval("train");
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success(), "{err}");
    assert!(
        err.contains("trained on split \"train\"") && err.contains("refusing"),
        "{err}"
    );
    let ok = eval("test");
    let out = String::from_utf8_lossy(&ok.stdout);
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    // The report header names the checkpoint's split and the command that made it.
    assert!(out.contains("split train of splits/v1.toml"), "{out}");
    assert!(out.contains("--split train"), "{out}");
}

/// `diver train recipe --toy`: the recipe's whole chain at toy size — imitation on the train
/// split with k-means anchors, closed-loop GRPO from it (a real launch of perception, planner and
/// learner), the IL round and the GRPO snapshot chosen on `val` — leaves two shipped-style
/// checkpoints that carry their anchors and split, a val evaluation of both, and refuses to
/// write over a finished run.
#[test]
fn recipe_runs_imitation_grpo_and_val_eval_at_toy_size() {
    let data = common::data_dir();
    let scratch = common::tmpdir("recipe");
    let out = scratch.path().join("recipe");
    let stdout = common::stdout_of_success(
        common::diver("recipe")
            .env("DIVER_DATA", &data)
            .args(["train", "recipe", "--toy", "--seed", "3"])
            .args(["--dagger-expert-repeats", "2", "--out"])
            .arg(&out),
    );
    let report: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let names: Vec<&str> = report["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, common::TOY_RECIPE_STAGES, "{report}");
    // Both choices were made on val among real candidates, and what was shipped is what was
    // chosen: the IL round or its DAgger continuation, and one of the GRPO snapshots.
    let choices = report["choices"].as_array().unwrap();
    assert_eq!(choices.len(), 2, "{report}");
    assert_eq!(choices[0]["candidates"].as_array().unwrap().len(), 3);
    // The GRPO choice carries the IL it was measured against, and the report says so exactly
    // when the chosen snapshot drives worse than that IL.
    let grpo = &choices[1];
    let il_score = grpo["against"]["driving_score"].as_f64().unwrap();
    let chosen_score = grpo["candidates"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["checkpoint"] == grpo["chosen"])
        .unwrap()["driving_score"]
        .as_f64()
        .unwrap();
    let warnings = report["warnings"].as_array().unwrap();
    assert_eq!(
        warnings.len(),
        usize::from(chosen_score < il_score),
        "{report}"
    );
    if let Some(w) = warnings.first() {
        assert!(
            w.as_str().unwrap().contains("drives worse than its IL"),
            "{w}"
        );
    }
    // Reference dropout reaches every imitation stage and GRPO's learner; each DAgger round is
    // driven by the round before it, and rounds never share episode seeds.
    let learner: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("learner.json")).unwrap()).unwrap();
    assert_eq!(learner["ref_dropout"], 0.5, "{learner}");
    let command = |name: &str| -> Vec<String> {
        report["stages"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["name"] == name)
            .unwrap()["command"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| a.as_str().unwrap().to_string())
            .collect()
    };
    let flag = |cmd: &[String], f: &str| -> String {
        cmd[cmd
            .iter()
            .position(|a| a == f)
            .unwrap_or_else(|| panic!("{f} in {cmd:?}"))
            + 1]
        .clone()
    };
    for name in ["il", "il-dagger", "il-dagger-2"] {
        assert!(flag(&command(name), "--learner-config").ends_with("learner.json"));
    }
    // The expert cache (always the first) is read twice per epoch in every DAgger round.
    assert!(!command("il").contains(&"--cache-repeats".to_string()));
    assert_eq!(flag(&command("il-dagger"), "--cache-repeats"), "2,1");
    assert_eq!(flag(&command("il-dagger-2"), "--cache-repeats"), "2,1,1");
    assert!(flag(&command("cache-dagger"), "--dagger").ends_with("il/weights.safetensors"));
    assert!(
        flag(&command("cache-dagger-2"), "--dagger").ends_with("il-dagger/weights.safetensors")
    );
    assert_ne!(
        flag(&command("cache-dagger"), "--seed"),
        flag(&command("cache-dagger-2"), "--seed")
    );
    assert!(
        std::fs::read_to_string(out.join("grpo-launch.toml"))
            .unwrap()
            .contains("learner.json"),
        "GRPO's learner reads the same configuration"
    );
    let snapshots = choices[1]["candidates"].as_array().unwrap();
    assert!(!snapshots.is_empty(), "{report}");
    // GRPO snapshots are chosen by the DIVER targets against the IL, evaluated first in
    // the same run (toy size measures the open loop too: all six are judged).
    let val_grpo: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("val-grpo.json")).unwrap()).unwrap();
    let rows = val_grpo.as_array().unwrap();
    assert_eq!(rows.len(), snapshots.len() + 1, "{val_grpo}");
    assert!(
        rows[0]["checkpoint"]
            .as_str()
            .unwrap()
            .ends_with("padg-il.safetensors")
    );
    assert!(rows[0].get("targets").is_none());
    for (row, c) in rows[1..].iter().zip(snapshots) {
        assert_eq!(row["targets"]["judged"], 6, "{row}");
        assert_eq!(row["targets"]["met"], c["targets_met"], "{c}");
    }
    assert!(choices[1]["rule"].as_str().unwrap().contains("targets"));
    for c in choices {
        let chosen = c["chosen"].as_str().unwrap();
        assert!(
            c["candidates"]
                .as_array()
                .unwrap()
                .iter()
                .any(|k| k["checkpoint"] == chosen && k["driving_score"].is_f64()),
            "{c}"
        );
    }
    let chosen_diver = std::fs::read(choices[1]["chosen"].as_str().unwrap()).unwrap();
    assert_eq!(
        std::fs::read(out.join("padg-diver.safetensors")).unwrap(),
        chosen_diver
    );
    assert!(
        std::fs::read_to_string(out.join("val-grpo.json"))
            .unwrap()
            .contains("\"val\""),
        "snapshots chosen on val"
    );
    assert_ne!(
        report["il"]["sha256"], report["diver"]["sha256"],
        "GRPO changed nothing"
    );
    for file in ["padg-il.safetensors", "padg-diver.safetensors"] {
        let bytes = std::fs::read(out.join(file)).unwrap();
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        let meta = header.metadata().clone().unwrap();
        assert_eq!(meta["diver.split"], "train", "{file}: {meta:?}");
        assert!(meta.contains_key("diver.anchors"), "{file}: {meta:?}");
    }
    let eval = std::fs::read_to_string(out.join("eval-val.json")).unwrap();
    assert!(
        eval.contains("padg-il.safetensors") && eval.contains("padg-diver.safetensors"),
        "{eval}"
    );
    assert!(eval.contains("\"val\""), "evaluated on val: {eval}");
    let again = common::diver("recipe")
        .env("DIVER_DATA", &data)
        .args(["train", "recipe", "--toy", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("not empty"));
    // Out-of-range knobs are refused before anything is written.
    for (flag, value) in [("--ref-dropout", "1.5"), ("--dagger-fraction", "-0.1")] {
        let fresh = scratch.path().join("refused");
        let bad = common::diver("recipe")
            .env("DIVER_DATA", &data)
            .args([
                "train",
                "recipe",
                "--toy",
                &format!("{flag}={value}"),
                "--out",
            ])
            .arg(&fresh)
            .output()
            .unwrap();
        assert!(!bad.status.success(), "{flag} {value} accepted");
        assert!(String::from_utf8_lossy(&bad.stderr).contains(flag));
        assert!(!fresh.exists(), "{flag} {value}: wrote {}", fresh.display());
    }
}
