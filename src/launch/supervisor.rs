//! The supervisor: starts nodes in dependency order (waiting for each dependency's ready
//! event), restarts them by policy with exponential backoff, and stops them all with
//! SIGINT → SIGTERM → SIGKILL. Children run in their own process groups with
//! `PR_SET_PDEATHSIG = SIGKILL`, so none outlives the launcher, even a `kill -9`ed one.
//!
//! The loop is event driven: a thread per child blocks in `wait()`, signal-hook delivers
//! SIGINT/SIGTERM, and the main thread sleeps on a channel until the next event or timer.

use std::collections::VecDeque;
use std::fs::File;
use std::io::{BufRead, BufReader, IsTerminal, Write};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow};
use diver_bus::{Bus, BusOptions, NODE_NAME_ENV, ReadyListener};

use super::config::{LaunchFile, NodeConfig, Restart};

/// How long an exited node's output may take to reach the console before its exit is handled:
/// the pipes close when the node exits, unless a process it started keeps them open, which
/// must not hold the exit back.
const PIPE_DRAIN: Duration = Duration::from_secs(2);

enum Event {
    Exited {
        node: usize,
        generation: u64,
        status: std::io::Result<ExitStatus>,
    },
    Signal(i32),
}

struct NodeRun {
    cfg: NodeConfig,
    pid: Option<u32>,
    generation: u64,
    restarts: VecDeque<Instant>,
    restart_at: Option<Instant>,
    failed_for_good: bool,
    done: bool,
    log: Arc<Mutex<File>>,
    ready: Option<ReadyListener>,
}

enum Startup {
    Ready,
    Abort(Outcome),
}

/// Why the launch ended.
#[derive(Debug, PartialEq, Eq)]
pub enum Outcome {
    Clean,
    RequiredFailed(String),
}

pub struct Supervisor {
    launch: LaunchFile,
    session_dir: PathBuf,
    nodes: Vec<NodeRun>,
    tx: Sender<Event>,
    rx: Receiver<Event>,
    bus: Bus,
    colour: bool,
    launch_copy: PathBuf,
}

fn describe(status: &std::io::Result<ExitStatus>) -> (String, bool) {
    match status {
        Ok(s) => match (s.code(), s.signal()) {
            (Some(0), _) => ("exited with status 0".into(), true),
            (Some(c), _) => (format!("exited with status {c}"), false),
            (None, Some(sig)) => (format!("killed by signal {sig}"), false),
            _ => ("exited".into(), false),
        },
        Err(e) => (format!("wait failed: {e}"), false),
    }
}

fn signal_group(pid: u32, sig: i32) {
    // SAFETY: plain syscall; the child leads its own process group (setpgid in pre_exec).
    unsafe {
        libc::kill(-(pid as i32), sig);
        libc::kill(pid as i32, sig);
    }
}

impl Supervisor {
    pub fn new(launch: LaunchFile, session_dir: PathBuf) -> Result<Supervisor> {
        std::fs::create_dir_all(session_dir.join("logs"))
            .with_context(|| format!("creating {}", session_dir.display()))?;
        let launch_copy = session_dir.join("launch.toml");
        std::fs::write(&launch_copy, &launch.text)?;
        let bus = Bus::with_options(
            "launcher",
            BusOptions {
                handle_signals: false,
                ..BusOptions::default()
            },
        )?;
        let (tx, rx) = mpsc::channel();
        let mut nodes = Vec::new();
        for cfg in &launch.nodes {
            let name = cfg.name.get_ref();
            let log = File::options()
                .create(true)
                .append(true)
                .open(session_dir.join("logs").join(format!("{name}.log")))?;
            nodes.push(NodeRun {
                cfg: cfg.clone(),
                pid: None,
                generation: 0,
                restarts: VecDeque::new(),
                restart_at: None,
                failed_for_good: false,
                done: false,
                log: Arc::new(Mutex::new(log)),
                ready: None,
            });
        }
        Ok(Supervisor {
            launch,
            session_dir,
            nodes,
            tx,
            rx,
            bus,
            colour: std::io::stdout().is_terminal(),
            launch_copy,
        })
    }

