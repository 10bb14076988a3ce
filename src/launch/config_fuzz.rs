//! Property tests of the launch file parser: whatever the text, `LaunchFile::parse` returns a
//! file or an error naming a line of it — never a panic — and a file it accepts holds no value
//! the launcher would panic on later (a time too long to add to `Instant::now()`).
//! Case counts are small so that CI runs them in seconds; `PROPTEST_CASES` raises them.

use std::path::Path;
use std::time::{Duration, Instant};

use proptest::prelude::*;

use super::config::{ConfigError, LaunchFile, parse_duration};

fn parse(text: &str) -> Result<LaunchFile, ConfigError> {
    LaunchFile::parse(Path::new("fuzz.toml"), text.to_string())
}

/// What an error must say: the file, and a line that exists in it.
fn check_error(text: &str, e: &ConfigError) {
    let lines = text.split('\n').count();
    assert!(
        (1..=lines).contains(&e.line),
        "error on line {} of a {lines}-line file: {e}\n{text}",
        e.line
    );
    assert!(e.to_string().starts_with("fuzz.toml:"), "{e}");
}

/// Everything the supervisor later turns into a time, checked the way it will use it.
fn check_accepted(f: &LaunchFile) {
    let now = Instant::now();
    let secs = |v: f64| {
        let d = Duration::try_from_secs_f64(v).expect("seconds the supervisor cannot use");
        assert!(now.checked_add(d).is_some(), "{v} s overflows an Instant");
    };
    for n in &f.nodes {
        secs(n.stop_timeout_s);
        secs(n.restart_window_s);
        secs(n.ready_timeout_s);
        for ms in [n.restart_delay_ms, n.restart_delay_max_ms] {
            let doubled = ms.saturating_mul(1 << 20).min(n.restart_delay_max_ms);
            assert!(now.checked_add(Duration::from_millis(doubled)).is_some());
        }
    }
    for t in &f.bridge.topics {
        if t.max_hz > 0.0 {
            secs(1.0 / t.max_hz);
        }
    }
    if let Some(d) = f.duration {
        assert!(now.checked_add(d).is_some());
    }
}

fn check(text: &str) {
    match parse(text) {
        Ok(f) => check_accepted(&f),
        Err(e) => check_error(text, &e),
    }
}

/// A TOML value of any type, with extreme numbers.
fn value() -> impl Strategy<Value = toml::Value> {
    let leaf = prop_oneof![
        any::<i64>().prop_map(toml::Value::Integer),
        prop_oneof![
            any::<f64>(),
            Just(f64::NAN),
            Just(f64::INFINITY),
            Just(-1.0),
            Just(1e300),
            Just(1e-300)
        ]
        .prop_map(toml::Value::Float),
        any::<bool>().prop_map(toml::Value::Boolean),
        "[a-z]{0,3}|planner|perception|on-failure|always|never|30s|1e300|scene|[^\u{0}]{0,8}"
            .prop_map(toml::Value::String),
    ];
    leaf.prop_recursive(2, 8, 4, |inner| {
        prop::collection::vec(inner, 0..4).prop_map(toml::Value::Array)
    })
}

const NODE_KEYS: &[&str] = &[
    "name",
    "cmd",
    "args",
    "env",
    "cwd",
    "restart",
    "max_restarts",
    "restart_window_s",
    "restart_delay_ms",
    "restart_delay_max_ms",
    "restart_prevent_exit_status",
    "depends_on",
    "stop_timeout_s",
    "required",
    "wait_ready",
    "ready_timeout_s",
    "publishes",
    "subscribes",
    "bogus",
];

/// A node table: a plausible name and cmd, then keys with arbitrary values.
fn node() -> impl Strategy<Value = toml::Table> {
    (
        "[abc]",
        "planner|perception|sleep|",
        prop::collection::vec((prop::sample::select(NODE_KEYS), value()), 0..6),
        prop::collection::vec("[abcz]", 0..3),
    )
        .prop_map(|(name, cmd, kv, deps)| {
            let mut t = toml::Table::new();
            t.insert("name".into(), toml::Value::String(name));
            t.insert("cmd".into(), toml::Value::String(cmd));
            t.insert(
                "depends_on".into(),
                toml::Value::Array(deps.into_iter().map(toml::Value::String).collect()),
            );
            for (k, v) in kv {
                t.insert(k.to_string(), v);
            }
            t
        })
}

