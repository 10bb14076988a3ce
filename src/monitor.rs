//! `diver monitor`: watch a running pipeline from anywhere over zenoh (connects directly to the
//! bridge's endpoint). The default view refreshes once a second: per-topic rate, last
//! sequence, gaps, age of the last message, live nodes and the latest learner metrics.
//! `monitor echo TOPIC` prints decoded messages; `monitor hz TOPIC` prints rates.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::io::Write;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Result, anyhow};
use zenoh::Wait;
use zenoh::sample::{Sample, SampleKind};

use crate::wire::{self, WireMeta};

#[derive(clap::Args)]
pub struct MonitorArgs {
    /// The bridge's zenoh endpoint.
    #[arg(long, default_value = "tcp/127.0.0.1:7447", global = true)]
    pub connect: String,
    /// Stop after this long (default: until Ctrl-C).
    #[arg(long = "for", value_parser = crate::launch::config::parse_duration, global = true)]
    pub run_for: Option<Duration>,
    #[command(subcommand)]
    pub what: Option<MonitorCmd>,
}

#[derive(clap::Subcommand)]
pub enum MonitorCmd {
    /// Print decoded messages of one topic.
    Echo {
        topic: String,
        /// Print one message and exit.
        #[arg(long)]
        once: bool,
    },
    /// Print the receive rate of one topic, like `ros2 topic hz`.
    Hz { topic: String },
}

#[derive(Default)]
struct TopicStat {
    arrivals: VecDeque<Instant>,
    last_seq: Option<u64>,
    gaps: u64,
    count: u64,
    last_at: Option<Instant>,
}

#[derive(Default)]
struct State {
    topics: BTreeMap<String, TopicStat>,
    nodes: BTreeSet<String>,
    metrics: Option<String>,
}

fn meta_of(sample: &Sample) -> Option<WireMeta> {
    let a = sample.attachment()?;
    serde_json::from_slice(&a.to_bytes()).ok()
}

fn topic_of(sample: &Sample) -> String {
    sample
        .key_expr()
        .as_str()
        .strip_prefix("diver/")
        .unwrap_or(sample.key_expr().as_str())
        .to_string()
}

fn open(connect: &str) -> Result<zenoh::Session> {
    zenoh::open(wire::zenoh_config(&[], &[connect])?)
        .wait()
        .map_err(|e| anyhow!("zenoh: cannot connect to {connect}: {e}"))
}

fn until(run_for: Option<Duration>) -> impl Fn() -> bool {
    let end = run_for.map(|d| Instant::now() + d);
    move || end.is_some_and(|e| Instant::now() >= e)
}

pub fn run(args: MonitorArgs) -> Result<()> {
    match args.what {
        None => dashboard(&args.connect, args.run_for),
        Some(MonitorCmd::Echo { ref topic, once }) => {
            echo(&args.connect, topic, once, args.run_for)
        }
        Some(MonitorCmd::Hz { ref topic }) => hz(&args.connect, topic, args.run_for),
    }
}

fn dashboard(connect: &str, run_for: Option<Duration>) -> Result<()> {
    let session = open(connect)?;
    let state = Arc::new(Mutex::new(State::default()));
    let st = state.clone();
    let _sub = session
        .declare_subscriber("diver/**")
        .callback(move |sample| {
            let topic = topic_of(&sample);
            let meta = meta_of(&sample);
            let Ok(mut s) = st.lock() else { return };
            if topic == "metrics" {
                s.metrics = sample
                    .payload()
                    .try_to_string()
                    .ok()
                    .map(|c| c.into_owned());
            }
            let t = s.topics.entry(topic).or_default();
            let now = Instant::now();
            t.arrivals.push_back(now);
            t.count += 1;
            t.last_at = Some(now);
            if let Some(m) = meta {
                if let Some(last) = t.last_seq
                    && m.seq > last + 1 + m.skipped
                {
                    t.gaps += m.seq - last - 1 - m.skipped;
                }
                t.last_seq = Some(m.seq);
            }
        })
        .wait()
        .map_err(|e| anyhow!("zenoh subscriber: {e}"))?;
    let st = state.clone();
    let _live = session
        .liveliness()
        .declare_subscriber("diver/@nodes/**")
        .history(true)
        .callback(move |sample| {
            let name = sample
                .key_expr()
                .as_str()
                .trim_start_matches("diver/@nodes/")
                .to_string();
            if let Ok(mut s) = st.lock() {
                match sample.kind() {
                    SampleKind::Put => {
                        s.nodes.insert(name);
                    }
                    SampleKind::Delete => {
                        s.nodes.remove(&name);
                    }
                }
            }
        })
        .wait()
        .map_err(|e| anyhow!("zenoh liveliness: {e}"))?;
    let done = until(run_for);
    let tty = std::io::IsTerminal::is_terminal(&std::io::stdout());
    loop {
        std::thread::sleep(Duration::from_secs(1));
        let mut s = state.lock().map_err(|_| anyhow!("poisoned"))?;
        let now = Instant::now();
        let mut out = String::new();
        if tty {
            out.push_str("\x1b[2J\x1b[H");
        }
        out.push_str(&format!("diver monitor — {connect}\n\n"));
        out.push_str(&format!(
            "{:<10} {:>8} {:>10} {:>8} {:>9} {:>8}\n",
            "topic", "Hz", "last seq", "gaps", "age s", "count"
        ));
        for (name, t) in s.topics.iter_mut() {
            while t
                .arrivals
                .front()
                .is_some_and(|a| now.duration_since(*a) > Duration::from_secs(5))
            {
                t.arrivals.pop_front();
            }
            let hz = t.arrivals.len() as f64 / 5.0;
            let age = t
                .last_at
                .map(|a| now.duration_since(a).as_secs_f64())
                .unwrap_or(f64::NAN);
            out.push_str(&format!(
                "{:<10} {:>8.2} {:>10} {:>8} {:>9.2} {:>8}\n",
                name,
                hz,
                t.last_seq
                    .map(|q| q.to_string())
                    .unwrap_or_else(|| "-".into()),
                t.gaps,
                age,
                t.count
            ));
        }
        out.push_str(&format!(
            "\nnodes alive: {}\n",
            s.nodes.iter().cloned().collect::<Vec<_>>().join(", ")
        ));
        if let Some(m) = &s.metrics {
            out.push_str(&format!("learner: {m}\n"));
        }
        drop(s);
        let mut stdout = std::io::stdout().lock();
        let _ = stdout.write_all(out.as_bytes());
        let _ = stdout.flush();
        if done() {
            return Ok(());
        }
    }
}