    fn command_for(&self, cfg: &NodeConfig) -> Result<Command> {
        let mut cmd = if cfg.is_diver() {
            let mut c = Command::new(crate::self_exe::diver_exe()?);
            c.arg(&cfg.cmd);
            c
        } else {
            Command::new(&cfg.cmd)
        };
        cmd.args(&cfg.args);
        if cfg.cmd == "bridge" && !cfg.args.iter().any(|a| a == "--endpoint") {
            cmd.arg("--endpoint").arg(&self.launch.bridge.endpoint);
            for t in &self.launch.bridge.topics {
                cmd.arg("--topic")
                    .arg(format!("{}={}", t.name.get_ref(), t.max_hz));
            }
        }
        if let Some(dir) = &cfg.cwd {
            let base = self.launch.path.parent().unwrap_or(Path::new("."));
            cmd.current_dir(base.join(dir));
        }
        cmd.envs(&cfg.env)
            .env(NODE_NAME_ENV, cfg.name.get_ref())
            .env("DIVER_SESSION_DIR", &self.session_dir)
            .env("DIVER_SEED", self.launch.session.seed.to_string())
            .env("DIVER_LAUNCH_FILE", &self.launch_copy)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        let parent = std::process::id() as i32;
        // SAFETY: only async-signal-safe calls between fork and exec.
        unsafe {
            cmd.pre_exec(move || {
                libc::setpgid(0, 0);
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
                // The launcher may have died between fork and prctl.
                if libc::getppid() != parent {
                    libc::_exit(1);
                }
                Ok(())
            });
        }
        Ok(cmd)
    }

    /// Forwards a node's output stream to its log and the console, line by line; `done` is
    /// sent once the stream has ended (the node closed it: exited), see [`PIPE_DRAIN`].
    fn pipe_output(
        &self,
        idx: usize,
        stream: impl std::io::Read + Send + 'static,
        done: Sender<()>,
    ) {
        let name = self.nodes[idx].cfg.name.get_ref().clone();
        let log = self.nodes[idx].log.clone();
        let colour = self.colour;
        let hue = 31 + (idx % 6);
        std::thread::spawn(move || {
            for line in BufReader::new(stream).lines() {
                let Ok(line) = line else { break };
                if let Ok(mut f) = log.lock() {
                    let _ = writeln!(f, "{line}");
                }
                let mut out = std::io::stdout().lock();
                let _ = if colour {
                    writeln!(out, "\x1b[{hue}m[{name}]\x1b[0m {line}")
                } else {
                    writeln!(out, "[{name}] {line}")
                };
            }
            let _ = done.send(());
        });
    }

    fn spawn(&mut self, idx: usize) -> Result<()> {
        let name = self.nodes[idx].cfg.name.get_ref().clone();
        if self.nodes[idx].cfg.waits_ready() {
            self.nodes[idx].ready = Some(self.bus.ready_listener(&name)?);
        }
        let mut cmd = self.command_for(&self.nodes[idx].cfg)?;
        let mut child = cmd
            .spawn()
            .with_context(|| format!("starting node '{name}' ({})", self.nodes[idx].cfg.cmd))?;
        let pid = child.id();
        let (piped, drained) = mpsc::channel();
        let mut pipes = 0;
        if let Some(o) = child.stdout.take() {
            self.pipe_output(idx, o, piped.clone());
            pipes += 1;
        }
        if let Some(e) = child.stderr.take() {
            self.pipe_output(idx, e, piped.clone());
            pipes += 1;
        }
        drop(piped);
        let node = &mut self.nodes[idx];
        node.generation += 1;
        node.pid = Some(pid);
        let generation = node.generation;
        let tx = self.tx.clone();
        std::thread::spawn(move || {
            let status = child.wait();
            // The node's last lines, often the error it exited with, may still be in its pipes:
            // forward them before the exit is handled, so that a launch that ends on this exit
            // has printed why (it used to end first now and then, losing the message).
            let until = Instant::now() + PIPE_DRAIN;
            for _ in 0..pipes {
                if drained
                    .recv_timeout(until.saturating_duration_since(Instant::now()))
                    .is_err()
                {
                    break;
                }
            }
            let _ = tx.send(Event::Exited {
                node: idx,
                generation,
                status,
            });
        });
        tracing::info!(node = %name, pid, generation, "started");
        Ok(())
    }

