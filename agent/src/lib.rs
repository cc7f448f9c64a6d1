//! A ClusterComm agent: its learner, usable in-process without a bus, and its node on
//! one.
//!
//! Main types: [`learner::Learner`] (network, Adam, codebook, rollout and the PPO update),
//! [`config::AgentConfig`] (every hyperparameter, CleanRL style) and
//! [`config::CommMode`]; [`kmeans::Codebook`] is the Mini-Batch K-Means codebook,
//! [`comm`] builds the message-encoder input, [`sparse`] stores one-hot observations by
//! their non-zero inputs, and [`checkpoint`] writes and reads atomic checkpoints (the
//! per-update `metrics.csv` is `runfiles::metrics`). [`node`] runs the agent on a bus:
//! [`node::run`] is written against the [`node::AgentBus`] trait, with
//! [`node::ZenohAgentBus`] as its zenoh edge.
//!
//! The learner does no I/O; agents share no parameters — only protocol messages cross a
//! process boundary.

// A library logs through `tracing`; printing is for the binaries, and a stray debug print
// fails clippy.
#![cfg_attr(not(test), deny(clippy::print_stdout, clippy::print_stderr))]

pub mod adam;
pub mod checkpoint;
pub mod comm;
pub mod config;
pub mod fastnet;
pub mod game;
pub mod hostnet;
pub mod kmeans;
pub mod learner;
pub mod net;
pub mod node;
pub mod numerics;
pub mod ppo;
pub mod sparse;

/// Everything the agent library can fail with.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An impossible configuration.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A checkpoint is missing, damaged or does not fit this agent.
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    /// `--kmeans-*` flags that differ from the settings of the codebook being resumed
    /// (which would keep its own): the flag, the value given, the checkpoint's.
    #[error(
        "the checkpoint's codebook was trained with other K-Means settings than given ({}); \
         a resumed codebook keeps its own settings, so these flags would be ignored: to \
         resume, give the checkpoint's values ({}); to train with the new ones, start a new \
         run (another run folder, no --resume)",
        differences(.0),
        resume_flags(.0)
    )]
    CodebookSettings(Vec<(&'static str, String, String)>),
    /// This agent's communication mode or K differs from its run's.
    #[error("this agent does not fit its run: {0}")]
    RunMismatch(String),
    /// `--resume` in a run that only evaluates, and no checkpoint to evaluate.
    #[error(
        "nothing to evaluate: no checkpoint in {} (this run only evaluates, so --resume \
         needs a trained agent): train it first (`launcher up`); if its run was cut before \
         its first checkpoint, train it again",
        .0.display()
    )]
    NoCheckpoint(std::path::PathBuf),
    /// This agent cannot join its run (no env server, an id out of range, a mode or K
    /// that differs from the run's).
    #[error("{0}")]
    Join(String),
    /// The bus failed (a session, a declaration, a query).
    #[error("bus: {0}")]
    Bus(String),
    /// A file or folder could not be read or written.
    #[error("{}: {source}", path.display())]
    Path {
        /// The file or folder.
        path: std::path::PathBuf,
        /// What went wrong.
        source: std::io::Error,
    },
    /// libtorch failed.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// A file could not be read or written.
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
    /// JSON (de)serialisation failed.
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),
}

impl Error {
    /// An I/O error at `path`.
    pub fn at(path: &std::path::Path, source: std::io::Error) -> Self {
        Error::Path {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// `--kmeans-batch 64, checkpoint 256; …`
fn differences(d: &[(&'static str, String, String)]) -> String {
    d.iter()
        .map(|(flag, given, saved)| format!("{flag} {given}, checkpoint {saved}"))
        .collect::<Vec<_>>()
        .join("; ")
}

/// The flags that give the checkpoint's values (a switch is given or left out).
fn resume_flags(d: &[(&'static str, String, String)]) -> String {
    d.iter()
        .map(|(flag, _, saved)| match saved.as_str() {
            "on" => flag.to_string(),
            "off" => format!("no {flag}"),
            v => format!("{flag} {v}"),
        })
        .collect::<Vec<_>>()
        .join(", ")
}

/// Result alias of the agent library.
pub type Result<T> = std::result::Result<T, Error>;
