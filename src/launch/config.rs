//! The launch file (`launch.toml`): nodes, the zenoh bridge and the session. Every error names
//! the file, line and column, and nothing is started until the whole file is valid.

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use toml::Spanned;

/// A launch-file error with its position, printed as `file:line:col: message`.
#[derive(Debug)]
pub struct ConfigError {
    pub file: PathBuf,
    pub line: usize,
    pub col: usize,
    pub message: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}:{}:{}: {}",
            self.file.display(),
            self.line,
            self.col,
            self.message
        )
    }
}

impl std::error::Error for ConfigError {}

/// Restart policy of a node.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Restart {
    #[default]
    Never,
    OnFailure,
    Always,
}

fn default_true() -> bool {
    true
}
fn default_max_restarts() -> u32 {
    5
}
fn default_window() -> f64 {
    60.0
}
fn default_delay() -> u64 {
    200
}
fn default_delay_max() -> u64 {
    5_000
}
/// Exit statuses that say restarting cannot help (as systemd's `RestartPreventExitStatus`):
/// 2 usage, and the sysexits 64 usage, 65 data error, 66 missing input, 78 configuration.
fn default_restart_prevent() -> Vec<i32> {
    vec![2, 64, 65, 66, 78]
}
fn default_stop_timeout() -> f64 {
    5.0
}
fn default_ready_timeout() -> f64 {
    60.0
}

/// One `[[node]]` table.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NodeConfig {
    pub name: Spanned<String>,
    /// A diver subcommand (`perception`, `planner`, ...) or any executable (`python3`, a path).
    pub cmd: String,
    #[serde(default)]
    pub args: Vec<String>,
    #[serde(default)]
    pub env: BTreeMap<String, String>,
    pub cwd: Option<PathBuf>,
    #[serde(default)]
    pub restart: Restart,
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    #[serde(default = "default_window")]
    pub restart_window_s: f64,
    /// First restart delay; doubles per restart within the window up to `restart_delay_max_ms`.
    #[serde(default = "default_delay")]
    pub restart_delay_ms: u64,
    #[serde(default = "default_delay_max")]
    pub restart_delay_max_ms: u64,
    /// A node exiting with one of these is failed for good at once, whatever `restart` says:
    /// a missing checkpoint is still missing on the next try.
    #[serde(default = "default_restart_prevent")]
    pub restart_prevent_exit_status: Vec<i32>,
    #[serde(default)]
    pub depends_on: Vec<Spanned<String>>,
    #[serde(default = "default_stop_timeout")]
    pub stop_timeout_s: f64,
    /// When this node fails for good (gave up restarting, or exits with restart = "never"),
    /// the launch stops and exits non-zero.
    #[serde(default = "default_true")]
    pub required: bool,
    /// Wait for the node's ready event before starting nodes that depend on it. diver
    /// subcommands signal it; other executables may never, so the default is per `cmd`.
    pub wait_ready: Option<bool>,
    #[serde(default = "default_ready_timeout")]
    pub ready_timeout_s: f64,
    /// Topics the node publishes/subscribes (for `--dry-run`; known for diver subcommands).
    pub publishes: Option<Vec<String>>,
    pub subscribes: Option<Vec<String>>,
}

/// One mirrored topic of the `[bridge]` table.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct BridgeTopic {
    pub name: Spanned<String>,
    /// Most messages per second sent to zenoh (0 = unlimited).
    #[serde(default)]
    pub max_hz: f64,
}

/// The `[bridge]` table: what the `bridge` node mirrors to zenoh.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BridgeConfig {
    #[serde(default = "default_endpoint")]
    pub endpoint: String,
    #[serde(default)]
    pub topics: Vec<BridgeTopic>,
}

fn default_endpoint() -> String {
    "tcp/127.0.0.1:7447".into()
}

impl Default for BridgeConfig {
    fn default() -> Self {
        BridgeConfig {
            endpoint: default_endpoint(),
            topics: Vec::new(),
        }
    }
}

