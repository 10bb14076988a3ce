//! `diver train cache`: `train`-split scene frames (what the `scene` topic carries) generated
//! in-process into MCAP shards on disk, with a manifest, for `diver train il --cache DIR` to
//! stream. See [`manifest`] for how a killed run is detected and resumed, [`shard`] for the
//! file format, [`generate`] for seeding, perturbation and DAgger.

pub mod generate;
pub mod manifest;
pub mod shard;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};
use diver_perception::map::EdgeSet;

use manifest::{DaggerParams, GENERATOR_VERSION, Manifest, Params};

/// `diver train cache`.
#[derive(clap::Args, Debug, Clone)]
pub struct CacheArgs {
    /// The split whose CommonRoad files and seed range the worlds use.
    #[arg(long, default_value = "train")]
    pub split: String,
    /// Split file for `--split` (default: the built-in splits/v1.toml).
    #[arg(long)]
    pub splits: Option<PathBuf>,
    /// Data root (holds commonroad/); else $DIVER_DATA, else ../shared/data.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Scene frames in all.
    #[arg(long)]
    pub frames: u64,
    /// Output folder: cache.json and shard-NNNNN.mcap. A folder with an unfinished cache of the
    /// same parameters is resumed; anything else that is not empty is refused.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Frames per shard.
    #[arg(long, default_value_t = 10_000)]
    pub shard_frames: u64,
    /// Worlds stepped in lockstep per shard (one frame each per step).
    #[arg(long, default_value_t = 2)]
    pub worlds: usize,
    /// Start-state perturbation scale (0 = off; 1 = up to 1 m, 0.15 rad, ±30 % speed).
    #[arg(long, default_value_t = 0.0)]
    pub perturb: f64,
    /// DAgger: PADG weights that drive a fraction of the episodes (their frames keep the
    /// expert's GTs for the states the planner reaches).
    #[arg(long)]
    pub dagger: Option<PathBuf>,
    /// Fraction of episodes the `--dagger` planner drives.
    #[arg(long, default_value_t = 0.5, requires = "dagger")]
    pub dagger_fraction: f64,
    /// DAgger handover: the expert drives the first `h` seconds of each planner-driven
    /// episode, `h` seeded per episode and uniform in `[0, SECONDS]` (0 = the planner from the
    /// first step), so the relabelled states include those before the expert's decisions.
    #[arg(
        long,
        default_value_t = 0.0,
        requires = "dagger",
        value_name = "SECONDS"
    )]
    pub dagger_handover: f64,
    /// Scenario families the worlds are drawn from (comma list or `all`), as perception's
    /// `--scenario`: a DAgger round can revisit only the families where the planner fails.
    #[arg(long, default_value = "all")]
    pub scenario: String,
    /// Which road edges the cached scenes' edge tokens carry (perception's `--map-edges`):
    /// weights trained on the cache read them, so a planner must be run with the same set.
    #[arg(long, value_enum, default_value_t = EdgeSet::default())]
    pub map_edges: EdgeSet,
}

fn params(args: &CacheArgs) -> anyhow::Result<Params> {
    anyhow::ensure!(args.frames > 0, "--frames must be at least 1");
    anyhow::ensure!(args.shard_frames > 0, "--shard-frames must be at least 1");
    anyhow::ensure!(
        (0.0..=1.0).contains(&args.dagger_fraction),
        "--dagger-fraction must be in [0, 1]"
    );
    anyhow::ensure!(
        args.dagger_handover.is_finite() && args.dagger_handover >= 0.0,
        "--dagger-handover must be a finite number of seconds ≥ 0"
    );
    anyhow::ensure!(
        args.perturb.is_finite() && args.perturb >= 0.0,
        "--perturb must be a finite number ≥ 0"
    );
    diver_perception::process::families(&args.scenario).context("--scenario")?;
    let data = diver_perception::data_root(args.data.as_deref());
    let worlds =
        crate::provenance::for_worlds(&data, Some(&args.split), args.splits.as_deref(), args.seed)?;
    let dagger = match &args.dagger {
        Some(w) => Some(DaggerParams {
            weights: w.clone(),
            weights_sha256: manifest::file_sha256(w)
                .with_context(|| format!("--dagger weights {}", w.display()))?,
            fraction: args.dagger_fraction,
            handover_s: args.dagger_handover,
        }),
        None => None,
    };
    Ok(Params {
        split: args.split.clone(),
        split_file: worlds.split_file,
        worlds_sha256: worlds.data_sha256,
        seed: args.seed,
        frames: args.frames,
        shard_frames: args.shard_frames,
        worlds: args.worlds.max(1),
        perturb: args.perturb,
        dagger,
        scenario: args.scenario.clone(),
        road_edges: args.map_edges,
        generator_version: GENERATOR_VERSION,
        contract_version: diver_bus::CONTRACT_VERSION,
    })
}

