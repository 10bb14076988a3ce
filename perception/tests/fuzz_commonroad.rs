//! Property test of the CommonRoad reader, the input a user brings from outside (`diver eval
//! --scenarios`, the shared data): mutated real files — truncated, bytes flipped, numbers replaced
//! by junk (`nan`, `inf`, `-1e308`, empty, text), elements deleted or duplicated — never panic,
//! in the reader or in the road map built from what it accepted. An error is fine; a panic is a
//! bug, and proptest keeps its input in `fuzz_commonroad.proptest-regressions` beside this file.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

use std::path::{Path, PathBuf};

use diver_perception::commonroad::parse_scenario;
use diver_perception::map::RoadMap;
use proptest::prelude::*;

fn data() -> PathBuf {
    std::env::var_os("DIVER_DATA").map_or_else(
        || PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data")),
        Into::into,
    )
}

/// A map-only file (intersection) and a recorded-traffic file (NGSIM), read once.
fn seeds() -> &'static [(PathBuf, String)] {
    static SEEDS: std::sync::OnceLock<Vec<(PathBuf, String)>> = std::sync::OnceLock::new();
    SEEDS.get_or_init(|| {
        let root = data().join("commonroad");
        [
            "maps/INTERACTION/BGR_Intersection-1.xml",
            "ngsim/Lankershim/USA_Lanker-1_10_T-1.xml",
        ]
        .iter()
        .map(|rel| {
            let p = root.join(rel);
            let text = std::fs::read_to_string(&p).unwrap_or_else(|e| {
                panic!("{}: {e} (set DIVER_DATA to the shared data)", p.display())
            });
            (p, text)
        })
        .collect()
    })
}

/// Everything downstream of the reader that a scenario feeds: the road map and its queries.
fn exercise(text: &str, path: &Path) {
    let Ok(sc) = parse_scenario(text, path) else {
        return;
    };
    let Ok(map) = RoadMap::from_scenario(&sc) else {
        return;
    };
    for lane in map.lanes.iter().take(8) {
        if let Some(p) = lane.centerline.points().first().copied() {
            let _ = map.is_drivable(p);
            let _ = map.locate(p, 0.0);
        }
    }
}

#[derive(Debug, Clone)]
enum Mutation {
    Truncate(f64),
    Flip(f64, u8),
    /// Replace the n-th number in the text by junk.
    Number(f64, &'static str),
    /// Remove the n-th element's text span (from its `<` to the next `>`).
    DropTag(f64),
    /// Duplicate a slice of the text in place.
    Repeat(f64, usize),
}

const JUNK: &[&str] = &[
    "nan",
    "NaN",
    "inf",
    "-inf",
    "-1e308",
    "1e308",
    "",
    "abc",
    "0x10",
    "-0",
    "1e-320",
    "99999999999999999999",
];

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (0.0..1.0f64).prop_map(Mutation::Truncate),
        (0.0..1.0f64, any::<u8>()).prop_map(|(a, b)| Mutation::Flip(a, b)),
        (0.0..1.0f64, proptest::sample::select(JUNK)).prop_map(|(a, j)| Mutation::Number(a, j)),
        (0.0..1.0f64).prop_map(Mutation::DropTag),
        (0.0..1.0f64, 1usize..400).prop_map(|(a, n)| Mutation::Repeat(a, n)),
    ]
}

/// The index of a char boundary at fraction `at` of `s`.
fn boundary(s: &str, at: f64) -> usize {
    let mut i = ((s.len() as f64) * at) as usize;
    while i < s.len() && !s.is_char_boundary(i) {
        i += 1;
    }
    i.min(s.len())
}

fn apply(text: &str, m: &Mutation) -> String {
    match *m {
        Mutation::Truncate(at) => text[..boundary(text, at)].to_string(),
        Mutation::Flip(at, b) => {
            let mut bytes = text.as_bytes().to_vec();
            let i = ((bytes.len() as f64) * at) as usize % bytes.len().max(1);
            if let Some(x) = bytes.get_mut(i) {
                *x ^= b | 1;
            }
            String::from_utf8_lossy(&bytes).into_owned()
        }
        Mutation::Number(at, junk) => {
            // Numbers sit between `>` and `<` in CommonRoad (`<x>12.5</x>`).
            let spans: Vec<(usize, usize)> = text
                .match_indices('>')
                .filter_map(|(i, _)| {
                    let rest = &text[i + 1..];
                    let end = rest.find('<')?;
                    let v = rest[..end].trim();
                    (!v.is_empty() && v.parse::<f64>().is_ok()).then_some((i + 1, i + 1 + end))
                })
                .collect();
            if spans.is_empty() {
                return text.to_string();
            }
            let (a, b) = spans[((spans.len() as f64) * at) as usize % spans.len()];
            format!("{}{junk}{}", &text[..a], &text[b..])
        }
        Mutation::DropTag(at) => {
            let i = boundary(text, at);
            match (text[i..].find('<'), text[i..].find('>')) {
                (Some(a), Some(_)) => {
                    let a = i + a;
                    match text[a..].find('>') {
                        Some(b) => format!("{}{}", &text[..a], &text[a + b + 1..]),
                        None => text.to_string(),
                    }
                }
                _ => text.to_string(),
            }
        }
        Mutation::Repeat(at, n) => {
            let i = boundary(text, at);
            let j = boundary(text, (i + n) as f64 / text.len().max(1) as f64);
            format!("{}{}{}", &text[..j], &text[i..j], &text[j..])
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn mutated_files_never_panic(which in 0usize..2, ms in proptest::collection::vec(mutation(), 1..4)) {
        let (path, text) = &seeds()[which];
        let mut t = text.clone();
        for m in &ms {
            t = apply(&t, m);
        }
        exercise(&t, path);
    }
}

#[test]
fn unmutated_seeds_parse_and_build_a_map() {
    // The property above is only worth something if the seeds themselves get past the reader.
    for (path, text) in seeds() {
        let sc = parse_scenario(text, path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        RoadMap::from_scenario(&sc).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    }
}

/// Found by the property above: a coordinate of 1e20 m made the drivable-area grid allocate
/// 2.2 GB and abort. Such a lanelet is now not used (with a warning), and the map still builds.
#[test]
fn a_lanelet_coordinate_of_1e20_is_dropped_not_allocated() {
    let (path, text) = &seeds()[0];
    let before = RoadMap::from_scenario(&parse_scenario(text, path).unwrap())
        .unwrap()
        .lanes
        .len();
    let at = text.find("<x>").unwrap() + 3;
    let end = at + text[at..].find('<').unwrap();
    let bad = format!("{}99999999999999999999{}", &text[..at], &text[end..]);
    let map = RoadMap::from_scenario(&parse_scenario(&bad, path).unwrap()).unwrap();
    assert_eq!(map.lanes.len(), before - 1);
}

/// Found by the property above: a time step of 1e308 saturated to i64::MAX and overflowed the
/// consecutiveness check (a panic in debug builds). It is now a note naming the obstacle.
#[test]
fn a_time_step_of_1e308_is_refused_with_a_note() {
    let (path, text) = &seeds()[1];
    let at = text.find("<time>").unwrap();
    let ex = at + text[at..].find("<exact>").unwrap() + 7;
    let end = ex + text[ex..].find('<').unwrap();
    let bad = format!("{}1e308{}", &text[..ex], &text[end..]);
    let sc = parse_scenario(&bad, path).unwrap();
    assert!(
        sc.ignored.iter().any(|n| n.contains("time step")),
        "{:?}",
        sc.ignored
    );
}
