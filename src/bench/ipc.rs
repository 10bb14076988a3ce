//! `diver bench ipc`: one-way latency between two processes for 1 KiB … 16 MiB payloads over
//! (a) iceoryx2, the subscriber asleep in a WaitSet, and (b) zenoh over loopback TCP, plus the
//! CPU use of an idle bus subscriber.
//!
//! The publisher fills each payload first (in place for iceoryx2, into a buffer for zenoh),
//! then stamps CLOCK_MONOTONIC into its first bytes and sends; the subscriber reads the clock
//! as soon as it wakes. One sample is in flight at a time (the subscriber acks on stdout), so
//! the figures are latencies, not queueing.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use diver_bus::schema::bench::DATA;
use diver_bus::{Bus, BusOptions, PREFIX_ENV, TensorSpec, TensorsMut, topics};
use zenoh::Wait;

pub(super) const SIZES: [usize; 4] = [1024, 64 * 1024, 1 << 20, 16 << 20];
/// Marks the start of the idle window (frame_id / size field).
const IDLE_MARK: u64 = u64::MAX - 1;
/// Ends the run.
pub(super) const END_MARK: u64 = u64::MAX;

#[derive(clap::Args)]
pub struct IpcArgs {
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
    /// Samples per payload size (16 MiB uses a quarter of it).
    #[arg(long, default_value_t = 400)]
    samples: usize,
    /// Length of the idle-subscriber CPU measurement, seconds.
    #[arg(long, default_value_t = 5.0)]
    idle_secs: f64,
}

#[derive(clap::Args)]
pub struct PeerArgs {
    /// iceoryx2, iceoryx2-floor or zenoh.
    #[arg(long)]
    transport: String,
    /// Base service name of the iceoryx2-floor run.
    #[arg(long, default_value = "")]
    service: String,
    /// zenoh endpoint to listen on.
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    endpoint: String,
}

pub(super) fn mono_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid pointer to a timespec; CLOCK_MONOTONIC is shared by all processes.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

fn cpu_seconds() -> f64 {
    // SAFETY: getrusage fills the struct we own.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) };
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    tv(ru.ru_utime) + tv(ru.ru_stime)
}

pub(super) fn count_for(size: usize, samples: usize) -> usize {
    if size >= 16 << 20 {
        (samples / 4).max(10)
    } else {
        samples
    }
}

/// The subscriber process, its stdout read line by line on a thread.
pub(super) struct PeerProc {
    child: Child,
    lines: mpsc::Receiver<String>,
}

impl PeerProc {
    pub(super) fn spawn(args: &[&str], prefix: &str) -> Result<PeerProc> {
        let exe = crate::self_exe::diver_exe()?;
        let mut child = Command::new(exe)
            .arg("bench-ipc-peer")
            .args(args)
            .env(PREFIX_ENV, prefix)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .context("spawning the subscriber process")?;
        let stdout = child.stdout.take().ok_or_else(|| anyhow!("no stdout"))?;
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Ok(PeerProc { child, lines: rx })
    }

    pub(super) fn expect(&self, want: &str, timeout: Duration) -> Result<String> {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let line = self
                .lines
                .recv_timeout(left)
                .map_err(|_| anyhow!("subscriber process did not say '{want}' in {timeout:?}"))?;
            if line.starts_with(want) {
                return Ok(line);
            }
        }
    }
}

impl Drop for PeerProc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub(super) type Latencies = BTreeMap<usize, Vec<f64>>;