/// The scene source of shard `index`.
fn shard_source(
    args: &CacheArgs,
    p: &Params,
    index: u64,
) -> anyhow::Result<diver_perception::scene::SceneSource> {
    let seed = p.seed.wrapping_add(index.wrapping_mul(p.shard_frames));
    let mut argv: Vec<String> = vec![
        "--worlds".into(),
        p.worlds.to_string(),
        "--scenario".into(),
        p.scenario.clone(),
        "--seed".into(),
        seed.to_string(),
        "--split".into(),
        p.split.clone(),
        "--perturb".into(),
        p.perturb.to_string(),
        "--driver".into(),
        if p.dagger.is_some() {
            "planner"
        } else {
            "expert"
        }
        .into(),
        // Imitation reads no `agent_future` (the rewarder's forecast): without it a shard is
        // as small, and as fast to write, as before the forecast existed.
        "--no-agent-future".into(),
        "--map-edges".into(),
        p.road_edges.name().into(),
    ];
    if let Some(f) = &args.splits {
        argv.extend(["--splits".into(), f.display().to_string()]);
    }
    if let Some(d) = &args.data {
        argv.extend(["--data".into(), d.display().to_string()]);
    }
    diver_perception::process::source(&diver_perception::process::args_from(argv)?)
}

/// `diver train cache`.
pub fn run(args: CacheArgs) -> anyhow::Result<()> {
    let p = params(&args)?;
    let dir = &args.out;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut m = match Manifest::load(dir)? {
        Some((m, _)) => {
            let diff = manifest::differences(&m.params, &p);
            if !diff.is_empty() {
                bail!(
                    "{} holds a cache made with other parameters; delete it or choose another \
                     --out:\n  {}",
                    dir.display(),
                    diff.join("\n  ")
                );
            }
            // Finished shards must be intact before anything is added to them.
            shard::verify(dir, &m, true)?;
            if m.complete {
                println!(
                    "cache {} is complete ({} frames in {} shards): nothing to do",
                    dir.display(),
                    m.frames(),
                    m.shards.len()
                );
                return Ok(());
            }
            tracing::info!(
                shards = m.shards.len(),
                frames = m.frames(),
                "resuming an unfinished cache"
            );
            m
        }
        None => {
            let foreign = std::fs::read_dir(dir)
                .with_context(|| format!("reading {}", dir.display()))?
                .next()
                .is_some();
            if foreign {
                bail!(
                    "{} is not empty and holds no scene-cache manifest: the cache never writes \
                     over other files",
                    dir.display()
                );
            }
            let m = Manifest {
                format: manifest::FORMAT.to_string(),
                diver_version: env!("CARGO_PKG_VERSION").to_string(),
                command: diver_rewarder::provenance::command_line(),
                params: p.clone(),
                complete: false,
                shards: Vec::new(),
            };
            m.save(dir)?;
            m
        }
    };
    let dagger = match &args.dagger {
        Some(w) => Some(generate::Dagger {
            planner: crate::eval::planner_for(w)?,
            fraction: args.dagger_fraction,
            seed: p.seed,
            handover_s: args.dagger_handover,
        }),
        None => None,
    };
    let n_shards = p.frames.div_ceil(p.shard_frames);
    let pb = indicatif::ProgressBar::new(p.frames);
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "{prefix} [{elapsed_precise}] {wide_bar} {pos}/{len} {per_sec} eta {eta}",
    ) {
        pb.set_style(style);
    }
    pb.set_prefix("scene cache");
    pb.set_position(m.frames());
    let started = Instant::now();
    let mut generated = 0u64;
    for index in m.shards.len() as u64..n_shards {
        let n = p.shard_frames.min(p.frames - index * p.shard_frames);
        let t = Instant::now();
        let meta = BTreeMap::from([
            ("shard".to_string(), index.to_string()),
            ("split".to_string(), p.split.clone()),
            ("seed".to_string(), p.seed.to_string()),
            (
                "generator_version".to_string(),
                GENERATOR_VERSION.to_string(),
            ),
        ]);
        let mut w = shard::ShardWriter::create(dir, index, meta)?;
        let mut src = shard_source(&args, &p, index)?;
        let mut planner_frames = 0u64;
        let mut sequence = index * p.shard_frames;
        while w.frames() < n {
            for s in generate::step(&mut src, dagger.as_ref())? {
                if w.frames() >= n {
                    break;
                }
                w.write(&diver_perception::process::owned_scene(&s.frame, sequence)?)?;
                sequence += 1;
                planner_frames += u64::from(s.planner_driven);
                pb.inc(1);
            }
        }
        let (path, bytes, sha256) = w.finish()?;
        let seconds = t.elapsed().as_secs_f64();
        generated += n;
        tracing::info!(
            shard = %path.display(),
            frames = n,
            planner_frames,
            mb = bytes as f64 / 1e6,
            frames_per_s = n as f64 / seconds.max(1e-9),
            "shard finished"
        );
        m.shards.push(manifest::Shard {
            file: shard::shard_name(index),
            frames: n,
            planner_frames,
            bytes,
            sha256,
            seconds,
        });
        m.save(dir)?;
    }
    m.complete = true;
    m.save(dir)?;
    pb.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    let bytes: u64 = m.shards.iter().map(|s| s.bytes).sum();
    tracing::info!(
        frames = generated,
        seconds = secs,
        frames_per_s = generated as f64 / secs.max(1e-9),
        mb_per_1000_frames = bytes as f64 / 1e6 / (m.frames() as f64 / 1000.0),
        "scene cache complete"
    );
    println!(
        "cache {}: {} frames in {} shards, {:.1} MB ({:.1} frames/s this run)",
        dir.display(),
        m.frames(),
        m.shards.len(),
        bytes as f64 / 1e6,
        generated as f64 / secs.max(1e-9)
    );
    Ok(())
}