    /// Waits for a node's ready event while still reacting to signals, exits (by the restart
    /// policy: a restarted node is waited for again) and due restarts of other nodes.
    fn wait_ready(&mut self, idx: usize) -> Result<Startup> {
        let name = self.nodes[idx].cfg.name.get_ref().clone();
        let deadline =
            Instant::now() + Duration::from_secs_f64(self.nodes[idx].cfg.ready_timeout_s);
        loop {
            if self.nodes[idx].done {
                // Gave up on it (or it finished): dependents start anyway unless it was required.
                return Ok(Startup::Ready);
            }
            if let Some(listener) = &self.nodes[idx].ready
                && listener.wait(Duration::from_millis(100))?
            {
                self.nodes[idx].ready = None;
                tracing::info!(node = %name, "ready");
                return Ok(Startup::Ready);
            }
            if self.nodes[idx].ready.is_none() && self.nodes[idx].pid.is_some() {
                return Ok(Startup::Ready);
            }
            match self
                .rx
                .recv_timeout(Duration::from_millis(if self.nodes[idx].ready.is_some() {
                    0
                } else {
                    100
                })) {
                Ok(Event::Signal(_)) => return Ok(Startup::Abort(Outcome::Clean)),
                Ok(Event::Exited {
                    node,
                    generation,
                    status,
                }) => {
                    if generation == self.nodes[node].generation
                        && let Some(o) = self.on_exit(node, status)
                    {
                        return Ok(Startup::Abort(o));
                    }
                }
                Err(_) => {}
            }
            let now = Instant::now();
            for i in 0..self.nodes.len() {
                if self.nodes[i].restart_at.is_some_and(|t| now >= t) {
                    self.nodes[i].restart_at = None;
                    self.spawn(i)?;
                }
            }
            if now > deadline {
                tracing::warn!(node = %name, "not ready after {:?} s; starting dependents anyway", self.nodes[idx].cfg.ready_timeout_s);
                self.nodes[idx].ready = None;
                return Ok(Startup::Ready);
            }
        }
    }

