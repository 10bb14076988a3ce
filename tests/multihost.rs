//! Scale-out over zenoh: actors on other hosts (Linux network namespaces joined by veth links,
//! each host with its own iceoryx2 prefix, so nothing passes through shared memory) feed one
//! learner; foreign peers are refused; an actor checks the weights it receives.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

mod common;

use std::process::Command;
use std::time::{Duration, Instant};

use common::*;
use diver_bus::{Bus, BusOptions, FrameLayout, OwnedFrame, TensorSpec, TensorsMut, schema, topics};
use zenoh::Wait;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// The shipped configs with a fresh password, made by the shipped script.
fn credentials(dir: &std::path::Path) {
    let out = Command::new("bash")
        .arg(format!("{ROOT}/examples/multihost/make-credentials.sh"))
        .arg(dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
}

/// A `weights` frame in the scale-out wire form (header bytes, then payload).
fn weights_wire(version: u64, safetensors: &[u8]) -> Vec<u8> {
    let layout = FrameLayout::new(&[TensorSpec::u8(
        schema::weights::SAFETENSORS.name,
        &[safetensors.len()],
    )])
    .unwrap();
    let mut f = OwnedFrame::with_layout(&layout);
    f.u8_mut(schema::weights::SAFETENSORS.name)
        .unwrap()
        .copy_from_slice(safetensors);
    f.header_mut().schema_id = topics::WEIGHTS.schema_id;
    f.header_mut().weights_version = version;
    let mut v = f.header().as_bytes().to_vec();
    v.extend_from_slice(f.payload());
    v
}

/// Waits until some collected line satisfies `pred`.
fn wait_line(
    r: &mut Running,
    what: &str,
    timeout: Duration,
    pred: impl Fn(&str) -> bool,
) -> String {
    let end = Instant::now() + timeout;
    loop {
        r.drain();
        if let Some(l) = r.seen.iter().find(|l| pred(l)) {
            return l.clone();
        }
        if Instant::now() > end {
            panic!(
                "no line {what} within {timeout:?}; saw:\n{}",
                r.seen.join("\n")
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The JSON of the newest "ingress stats" line.
fn ingress_stats(r: &mut Running) -> Option<serde_json::Value> {
    r.drain();
    let line = r.seen.iter().rev().find(|l| l.contains("ingress st"))?;
    serde_json::from_str(line.split("stats=").last()?).ok()
}

/// The version in a planner's "weights vN applied" line.
fn applied_version(l: &str) -> Option<u64> {
    l.split("weights v")
        .nth(1)?
        .split(' ')
        .next()?
        .parse()
        .ok()
        .filter(|_| l.contains(" applied"))
}

fn probe_report(out: &str) -> serde_json::Value {
    let line = out
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .unwrap_or("{}");
    serde_json::from_str(line).unwrap()
}

#[test]
fn foreign_peers_are_refused_and_the_actor_checks_weights() {
    let scratch = tmpdir("mh_sec");
    let dir = scratch.path();
    credentials(dir);
    // A user the learner authenticates but its ACL does not name: it must get nothing either.
    let mut dict = std::fs::read_to_string(dir.join("credentials.txt")).unwrap();
    dict.push_str("guest:guest-password\n");
    std::fs::write(dir.join("credentials.txt"), dict).unwrap();
    // Learner side: the ingress behind user/password authentication + ACL; the test publishes
    // one weights frame on the learner's bus and watches its scene topic.
    let test = "mh_sec";
    let bus = Bus::with_options(
        "test",
        BusOptions {
            prefix: Some(prefix(test)),
            ..Default::default()
        },
    )
    .unwrap();
    let mut wpub = bus.publisher(&topics::WEIGHTS).unwrap();
    let layout =
        FrameLayout::new(&[TensorSpec::u8(schema::weights::SAFETENSORS.name, &[16])]).unwrap();
    let mut w = OwnedFrame::with_layout(&layout);
    w.header_mut().weights_version = 7;
    let mut scenes = bus.subscriber(&topics::SCENE).unwrap();
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut ingress = Running::spawn({
        let mut c = diver(test);
        c.current_dir(dir).args([
            "ingress",
            "--session",
            "sec",
            "--listen",
            &endpoint,
            "--zenoh-config",
            "learner.json5",
            "--report-every-s",
            "0.3",
        ]);
        c
    });
    ingress.wait_for("ingress ready", Duration::from_secs(30));
    // iceoryx2 hands history to a late subscriber on the publisher's next send.
    wpub.send_owned(&w).unwrap();
    ingress.wait_for("weights egressed", Duration::from_secs(10));
    let probe = |cfg: Option<&str>, id: &str| {
        let mut c = diver(test);
        c.current_dir(dir).args([
            "scale-probe",
            "--session",
            "sec",
            "--connect",
            &endpoint,
            "--seconds",
            "3",
            "--junk",
            "9",
            "--forge-weights",
            "2",
            "--actor-id",
            id,
        ]);
        if let Some(cfg) = cfg {
            c.args(["--zenoh-config", cfg]);
        }
        probe_report(&stdout_of_success(&mut c))
    };
    // No credentials: the handshake fails, so nothing is received and nothing gets in.
    let unauth = probe(None, "9");
    assert_eq!(unauth["junk_put"], 9);
    assert_eq!(
        unauth["weights_received"], 0,
        "an unauthenticated peer got weights"
    );
    std::thread::sleep(Duration::from_millis(800));
    let stats = ingress_stats(&mut ingress).expect("no ingress stats");
    assert_eq!(
        stats["rejected"], 0,
        "unauthenticated junk reached the ingress: {stats}"
    );
    assert!(stats["actors"].get("9").is_none(), "{stats}");
    // A wrong password is refused the same way.
    let wrong = dir.join("wrong.json5");
    let text = std::fs::read_to_string(dir.join("actor.json5")).unwrap();
    let pw = text
        .split("password: \"")
        .nth(1)
        .unwrap()
        .split('"')
        .next()
        .unwrap();
    std::fs::write(&wrong, text.replace(pw, "not-the-password")).unwrap();
    let bad_pw = probe(Some("wrong.json5"), "10");
    assert_eq!(bad_pw["weights_received"], 0);
    // Authenticated as `guest`, not an actor in the ACL: default deny, nothing either way.
    std::fs::write(
        dir.join("guest.json5"),
        text.replace("user: \"actor\"", "user: \"guest\"")
            .replace(pw, "guest-password"),
    )
    .unwrap();
    let guest = probe(Some("guest.json5"), "11");
    assert_eq!(
        guest["weights_received"], 0,
        "the ACL let a non-actor user subscribe to weights"
    );
    std::thread::sleep(Duration::from_millis(800));
    let stats = ingress_stats(&mut ingress).expect("no ingress stats");
    assert_eq!(
        stats["rejected"], 0,
        "a non-actor user's junk reached the ingress: {stats}"
    );
    assert!(stats["actors"].get("11").is_none(), "{stats}");
    // Authenticated: it gets the newest weights (re-sent when it is first heard from), and its
    // junk is validated, counted and dropped; the ingress stays up and publishes nothing.
    let auth = probe(Some("actor.json5"), "8");
    assert!(auth["weights_received"].as_u64().unwrap() >= 1, "{auth}");
    let stats = wait_stats(&mut ingress, |s| s["rejected"].as_u64() >= Some(9));
    assert_eq!(stats["actors"]["8"]["rejected"], 9, "{stats}");
    assert_eq!(stats["rollouts"], 0);
    assert!(stats["actors"].get("10").is_none(), "{stats}");
    assert!(
        scenes.try_recv().unwrap().is_none(),
        "junk reached the learner's bus"
    );
    assert!(ingress.child.try_wait().unwrap().is_none(), "ingress died");

    // Actor side: the test is the learner's egress; a real planner behind `diver actor`.
    let test = "mh_actor";
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut cfg = zenoh::Config::default();
    for (k, v) in [
        ("mode", "\"peer\"".to_string()),
        ("scouting/multicast/enabled", "false".into()),
        ("listen/endpoints", format!("[\"{endpoint}\"]")),
    ] {
        cfg.insert_json5(k, &v).unwrap();
    }
    let z = zenoh::open(cfg).wait().unwrap();
    let mut planner = Running::spawn({
        let mut c = diver(test);
        c.current_dir(ROOT).env("RAYON_NUM_THREADS", "1").args([
            "planner",
            "--checkpoint",
            "models/padg-il.safetensors",
        ]);
        c
    });
    planner.wait_for("planner ready", Duration::from_secs(60));
    let mut actor = Running::spawn({
        let mut c = diver(test);
        c.args([
            "actor",
            "--session",
            "sec",
            "--connect",
            &endpoint,
            "--actor-id",
            "1",
        ]);
        c
    });
    actor.wait_for("actor ready", Duration::from_secs(30));
    let good = std::fs::read(format!("{ROOT}/models/padg-il.safetensors")).unwrap();
    let put = |bytes: Vec<u8>| z.put("diver/sec/weights", bytes).wait().unwrap();
    // The subscription of the actor must have reached us: re-put until the first one lands.
    let end = Instant::now() + Duration::from_secs(20);
    loop {
        put(weights_wire(3, &good));
        std::thread::sleep(Duration::from_millis(300));
        if planner.count("weights v3 applied") > 0 || Instant::now() > end {
            break;
        }
    }
    planner.wait_for("weights v3 applied", Duration::from_secs(1));
    // Backwards: refused by the actor before it reaches the bus.
    put(weights_wire(2, &good));
    actor.wait_for("version not newer", Duration::from_secs(10));
    // Garbage: refused as an invalid frame.
    put(vec![7; 3000]);
    actor.wait_for("invalid frame", Duration::from_secs(10));
    // Newer but tensors that do not match the model: the planner refuses, keeps v3.
    let tensor =
        safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![2], &[0u8; 8]).unwrap();
    let wrong = safetensors::serialize([("not_a_padg_tensor", tensor)], None).unwrap();
    put(weights_wire(4, &wrong));
    planner.wait_for("rejected weights v4", Duration::from_secs(10));
    assert_eq!(planner.count(" applied"), 1, "{}", planner.seen.join("\n"));
    drop(z);
}

fn wait_stats(r: &mut Running, pred: impl Fn(&serde_json::Value) -> bool) -> serde_json::Value {
    let end = Instant::now() + Duration::from_secs(20);
    loop {
        if let Some(s) = ingress_stats(r).filter(|s| pred(s)) {
            return s;
        }
        if Instant::now() > end {
            panic!("ingress stats never matched; saw:\n{}", r.seen.join("\n"));
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// Network namespaces and veth links made for one test, removed on every exit path.
struct Hosts {
    names: Vec<String>,
}

fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("ip: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr)
        ))
    }
}

impl Hosts {
    /// Namespace `<tag>l` (learner) and `<tag>a<k>` for k in 1..=n, actor k linked to the learner
    /// by a veth pair 10.213.k.1 (learner side) / 10.213.k.2 (actor side), /30.
    fn make(tag: &str, n: u8) -> Result<Hosts, String> {
        let mut h = Hosts { names: Vec::new() };
        let learner = format!("{tag}l");
        ip(&["netns", "add", &learner])?;
        h.names.push(learner.clone());
        ip(&["-n", &learner, "link", "set", "lo", "up"])?;
        for k in 1..=n {
            let ns = format!("{tag}a{k}");
            ip(&["netns", "add", &ns])?;
            h.names.push(ns.clone());
            ip(&["-n", &ns, "link", "set", "lo", "up"])?;
            let (va, vb) = (format!("{tag}{k}l"), format!("{tag}{k}a"));
            ip(&["link", "add", &va, "type", "veth", "peer", "name", &vb])?;
            ip(&["link", "set", &va, "netns", &learner])?;
            ip(&["link", "set", &vb, "netns", &ns])?;
            ip(&[
                "-n",
                &learner,
                "addr",
                "add",
                &format!("10.213.{k}.1/30"),
                "dev",
                &va,
            ])?;
            ip(&[
                "-n",
                &ns,
                "addr",
                "add",
                &format!("10.213.{k}.2/30"),
                "dev",
                &vb,
            ])?;
            ip(&["-n", &learner, "link", "set", &va, "up"])?;
            ip(&["-n", &ns, "link", "set", &vb, "up"])?;
        }
        Ok(h)
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        // Deleting a namespace deletes the veth ends inside it (and so their peers).
        for n in &self.names {
            let _ = ip(&["netns", "del", n]);
        }
    }
}

/// `diver ARGS` inside namespace `ns` with its own iceoryx2 prefix.
fn in_ns(ns: &str, prefix: &str, args: &[&str]) -> Command {
    let mut c = Command::new("ip");
    c.args(["netns", "exec", ns, env!("CARGO_BIN_EXE_diver")])
        .args(args)
        .env("DIVER_IPC_PREFIX", prefix)
        .env("RUST_LOG", "info")
        .env("RAYON_NUM_THREADS", "1")
        .env_remove("DIVER_NODE_NAME")
        .current_dir(ROOT)
        .stdin(std::process::Stdio::null());
    c
}

/// One actor host: planner, actor bridge, perception.
struct ActorHost {
    planner: Running,
    bridge: Running,
    perception: Running,
}

fn start_actor(ns: &str, k: u8, data: &str, creds: &std::path::Path) -> ActorHost {
    let prefix = format!("dvmh_{}_a{k}_", std::process::id());
    let seed = k.to_string();
    let mut planner = Running::spawn(in_ns(
        ns,
        &prefix,
        &[
            "planner",
            "--stochastic",
            "--seed",
            &seed,
            "--checkpoint",
            "models/padg-il.safetensors",
        ],
    ));
    planner.wait_for("planner ready", Duration::from_secs(60));
    let learner = format!("tcp/10.213.{k}.1:7450");
    let cfg = creds.join("actor.json5");
    let mut bridge = Running::spawn(in_ns(
        ns,
        &prefix,
        &[
            "actor",
            "--session",
            "mh",
            "--connect",
            &learner,
            "--actor-id",
            &seed,
            "--zenoh-config",
            cfg.to_str().unwrap(),
            "--report-every-s",
            "1",
        ],
    ));
    bridge.wait_for("actor ready", Duration::from_secs(30));
    let mut p = in_ns(
        ns,
        &prefix,
        &[
            "perception",
            "--worlds",
            "1",
            "--scenario",
            "all",
            "--seed",
            &seed,
            "--rate",
            "6",
            "--threads",
            "1",
            // Short episodes, so that their outcomes travel while the test runs.
            "--episode-timeout",
            "4",
        ],
    );
    p.env("DIVER_DATA", data);
    let perception = Running::spawn(p);
    ActorHost {
        planner,
        bridge,
        perception,
    }
}

fn kill_actor(a: &mut ActorHost) {
    for r in [&mut a.perception, &mut a.bridge, &mut a.planner] {
        let _ = r.child.kill();
        let _ = r.child.wait();
    }
}

fn updates(r: &mut Running) -> usize {
    r.count("diver_rewarder::process: update ")
}

#[test]
fn actors_on_other_hosts_feed_one_learner_over_zenoh() {
    if std::env::var("DIVER_SKIP_NETNS").as_deref() == Ok("1") {
        eprintln!("DIVER_SKIP_NETNS=1: the multi-host test did NOT run");
        return;
    }
    let data = data_dir();
    let scratch = tmpdir("mh_net");
    let creds = scratch.path().to_path_buf();
    credentials(&creds);
    let tag = format!("dvm{}", std::process::id() % 100_000);
    let hosts = Hosts::make(&tag, 3).unwrap_or_else(|e| {
        panic!("cannot make network namespaces ({e}); run as root, or set DIVER_SKIP_NETNS=1")
    });
    let learner_ns = hosts.names[0].clone();
    let lp = format!("dvmh_{}_l_", std::process::id());
    let session = creds.join("s");
    let sd = session.to_str().unwrap().to_string();
    let mut recorder = Running::spawn(in_ns(&learner_ns, &lp, &["recorder", "--session-dir", &sd]));
    recorder.wait_for("recording", Duration::from_secs(30));
    // r_CL on: the learner holds each remote rollout until its episode's outcome comes over
    // the same wire (the actors forward `episode` frames), and credits it.
    let lj = creds.join("learner.json");
    std::fs::write(
        &lj,
        r#"{"rewards":{"lambda_cl":1.0,"outcome":{"horizon_s":30.0}}}"#,
    )
    .unwrap();
    let mut rewarder = Running::spawn(in_ns(
        &learner_ns,
        &lp,
        &[
            "rewarder",
            "--init-weights",
            "models/padg-il.safetensors",
            "--publish-every",
            "2",
            "--buffer",
            "128",
            "--learner-config",
            lj.to_str().unwrap(),
            "--session-dir",
            &sd,
        ],
    ));
    rewarder.wait_for("rewarder ready", Duration::from_secs(60));
    let lcfg = creds.join("learner.json5");
    // A fixed port is fine here: the learner's network namespace is private to this test.
    let mut ingress = Running::spawn(in_ns(
        &learner_ns,
        &lp,
        &[
            "ingress",
            "--session",
            "mh",
            "--listen",
            "tcp/0.0.0.0:7450",
            "--zenoh-config",
            lcfg.to_str().unwrap(),
            "--report-every-s",
            "1",
            "--max-staleness",
            "6",
        ],
    ));
    ingress.wait_for("ingress ready", Duration::from_secs(30));
    let mut a1 = start_actor(&hosts.names[1], 1, &data, &creds);
    let mut a2 = start_actor(&hosts.names[2], 2, &data, &creds);
    // Both actors' rollouts reach the learner and are republished on its bus.
    let stats = wait_stats_for(&mut ingress, 60, |s| {
        (1..=2).all(|k| s["actors"][k.to_string()]["rollouts"].as_u64() >= Some(3))
    });
    eprintln!("ingress: {stats}");
    // ... and trained on.
    wait_line(
        &mut rewarder,
        "of a GRPO update",
        Duration::from_secs(60),
        |l| l.contains("diver_rewarder::process: update "),
    );
    // Weights reach both actors: their planners apply versions past the initial one.
    for a in [&mut a1, &mut a2] {
        wait_line(
            &mut a.planner,
            "weights v>1 applied",
            Duration::from_secs(60),
            |l| applied_version(l).is_some_and(|v| v > 1),
        );
    }
    // Killing actor 1 leaves the learner training on actor 2.
    kill_actor(&mut a1);
    std::thread::sleep(Duration::from_secs(1));
    let before = updates(&mut rewarder);
    let r2 = stats_of(&mut ingress)["actors"]["2"]["rollouts"]
        .as_u64()
        .unwrap_or(0);
    // Wait for both: two more updates, and a new rollout from actor 2 (on a loaded machine the
    // learner can make its two updates from rollouts already buffered before actor 2's next
    // one arrives; that is not the learner stopping).
    let r2_now = |ingress: &mut Running| {
        stats_of(ingress)["actors"]["2"]["rollouts"]
            .as_u64()
            .unwrap_or(0)
    };
    let end = Instant::now() + Duration::from_secs(60);
    while (updates(&mut rewarder) < before + 2 || r2_now(&mut ingress) <= r2)
        && Instant::now() < end
    {
        std::thread::sleep(Duration::from_millis(200));
    }
    assert!(
        updates(&mut rewarder) >= before + 2,
        "learner stopped training:\n{}",
        rewarder.seen.join("\n")
    );
    assert!(
        ingress.child.try_wait().unwrap().is_none() && rewarder.child.try_wait().unwrap().is_none()
    );
    assert!(
        stats_of(&mut ingress)["actors"]["2"]["rollouts"]
            .as_u64()
            .unwrap_or(0)
            > r2
    );
    // A third actor joining later receives weights.
    let mut a3 = start_actor(&hosts.names[3], 3, &data, &creds);
    wait_line(
        &mut a3.planner,
        "weights v>1 applied",
        Duration::from_secs(60),
        |l| applied_version(l).is_some_and(|v| v > 1),
    );
    wait_stats_for(&mut ingress, 60, |s| {
        s["actors"]["3"]["rollouts"].as_u64() >= Some(1)
    });
    // An unauthenticated peer on actor 2's host gets nothing and injects nothing.
    let mut probe = in_ns(
        &hosts.names[2],
        "dvmh_probe_",
        &[
            "scale-probe",
            "--session",
            "mh",
            "--connect",
            "tcp/10.213.2.1:7450",
            "--seconds",
            "3",
            "--junk",
            "6",
            "--actor-id",
            "77",
        ],
    );
    let out = probe_report(&stdout_of_success(&mut probe));
    assert_eq!(out["weights_received"], 0, "{out}");
    std::thread::sleep(Duration::from_millis(1500));
    let s = stats_of(&mut ingress);
    assert!(s["actors"].get("77").is_none(), "{s}");
    eprintln!("final ingress: {s}");
    // Off-policy honesty: the ingress knows the learner's version and reports staleness per actor.
    assert!(s["latest_weights"].as_u64() > Some(1), "{s}");
    for k in ["1", "2", "3"] {
        let a = &s["actors"][k];
        assert!(
            a["staleness_max"].as_u64() <= Some(6) && a["staleness_mean"].is_f64(),
            "{s}"
        );
        assert_eq!(a["rejected"], 0, "{s}");
    }
    // Episode outcomes travel with the rollouts, and r_CL credits remote rollouts with them.
    assert!(s["actors"]["2"]["episodes"].as_u64() >= Some(1), "{s}");
    let credited = |l: &String| {
        l.split(" credited=")
            .nth(1)
            .and_then(|r| r.split(' ').next())
            .and_then(|n| n.parse::<u64>().ok())
    };
    assert!(
        rewarder
            .seen
            .iter()
            .filter(|l| l.contains("diver_rewarder::process: update "))
            .any(|l| credited(l).is_some_and(|c| c > 0)),
        "no update credited an outcome:\n{}",
        rewarder.seen.join("\n")
    );
    kill_actor(&mut a2);
    kill_actor(&mut a3);
    // The recorder recorded the remote rollouts like local ones.
    kill(recorder.child.id() as i32, 2);
    assert!(
        recorder
            .wait_exit(Duration::from_secs(30))
            .is_some_and(|s| s.success()),
        "{}",
        recorder.seen.join("\n")
    );
    let out = stdout_of_success(
        diver("mh_net")
            .arg("info")
            .arg(session.join("session.mcap"))
            .arg("--json"),
    );
    let info: serde_json::Value = serde_json::from_str(&out).unwrap();
    for topic in [
        "\"scene\"",
        "\"plan\"",
        "\"weights\"",
        "\"rewards\"",
        "\"episode\"",
    ] {
        assert!(
            info.to_string().contains(topic),
            "{topic} not recorded: {info}"
        );
    }
    drop((recorder, rewarder, ingress));
    drop(hosts);
}

fn stats_of(r: &mut Running) -> serde_json::Value {
    ingress_stats(r).unwrap_or(serde_json::Value::Null)
}

fn wait_stats_for(
    r: &mut Running,
    secs: u64,
    pred: impl Fn(&serde_json::Value) -> bool,
) -> serde_json::Value {
    let end = Instant::now() + Duration::from_secs(secs);
    loop {
        if let Some(s) = ingress_stats(r).filter(|s| pred(s)) {
            return s;
        }
        if Instant::now() > end {
            panic!("ingress stats never matched; saw:\n{}", r.seen.join("\n"));
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}