/// Scene caches opened together (`diver train il --cache`, `diver rewarder --replay-cache`):
/// every shard verified, in manifest order, each cache's shards listed as often as its repeat
/// count says; all of one split and one set of road edges (weights trained on them read those
/// edges, and a split is never mixed into another's training).
pub struct OpenedCaches {
    pub shards: Vec<diver_rewarder::stream::CacheShard>,
    pub reader: shard::CacheShards,
    /// The manifest's sha256, or of the manifests' hashes (one per line) for several caches.
    pub manifest_sha256: String,
    pub split: String,
    pub split_file: String,
    pub edges: EdgeSet,
}

impl OpenedCaches {
    /// The caches as the rewarder crate streams them.
    pub fn scene_cache(&self) -> diver_rewarder::stream::SceneCache<'_> {
        diver_rewarder::stream::SceneCache {
            shards: self.shards.clone(),
            manifest_sha256: self.manifest_sha256.clone(),
            reader: &self.reader,
        }
    }
}

/// Opens `dirs` (each read `repeats[i]` times per epoch; none given: once each).
pub fn open_caches(dirs: &[PathBuf], repeats: &[u32]) -> anyhow::Result<OpenedCaches> {
    let mut all_shards = Vec::new();
    let mut expected = BTreeMap::new();
    let mut hashes = Vec::new();
    let mut split: Option<(String, String)> = None;
    let mut edges: Option<EdgeSet> = None;
    anyhow::ensure!(
        repeats.is_empty() || repeats.len() == dirs.len(),
        "--cache-repeats has {} counts for {} caches: give one per --cache, in their order",
        repeats.len(),
        dirs.len()
    );
    for (c, dir) in dirs.iter().enumerate() {
        let repeats = repeats.get(c).copied().unwrap_or(1);
        let (m, sha, shards, reader) = shard::open(dir)?;
        let this = (m.params.split.clone(), m.params.split_file.clone());
        match edges {
            Some(e) if e != m.params.road_edges => bail!(
                "caches with different road edges ({} vs {} in {}) cannot train one checkpoint",
                e.name(),
                m.params.road_edges.name(),
                dir.display()
            ),
            _ => edges = Some(m.params.road_edges),
        }
        match &split {
            Some(s) if *s != this => bail!(
                "caches of different splits ({} of {} vs {} of {}) cannot train one checkpoint",
                s.0,
                s.1,
                this.0,
                this.1
            ),
            Some(_) => {}
            None => split = Some(this),
        }
        tracing::info!(
            cache = %dir.display(),
            frames = m.frames(),
            shards = shards.len(),
            repeats,
            manifest_sha256 = %sha,
            "opened a scene cache"
        );
        hashes.push(sha);
        expected.extend(reader.expected);
        // `shard::open` verified every manifest shard's file, in manifest order.
        let entries: Vec<_> = shards
            .into_iter()
            .zip(&m.shards)
            .map(|(path, s)| diver_rewarder::stream::CacheShard {
                path,
                frames: s.frames,
            })
            .collect();
        for _ in 0..repeats {
            all_shards.extend(entries.iter().cloned());
        }
    }
    let (split, split_file) = split.context("at least one scene cache is needed")?;
    let manifest_sha256 = match hashes.as_slice() {
        [one] => one.clone(),
        many => manifest::sha256_hex(many.join("\n").as_bytes()),
    };
    Ok(OpenedCaches {
        shards: all_shards,
        reader: shard::CacheShards { expected },
        manifest_sha256,
        split,
        split_file,
        edges: edges.unwrap_or_default(),
    })
}

