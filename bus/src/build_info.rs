//! The git commit every binary was built from, baked in by `bus/build.rs`.
//!
//! Every ClusterComm binary links this crate, so [`current`] is the build of the binary
//! that calls it: its `--version` ([`version`]), the `"build"` record of a run's
//! `config.json` and `summary.json`, and the first log line of the env server and the
//! agents.

use std::sync::OnceLock;

pub use protocol::build::{short, BuildInfo, SHORT, UNKNOWN};

/// Parses what `bus/build.rs` baked in.
fn parse(commit: &str, dirty: &str) -> BuildInfo {
    let known = commit.len() == 40 && commit.bytes().all(|b| b.is_ascii_hexdigit());
    BuildInfo {
        commit: if known { commit } else { UNKNOWN }.to_owned(),
        dirty: match (known, dirty) {
            (true, "true") => Some(true),
            (true, "false") => Some(false),
            _ => None,
        },
    }
}

/// The build of this binary.
pub fn current() -> BuildInfo {
    parse(env!("CC_BUILD_COMMIT"), env!("CC_BUILD_DIRTY"))
}

/// The `--version` text after the binary's name: `0.1.0 (commit 1a2b3c4d5e6f, dirty)`.
/// `pkg_version` is the binary's `CARGO_PKG_VERSION`; the text is made once per process
/// (the first call's `pkg_version` is kept), for clap's
/// `#[command(version = bus::build_info::version(env!("CARGO_PKG_VERSION")))]`.
pub fn version(pkg_version: &str) -> &'static str {
    static TEXT: OnceLock<String> = OnceLock::new();
    TEXT.get_or_init(|| format!("{pkg_version} ({})", current().describe()))
}

/// Logs this binary's build at info level (structured fields `binary`, `commit`, `dirty`),
/// so that every process's log names the code it ran.
pub fn log_start(binary: &str) {
    let b = current();
    tracing::info!(binary, commit = %b.commit, dirty = ?b.dirty, "build");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn baked_values_parse_and_describe() {
        let c = "1a2b3c4d5e6f7a8b9c0d1a2b3c4d5e6f7a8b9c0d";
        let b = parse(c, "true");
        assert_eq!((b.commit.as_str(), b.dirty), (c, Some(true)));
        assert_eq!(b.describe(), "commit 1a2b3c4d5e6f, dirty");
        assert_eq!(parse(c, "false").describe(), "commit 1a2b3c4d5e6f");
        assert_eq!(parse("unknown", "unknown"), BuildInfo::default());
        // Anything but a full hash is unknown, and so is its dirty flag.
        assert_eq!(parse("1a2b", "true"), BuildInfo::default());
        assert_eq!(BuildInfo::default().describe(), "commit unknown");
        assert_eq!(short("abc"), "abc");
    }

    #[test]
    fn this_build_is_a_commit_or_unknown() {
        let b = current();
        assert!(b.commit == UNKNOWN || b.commit.len() == 40, "{b:?}");
        assert_eq!(b.dirty.is_none(), b.commit == UNKNOWN, "{b:?}");
        assert!(version("9.9.9").starts_with("9.9.9 (commit "));
    }
}
