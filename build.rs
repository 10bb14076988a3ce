//! Stamps the `diver` binary with the git commit it was built from (`DIVER_GIT_HEAD`), so that
//! weights, evaluation rows and recipe stage records can say which build made them. Written by
//! hand (a `git rev-parse`, a dozen lines) rather than pulling in `vergen` and its git backend
//! for one string. Outside a git checkout, or without git, the stamp is `unknown`.

use std::path::Path;
use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
        .filter(|s| !s.is_empty())
}

fn main() {
    let head = git(&["rev-parse", "--short=12", "HEAD"]);
    // Rebuild the stamp when HEAD moves: HEAD itself (a checkout) and the branch it names (a
    // commit). Only existing paths are watched; a missing one would rerun this on every build.
    if let Some(dir) = git(&["rev-parse", "--git-dir"]) {
        let dir = Path::new(&dir);
        let mut watch = vec![dir.join("HEAD"), dir.join("packed-refs")];
        if let Some(r) = git(&["symbolic-ref", "-q", "HEAD"]) {
            watch.push(dir.join(r));
        }
        for p in watch.iter().filter(|p| p.exists()) {
            println!("cargo:rerun-if-changed={}", p.display());
        }
    } else {
        println!("cargo:rerun-if-changed=build.rs");
    }
    println!(
        "cargo:rustc-env=DIVER_GIT_HEAD={}",
        head.as_deref().unwrap_or("unknown")
    );
}
