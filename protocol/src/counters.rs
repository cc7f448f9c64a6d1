//! `agent-<k>/counters.json`: what one agent sent and heard in one phase, written by the
//! agent at exit and read by the launcher for `summary.json` "bandwidth" and "faults".
//! A file format, not a bus payload; it lives here because both sides need it and neither
//! may depend on the other.

use serde::{Deserialize, Serialize};

/// One agent's traffic and faults in one phase (training or evaluation).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct PhaseCounters {
    /// Lock-steps acted.
    pub steps: u64,
    /// Env steps acted (lock-steps × copies).
    pub env_steps: u64,
    /// Payloads on the discrete topic.
    pub msg_payloads: u64,
    /// Their bytes (header included).
    pub msg_bytes: u64,
    /// Payloads on the latent topic.
    pub latent_payloads: u64,
    /// Their bytes.
    pub latent_bytes: u64,
    /// Centroid exchanges (CentroidComm evaluation).
    pub centroid_payloads: u64,
    /// Their bytes.
    pub centroid_bytes: u64,
    /// Action payloads.
    pub act_payloads: u64,
    /// Their bytes.
    pub act_bytes: u64,
    /// Messages lost on purpose (`--fault-drop`).
    pub dropped: u64,
    /// Steps held back on purpose (`--fault-delay-ms`).
    pub delayed: u64,
    /// Other agents' messages that did not arrive in time (heard as silence).
    pub silences_received: u64,
    /// Own actions that missed the env server's deadline.
    pub missed_actions: u64,
}