/// `diver rewarder`: the learner process, with its `--replay-cache` opened here (the binary
/// alone reads the shard format). The caches must be of the perception node's split and road
/// edges, as the launch file it runs under names them: replaying `val` scenes into training
/// would tune on `val`, and other edges are other inputs.
pub fn run_rewarder(args: diver_rewarder::RewarderArgs) -> anyhow::Result<()> {
    if args.replay_cache.is_empty() {
        return diver_rewarder::run(args, None);
    }
    let caches = open_caches(&args.replay_cache, &[])?;
    match &args.provenance {
        Some(p) if p.split != diver_rewarder::provenance::UNKNOWN => {
            check_replay_matches(p, &caches)?
        }
        _ => tracing::warn!(
            "the worlds' split is unknown (not under diver launch): --replay-cache's split and \
             road edges are not checked against them"
        ),
    }
    diver_rewarder::run(args, Some(&caches.scene_cache()))
}

/// The replayed caches hold the worlds' split and road edges.
fn check_replay_matches(
    p: &diver_rewarder::Provenance,
    caches: &OpenedCaches,
) -> anyhow::Result<()> {
    if p.split != caches.split {
        bail!(
            "--replay-cache holds `{}` scenes, the worlds drive `{}`: the replay must be of \
             the training split",
            caches.split,
            p.split
        );
    }
    let edges = p.map_edges.as_deref().unwrap_or(EdgeSet::default().name());
    if edges != caches.edges.name() {
        bail!(
            "--replay-cache scenes carry `{}` road edges, the worlds `{edges}`: the model \
             would imitate inputs the planner never sees",
            caches.edges.name()
        );
    }
    Ok(())
}

