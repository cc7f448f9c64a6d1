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

/// How a process computed its floats: the settings that pin the code paths libtorch and
/// MKL would otherwise pick by CPU, and what it ran on. Written by each agent into its
/// `counters.json`, gathered into `summary.json`.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Numerics {
    /// `pinned` (the default), `native` (`CLUSTERCOMM_NUMERICS=native`: the machine's
    /// choices) or `unpinned` (the library in a process that did not pin).
    pub mode: String,
    /// Each pinning variable that was set in the process, with its value.
    pub settings: std::collections::BTreeMap<String, String>,
    /// MKL's reproducibility branch as MKL reports it (e.g. `AVX2,STRICT`).
    pub mkl_cbwr: Option<String>,
    /// MKL's version string.
    pub mkl_version: Option<String>,
    /// The libtorch version the binary was built against.
    pub libtorch_version: Option<String>,
    /// Whether our own acting passes ran their AVX2 build (the same bits either way).
    pub simd: Option<bool>,
    /// The CPU ([`cpu_model`]).
    pub cpu_model: Option<String>,
}

/// The CPU's model name, from `/proc/cpuinfo` (`None` where there is none).
pub fn cpu_model() -> Option<String> {
    let text = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    text.lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.split_once(':'))
        .map(|(_, v)| v.trim().to_owned())
}
