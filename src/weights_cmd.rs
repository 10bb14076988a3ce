//! `diver weights SESSION`: list the weights versions a session recorded, or extract one as a
//! `.safetensors` file. The recorder stores each version once, on the exact `weights` channel
//! (older sessions and split continuations carry attachments; both are read).

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use diver_recorder::{Frames, Recorded, verify::weights_of};
use sha2::{Digest, Sha256};

#[derive(clap::Args)]
pub struct WeightsArgs {
    /// Session file or folder.
    pub session: PathBuf,
    /// List the versions (size, first log time, SHA-256, tensors, metadata) instead of extracting.
    #[arg(long)]
    pub list: bool,
    /// Version to extract (default: the newest).
    #[arg(long)]
    pub version: Option<u64>,
    /// Where to write the extracted safetensors file.
    #[arg(short, long, required_unless_present = "list")]
    pub output: Option<PathBuf>,
    /// Replace OUTPUT if it exists (otherwise an existing file is an error, never overwritten).
    #[arg(long)]
    pub force: bool,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// One recorded weights version.
#[derive(Debug, serde::Serialize)]
struct Version {
    version: u64,
    bytes: usize,
    /// First time (UNIX ns) the session saw this version.
    log_time_ns: u64,
    sha256: String,
    tensors: usize,
    /// The safetensors header's `__metadata__` (split, data hash, command line, anchors...).
    metadata: BTreeMap<String, String>,
    #[serde(skip)]
    data: Vec<u8>,
}

pub fn run(args: WeightsArgs) -> anyhow::Result<()> {
    let versions = read(&args.session)?;
    if args.list {
        return list(&versions, args.json);
    }
    let Some(out) = args.output.as_deref() else {
        bail!("--output FILE is required unless --list");
    };
    let chosen = match args.version {
        Some(v) => versions.get(&v).with_context(|| {
            format!(
                "{} has no weights version {v} (it has {:?})",
                args.session.display(),
                versions.keys().collect::<Vec<_>>()
            )
        })?,
        None => versions
            .values()
            .next_back()
            .with_context(|| format!("{} recorded no weights", args.session.display()))?,
    };
    write_new(out, &chosen.data, args.force)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(chosen)?);
    } else {
        println!(
            "wrote weights v{} ({} bytes, sha256 {}) to {}",
            chosen.version,
            chosen.bytes,
            chosen.sha256,
            out.display()
        );
    }
    Ok(())
}

/// Every version of the session, each checked to be a readable safetensors file.
fn read(session: &Path) -> anyhow::Result<BTreeMap<u64, Version>> {
    let mut out = BTreeMap::new();
    let frames =
        Frames::open(session).with_context(|| format!("cannot read {}", session.display()))?;
    for r in frames {
        let r = r.with_context(|| format!("reading {}", session.display()))?;
        let log_time_ns = match &r {
            Recorded::Frame(f) => f.log_time,
            Recorded::Attachment { log_time, .. } => *log_time,
            Recorded::Metadata { .. } => continue,
        };
        let Some((version, data)) = weights_of(r) else {
            continue;
        };
        if out.contains_key(&version) {
            continue;
        }
        let (tensors, metadata) = describe(&data)
            .with_context(|| format!("weights v{version} in {}", session.display()))?;
        out.insert(
            version,
            Version {
                version,
                bytes: data.len(),
                log_time_ns,
                sha256: format!("{:x}", Sha256::digest(&data)),
                tensors,
                metadata,
                data,
            },
        );
    }
    Ok(out)
}

/// Tensor count and header metadata; an error when the bytes are not safetensors.
fn describe(data: &[u8]) -> anyhow::Result<(usize, BTreeMap<String, String>)> {
    let (_, header) =
        safetensors::SafeTensors::read_metadata(data).context("not a safetensors file")?;
    let metadata = header
        .metadata()
        .as_ref()
        .map(|m| m.iter().map(|(k, v)| (k.clone(), v.clone())).collect())
        .unwrap_or_default();
    Ok((header.tensors().len(), metadata))
}

fn list(versions: &BTreeMap<u64, Version>, json: bool) -> anyhow::Result<()> {
    if json {
        let rows: Vec<&Version> = versions.values().collect();
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    println!(
        "{:>8} {:>12} {:>8} {:<16}  first seen (UNIX ns)",
        "version", "bytes", "tensors", "sha256"
    );
    for v in versions.values() {
        println!(
            "{:>8} {:>12} {:>8} {:<16}  {}",
            v.version,
            v.bytes,
            v.tensors,
            &v.sha256[..16],
            v.log_time_ns
        );
    }
    Ok(())
}

/// Writes `data` to `path` through a temporary file beside it, so a crash never leaves half a
/// checkpoint under the final name; refuses to replace an existing file unless `force`.
fn write_new(path: &Path, data: &[u8], force: bool) -> anyhow::Result<()> {
    if path.exists() && !force {
        bail!("{} exists; pass --force to replace it", path.display());
    }
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let name = path
        .file_name()
        .with_context(|| format!("{} is not a file name", path.display()))?;
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(data)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(e).with_context(|| format!("cannot write {}", path.display()));
    }
    Ok(())
}