    pub fn run(mut self, run_for: Option<Duration>) -> Result<Outcome> {
        let signals = signal_hook::iterator::Signals::new([libc::SIGINT, libc::SIGTERM])
            .context("installing signal handlers")?;
        let handle = signals.handle();
        let tx = self.tx.clone();
        let mut signals = signals;
        std::thread::spawn(move || {
            for s in signals.forever() {
                if tx.send(Event::Signal(s)).is_err() {
                    break;
                }
            }
        });
        let deadline = run_for.map(|d| Instant::now() + d);
        let mut outcome = Outcome::Clean;
        let mut stopping = false;
        // Start in dependency order, each after its dependencies reported ready.
        for idx in 0..self.nodes.len() {
            let deps: Vec<usize> = self.nodes[idx]
                .cfg
                .depends_on
                .iter()
                .filter_map(|d| {
                    self.nodes
                        .iter()
                        .position(|n| n.cfg.name.get_ref() == d.get_ref())
                })
                .collect();
            let mut abort = None;
            for d in deps {
                if let Startup::Abort(o) = self.wait_ready(d)? {
                    abort = Some(o);
                    break;
                }
            }
            if let Some(o) = abort {
                outcome = o;
                stopping = true;
                break;
            }
            self.spawn(idx)?;
        }
        while !stopping {
            let now = Instant::now();
            let mut next = deadline;
            for n in &self.nodes {
                if let Some(t) = n.restart_at {
                    next = Some(next.map_or(t, |d| d.min(t)));
                }
            }
            let timeout = next
                .map(|t| t.saturating_duration_since(now))
                .unwrap_or(Duration::from_secs(3600));
            match self.rx.recv_timeout(timeout) {
                Ok(Event::Signal(s)) => {
                    tracing::info!(signal = s, "stopping");
                    stopping = true;
                }
                Ok(Event::Exited {
                    node,
                    generation,
                    status,
                }) => {
                    if generation != self.nodes[node].generation {
                        continue;
                    }
                    if let Some(o) = self.on_exit(node, status) {
                        outcome = o;
                        stopping = true;
                    }
                    if self.nodes.iter().all(|n| n.done) {
                        tracing::info!("all nodes finished");
                        break;
                    }
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
            let now = Instant::now();
            if deadline.is_some_and(|d| now >= d) {
                tracing::info!("--for elapsed; stopping");
                stopping = true;
            }
            for idx in 0..self.nodes.len() {
                if self.nodes[idx].restart_at.is_some_and(|t| now >= t) && !stopping {
                    self.nodes[idx].restart_at = None;
                    if let Err(e) = self.spawn(idx) {
                        tracing::error!("{e:#}");
                        self.nodes[idx].failed_for_good = true;
                        self.nodes[idx].done = true;
                    }
                }
            }
        }
        self.stop_all()?;
        handle.close();
        Ok(outcome)
    }

    /// Applies the restart policy; returns an outcome when the launch must stop.
    fn on_exit(&mut self, idx: usize, status: std::io::Result<ExitStatus>) -> Option<Outcome> {
        let (what, success) = describe(&status);
        let node = &mut self.nodes[idx];
        let name = node.cfg.name.get_ref().clone();
        node.pid = None;
        let code = status.as_ref().ok().and_then(|s| s.code());
        let hopeless = code.is_some_and(|c| node.cfg.restart_prevent_exit_status.contains(&c));
        if hopeless && node.cfg.restart != Restart::Never {
            tracing::error!(node = %name, "{what}, which says a restart cannot help (restart_prevent_exit_status); not restarting");
            node.failed_for_good = true;
            node.done = true;
            return node
                .cfg
                .required
                .then(|| Outcome::RequiredFailed(format!("required node '{name}' {what}")));
        }
        let restart = match node.cfg.restart {
            Restart::Never => false,
            Restart::OnFailure => !success,
            Restart::Always => true,
        };
        if !restart {
            tracing::info!(node = %name, "{what}");
            node.done = true;
            if node.cfg.restart == Restart::Never && node.cfg.required {
                return Some(if success {
                    Outcome::Clean
                } else {
                    node.failed_for_good = true;
                    Outcome::RequiredFailed(format!("required node '{name}' {what}"))
                });
            }
            return None;
        }
        let now = Instant::now();
        let window = Duration::from_secs_f64(node.cfg.restart_window_s.max(0.0));
        while node
            .restarts
            .front()
            .is_some_and(|t| now.duration_since(*t) > window)
        {
            node.restarts.pop_front();
        }
        if node.restarts.len() as u32 >= node.cfg.max_restarts {
            tracing::error!(node = %name, "{what}; giving up after {} restarts in {:?}", node.restarts.len(), window);
            node.failed_for_good = true;
            node.done = true;
            return node.cfg.required.then(|| {
                Outcome::RequiredFailed(format!(
                    "required node '{name}' failed {} times",
                    node.restarts.len() + 1
                ))
            });
        }
        let k = node.restarts.len() as u32;
        let delay = node
            .cfg
            .restart_delay_ms
            .saturating_mul(1u64 << k.min(20))
            .min(node.cfg.restart_delay_max_ms);
        node.restarts.push_back(now);
        node.restart_at = Some(now + Duration::from_millis(delay));
        tracing::warn!(node = %name, "{what}; restarting in {delay} ms (restart {}/{})", k + 1, node.cfg.max_restarts);
        None
    }

    fn alive(&self) -> Vec<usize> {
        (0..self.nodes.len())
            .filter(|&i| self.nodes[i].pid.is_some())
            .collect()
    }

    /// SIGINT to every node, SIGTERM after its stop timeout, SIGKILL after another; a second
    /// Ctrl-C kills at once. Nodes stop in reverse start order.
    fn stop_all(&mut self) -> Result<()> {
        for n in &mut self.nodes {
            n.restart_at = None;
        }
        let timeout = self
            .nodes
            .iter()
            .map(|n| n.cfg.stop_timeout_s)
            .fold(0.0, f64::max);
        let timeout = Duration::from_secs_f64(timeout);
        for (sig, name) in [
            (libc::SIGINT, "SIGINT"),
            (libc::SIGTERM, "SIGTERM"),
            (libc::SIGKILL, "SIGKILL"),
        ] {
            let alive = self.alive();
            if alive.is_empty() {
                return Ok(());
            }
            for &i in alive.iter().rev() {
                if let Some(pid) = self.nodes[i].pid {
                    tracing::info!(node = %self.nodes[i].cfg.name.get_ref(), pid, "sending {name}");
                    signal_group(pid, sig);
                }
            }
            let deadline = Instant::now()
                + if sig == libc::SIGKILL {
                    Duration::from_secs(5)
                } else {
                    timeout
                };
            while !self.alive().is_empty() {
                let left = deadline.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    break;
                }
                match self.rx.recv_timeout(left) {
                    Ok(Event::Exited {
                        node,
                        generation,
                        status,
                    }) => {
                        if generation == self.nodes[node].generation {
                            let (what, _) = describe(&status);
                            tracing::info!(node = %self.nodes[node].cfg.name.get_ref(), "{what}");
                            self.nodes[node].pid = None;
                        }
                    }
                    Ok(Event::Signal(_)) => {
                        tracing::warn!("second signal: killing all nodes");
                        for i in self.alive() {
                            if let Some(pid) = self.nodes[i].pid {
                                signal_group(pid, libc::SIGKILL);
                            }
                        }
                    }
                    Err(_) => break,
                }
            }
        }
        if !self.alive().is_empty() {
            return Err(anyhow!("some nodes did not exit even after SIGKILL"));
        }
        Ok(())
    }
}
