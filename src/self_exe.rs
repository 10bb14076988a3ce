//! The path to run this `diver` binary again (launch nodes, bench peers, recipe stages).
//!
//! `std::env::current_exe()` reads `/proc/self/exe`'s target, which becomes
//! `…/diver (deleted)` once `cargo build` replaces the file under a running pipeline: every later
//! restart of a node then failed with "No such file or directory". `/proc/self/exe` itself
//! still opens the running image, so children keep running the very binary (and contract
//! version) their launcher runs.

use std::path::PathBuf;

use anyhow::Context;

pub fn diver_exe() -> anyhow::Result<PathBuf> {
    let proc_exe = PathBuf::from("/proc/self/exe");
    if proc_exe.exists() {
        return Ok(proc_exe);
    }
    std::env::current_exe().context("locating the diver binary")
}
