//! `diver topics --schema TOPIC` prints what `diver_bus::schema` defines (it is generated from
//! it): every tensor with dtype and symbolic shape, and the integer slots.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use diver_bus::schema;

fn topics(args: &[&str]) -> (bool, String) {
    let out = common::diver("topics_schema")
        .arg("topics")
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("running diver: {e}"));
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
    )
}

#[test]
fn topics_schema_is_generated_from_the_bus_schema() {
    let (ok, json) = topics(&["--schema", "scene", "--json"]);
    assert!(ok, "{json}");
    let doc: serde_json::Value = serde_json::from_str(&json).unwrap_or_else(|e| panic!("{e}"));
    let names: Vec<&str> = doc["tensors"]
        .as_array()
        .map(|a| a.iter().filter_map(|t| t["name"].as_str()).collect())
        .unwrap_or_default();
    let want: Vec<&str> = schema::scene::TENSORS.iter().map(|t| t.name).collect();
    assert_eq!(names, want);
    assert_eq!(
        doc["slots"]["slots"][schema::scene::info::N_REF_VALID]["name"],
        "N_REF_VALID"
    );
    assert_eq!(doc["tensors"][3]["shape"], serde_json::json!(["NA", 10]));

    let (ok, text) = topics(&["--schema", "plan"]);
    assert!(ok, "{text}");
    for t in schema::plan::TENSORS {
        assert!(text.contains(t.name), "{} missing from:\n{text}", t.name);
    }
    assert!(text.contains("SCENE_SEQUENCE"), "{text}");
    let (ok, _) = topics(&["--schema", "no_such_topic"]);
    assert!(!ok, "an unknown topic is an error");
}
