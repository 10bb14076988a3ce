//! The files of a session: a session is a folder, its recording is `session.mcap`,
//! `session-001.mcap`, `session-002.mcap`, … in that order. A restarted recorder and a
//! `--max-file-size`/`--max-duration` split both start the next file, so no file is ever
//! written twice; readers take the folder and read its files in order as one session.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use crate::error::{RecorderError, Result};

/// Stem of the recorder's files inside a session folder.
pub const STEM: &str = "session";
/// Extension of every recording file.
pub const EXT: &str = "mcap";

/// The numbered files `<dir>/<stem>.mcap`, `<dir>/<stem>-001.mcap`, … of one recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Series {
    pub dir: PathBuf,
    pub stem: String,
}

impl Series {
    /// The recorder's series in a session folder.
    pub fn in_dir(dir: &Path) -> Series {
        Series {
            dir: dir.to_path_buf(),
            stem: STEM.to_string(),
        }
    }

    /// The series a file name starts (`out/run.mcap` → `run.mcap`, `run-001.mcap`, …); a
    /// numbered name continues its own series.
    pub fn of_file(path: &Path) -> Series {
        let dir = path
            .parent()
            .filter(|d| !d.as_os_str().is_empty())
            .unwrap_or(Path::new("."))
            .to_path_buf();
        let stem = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| STEM.to_string());
        let stem = match stem.rsplit_once('-') {
            Some((base, n)) if n.len() >= 3 && n.bytes().all(|b| b.is_ascii_digit()) => {
                base.to_string()
            }
            _ => stem,
        };
        Series { dir, stem }
    }

    /// File `index` of the series: 0 is `<stem>.mcap`, then `<stem>-001.mcap`, ….
    pub fn path(&self, index: u32) -> PathBuf {
        if index == 0 {
            self.dir.join(format!("{}.{EXT}", self.stem))
        } else {
            self.dir.join(format!("{}-{index:03}.{EXT}", self.stem))
        }
    }

    /// The index of a file name in this series.
    pub fn index_of(&self, name: &str) -> Option<u32> {
        let rest = name.strip_prefix(self.stem.as_str())?;
        let rest = rest.strip_suffix(&format!(".{EXT}"))?;
        if rest.is_empty() {
            return Some(0);
        }
        let n = rest.strip_prefix('-')?;
        if n.len() < 3 || !n.bytes().all(|b| b.is_ascii_digit()) {
            return None;
        }
        n.parse().ok().filter(|&i| i > 0)
    }

    /// The files of the series that exist, in order.
    pub fn existing(&self) -> Result<Vec<(u32, PathBuf)>> {
        let entries = match std::fs::read_dir(&self.dir) {
            Ok(e) => e,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(e) => return Err(RecorderError::io("list", &self.dir, e)),
        };
        let mut out = Vec::new();
        for entry in entries {
            let entry = entry.map_err(|e| RecorderError::io("list", &self.dir, e))?;
            let name = entry.file_name();
            if let Some(i) = name.to_str().and_then(|n| self.index_of(n))
                && entry.file_type().is_ok_and(|t| t.is_file())
            {
                out.push((i, entry.path()));
            }
        }
        out.sort();
        Ok(out)
    }

    /// The index after the last existing file (0 for an empty series).
    pub fn next_index(&self) -> Result<u32> {
        Ok(self.existing()?.last().map_or(0, |(i, _)| i + 1))
    }
}

/// The recording files of a session folder in order, or the file itself.
pub fn inputs(path: &Path) -> Result<Vec<PathBuf>> {
    if !path.is_dir() {
        return Ok(vec![path.to_path_buf()]);
    }
    let files: Vec<PathBuf> = Series::in_dir(path)
        .existing()?
        .into_iter()
        .map(|(_, p)| p)
        .collect();
    if files.is_empty() {
        return Err(RecorderError::Invalid(format!(
            "session folder '{}' holds no {STEM}.{EXT} / {STEM}-NNN.{EXT}",
            path.display()
        )));
    }
    Ok(files)
}

/// Whether a file ends with an MCAP footer and the closing magic (a finished writer), read
/// from its last 37 bytes only.
pub fn is_finished(path: &Path) -> Result<bool> {
    const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
    const TAIL: u64 = 9 + 20 + 8;
    let mut f = File::open(path).map_err(|e| RecorderError::io("open", path, e))?;
    let len = f
        .metadata()
        .map_err(|e| RecorderError::io("stat", path, e))?
        .len();
    if len < 8 + TAIL {
        return Ok(false);
    }
    let mut tail = [0u8; TAIL as usize];
    f.seek(SeekFrom::Start(len - TAIL))
        .and_then(|_| f.read_exact(&mut tail))
        .map_err(|e| RecorderError::io("read", path, e))?;
    Ok(tail[0] == 0x02 && tail[1..9] == 20u64.to_le_bytes() && &tail[29..] == MAGIC)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_indexes_round_trip() {
        let s = Series::in_dir(Path::new("/s"));
        assert_eq!(s.path(0), Path::new("/s/session.mcap"));
        assert_eq!(s.path(1), Path::new("/s/session-001.mcap"));
        assert_eq!(s.path(1234), Path::new("/s/session-1234.mcap"));
        for i in [0, 1, 2, 999, 1000, 1234] {
            let p = s.path(i);
            let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
            assert_eq!(s.index_of(name), Some(i), "{name}");
        }
        for other in [
            "session-1.mcap",
            "session-000.mcap",
            "session-abc.mcap",
            "session.mcap.tmp",
            ".session.mcap.recovering",
            "sessionx.mcap",
        ] {
            assert_eq!(s.index_of(other), None, "{other}");
        }
        let f = Series::of_file(Path::new("out/run-002.mcap"));
        assert_eq!(
            (f.dir.as_path(), f.stem.as_str()),
            (Path::new("out"), "run")
        );
        assert_eq!(Series::of_file(Path::new("x.mcap")).dir, Path::new("."));
    }
}