fn echo(connect: &str, topic: &str, once: bool, run_for: Option<Duration>) -> Result<()> {
    let session = open(connect)?;
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    let _sub = session
        .declare_subscriber(format!("diver/{topic}"))
        .callback(move |sample| {
            let meta = meta_of(&sample);
            let enc = sample.encoding().to_string();
            let bytes = sample.payload().to_bytes();
            let mut text = format!(
                "--- {} seq={} frame={} sim_t={:.3}s weights=v{} encoding={enc}\n",
                topic_of(&sample),
                meta.as_ref().map(|m| m.seq).unwrap_or(0),
                meta.as_ref().map(|m| m.frame_id).unwrap_or(0),
                meta.as_ref()
                    .map(|m| m.sim_time_ns as f64 * 1e-9)
                    .unwrap_or(0.0),
                meta.as_ref().map(|m| m.weights_version).unwrap_or(0),
            );
            if enc.starts_with("application/json") {
                text.push_str(&String::from_utf8_lossy(&bytes));
                text.push('\n');
            } else {
                match wire::decode_safetensors(&bytes, 6) {
                    Ok(ts) => {
                        for t in ts {
                            text.push_str(&format!(
                                "  {:<12} {:<4} {:?} {:?}\n",
                                t.name, t.dtype, t.shape, t.preview
                            ));
                        }
                    }
                    Err(e) => text.push_str(&format!("  undecodable: {e}\n")),
                }
            }
            let _ = tx.send(text);
        })
        .wait()
        .map_err(|e| anyhow!("zenoh subscriber: {e}"))?;
    let done = until(run_for);
    loop {
        match rx.recv_timeout(Duration::from_millis(500)) {
            Ok(text) => {
                print!("{text}");
                let _ = std::io::stdout().flush();
                if once {
                    return Ok(());
                }
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            Err(_) => return Ok(()),
        }
        if done() {
            if once {
                return Err(anyhow!("no message on diver/{topic}"));
            }
            return Ok(());
        }
    }
}

fn hz(connect: &str, topic: &str, run_for: Option<Duration>) -> Result<()> {
    let session = open(connect)?;
    let times = Arc::new(Mutex::new(VecDeque::<Instant>::new()));
    let t2 = times.clone();
    let _sub = session
        .declare_subscriber(format!("diver/{topic}"))
        .callback(move |_| {
            if let Ok(mut t) = t2.lock() {
                t.push_back(Instant::now());
                if t.len() > 10_000 {
                    t.pop_front();
                }
            }
        })
        .wait()
        .map_err(|e| anyhow!("zenoh subscriber: {e}"))?;
    let done = until(run_for);
    loop {
        std::thread::sleep(Duration::from_secs(1));
        let t = times.lock().map_err(|_| anyhow!("poisoned"))?;
        if t.len() < 2 {
            println!("no new messages on diver/{topic}");
        } else {
            let gaps: Vec<f64> = t
                .iter()
                .zip(t.iter().skip(1))
                .map(|(a, b)| b.duration_since(*a).as_secs_f64())
                .collect();
            let mean = gaps.iter().sum::<f64>() / gaps.len() as f64;
            let var = gaps.iter().map(|g| (g - mean).powi(2)).sum::<f64>() / gaps.len() as f64;
            let (min, max) = gaps
                .iter()
                .fold((f64::MAX, 0f64), |(lo, hi), g| (lo.min(*g), hi.max(*g)));
            println!(
                "average rate: {:.3}\n\tmin: {:.3}s max: {:.3}s std dev: {:.5}s window: {}",
                1.0 / mean,
                min,
                max,
                var.sqrt(),
                t.len()
            );
        }
        let _ = std::io::stdout().flush();
        if done() {
            return Ok(());
        }
    }
}