/// `diver train il --cache DIR...`: the caches' shards streamed into the imitation trainer;
/// the weights' provenance is the caches' split, and `diver.data_sha256` is the sha256 of the
/// manifest (which names every shard's sha256) — of the manifests' hashes, one per line, when
/// several caches are streamed together.
pub fn train_il(
    args: &diver_rewarder::TrainIlArgs,
) -> anyhow::Result<diver_rewarder::TrainSummary> {
    let caches = open_caches(&args.cache, &args.cache_repeats)?;
    let mut args = args.clone();
    args.provenance = Some(diver_rewarder::Provenance {
        split: caches.split.clone(),
        split_file: caches.split_file.clone(),
        data_sha256: caches.manifest_sha256.clone(),
        command: diver_rewarder::provenance::command_line(),
        map_edges: Some(caches.edges.name().to_string()),
        build: Some(crate::provenance::BUILD.to_string()),
    });
    diver_rewarder::train_il_cached(&args, &caches.scene_cache())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        cache: CacheArgs,
    }

    fn opened(split: &str, edges: EdgeSet) -> OpenedCaches {
        OpenedCaches {
            shards: Vec::new(),
            reader: shard::CacheShards {
                expected: BTreeMap::new(),
            },
            manifest_sha256: String::new(),
            split: split.to_string(),
            split_file: "splits/v1.toml".to_string(),
            edges,
        }
    }

    /// The replay holds the worlds' split and road edges, or the learner does not start.
    #[test]
    fn replay_of_another_split_or_edges_is_refused() {
        let worlds = |split: &str, edges: Option<&str>| diver_rewarder::Provenance {
            split: split.to_string(),
            split_file: "splits/v1.toml".to_string(),
            data_sha256: String::new(),
            command: String::new(),
            map_edges: edges.map(String::from),
            build: None,
        };
        let drivable = worlds("train", Some("drivable"));
        check_replay_matches(&drivable, &opened("train", EdgeSet::Drivable)).unwrap();
        let e = check_replay_matches(&drivable, &opened("val", EdgeSet::Drivable)).unwrap_err();
        assert!(e.to_string().contains("`val` scenes"), "{e}");
        let e = check_replay_matches(&drivable, &opened("train", EdgeSet::default()))
            .unwrap_err()
            .to_string();
        assert!(e.contains("road edges"), "{e}");
        // A launch file without --map-edges runs the default edges.
        check_replay_matches(&worlds("train", None), &opened("train", EdgeSet::default())).unwrap();
    }

    fn args(extra: &[&str]) -> CacheArgs {
        let data = diver_perception::data_root(None);
        let mut argv = vec!["cache", "--frames", "8", "--out", "/nonexistent", "--data"];
        let data = data.display().to_string();
        argv.push(&data);
        argv.extend_from_slice(extra);
        Cli::try_parse_from(argv).unwrap().cache
    }

    /// `--scenario` reaches the worlds of every shard and the manifest (a resume with other
    /// families is another cache), and an unknown family is refused by name.
    #[test]
    fn scenario_restricts_the_families_of_the_worlds() {
        let a = args(&["--scenario", "give_way,merging", "--worlds", "4"]);
        let p = params(&a).unwrap();
        assert_eq!(p.scenario, "give_way,merging");
        assert_ne!(p, params(&args(&["--worlds", "4"])).unwrap());
        for shard in 0..2 {
            let src = shard_source(&a, &p, shard).unwrap();
            let families: Vec<&str> = src.worlds().map(|w| w.family.name()).collect();
            assert_eq!(families.len(), 4);
            assert!(
                families.iter().all(|f| ["give_way", "merging"].contains(f)),
                "{families:?}"
            );
        }
        let err = params(&args(&["--scenario", "roundabout"])).unwrap_err();
        assert!(format!("{err:#}").contains("roundabout"), "{err:#}");
        // A manifest written before the option existed reads as all families.
        let mut json = serde_json::to_value(params(&args(&[])).unwrap()).unwrap();
        json.as_object_mut().unwrap().remove("scenario");
        let old: Params = serde_json::from_value(json).unwrap();
        assert_eq!(old.scenario, "all");
    }
}
