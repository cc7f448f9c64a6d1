//! The one error type of the env-server library.

/// Everything the env-server library can fail with.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The environment name is not one of the known ones.
    #[error(
        "unknown environment {0:?}: expected one of bottleneck, closedrooms, redbluedoors, lbf"
    )]
    UnknownEnv(String),
    /// The environment does not support this many agents.
    #[error("environment {env} does not support {agents} agents (supported: {supported})")]
    UnsupportedAgents {
        /// Environment name.
        env: &'static str,
        /// Requested agent count.
        agents: usize,
        /// Human-readable list of supported counts.
        supported: &'static str,
    },
    /// A configuration value is out of range.
    #[error("invalid configuration: {0}")]
    InvalidConfig(String),
    /// A zenoh operation failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// A file could not be read or written.
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
    /// A picture could not be drawn.
    #[error("drawing: {0}")]
    Draw(String),
}

/// Result alias of the env-server library.
pub type Result<T> = std::result::Result<T, Error>;
