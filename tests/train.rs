//! `diver train il` on expert-driven worlds run in the same process (no session file): the
//! imitation path from real maps and traffic to a weights file the planner can load.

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
            ])
            .arg("--out")
            .arg(dir.join("il")),
    );
    assert!(stdout.contains("scenes: 24"), "{stdout}");
    let weights = dir.join("il/weights.safetensors");
    assert!(std::fs::metadata(&weights).unwrap().len() > 100_000);
    assert!(dir.join("il/il_curves.csv").is_file());

    // The planner accepts them as its starting checkpoint.
    let plan = common::diver("train_il")
        .args(["planner", "--max-frames", "0", "--checkpoint"])
        .arg(&weights)
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&plan.stderr);
    assert!(log.contains("weights from checkpoint"), "{log}");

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
