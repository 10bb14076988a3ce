//! The exit status of a failed command, in the sysexits convention the launcher reads
//! (`restart_prevent_exit_status`): a missing input file is still missing on the next try, so
//! it exits 66 and is not restarted; any other error exits 1 and may be.

use std::process::ExitCode;

/// sysexits `EX_NOINPUT`: an input file did not exist or was not readable.
pub const EX_NOINPUT: u8 = 66;

/// 66 when a file the command needed is missing anywhere in the error's chain, else 1.
pub fn for_error(e: &anyhow::Error) -> ExitCode {
    let missing = e.chain().any(|cause| {
        cause
            .downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::NotFound)
    });
    if missing {
        ExitCode::from(EX_NOINPUT)
    } else {
        ExitCode::FAILURE
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_file_anywhere_in_the_chain_is_66() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "gone");
        let e = anyhow::Error::new(io).context("reading checkpoint x");
        assert_eq!(for_error(&e), ExitCode::from(EX_NOINPUT));
        let denied = std::io::Error::new(std::io::ErrorKind::PermissionDenied, "no");
        assert_eq!(for_error(&anyhow::Error::new(denied)), ExitCode::FAILURE);
        assert_eq!(for_error(&anyhow::anyhow!("plain")), ExitCode::FAILURE);
    }
}
