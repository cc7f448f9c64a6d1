//! Which git commit a binary was built from: the record every run folder keeps of the
//! code that made it (`bus::build_info` bakes the values in; the env server and the agents
//! write theirs into `env-stats.json` and `counters.json`).

use serde::{Deserialize, Serialize};

/// The commit of a build that does not know it (no git, not a repository), and of runs
/// recorded before builds were recorded.
pub const UNKNOWN: &str = "unknown";

/// Characters of the commit hash shown in `--version` and in reports.
pub const SHORT: usize = 12;

/// The git state a binary was built from.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct BuildInfo {
    /// The full commit hash (`git rev-parse HEAD`), or [`UNKNOWN`].
    pub commit: String,
    /// Whether tracked files had uncommitted changes; `None` where that is not known.
    pub dirty: Option<bool>,
}

impl Default for BuildInfo {
    /// An unknown build: what a run folder written before builds were recorded holds.
    fn default() -> Self {
        Self {
            commit: UNKNOWN.to_owned(),
            dirty: None,
        }
    }
}

impl BuildInfo {
    /// The commit shortened to [`SHORT`] characters (`unknown` stays as it is).
    pub fn short(&self) -> &str {
        short(&self.commit)
    }

    /// `commit 1a2b3c4d5e6f`, with `, dirty` after it when the tree had uncommitted
    /// changes.
    pub fn describe(&self) -> String {
        match self.dirty {
            Some(true) => format!("commit {}, dirty", self.short()),
            _ => format!("commit {}", self.short()),
        }
    }
}

/// A commit hash shortened to [`SHORT`] characters; shorter strings as they are.
pub fn short(commit: &str) -> &str {
    commit.get(..SHORT).unwrap_or(commit)
}
