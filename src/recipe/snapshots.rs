//! Snapshots of an online GRPO run's weights, taken while it runs, so that the recipe can
//! choose among them on `val` afterwards.
//!
//! The learner checkpoints every few seconds and prunes all but its newest few (a checkpoint
//! with optimiser state is megabytes), so the history the choice needs would be gone by the
//! end. The weights alone are ~1 MB: a copy every `every` seconds keeps the trajectory of the
//! run at negligible cost. GRPO's closed-loop score is not monotone in the update count (the
//! shipped run's val score went 0.34 → 0.53 → 0.48 over 20 min), which is why the newest
//! checkpoint is not simply taken.

use std::path::{Path, PathBuf};
use std::sync::mpsc::{self, RecvTimeoutError};
use std::time::Duration;

use anyhow::{Context, Result};

/// Copies the learner's newest weights (`CHECKPOINTS/<latest>/weights.safetensors`) to
/// `snapshots/<latest>.safetensors` every `every` until [`Snapshotter::finish`], and once more
/// at the end. Sleeps on a channel between copies: no polling of the learner's folder.
pub struct Snapshotter {
    stop: mpsc::Sender<()>,
    thread: std::thread::JoinHandle<Vec<PathBuf>>,
    checkpoints: PathBuf,
    snapshots: PathBuf,
}

impl Snapshotter {
    pub fn start(checkpoints: &Path, snapshots: &Path, every: Duration) -> Result<Snapshotter> {
        std::fs::create_dir_all(snapshots)
            .with_context(|| format!("creating {}", snapshots.display()))?;
        let (stop, rx) = mpsc::channel::<()>();
        let (from, to) = (checkpoints.to_path_buf(), snapshots.to_path_buf());
        let thread = std::thread::spawn(move || {
            let mut taken = Vec::new();
            while let Err(RecvTimeoutError::Timeout) = rx.recv_timeout(every) {
                take(&from, &to, &mut taken);
            }
            taken
        });
        Ok(Snapshotter {
            stop,
            thread,
            checkpoints: checkpoints.to_path_buf(),
            snapshots: snapshots.to_path_buf(),
        })
    }

    /// Stops the timer, takes the final snapshot and returns all of them, oldest first.
    pub fn finish(self) -> Vec<PathBuf> {
        // A send error means the thread already ended; join reports what it took either way.
        let _ = self.stop.send(());
        let mut taken = self.thread.join().unwrap_or_default();
        take(&self.checkpoints, &self.snapshots, &mut taken);
        taken
    }
}

/// The snapshots a finished run left in `dir` (`--resume` of a recipe whose GRPO stage is
/// kept), oldest first as [`Snapshotter::finish`] returns them: by learner step, then name; a
/// `.part` file (a copy cut off) is not a snapshot.
pub fn on_disk(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let path = entry
            .with_context(|| format!("reading {}", dir.display()))?
            .path();
        if path.to_str().is_some_and(|p| p.ends_with(".safetensors")) {
            found.push(path);
        }
    }
    found.sort_by(|a, b| step_of(a).cmp(&step_of(b)).then(a.cmp(b)));
    Ok(found)
}

/// The learner step of a snapshot (`…/step-00001234.safetensors` → 1234).
pub fn step_of(snapshot: &Path) -> Option<u64> {
    snapshot
        .file_stem()?
        .to_str()?
        .strip_prefix("step-")?
        .parse()
        .ok()
}

/// Keeps `n` of `taken` (oldest first), evenly spaced by learner step, the last always among
/// them, and deletes the others' files; returns the kept, oldest first. Each of the `n` targets
/// `last · k / n` takes the snapshot nearest to it (the later on a tie), so a run snapshotted
/// every few seconds is reduced to `n` points of its trajectory whatever its speed was. A file
/// whose name carries no step is kept and counted as step 0.
pub fn thin(taken: Vec<PathBuf>, n: usize) -> Vec<PathBuf> {
    let steps: Vec<u64> = taken.iter().map(|p| step_of(p).unwrap_or(0)).collect();
    let Some(&last) = steps.last() else {
        return taken;
    };
    let n = n.max(1);
    let mut keep = vec![false; taken.len()];
    for k in 1..=n {
        let target = last as f64 * k as f64 / n as f64;
        let nearest = steps
            .iter()
            .enumerate()
            .min_by(|(i, a), (j, b)| {
                (**a as f64 - target)
                    .abs()
                    .total_cmp(&(**b as f64 - target).abs())
                    .then(j.cmp(i))
            })
            .map(|(i, _)| i);
        if let Some(i) = nearest {
            keep[i] = true;
        }
    }
    taken
        .into_iter()
        .zip(keep)
        .filter_map(|(p, k)| {
            if !k && let Err(e) = std::fs::remove_file(&p) {
                tracing::warn!(snapshot = %p.display(), error = %e, "thinned snapshot not removed");
            }
            k.then_some(p)
        })
        .collect()
}

