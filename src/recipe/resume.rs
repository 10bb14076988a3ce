//! Continuing an interrupted recipe or ablation (`diver train recipe --resume`, `diver eval
//! ablation --resume`).
//!
//! A full-size recipe runs for hours (200 000 cached frames, DAgger rounds, 30 min of closed-loop
//! GRPO, `val` evaluations); a session cut off, a machine rebooted or a process killed for memory
//! would otherwise cost all of it. So each stage that exits 0 leaves a record,
//! `OUT/stages/<name>.json` (its command line, seconds and log; written to a temporary name and
//! renamed, so never half a file), and `--resume` keeps the stages recorded with the very command
//! line this run would give them, in order, up to the first that is not recorded. From there
//! every stage runs again and the later records are deleted: a stage run twice need not write
//! the same bits (GRPO's closed loop depends on timing), so nothing made after it is trusted. A
//! stage recorded with another command line is refused — the flags differ from the first run's —
//! and so is a configuration file the recipe writes from its flags that differs from the one on
//! disk.
//!
//! A stage that runs again starts from a clean output folder (the `scratch` its caller names),
//! except the scene cache, which continues its own unfinished shards (`diver train cache`
//! resumes a cache of the same parameters) and so keeps what it finished.

use std::cell::RefCell;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result, bail};

use super::snapshots::{self, Snapshotter};
use super::{Stage, Stages, fresh_out_dir, stage};

/// The folder of the stage records inside a recipe's output.
const STAGES: &str = "stages";

/// The stage runner of a multi-stage run (the recipe, the ablation): runs each stage, records
/// it, and on `--resume` keeps what an earlier run of the same command lines finished.
pub(crate) struct Ledger {
    out: PathBuf,
    resume: bool,
    state: RefCell<State>,
    /// `OUT/run.lock`, locked (`flock`) while this run lives: a second run in the same folder
    /// (a `--resume` started while the first still runs) is refused instead of interleaving
    /// its stages with the first's. The kernel drops the lock when the process dies, so a
    /// killed run leaves nothing to clean up.
    _lock: std::fs::File,
}

#[derive(Default)]
struct State {
    /// A stage ran in this invocation: every later one runs too.
    ran: bool,
    /// The stages kept so far (their records stay).
    kept: Vec<String>,
}