/// The `[session]` table.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionConfig {
    /// Output directory; `{time}` is replaced by the start time (YYYYmmdd-HHMMSS).
    #[serde(default = "default_dir")]
    pub dir: String,
    #[serde(default)]
    pub seed: u64,
    /// Stop after this long ("30s", "5m"; empty = until Ctrl-C).
    #[serde(default)]
    pub duration: String,
}

fn default_dir() -> String {
    "sessions/{time}".into()
}

impl Default for SessionConfig {
    fn default() -> Self {
        SessionConfig {
            dir: default_dir(),
            seed: 0,
            duration: String::new(),
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawLaunch {
    #[serde(default)]
    session: SessionConfig,
    #[serde(default)]
    bridge: BridgeConfig,
    #[serde(default)]
    node: Vec<NodeConfig>,
}

/// A validated launch file, nodes in start order.
#[derive(Debug, Clone)]
pub struct LaunchFile {
    pub path: PathBuf,
    pub text: String,
    pub session: SessionConfig,
    pub bridge: BridgeConfig,
    pub nodes: Vec<NodeConfig>,
    pub duration: Option<std::time::Duration>,
}

/// diver subcommands a node's `cmd` may name, with the topics each publishes / subscribes.
pub const DIVER_NODES: &[(&str, &[&str], &[&str])] = &[
    ("perception", &["scene", "map", "episode"], &["plan"]),
    ("planner", &["plan"], &["scene", "weights"]),
    (
        "rewarder",
        &["weights", "metrics", "rewards"],
        &["scene", "plan"],
    ),
    ("recorder", &[], &["*"]),
    ("record", &[], &["*"]),
    ("replay", &["*"], &[]),
    ("bridge", &[], &["*"]),
    // The live Foxglove view (off unless a launch file starts it).
    (
        "viz",
        &[],
        &["scene", "plan", "map", "rewards", "metrics", "episode"],
    ),
    // Scale-out (examples/multihost): an actor host's zenoh side, and the learner host's.
    ("actor", &["weights"], &["scene", "plan"]),
    ("ingress", &["scene", "plan"], &["weights"]),
    ("bench", &["(per args)"], &["(per args)"]),
];

impl NodeConfig {
    /// Whether `cmd` is a diver subcommand (run as `diver <cmd> <args>`).
    pub fn is_diver(&self) -> bool {
        DIVER_NODES.iter().any(|(n, _, _)| *n == self.cmd)
    }

    pub fn waits_ready(&self) -> bool {
        self.wait_ready.unwrap_or_else(|| self.is_diver())
    }

    pub fn topics(&self) -> (Vec<String>, Vec<String>) {
        let known = DIVER_NODES.iter().find(|(n, _, _)| *n == self.cmd);
        let own = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        (
            self.publishes
                .clone()
                .unwrap_or_else(|| known.map(|k| own(k.1)).unwrap_or_default()),
            self.subscribes
                .clone()
                .unwrap_or_else(|| known.map(|k| own(k.2)).unwrap_or_default()),
        )
    }
}

fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let mut offset = offset.min(text.len());
    // A span inside a multi-byte character (never expected) must not panic the slicing.
    while !text.is_char_boundary(offset) {
        offset -= 1;
    }
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let col = before.rfind('\n').map(|i| offset - i).unwrap_or(offset + 1);
    (line, col)
}

/// The longest time any launch setting may name (~31 years): every time the launcher derives
/// from one (`Instant::now() + d`, a doubled restart delay) stays representable, so no value
/// in a launch file can make it panic later.
pub const MAX_SECONDS: f64 = 1e9;
/// The longest restart delay in ms (one day).
pub const MAX_DELAY_MS: u64 = 86_400_000;

/// Parses "30s", "2m", "1h30m", "500ms" or plain seconds ("45", "2.5"), at most
/// [`MAX_SECONDS`].
pub fn parse_duration(s: &str) -> Result<std::time::Duration, String> {
    let s = s.trim();
    let d = if let Ok(secs) = s.parse::<f64>() {
        if !(secs.is_finite() && secs >= 0.0) {
            return Err(format!("bad duration '{s}'"));
        }
        std::time::Duration::try_from_secs_f64(secs.min(MAX_SECONDS * 2.0))
            .map_err(|e| format!("bad duration '{s}': {e}"))?
    } else {
        humantime::parse_duration(s).map_err(|e| format!("bad duration '{s}': {e}"))?
    };
    if d.as_secs_f64() > MAX_SECONDS {
        return Err(format!(
            "duration '{s}' is longer than the {MAX_SECONDS:e} s the launcher can wait"
        ));
    }
    Ok(d)
}

/// A seconds setting: finite, ≥ 0, at most [`MAX_SECONDS`].
fn check_seconds(node: &str, key: &str, v: f64) -> Result<(), String> {
    if v.is_finite() && (0.0..=MAX_SECONDS).contains(&v) {
        Ok(())
    } else {
        Err(format!(
            "node '{node}': {key} must be between 0 and {MAX_SECONDS:e} s, got {v}"
        ))
    }
}

impl LaunchFile {
    pub fn load(path: &Path) -> Result<LaunchFile, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError {
            file: path.to_path_buf(),
            line: 0,
            col: 0,
            message: format!("cannot read: {e}"),
        })?;
        Self::parse(path, text)
    }