fn bench_iceoryx2(args: &IpcArgs, prefix: &str) -> Result<(Latencies, f64)> {
    let bus = Bus::with_options(
        "bench_ipc_pub",
        BusOptions {
            prefix: Some(prefix.to_string()),
            ..Default::default()
        },
    )?;
    let mut publisher = bus.publisher(&topics::BENCH)?;
    let peer = PeerProc::spawn(&["--transport", "iceoryx2"], prefix)?;
    peer.expect("ready", Duration::from_secs(20))?;
    let mut send = |size: usize, mark: u64| -> Result<()> {
        // SAFETY: one tensor spans the whole payload, and every byte of it is written below.
        let mut loan = unsafe { publisher.loan_uninit(&[TensorSpec::u8(DATA.name, &[size])])? };
        loan.header_mut().frame_id = mark;
        let data = loan.u8_mut(DATA.name)?;
        data[16..].fill(0xA5); // the producer writes its payload in place
        data[..8].copy_from_slice(&(size as u64).to_le_bytes());
        data[8..16].copy_from_slice(&mono_ns().to_le_bytes());
        loan.send()?;
        Ok(())
    };
    for _ in 0..20 {
        send(1024, 0)?;
        peer.expect("a", Duration::from_secs(5))?;
    }
    for &size in &SIZES {
        for _ in 0..count_for(size, args.samples) {
            send(size, size as u64)?;
            peer.expect("a", Duration::from_secs(5))?;
            // Let the subscriber fall asleep again: we measure wake-up latency.
            std::thread::sleep(Duration::from_micros(300));
        }
    }
    send(1024, IDLE_MARK)?;
    std::thread::sleep(Duration::from_secs_f64(args.idle_secs));
    send(1024, END_MARK)?;
    let line = peer.expect("{", Duration::from_secs(20))?;
    parse_result(&line)
}

fn free_port() -> Result<u16> {
    let l = std::net::TcpListener::bind("127.0.0.1:0")?;
    Ok(l.local_addr()?.port())
}

fn bench_zenoh(args: &IpcArgs, prefix: &str) -> Result<Latencies> {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port()?);
    let peer = PeerProc::spawn(&["--transport", "zenoh", "--endpoint", &endpoint], prefix)?;
    peer.expect("ready", Duration::from_secs(20))?;
    let session = zenoh::open(crate::wire::zenoh_config(&[], &[&endpoint])?)
        .wait()
        .map_err(|e| anyhow!("zenoh open: {e}"))?;
    let publisher = session
        .declare_publisher("diver/bench")
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow!("zenoh publisher: {e}"))?;
    let send = |size: usize, mark: u64| -> Result<()> {
        let mut buf = vec![0xA5u8; size.max(16)];
        buf[..8].copy_from_slice(&mark.to_le_bytes());
        buf[8..16].copy_from_slice(&mono_ns().to_le_bytes());
        publisher
            .put(buf)
            .wait()
            .map_err(|e| anyhow!("zenoh put: {e}"))
    };
    // Routes take a moment to establish: warm up until the subscriber has seen something.
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        send(1024, 0)?;
        if peer.expect("a", Duration::from_millis(100)).is_ok() {
            break;
        }
        if Instant::now() > deadline {
            bail!("zenoh subscriber never received a warm-up sample");
        }
    }
    for _ in 0..20 {
        send(1024, 0)?;
        peer.expect("a", Duration::from_secs(5))?;
    }
    for &size in &SIZES {
        for _ in 0..count_for(size, args.samples) {
            send(size, size as u64)?;
            peer.expect("a", Duration::from_secs(10))?;
            std::thread::sleep(Duration::from_micros(300));
        }
    }
    send(1024, END_MARK)?;
    let line = peer.expect("{", Duration::from_secs(20))?;
    Ok(parse_result(&line)?.0)
}

pub(super) fn parse_result(line: &str) -> Result<(Latencies, f64)> {
    let v: serde_json::Value = serde_json::from_str(line).context("subscriber result")?;
    let mut out = Latencies::new();
    if let Some(m) = v["latencies_us"].as_object() {
        for (k, vals) in m {
            let size: usize = k.parse()?;
            let vals = vals
                .as_array()
                .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
                .unwrap_or_default();
            out.insert(size, vals);
        }
    }
    Ok((out, v["idle_cpu_pct"].as_f64().unwrap_or(f64::NAN)))
}