/// A whole well-formed document: session, bridge and nodes with arbitrary values.
fn document() -> impl Strategy<Value = String> {
    (
        prop::collection::vec(node(), 0..4),
        prop::collection::vec((value(), value()), 0..3),
        prop::option::of(value()),
        prop::option::of(value()),
    )
        .prop_map(|(nodes, topics, duration, seed)| {
            let mut doc = toml::Table::new();
            let mut session = toml::Table::new();
            if let Some(d) = duration {
                session.insert("duration".into(), d);
            }
            if let Some(s) = seed {
                session.insert("seed".into(), s);
            }
            doc.insert("session".into(), toml::Value::Table(session));
            let topics: Vec<toml::Value> = topics
                .into_iter()
                .map(|(name, hz)| {
                    let mut t = toml::Table::new();
                    let name = match name {
                        toml::Value::String(_) => toml::Value::String("scene".into()),
                        other => other,
                    };
                    t.insert("name".into(), name);
                    t.insert("max_hz".into(), hz);
                    toml::Value::Table(t)
                })
                .collect();
            let mut bridge = toml::Table::new();
            bridge.insert("topics".into(), toml::Value::Array(topics));
            doc.insert("bridge".into(), toml::Value::Table(bridge));
            doc.insert(
                "node".into(),
                toml::Value::Array(nodes.into_iter().map(toml::Value::Table).collect()),
            );
            toml::to_string(&doc).unwrap_or_default()
        })
}

const VALID: &str = "[session]\nseed = 1\nduration = \"30s\"\n\n[[node]]\nname = \"planner\"\ncmd = \"planner\"\nargs = [\"--seed\", \"0\"]\nrestart = \"on-failure\"\n\n[[node]]\nname = \"perception\"\ncmd = \"perception\"\ndepends_on = [\"planner\"]\nstop_timeout_s = 2.5\n";

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn arbitrary_text_never_panics(text in "\\PC{0,200}") {
        check(&text);
    }

    #[test]
    fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..300)) {
        check(&String::from_utf8_lossy(&bytes));
    }

    #[test]
    fn well_formed_tables_with_arbitrary_values_never_panic(text in document()) {
        check(&text);
    }

    /// A valid file with one broken line inserted: the error names exactly that line.
    #[test]
    fn a_broken_line_is_named(at in 0usize..17, junk in "[@!%&]{1,3} ?[a-z]{0,4}") {
        parse(VALID).expect("the base file is valid");
        let mut lines: Vec<&str> = VALID.split('\n').collect();
        let at = at.min(lines.len());
        lines.insert(at, &junk);
        let text = lines.join("\n");
        let e = parse(&text).expect_err("a broken line must be refused");
        check_error(&text, &e);
        prop_assert_eq!(e.line, at + 1, "{}", e);
    }

    #[test]
    fn durations_never_panic(s in "\\PC{0,12}|[0-9]{1,40}(\\.[0-9]{0,3})?(e[0-9]{1,3})?|[0-9]{1,25}(ns|ms|s|m|h|d|y)") {
        if let Ok(d) = parse_duration(&s) {
            prop_assert!(Instant::now().checked_add(d).is_some());
        }
    }
}

/// Inputs the properties found, kept as regressions.
#[test]
fn found_inputs() {
    // Each panicked in the launcher before the parser bounded times (Duration::from_secs_f64
    // of 1e300, Instant + u64::MAX ms, 1 / 1e-300 Hz).
    for text in [
        "[session]\nduration = \"1e300\"\n",
        "[[node]]\nname = \"a\"\ncmd = \"x\"\nready_timeout_s = 1e300\n",
        "[[node]]\nname = \"a\"\ncmd = \"x\"\nrestart_window_s = inf\n",
        "[[node]]\nname = \"a\"\ncmd = \"x\"\nstop_timeout_s = 1e300\n",
        "[[node]]\nname = \"a\"\ncmd = \"x\"\nrestart_delay_max_ms = 9223372036854775807\n",
        "[bridge]\ntopics = [{ name = \"scene\", max_hz = 1e-300 }]\n",
        "[bridge]\ntopics = [{ name = \"scene\", max_hz = nan }]\n",
    ] {
        let e = parse(text)
            .err()
            .unwrap_or_else(|| panic!("accepted {text}"));
        check_error(text, &e);
    }
    assert!(parse_duration("1e300").is_err());
    assert!(parse_duration("30s").is_ok());
}
