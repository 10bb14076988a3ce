//! A minimal bus peer for poking at topics from another process: `bus-peer sub --topic scene`
//! prints every received frame as a JSON line; `bus-peer pub --topic T --hold` holds a
//! publisher open (used by the multi-process tests to leave a dead node behind).

use std::io::Write;
use std::time::{Duration, Instant};

use diver_bus::{Bus, BusError, BusOptions, DType, FrameView, topics};

fn tensor_json(v: &FrameView<'_>) -> serde_json::Value {
    let mut map = serde_json::Map::new();
    for t in v.tensors() {
        let values: Vec<serde_json::Value> = match t.dtype {
            DType::F32 => v
                .f32(t.name)
                .map(|x| x.data.iter().map(|e| (*e as f64).into()).collect()),
            DType::F64 => v
                .f64(t.name)
                .map(|x| x.data.iter().map(|e| (*e).into()).collect()),
            DType::I32 => v
                .i32(t.name)
                .map(|x| x.data.iter().map(|e| (*e).into()).collect()),
            DType::I64 => v
                .i64(t.name)
                .map(|x| x.data.iter().map(|e| (*e).into()).collect()),
            DType::U8 => v
                .u8(t.name)
                .map(|x| x.data.iter().map(|e| (*e).into()).collect()),
        }
        .unwrap_or_default();
        map.insert(
            t.name.to_string(),
            serde_json::json!({"dtype": format!("{:?}", t.dtype), "shape": t.shape, "values": values}),
        );
    }
    serde_json::Value::Object(map)
}

fn arg<'a>(args: &'a [String], flag: &str) -> Option<&'a str> {
    args.iter()
        .position(|a| a == flag)
        .and_then(|i| args.get(i + 1))
        .map(String::as_str)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Err(e) = run(&args) {
        eprintln!("bus-peer: {e}");
        std::process::exit(1);
    }
}

fn run(args: &[String]) -> Result<(), BusError> {
    let mode = args.get(1).map(String::as_str).unwrap_or("");
    let topic = topics::by_name(arg(args, "--topic").unwrap_or("scene"))?;
    let num = |flag: &str, default: u64| {
        arg(args, flag)
            .and_then(|s| s.parse::<u64>().ok())
            .unwrap_or(default)
    };
    let opts = BusOptions {
        contract_version: num("--contract-version", diver_bus::CONTRACT_VERSION as u64) as u32,
        ..BusOptions::default()
    };
    let bus = Bus::with_options(&format!("peer_{}", std::process::id()), opts)?;
    let mut out = std::io::stdout();
    match mode {
        "sub" => {
            let mut sub = bus.subscriber(topic)?;
            sub.set_finite_check(args.iter().any(|a| a == "--finite-check"));
            let _ = writeln!(out, "ready");
            let _ = out.flush();
            std::thread::sleep(Duration::from_millis(num("--delay-ms", 0)));
            let count = num("--count", 1);
            let deadline = Instant::now() + Duration::from_millis(num("--timeout-ms", 5_000));
            let mut seen = 0;
            while seen < count {
                let left = deadline.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    break;
                }
                match sub.recv_timeout(left) {
                    Ok(Some(frame)) => {
                        seen += 1;
                        let v = frame.view();
                        let line = serde_json::json!({
                            "seq": frame.header().sequence,
                            "frame_id": frame.header().frame_id,
                            "tensors": tensor_json(&v),
                        });
                        let _ = writeln!(out, "{line}");
                    }
                    // Timed out or asked to stop: either way the stats line ends the run.
                    Ok(None) | Err(BusError::TerminationRequested) => break,
                    Err(e) if e.is_frame_error() => {
                        seen += 1;
                        let _ = writeln!(out, "{}", serde_json::json!({"error": e.to_string()}));
                    }
                    Err(e) => return Err(e),
                }
            }
            let s = sub.stats();
            let _ = writeln!(
                out,
                "{}",
                serde_json::json!({"stats": {"received": s.received, "rejected": s.rejected, "gaps": s.gaps}})
            );
        }
        "pub" => {
            let _publisher = bus.publisher(topic)?;
            let _ = writeln!(out, "ready");
            let _ = out.flush();
            while !bus.should_stop() {
                std::thread::sleep(Duration::from_millis(50));
            }
        }
        _ => {
            eprintln!(
                "usage: bus-peer sub|pub --topic NAME [--count N] [--timeout-ms MS] [--delay-ms MS] [--finite-check] [--hold]"
            );
            std::process::exit(2);
        }
    }
    Ok(())
}