pub fn run(args: IpcArgs) -> Result<()> {
    let prefix = format!("diver_bench_{}_", std::process::id());
    if !args.json {
        eprintln!("iceoryx2: two processes, WaitSet wake-ups...");
    }
    let (iox, idle) = bench_iceoryx2(&args, &prefix)?;
    if !args.json {
        eprintln!("floor: bare iceoryx2 (no diver contract), same ping...");
    }
    let floor = super::ipc_floor::bench(args.samples, &prefix)?;
    if !args.json {
        eprintln!("zenoh: two processes, peer over loopback TCP...");
    }
    let zen = bench_zenoh(&args, &prefix)?;
    let table = |lat: &Latencies| {
        let mut m = serde_json::Map::new();
        for (size, v) in lat {
            let mut v = v.clone();
            let (p50, p99) = super::percentiles(&mut v);
            m.insert(
                size.to_string(),
                serde_json::json!({"p50_us": (p50 * 100.0).round() / 100.0, "p99_us": (p99 * 100.0).round() / 100.0}),
            );
        }
        serde_json::Value::Object(m)
    };
    let p50 = |lat: &Latencies, size: usize| {
        let mut v = lat.get(&size).cloned().unwrap_or_default();
        super::percentiles(&mut v).0
    };
    let round = |x: f64| (x * 1000.0).round() / 1000.0;
    let out = serde_json::json!({
        "iceoryx2": table(&iox),
        "floor": table(&floor),
        "zenoh": table(&zen),
        "idle_cpu_pct": (idle * 1000.0).round() / 1000.0,
        // Targets of the performance issue: ≤ 1.5 each.
        "ratio_1k_over_floor": round(p50(&iox, 1024) / p50(&floor, 1024)),
        "ratio_16m_over_1k": round(p50(&iox, 16 << 20) / p50(&iox, 1024)),
    });
    if args.json {
        println!("{out}");
        return Ok(());
    }
    println!(
        "{:>10}  {:>12} {:>12}  {:>12} {:>12}  {:>12} {:>12}  {:>8}",
        "payload",
        "iox p50 µs",
        "iox p99 µs",
        "floor p50",
        "floor p99",
        "zenoh p50",
        "zenoh p99",
        "zen/iox"
    );
    for size in SIZES {
        let k = size.to_string();
        let g = |t: &str, q: &str| out[t][&k][q].as_f64().unwrap_or(f64::NAN);
        println!(
            "{:>10}  {:>12.2} {:>12.2}  {:>12.2} {:>12.2}  {:>12.2} {:>12.2}  {:>8.1}",
            size,
            g("iceoryx2", "p50_us"),
            g("iceoryx2", "p99_us"),
            g("floor", "p50_us"),
            g("floor", "p99_us"),
            g("zenoh", "p50_us"),
            g("zenoh", "p99_us"),
            g("zenoh", "p50_us") / g("iceoryx2", "p50_us"),
        );
    }
    println!(
        "diver 1 KiB p50 / floor: {:.2} (target ≤ 1.5); diver 16 MiB / 1 KiB p50: {:.2} (target ≤ 1.5)",
        out["ratio_1k_over_floor"].as_f64().unwrap_or(f64::NAN),
        out["ratio_16m_over_1k"].as_f64().unwrap_or(f64::NAN)
    );
    println!(
        "idle subscriber CPU: {:.3} %",
        out["idle_cpu_pct"].as_f64().unwrap_or(f64::NAN)
    );
    Ok(())
}

/// Records one latency sample; returns true at the end marker.
pub(super) fn record(lat: &mut Latencies, size: u64, sent_ns: u64, now_ns: u64) {
    if size != 0 && size < IDLE_MARK {
        lat.entry(size as usize)
            .or_default()
            .push(now_ns.saturating_sub(sent_ns) as f64 / 1000.0);
    }
}