impl Ledger {
    /// A new run into an empty `out`, or (`resume`) the continuation of the run in `out`
    /// (`what` names the command in the errors: `recipe`, `ablation`).
    pub(crate) fn start(out: &Path, resume: bool, what: &str) -> Result<Ledger> {
        let records = out.join(STAGES);
        if resume {
            if !records.is_dir() {
                bail!(
                    "--resume: {} holds no {what}'s stage records ({} is missing); start the \
                     {what} without --resume",
                    out.display(),
                    records.display()
                );
            }
            std::fs::create_dir_all(out.join("logs"))
                .with_context(|| format!("creating {}", out.join("logs").display()))?;
        } else {
            fresh_out_dir(out, what)?;
            std::fs::create_dir_all(&records)
                .with_context(|| format!("creating {}", records.display()))?;
        }
        let lock_path = out.join("run.lock");
        let lock = std::fs::File::create(&lock_path)
            .with_context(|| format!("creating {}", lock_path.display()))?;
        match lock.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => bail!(
                "another {what} is running in {} (it holds {}); wait for it or stop it first",
                out.display(),
                lock_path.display()
            ),
            Err(std::fs::TryLockError::Error(e)) => {
                return Err(e).with_context(|| format!("locking {}", lock_path.display()));
            }
        }
        Ok(Ledger {
            out: out.to_path_buf(),
            resume,
            state: RefCell::new(State::default()),
            _lock: lock,
        })
    }

    /// Writes a file the recipe makes from its flags (the learner configuration, GRPO's launch
    /// file). On `--resume` the file the first run wrote must be the same: the stages kept were
    /// made with it.
    pub(crate) fn write_input(&self, path: &Path, text: &str) -> Result<()> {
        if self.resume
            && let Ok(before) = std::fs::read_to_string(path)
            && before != text
        {
            bail!(
                "--resume: {} differs from what these flags write (the first run used other \
                 flags); resume with the first run's flags or start a new --out",
                path.display()
            );
        }
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
    }

    /// The record of stage `name` if this run keeps it: `--resume`, no stage run yet in this
    /// invocation, and a record of exactly the command line `diver ARGS`.
    pub(crate) fn kept(&self, name: &str, args: &[String]) -> Result<Option<Stage>> {
        self.kept_with(name, args, &[])
    }

    /// [`Ledger::kept`], also requiring the outputs `also` that the command line does not name.
    fn kept_with(&self, name: &str, args: &[String], also: &[&Path]) -> Result<Option<Stage>> {
        if !self.resume || self.state.borrow().ran {
            return Ok(None);
        }
        let path = self.record(name);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
        };
        let mut st: Stage = serde_json::from_str(&text).with_context(|| {
            format!(
                "{} is not a stage record (delete it to run the stage again)",
                path.display()
            )
        })?;
        let want = command_line(args);
        if st.name != name || st.command != want {
            bail!(
                "--resume: stage {name} was run as\n  {}\nbut these flags run it as\n  {}\n\
                 resume with the first run's flags or start a new --out",
                st.command.join(" "),
                want.join(" ")
            );
        }
        // A record outlives what it describes when someone frees disk space: a stage whose
        // outputs are gone runs again (and so does every later one), instead of a later stage
        // failing on a missing cache or weights file.
        let also = also.iter().map(|p| p.to_path_buf());
        if let Some(gone) = outputs(args).into_iter().chain(also).find(|p| !p.exists()) {
            tracing::warn!(
                stage = name,
                "recorded as finished, but its output {} is gone: running it again",
                gone.display()
            );
            return Ok(None);
        }
        if st.build != crate::provenance::BUILD {
            tracing::warn!(
                stage = name,
                "kept stage was run by diver build {}, this is {}: its outputs are that build's",
                if st.build.is_empty() {
                    "(not recorded)"
                } else {
                    &st.build
                },
                crate::provenance::BUILD
            );
        }
        tracing::info!(
            stage = name,
            seconds = st.seconds,
            "recipe stage kept (finished by an earlier run)"
        );
        st.kept = true;
        self.state.borrow_mut().kept.push(name.to_string());
        Ok(Some(st))
    }

    /// Stage `name` (`diver ARGS`): kept from an earlier run where [`Ledger::kept`] says so,
    /// else run — after removing `scratch` (the stage's own outputs, which must lie inside the
    /// recipe's folder) and, the first time in this invocation, every record not kept.
    pub(crate) fn run(&self, name: &str, args: &[String], scratch: &[&Path]) -> Result<Stage> {
        if let Some(st) = self.kept(name, args)? {
            return Ok(st);
        }
        self.prepare(scratch)?;
        let st = stage(&self.out, name, args)?;
        self.save(&st)?;
        Ok(st)
    }

    /// Before a stage that is not kept runs on `--resume`: the stale records go, and so do
    /// `scratch`, the stage's unfinished outputs. Nothing to do in a new run.
    pub(crate) fn prepare(&self, scratch: &[&Path]) -> Result<()> {
        if self.resume {
            self.forget_stale()?;
            for p in scratch {
                self.clear(p)?;
            }
        }
        Ok(())
    }

    /// A closed-loop GRPO stage `name` (`diver launch … --session-dir SESSION`) with the
    /// learner's weights copied into `snapshot_dir` every `every` while it runs
    /// ([`Snapshotter`]): the stage and its snapshots, oldest first. A kept stage's snapshots
    /// are read back from disk; one that runs again (the recipe's and the ablation's GRPO, cut
    /// off) starts whole, its session and snapshots removed first.
    pub(crate) fn run_snapshotted(
        &self,
        name: &str,
        args: &[String],
        session: &Path,
        snapshot_dir: &Path,
        every: Duration,
    ) -> Result<(Stage, Vec<PathBuf>)> {
        if let Some(st) = self.kept_with(name, args, &[snapshot_dir])? {
            let taken = snapshots::on_disk(snapshot_dir)?;
            if taken.is_empty() {
                bail!(
                    "--resume: stage {name} is recorded as finished but {} holds no snapshot; \
                     delete {} to run it again",
                    snapshot_dir.display(),
                    self.record(name).display()
                );
            }
            return Ok((st, taken));
        }
        self.prepare(&[session, snapshot_dir])?;
        let snapshotter = Snapshotter::start(
            &session.join("learner").join("checkpoints"),
            snapshot_dir,
            every,
        )?;
        let st = self.run(name, args, &[]);
        let taken = snapshotter.finish();
        Ok((st?, taken))
    }

    fn record(&self, name: &str) -> PathBuf {
        self.out.join(STAGES).join(format!("{name}.json"))
    }

    /// Deletes the records of stages not kept (once): they describe outputs this run replaces.
    fn forget_stale(&self) -> Result<()> {
        let mut state = self.state.borrow_mut();
        if state.ran {
            return Ok(());
        }
        state.ran = true;
        let dir = self.out.join(STAGES);
        for entry in
            std::fs::read_dir(&dir).with_context(|| format!("reading {}", dir.display()))?
        {
            let path = entry?.path();
            let stem = path
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or_default();
            if !state.kept.iter().any(|k| k == stem) {
                std::fs::remove_file(&path)
                    .with_context(|| format!("removing the stale record {}", path.display()))?;
            }
        }
        Ok(())
    }

    /// Removes a stage's earlier, unfinished outputs; refuses a path outside the recipe's folder.
    fn clear(&self, p: &Path) -> Result<()> {
        if !p.starts_with(&self.out) {
            bail!(
                "{} lies outside the recipe's folder {}: not removed",
                p.display(),
                self.out.display()
            );
        }
        let removed = if p.is_dir() {
            std::fs::remove_dir_all(p)
        } else if p.exists() {
            std::fs::remove_file(p)
        } else {
            return Ok(());
        };
        tracing::info!(path = %p.display(), "unfinished stage output removed");
        removed.with_context(|| format!("removing {}", p.display()))
    }

    fn save(&self, st: &Stage) -> Result<()> {
        let path = self.record(&st.name);
        let part = path.with_extension("json.part");
        std::fs::write(&part, serde_json::to_string_pretty(st)?)
            .with_context(|| format!("writing {}", part.display()))?;
        std::fs::rename(&part, &path).with_context(|| format!("writing {}", path.display()))
    }
}

