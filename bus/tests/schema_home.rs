//! The topic schemas have one home, `bus/src/schema/`: this test walks every `.rs` file of the
//! workspace outside it and fails on a raw `info[<digit>]` / `plan_info[<digit>]` slot index or
//! on a pipeline tensor name spelled as a string literal where a tensor is named (accessors,
//! layouts, `name == …`, a name followed by a shape or tensor argument). Names that are ordinary words
//! (`info`, `target`, `modes`, …) are flagged only in those positions, so a log level "info"
//! or a JSON key "modes" is not a hit; names no other code uses (`ref_gts`, `plan_info`, …)
//! are flagged anywhere.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use std::path::{Path, PathBuf};

/// Files that deliberately build frames outside the schema (malformed or free-form frames on
/// the test topics). Keep this list short.
const EXEMPT: &[&str] = &[];

/// Accessor-like calls whose first argument is a tensor name.
const NAME_CALLS: &[&str] = &[
    "f32(",
    "f64(",
    "i32(",
    "i64(",
    "u8(",
    "_mut(",
    "tensor(",
    "expect_shape(",
    "has(",
    "check(",
];

/// Helpers that take `(frame, name)`.
const FRAME_ARG: &[&str] = &["frame, ", "view, ", "v, ", "f, "];

fn distinctive(name: &str) -> bool {
    name.contains('_')
}

/// Violations in one file's text, as `line: why`.
fn violations(text: &str, names: &[&str]) -> Vec<String> {
    let mut out = Vec::new();
    for (no, line) in text.lines().enumerate() {
        let at = |why: String| format!("{}: {why}: {}", no + 1, line.trim());
        let mut from = 0;
        while let Some(i) = line[from..].find("info") {
            let start = from + i;
            from = start + 4;
            // `info`, `plan_info`, `info0` … but not `ego_info` or `information`.
            let before = &line[..start];
            let word_start = before.ends_with("plan_")
                || !before
                    .chars()
                    .next_back()
                    .is_some_and(|c| c.is_alphanumeric() || c == '_');
            let after = line[start + 4..].trim_start_matches(|c: char| c.is_ascii_digit());
            let indexed = ["[", ".get(", ".data[", ".data.get("]
                .iter()
                .find_map(|p| after.strip_prefix(p))
                .is_some_and(|rest| rest.starts_with(|c: char| c.is_ascii_digit()));
            if word_start && indexed {
                out.push(at("raw slot index".to_string()));
            }
        }
        for name in names {
            let lit = format!("\"{name}\"");
            let mut from = 0;
            while let Some(i) = line[from..].find(&lit) {
                let start = from + i;
                let before = &line[..start];
                let after = &line[start + lit.len()..];
                let hit = distinctive(name)
                    || NAME_CALLS.iter().any(|c| before.ends_with(c))
                    || before.contains("TensorSpec::") && before.trim_end().ends_with('(')
                    || FRAME_ARG.iter().any(|c| before.ends_with(c))
                    || before.trim_end().ends_with("==")
                    || (before.ends_with('(') && after.starts_with(", &"));
                if hit {
                    out.push(at(format!("tensor name literal {lit}")));
                }
                from = start + lit.len();
            }
        }
    }
    out
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        let name = e.file_name();
        let name = name.to_string_lossy();
        if p.is_dir() {
            if name != "target" && !name.starts_with('.') {
                rust_files(&p, out);
            }
        } else if name.ends_with(".rs") {
            out.push(p);
        }
    }
}

#[test]
fn no_tensor_name_or_slot_literal_outside_the_schema() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("bus/ lives in the workspace");
    let mut names: Vec<&str> = diver_bus::schema::pipeline_tensor_names().collect();
    names.sort_unstable();
    names.dedup();
    assert!(names.contains(&"ref_gts") && names.contains(&"plan_info"));
    let home = root.join("bus/src/schema");
    let mut files = Vec::new();
    rust_files(root, &mut files);
    assert!(files.len() > 50, "walked only {} files", files.len());
    let mut found = Vec::new();
    for f in files {
        let rel = f.strip_prefix(root).unwrap_or(&f);
        if f.starts_with(&home) || EXEMPT.iter().any(|e| rel == Path::new(e)) {
            continue;
        }
        if rel == Path::new("bus/tests/schema_home.rs") {
            continue;
        }
        let text = std::fs::read_to_string(&f).unwrap_or_default();
        for v in violations(&text, &names) {
            found.push(format!("{}:{v}", rel.display()));
        }
    }
    assert!(
        found.is_empty(),
        "{} tensor-name / slot literals outside bus/src/schema (use diver_bus::schema):\n{}",
        found.len(),
        found.join("\n")
    );
}

/// The scanner itself finds what it must (so the walk above can fail).
#[test]
fn scanner_flags_planted_literals_and_not_ordinary_words() {
    let names = ["info", "ego", "ref_gts", "modes", "plan_info"];
    let bad = [
        "let x = info[7];",
        "p.plan_info[0] as u64",
        "info.get(5).is_some()",
        "assert_eq!(info2[1], 0);",
        "info.data[7]",
        "v.i32(\"info\")?",
        "loan.f32_mut(\"ego\")?",
        "TensorSpec::f32(\"modes\", &[m, t, 2]),",
        "let k = \"ref_gts\";",
        "for (n, t) in [(\"ego\", &s.ego)] {}",
        "get(frame, \"ego\")?",
        "t.name == \"info\"",
        "t(\"ego\", &[8]),",
    ];
    for b in bad {
        assert_eq!(violations(b, &names).len(), 1, "not flagged: {b}");
    }
    let fine = [
        "EnvFilter::new(\"info\")",
        "doc[\"modes\"] = json!(rows);",
        "info[info::N_REF_VALID]",
        "ego_info[3]",
        "information[2]",
    ];
    for f in fine {
        assert!(violations(f, &names).is_empty(), "flagged: {f}");
    }
}