/// One snapshot of the newest checkpoint, unless it is the one taken last. A checkpoint that
/// cannot be read now (none yet, or pruned between reading `latest` and copying) is skipped
/// with a warning: the next tick takes a newer one.
fn take(checkpoints: &Path, snapshots: &Path, taken: &mut Vec<PathBuf>) {
    let Ok(name) = std::fs::read_to_string(checkpoints.join("latest")) else {
        // The learner's first checkpoint comes some seconds after the launch: not a warning.
        tracing::debug!(dir = %checkpoints.display(), "no checkpoint to snapshot yet");
        return;
    };
    let name = name.trim();
    // `latest` is the learner's file: a name that is not one plain folder name (empty, a path,
    // `..`) is refused rather than followed out of the checkpoint folder.
    if name.is_empty() || name == ".." || name.contains(['/', '\\']) {
        tracing::warn!(dir = %checkpoints.display(), latest = name, "latest names no checkpoint folder");
        return;
    }
    let to = snapshots.join(format!("{name}.safetensors"));
    if taken.last() == Some(&to) {
        return;
    }
    let from = checkpoints.join(name).join("weights.safetensors");
    // Copy to a temporary name and rename, so a snapshot is never half a file.
    let part = snapshots.join(format!("{name}.safetensors.part"));
    match std::fs::copy(&from, &part).and_then(|_| std::fs::rename(&part, &to)) {
        Ok(()) => {
            tracing::debug!(snapshot = %to.display(), "GRPO snapshot");
            taken.push(to);
        }
        Err(e) => {
            let _ = std::fs::remove_file(&part);
            tracing::warn!(from = %from.display(), error = %e, "GRPO snapshot skipped");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thinning_keeps_n_evenly_spaced_and_the_last() {
        let root = tempfile::tempdir().unwrap();
        let taken: Vec<PathBuf> = (1..=20)
            .map(|i| {
                let p = root.path().join(format!("step-{:08}.safetensors", i * 50));
                std::fs::write(&p, b"w").unwrap();
                p
            })
            .collect();
        assert_eq!(step_of(&taken[3]), Some(200));
        let kept = thin(taken.clone(), 4);
        let steps: Vec<u64> = kept.iter().map(|p| step_of(p).unwrap()).collect();
        assert_eq!(steps, [250, 500, 750, 1000]);
        for p in &taken {
            assert_eq!(p.exists(), kept.contains(p), "{}", p.display());
        }
        // Fewer snapshots than asked for: each kept once; none: nothing.
        let two = vec![kept[0].clone(), kept[3].clone()];
        assert_eq!(thin(two.clone(), 6), two);
        assert!(thin(Vec::new(), 3).is_empty());
    }

    fn checkpoint(dir: &Path, name: &str, bytes: &[u8]) {
        std::fs::create_dir_all(dir.join(name)).unwrap();
        std::fs::write(dir.join(name).join("weights.safetensors"), bytes).unwrap();
        std::fs::write(dir.join("latest"), name).unwrap();
    }

    #[test]
    fn takes_each_new_checkpoint_once_and_the_last_at_the_end() {
        let root = tempfile::tempdir().unwrap();
        let (ck, snaps) = (root.path().join("ck"), root.path().join("snaps"));
        std::fs::create_dir_all(&ck).unwrap();
        let mut taken = Vec::new();
        take(&ck, &snaps, &mut taken); // nothing yet: skipped, no panic
        assert!(taken.is_empty());
        std::fs::create_dir_all(&snaps).unwrap();
        checkpoint(&ck, "step-00000010", b"a");
        take(&ck, &snaps, &mut taken);
        take(&ck, &snaps, &mut taken); // unchanged: not taken twice
        assert_eq!(taken.len(), 1);
        // A `latest` naming a pruned folder is skipped and leaves no partial file.
        std::fs::write(ck.join("latest"), "step-00000020").unwrap();
        take(&ck, &snaps, &mut taken);
        assert_eq!(taken.len(), 1);
        assert!(!snaps.join("step-00000020.safetensors.part").exists());
        // A `latest` that points out of the checkpoint folder is not followed.
        checkpoint(root.path(), "outside", b"x");
        std::fs::write(ck.join("latest"), "../outside").unwrap();
        take(&ck, &snaps, &mut taken);
        assert_eq!(taken.len(), 1);

        let s = Snapshotter::start(&ck, &snaps, Duration::from_secs(3600)).unwrap();
        checkpoint(&ck, "step-00000030", b"c");
        let all = s.finish();
        assert_eq!(all, [snaps.join("step-00000030.safetensors")]);
        assert_eq!(std::fs::read(&all[0]).unwrap(), b"c");
        // What a resumed recipe finds on disk is every snapshot taken, oldest first, without
        // a cut-off copy.
        std::fs::write(snaps.join("step-00000040.safetensors.part"), b"half").unwrap();
        let expected: Vec<PathBuf> = taken.iter().chain(&all).cloned().collect();
        assert_eq!(on_disk(&snaps).unwrap(), expected);
    }
}