impl Stages for Ledger {
    fn out(&self) -> &Path {
        &self.out
    }

    fn stage(&self, name: &str, args: &[String]) -> Result<Stage> {
        self.run(name, args, &[])
    }
}

/// The command line a stage record holds: `diver` and the stage's arguments.
pub(crate) fn command_line(args: &[String]) -> Vec<String> {
    std::iter::once("diver".to_string())
        .chain(args.iter().cloned())
        .collect()
}

/// The paths a stage's command line writes: the values of its output flags (`--out` of the
/// caches and trainers, `--json` / `--md` / `--export` of the evaluations, `--session-dir` of
/// a GRPO launch).
fn outputs(args: &[String]) -> Vec<PathBuf> {
    const OUTPUT_FLAGS: [&str; 5] = ["--out", "--json", "--md", "--export", "--session-dir"];
    args.windows(2)
        .filter(|w| OUTPUT_FLAGS.contains(&w[0].as_str()))
        .map(|w| PathBuf::from(&w[1]))
        .collect()
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports

    use super::*;

    fn rec(out: &Path, name: &str, args: &[&str]) {
        let st = Stage {
            name: name.into(),
            command: command_line(&args.iter().map(|a| a.to_string()).collect::<Vec<_>>()),
            seconds: 1.0,
            log: out.join("logs").join(format!("{name}.log")),
            build: "0123456789ab".into(),
            kept: false,
        };
        let l = Ledger::start(out, true, "recipe").unwrap();
        l.save(&st).unwrap();
    }

    fn words(a: &[&str]) -> Vec<String> {
        a.iter().map(|s| s.to_string()).collect()
    }

    /// Records of the same command line are kept in order; another command line is refused by
    /// name; once a stage is not kept, no later one is, and its stale records go.
    #[test]
    fn keeps_matching_records_up_to_the_first_missing_one() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("r");
        drop(Ledger::start(&out, false, "recipe").unwrap());
        rec(&out, "a", &["x", "1"]);
        rec(&out, "c", &["z"]);
        let err = format!(
            "{:#}",
            Ledger::start(&out, true, "recipe")
                .unwrap()
                .kept("a", &words(&["x", "2"]))
                .unwrap_err()
        );
        assert!(
            err.contains("stage a") && err.contains("diver x 1"),
            "{err}"
        );
        let l = Ledger::start(&out, true, "recipe").unwrap();
        assert!(l.kept("a", &words(&["x", "1"])).unwrap().unwrap().kept);
        assert!(l.kept("b", &words(&["y"])).unwrap().is_none());
        // Before b would run, c's record (made after b's place in the order) is dropped.
        l.forget_stale().unwrap();
        assert!(out.join(STAGES).join("a.json").exists());
        assert!(!out.join(STAGES).join("c.json").exists());
        assert!(l.kept("c", &words(&["z"])).unwrap().is_none());
    }

    /// A record whose outputs are gone is not kept: that stage runs again, and every later one.
    #[test]
    fn a_record_without_its_outputs_is_run_again() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("r");
        drop(Ledger::start(&out, false, "recipe").unwrap());
        let cache = out.join("cache");
        std::fs::create_dir_all(&cache).unwrap();
        let json = out.join("val.json");
        let a = ["train", "cache", "--out", cache.to_str().unwrap()];
        let b = ["eval", "--json", json.to_str().unwrap()];
        rec(&out, "a", &a);
        rec(&out, "b", &b);
        let l = Ledger::start(&out, true, "recipe").unwrap();
        assert!(
            l.kept("a", &words(&a)).unwrap().is_some(),
            "its cache is there"
        );
        assert!(
            l.kept("b", &words(&b)).unwrap().is_none(),
            "val.json is gone"
        );
        drop(l);
        // GRPO's snapshots are not on its command line: the stage names them itself.
        let l = Ledger::start(&out, true, "recipe").unwrap();
        let snaps = out.join("snaps");
        assert!(l.kept_with("a", &words(&a), &[&snaps]).unwrap().is_none());
        assert_eq!(outputs(&words(&a)), [cache]);
        assert!(outputs(&words(&["train", "il", "--steps", "3"])).is_empty());
    }

    /// A resume needs records; a new run needs an empty folder; one run at a time; a stage's
    /// scratch must lie inside the recipe's folder; a changed input file is refused.
    #[test]
    fn refuses_what_it_cannot_continue() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("r");
        let err = format!("{:#}", Ledger::start(&out, true, "recipe").err().unwrap());
        assert!(err.contains("--resume") && err.contains("stages"), "{err}");
        let l = Ledger::start(&out, false, "recipe").unwrap();
        assert!(Ledger::start(&out, false, "recipe").is_err(), "not empty");
        l.write_input(&out.join("learner.json"), "{}").unwrap();
        drop(l);
        let l = Ledger::start(&out, true, "recipe").unwrap();
        l.write_input(&out.join("learner.json"), "{}").unwrap();
        // While it lives, no second run starts in the folder.
        let err = format!("{:#}", Ledger::start(&out, true, "recipe").err().unwrap());
        assert!(err.contains("another recipe is running"), "{err}");
        let err = format!(
            "{:#}",
            l.write_input(&out.join("learner.json"), "{1}").unwrap_err()
        );
        assert!(err.contains("learner.json"), "{err}");
        let err = format!("{:#}", l.clear(dir.path()).unwrap_err());
        assert!(err.contains("outside"), "{err}");
        std::fs::create_dir_all(out.join("il").join("x")).unwrap();
        l.clear(&out.join("il")).unwrap();
        assert!(!out.join("il").exists());
    }
}