pub(super) fn print_result(lat: &Latencies, idle_cpu_pct: f64) {
    let m: serde_json::Map<String, serde_json::Value> = lat
        .iter()
        .map(|(k, v)| (k.to_string(), serde_json::json!(v)))
        .collect();
    let mut out = std::io::stdout();
    let _ = writeln!(
        out,
        "{}",
        serde_json::json!({"latencies_us": m, "idle_cpu_pct": idle_cpu_pct})
    );
    let _ = out.flush();
}

pub(super) fn ack() {
    let mut out = std::io::stdout();
    let _ = writeln!(out, "a");
    let _ = out.flush();
}

pub fn run_peer(args: PeerArgs) -> Result<()> {
    match args.transport.as_str() {
        "iceoryx2" => peer_iceoryx2(),
        "iceoryx2-floor" => super::ipc_floor::peer(&args.service),
        "zenoh" => peer_zenoh(&args.endpoint),
        other => bail!("unknown transport '{other}'"),
    }
}

fn peer_iceoryx2() -> Result<()> {
    let bus = Bus::new("bench_ipc_sub")?;
    let mut sub = bus.subscriber(&topics::BENCH)?;
    println!("ready");
    std::io::stdout().flush()?;
    let mut lat = Latencies::new();
    let mut idle_start: Option<(Instant, f64)> = None;
    loop {
        let Some(frame) = sub.recv_timeout(Duration::from_secs(60))? else {
            bail!("no sample for 60 s");
        };
        let now = mono_ns();
        let data = frame.u8(DATA.name)?.data;
        let size = u64::from_le_bytes(data[..8].try_into()?);
        let sent = u64::from_le_bytes(data[8..16].try_into()?);
        match frame.header().frame_id {
            IDLE_MARK => idle_start = Some((Instant::now(), cpu_seconds())),
            END_MARK => {
                let idle = idle_start
                    .map(|(t, c)| (cpu_seconds() - c) / t.elapsed().as_secs_f64() * 100.0)
                    .unwrap_or(f64::NAN);
                print_result(&lat, idle);
                return Ok(());
            }
            _ => {
                record(&mut lat, size, sent, now);
                drop(frame);
                ack();
            }
        }
    }
}

fn peer_zenoh(endpoint: &str) -> Result<()> {
    let session = zenoh::open(crate::wire::zenoh_config(&[endpoint], &[])?)
        .wait()
        .map_err(|e| anyhow!("zenoh open: {e}"))?;
    let lat = Arc::new(Mutex::new(Latencies::new()));
    let (done_tx, done_rx) = mpsc::channel::<()>();
    let lat2 = lat.clone();
    let _sub = session
        .declare_subscriber("diver/bench")
        .callback(move |sample| {
            let now = mono_ns();
            let mut head = [0u8; 16];
            let mut n = 0;
            for s in sample.payload().slices() {
                let take = (16 - n).min(s.len());
                head[n..n + take].copy_from_slice(&s[..take]);
                n += take;
                if n == 16 {
                    break;
                }
            }
            let mark = u64::from_le_bytes(head[..8].try_into().unwrap_or([0; 8]));
            let sent = u64::from_le_bytes(head[8..].try_into().unwrap_or([0; 8]));
            if mark == END_MARK {
                let _ = done_tx.send(());
                return;
            }
            if let Ok(mut l) = lat2.lock() {
                record(&mut l, mark, sent, now);
            }
            ack();
        })
        .wait()
        .map_err(|e| anyhow!("zenoh subscriber: {e}"))?;
    println!("ready");
    std::io::stdout().flush()?;
    done_rx
        .recv_timeout(Duration::from_secs(300))
        .map_err(|_| anyhow!("no end marker"))?;
    let l = lat.lock().map_err(|_| anyhow!("poisoned"))?;
    print_result(&l, f64::NAN);
    Ok(())
}
