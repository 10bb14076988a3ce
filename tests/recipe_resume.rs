//! `diver train recipe --resume`: a recipe killed mid-run (the recipe and the stage it was
//! running, SIGKILL, as a cut-off session or the OOM killer would) continues in the same folder:
//! the stages it finished are kept, not run again, the rest run, and the run ends with both
//! checkpoints as an uninterrupted one does. Other flags than the first run's are refused by
//! stage name before anything runs.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use std::os::unix::process::CommandExt;
use std::time::Duration;

mod common;

#[test]
fn a_killed_recipe_resumes_with_its_finished_stages_kept() {
    let data = common::data_dir();
    let scratch = common::tmpdir("recipe_resume");
    let out = scratch.path().join("recipe");
    let recipe = |extra: &[&str]| {
        let mut c = common::diver("recipe_resume");
        c.env("DIVER_DATA", &data)
            .args(["train", "recipe", "--toy", "--seed", "5"])
            .args(extra)
            .arg("--out")
            .arg(&out);
        c
    };

    // Killed, with the stage it runs, once the first DAgger round has finished.
    let mut first = recipe(&[]);
    first.process_group(0);
    let mut run = common::Running::spawn(first);
    run.wait_for("stage=\"cache-dagger-2\"", Duration::from_secs(300));
    let pgid = i32::try_from(run.child.id()).unwrap();
    common::kill(-pgid, 9);
    assert!(run.wait_exit(Duration::from_secs(30)).is_some());
    assert!(!out.join("recipe.json").exists(), "killed before the end");
    let records = out.join("stages");
    for name in ["cache", "il", "cache-dagger", "il-dagger"] {
        assert!(records.join(format!("{name}.json")).exists(), "{name}");
    }
    assert!(!records.join("il-dagger-2.json").exists());
    // Each record names the build that ran the stage.
    let cache: serde_json::Value =
        serde_json::from_slice(&std::fs::read(records.join("cache.json")).unwrap()).unwrap();
    assert_eq!(cache["build"], common::diver_build().as_str(), "{cache}");

    // Other flags: refused by the first stage whose command line differs, nothing run.
    let refused = common::failure(&mut recipe(&["--resume", "--perturb", "0.25"]));
    assert!(
        refused.contains("stage cache was run as") && refused.contains("--perturb 0.5"),
        "{refused}"
    );
    assert!(
        records.join("il-dagger.json").exists(),
        "a refusal deletes nothing"
    );

    let stdout = common::stdout_of_success(&mut recipe(&["--resume"]));
    let report: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let stages = report["stages"].as_array().unwrap();
    let names: Vec<&str> = stages.iter().map(|s| s["name"].as_str().unwrap()).collect();
    assert_eq!(names, common::TOY_RECIPE_STAGES, "{report}");
    // The finished stages are kept (a prefix: the kill may have come after cache-dagger-2 too);
    // from the first stage run again on, nothing is kept.
    let kept: Vec<bool> = stages.iter().map(|s| s["kept"] == true).collect();
    assert!(kept[..4].iter().all(|k| *k), "{report}");
    let first_run = kept.iter().position(|k| !k).unwrap();
    assert!(kept[first_run..].iter().all(|k| !k), "{report}");
    assert!(first_run <= 5, "il-dagger-2 never finished: {report}");
    for file in [
        "padg-il.safetensors",
        "padg-diver.safetensors",
        "eval-val.json",
    ] {
        assert!(out.join(file).exists(), "{file}");
    }

    // A finished run resumed again keeps every stage and runs none.
    let again = common::stdout_of_success(&mut recipe(&["--resume"]));
    let again: serde_json::Value = serde_json::from_str(&again).unwrap();
    assert!(
        again["stages"]
            .as_array()
            .unwrap()
            .iter()
            .all(|s| s["kept"] == true),
        "{again}"
    );
    assert_eq!(again["diver"]["sha256"], report["diver"]["sha256"]);
}
