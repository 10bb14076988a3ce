//! Before a launch: do the weights the planner and the learner load know the road edges
//! perception will publish? The planner warns once scenes arrive, but a drivable-trained
//! candidate started from a launch file whose perception runs the default lane bounds would
//! otherwise drive a whole session on tokens it never learned before anyone reads that line.
//! Said, not refused: running weights on another edge set is a measurement a user may want.

use std::path::{Path, PathBuf};

use diver_perception::map::EdgeSet;

use super::config::{LaunchFile, NodeConfig};

/// The value of `flag` in `args` (`--flag V` or `--flag=V`).
fn flag_value<'a>(args: &'a [String], flag: &str) -> Option<&'a str> {
    args.iter().enumerate().find_map(|(i, a)| {
        if a == flag {
            args.get(i + 1).map(String::as_str)
        } else {
            a.strip_prefix(flag)?.strip_prefix('=')
        }
    })
}

/// The road-edge set a weights file trained on (`None` where it cannot be read: the node
/// itself reports a missing or broken file).
fn trained_edges(path: &Path) -> Option<String> {
    let ck = crate::eval::checkpoint::Checkpoint::open(path).ok()?;
    Some(ck.map_edges().to_string())
}

/// A node's path argument as the node will open it (relative to its `cwd`, if it has one).
fn node_path(node: &NodeConfig, value: &str) -> PathBuf {
    match &node.cwd {
        Some(dir) => dir.join(value),
        None => PathBuf::from(value),
    }
}

/// One line per diver node whose weights trained on another road-edge set than the launch
/// file's perception publishes (nothing without a perception node).
pub fn mismatches(file: &LaunchFile) -> Vec<String> {
    let Some(perception) = file.nodes.iter().find(|n| n.cmd == "perception") else {
        return Vec::new();
    };
    let published = flag_value(&perception.args, "--map-edges")
        .unwrap_or(EdgeSet::default().name())
        .to_string();
    let weights_flag = |cmd: &str| match cmd {
        "planner" => Some("--checkpoint"),
        "rewarder" => Some("--init-weights"),
        _ => None,
    };
    file.nodes
        .iter()
        .filter_map(|n| {
            let flag = weights_flag(&n.cmd)?;
            let path = node_path(n, flag_value(&n.args, flag)?);
            let trained = trained_edges(&path)?;
            (trained != published).then(|| {
                format!(
                    "node {}: {} trained on road edges {trained}, but perception ({}) publishes \
                     {published}: add \"--map-edges\", \"{trained}\" to its args to drive the \
                     weights on the tokens they learned",
                    n.name.get_ref(),
                    path.display(),
                    perception.name.get_ref()
                )
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn words(a: &[&str]) -> Vec<String> {
        a.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn flag_values_in_both_spellings() {
        let a = words(&["--seed", "0", "--map-edges", "drivable"]);
        assert_eq!(flag_value(&a, "--map-edges"), Some("drivable"));
        let a = words(&["--map-edges=drivable"]);
        assert_eq!(flag_value(&a, "--map-edges"), Some("drivable"));
        assert_eq!(flag_value(&words(&["--map-edges"]), "--map-edges"), None);
        assert_eq!(flag_value(&words(&["--map-edgesx"]), "--map-edges"), None);
    }
}