    pub fn parse(path: &Path, text: String) -> Result<LaunchFile, ConfigError> {
        let err_at = |offset: usize, message: String| {
            let (line, col) = line_col(&text, offset);
            ConfigError {
                file: path.to_path_buf(),
                line,
                col,
                message,
            }
        };
        let raw: RawLaunch = toml::from_str(&text).map_err(|e| {
            let offset = e.span().map(|s| s.start).unwrap_or(0);
            err_at(offset, e.message().to_string())
        })?;
        let mut index: HashMap<&str, usize> = HashMap::new();
        for (i, n) in raw.node.iter().enumerate() {
            if n.name.get_ref().is_empty() {
                return Err(err_at(
                    n.name.span().start,
                    "node name must not be empty".into(),
                ));
            }
            if let Some(first) = index.insert(n.name.get_ref(), i) {
                let (l, _) = line_col(&text, raw.node[first].name.span().start);
                return Err(err_at(
                    n.name.span().start,
                    format!(
                        "duplicate node name '{}' (first defined on line {l})",
                        n.name.get_ref()
                    ),
                ));
            }
            if n.cmd.is_empty() {
                return Err(err_at(
                    n.name.span().start,
                    format!("node '{}' has an empty cmd", n.name.get_ref()),
                ));
            }
            let name = n.name.get_ref();
            for (key, v) in [
                ("stop_timeout_s", n.stop_timeout_s),
                ("restart_window_s", n.restart_window_s),
                ("ready_timeout_s", n.ready_timeout_s),
            ] {
                check_seconds(name, key, v).map_err(|m| err_at(n.name.span().start, m))?;
            }
            for (key, v) in [
                ("restart_delay_ms", n.restart_delay_ms),
                ("restart_delay_max_ms", n.restart_delay_max_ms),
            ] {
                if v > MAX_DELAY_MS {
                    return Err(err_at(
                        n.name.span().start,
                        format!("node '{name}': {key} must be at most {MAX_DELAY_MS} ms, got {v}"),
                    ));
                }
            }
        }
        for n in &raw.node {
            for d in &n.depends_on {
                if !index.contains_key(d.get_ref().as_str()) {
                    return Err(err_at(
                        d.span().start,
                        format!(
                            "node '{}' depends on unknown node '{}'",
                            n.name.get_ref(),
                            d.get_ref()
                        ),
                    ));
                }
                if d.get_ref() == n.name.get_ref() {
                    return Err(err_at(
                        d.span().start,
                        format!("node '{}' depends on itself", d.get_ref()),
                    ));
                }
            }
        }
        for t in &raw.bridge.topics {
            // 0 = unlimited; else the period 1/max_hz must be a time the bridge can wait.
            if !(t.max_hz == 0.0 || (t.max_hz.is_finite() && t.max_hz >= 1.0 / MAX_SECONDS)) {
                return Err(err_at(
                    t.name.span().start,
                    format!(
                        "bridge: topic '{}': max_hz must be 0 (unlimited) or between {:e} and a \
                         finite rate, got {}",
                        t.name.get_ref(),
                        1.0 / MAX_SECONDS,
                        t.max_hz
                    ),
                ));
            }
            if diver_bus::topics::by_name(t.name.get_ref()).is_err() {
                return Err(err_at(
                    t.name.span().start,
                    format!(
                        "bridge: unknown topic '{}' (see `diver topics`)",
                        t.name.get_ref()
                    ),
                ));
            }
        }
        // Topological order (Kahn), stable in file order; a leftover means a cycle.
        let n = raw.node.len();
        let mut indegree: Vec<usize> = raw.node.iter().map(|x| x.depends_on.len()).collect();
        let mut order = Vec::with_capacity(n);
        let mut placed = vec![false; n];
        while order.len() < n {
            let Some(next) = (0..n).find(|&i| !placed[i] && indegree[i] == 0) else {
                let stuck = (0..n).find(|&i| !placed[i]).unwrap_or(0);
                let cycle: Vec<&str> = (0..n)
                    .filter(|&i| !placed[i])
                    .map(|i| raw.node[i].name.get_ref().as_str())
                    .collect();
                return Err(err_at(
                    raw.node[stuck]
                        .depends_on
                        .first()
                        .map(|d| d.span().start)
                        .unwrap_or(raw.node[stuck].name.span().start),
                    format!("dependency cycle among nodes: {}", cycle.join(" -> ")),
                ));
            };
            placed[next] = true;
            order.push(next);
            for (j, m) in raw.node.iter().enumerate() {
                if m.depends_on
                    .iter()
                    .any(|d| d.get_ref() == raw.node[next].name.get_ref())
                {
                    indegree[j] -= 1;
                }
            }
        }
        let duration = if raw.session.duration.trim().is_empty() {
            None
        } else {
            Some(parse_duration(&raw.session.duration).map_err(|m| {
                let off = text.find("duration").unwrap_or(0);
                err_at(off, format!("session.duration: {m}"))
            })?)
        };
        let nodes = order.into_iter().map(|i| raw.node[i].clone()).collect();
        Ok(LaunchFile {
            path: path.to_path_buf(),
            text,
            session: raw.session,
            bridge: raw.bridge,
            nodes,
            duration,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<LaunchFile, ConfigError> {
        LaunchFile::parse(Path::new("t.toml"), s.to_string())
    }

    #[test]
    fn orders_by_dependencies() {
        let f =
            parse("[[node]]\nname='b'\ncmd='x'\ndepends_on=['a']\n[[node]]\nname='a'\ncmd='y'\n")
                .unwrap();
        let names: Vec<_> = f.nodes.iter().map(|n| n.name.get_ref().clone()).collect();
        assert_eq!(names, ["a", "b"]);
    }

    #[test]
    fn errors_name_line_and_column() {
        let e = parse("[[node]]\nname='a'\ncmd='x'\nbogus=1\n").unwrap_err();
        assert_eq!((e.line, e.col), (4, 1), "{e}");
        assert!(e.message.contains("bogus"), "{e}");
        let e = parse("[[node]]\nname='a'\ncmd='x'\nmax_restarts='many'\n").unwrap_err();
        assert_eq!(e.line, 4, "{e}");
        let e = parse("[[node]]\nname='a'\ncmd='x'\n[[node]]\nname='a'\ncmd='y'\n").unwrap_err();
        assert_eq!((e.line, e.col), (5, 6), "{e}");
        assert!(
            e.to_string()
                .starts_with("t.toml:5:6: duplicate node name 'a'"),
            "{e}"
        );
        let e = parse("[[node]]\nname='a'\ncmd='x'\ndepends_on=['b']\n[[node]]\nname='b'\ncmd='y'\ndepends_on=['a']\n").unwrap_err();
        assert!(e.message.contains("cycle"), "{e}");
        assert_eq!(e.line, 4, "{e}");
        let e = parse("[[node]]\nname='a'\ncmd='x'\ndepends_on=['zz']\n").unwrap_err();
        assert_eq!((e.line, e.col), (4, 13), "{e}");
    }

    #[test]
    fn durations() {
        assert_eq!(parse_duration("30s").unwrap().as_secs(), 30);
        assert_eq!(parse_duration("2.5").unwrap().as_millis(), 2500);
        assert!(parse_duration("soon").is_err());
    }
}
