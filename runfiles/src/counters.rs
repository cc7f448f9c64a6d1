//! `agent-<k>/counters.json`: what one agent sent and heard, per phase, written by the
//! agent at exit ([`AgentCounters::write`]) and read by the launcher for `summary.json`
//! "bandwidth", "faults" and "binaries" ([`AgentCounters::read`]). An evaluation of a
//! trained run (no training steps) writes `counters-eval.json` instead, so that the
//! training counters stay.

use std::io;
use std::path::Path;

use protocol::build::BuildInfo;
use protocol::CommMode;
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

impl std::ops::Add for PhaseCounters {
    type Output = Self;

    /// Field by field (both phases of one agent, for example).
    fn add(self, o: Self) -> Self {
        Self {
            steps: self.steps + o.steps,
            env_steps: self.env_steps + o.env_steps,
            msg_payloads: self.msg_payloads + o.msg_payloads,
            msg_bytes: self.msg_bytes + o.msg_bytes,
            latent_payloads: self.latent_payloads + o.latent_payloads,
            latent_bytes: self.latent_bytes + o.latent_bytes,
            centroid_payloads: self.centroid_payloads + o.centroid_payloads,
            centroid_bytes: self.centroid_bytes + o.centroid_bytes,
            act_payloads: self.act_payloads + o.act_payloads,
            act_bytes: self.act_bytes + o.act_bytes,
            dropped: self.dropped + o.dropped,
            delayed: self.delayed + o.delayed,
            silences_received: self.silences_received + o.silences_received,
            missed_actions: self.missed_actions + o.missed_actions,
        }
    }
}

/// The faults injected into an agent on purpose, as its flags set them.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct InjectedFaults {
    /// `--fault-delay-ms`.
    pub delay_ms: u64,
    /// `--fault-delay-window` (`FROM..TO` training env steps).
    pub delay_window: String,
    /// `--fault-drop` (share of messages lost).
    pub drop: f64,
    /// `--fault-drop-window`.
    pub drop_window: String,
}

/// One agent's `counters.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct AgentCounters {
    /// The agent's id.
    pub agent: usize,
    /// Its communication mode (`None` in a file without one).
    pub comm: Option<CommMode>,
    /// Copies B per lock-step.
    pub copies: usize,
    /// Codebook size K.
    pub k: usize,
    /// Indices per discrete message M (`--msg-indices`; 1 in older run folders).
    #[serde(default = "one")]
    pub msg_indices: usize,
    /// Length of a latent vector (`--hidden`; 32 in older run folders).
    #[serde(default = "hidden")]
    pub hidden: usize,
    /// The training phase.
    pub train: PhaseCounters,
    /// The evaluation phase.
    pub eval: PhaseCounters,
    /// How a CentroidComm agent talked at evaluation (`indices` or `vectors`; `None` for
    /// the other modes).
    pub centroid_eval: Option<String>,
    /// Whether it sent indices (its centres having gone out) at evaluation.
    pub sent_indices_at_eval: bool,
    /// Bad payloads it dropped.
    pub malformed_received: u64,
    /// The faults injected into it.
    pub faults: InjectedFaults,
    /// Its peak resident memory (VmHWM), MiB, where the kernel says.
    pub peak_rss_mb: Option<f64>,
    /// Its CPU time so far (user + system, every thread), seconds; `None` where unknown or
    /// written before it was recorded.
    pub cpu_seconds: Option<f64>,
    /// The build of the agent binary.
    pub build: BuildInfo,
    /// How it computed its floats (absent in files written before it was recorded).
    pub numerics: Option<protocol::build::Numerics>,
}

impl AgentCounters {
    /// Bits of content one evaluation message carries per env copy: M·⌈log2 K⌉ for the
    /// cluster modes, 32 per float of a vector (LatentComm; CentroidComm unless it sent
    /// indices), ⌈log2 K⌉ for CentroidComm's indices, 0 without a channel.
    pub fn eval_message_bits(&self) -> f64 {
        let index = protocol::bits_for(self.k) as f64;
        let vector = 32.0 * self.hidden as f64;
        match self.comm {
            Some(CommMode::Cluster | CommMode::ClusterSpherical) => self.msg_indices as f64 * index,
            Some(CommMode::Latent) => vector,
            Some(CommMode::Centroid) if self.sent_indices_at_eval => index,
            Some(CommMode::Centroid) => vector,
            Some(CommMode::None | CommMode::Random) | None => 0.0,
        }
    }

    /// The file name: `counters-eval.json` for a process that only evaluated.
    pub fn file_name(eval_only: bool) -> &'static str {
        if eval_only {
            "counters-eval.json"
        } else {
            "counters.json"
        }
    }

    /// Writes the file into the agent's folder `dir`, atomically; its name follows
    /// from the steps counted.
    pub fn write(&self, dir: &Path) -> io::Result<()> {
        let eval_only = self.train.steps == 0 && self.eval.steps > 0;
        crate::write_json_atomic(&dir.join(Self::file_name(eval_only)), self)
    }

    /// Reads the agent folder `dir`'s file (`eval_only`: that of an evaluation run);
    /// `None` where it is missing or not one.
    pub fn read(dir: &Path, eval_only: bool) -> Option<Self> {
        let text = std::fs::read_to_string(dir.join(Self::file_name(eval_only))).ok()?;
        serde_json::from_str(&text).ok()
    }
}

/// The paper's single index, for run folders written before `--msg-indices`.
fn one() -> usize {
    1
}

/// The agents' default `--hidden`, for run folders written before it was recorded.
fn hidden() -> usize {
    32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counters_round_trip_and_an_evaluation_keeps_the_training_file() {
        let dir = tempfile::tempdir().unwrap();
        let mut c = AgentCounters {
            agent: 1,
            comm: Some(CommMode::Cluster),
            copies: 16,
            k: 8,
            ..Default::default()
        };
        c.train.steps = 10;
        c.write(dir.path()).unwrap();
        assert_eq!(AgentCounters::read(dir.path(), false), Some(c.clone()));
        let e = AgentCounters {
            eval: PhaseCounters {
                steps: 5,
                ..Default::default()
            },
            ..c.clone()
        };
        let e = AgentCounters {
            train: PhaseCounters::default(),
            ..e
        };
        e.write(dir.path()).unwrap();
        assert_eq!(AgentCounters::read(dir.path(), true), Some(e));
        assert_eq!(
            AgentCounters::read(dir.path(), false),
            Some(c),
            "training file kept"
        );
        // An older file with fewer fields still reads.
        std::fs::write(dir.path().join("counters.json"), r#"{"train":{"steps":3}}"#).unwrap();
        assert_eq!(
            AgentCounters::read(dir.path(), false).unwrap().train.steps,
            3
        );
    }

    #[test]
    fn message_bits_follow_the_channel() {
        let c = |comm, k, m, indices| AgentCounters {
            comm: Some(comm),
            k,
            msg_indices: m,
            hidden: 32,
            sent_indices_at_eval: indices,
            ..Default::default()
        };
        assert_eq!(c(CommMode::Cluster, 8, 1, false).eval_message_bits(), 3.0);
        assert_eq!(
            c(CommMode::ClusterSpherical, 64, 4, false).eval_message_bits(),
            24.0
        );
        assert_eq!(c(CommMode::Cluster, 2, 2, false).eval_message_bits(), 2.0);
        assert_eq!(c(CommMode::Latent, 8, 1, false).eval_message_bits(), 1024.0);
        assert_eq!(c(CommMode::Centroid, 16, 1, true).eval_message_bits(), 4.0);
        assert_eq!(
            c(CommMode::Centroid, 16, 1, false).eval_message_bits(),
            1024.0
        );
        assert_eq!(c(CommMode::None, 8, 1, false).eval_message_bits(), 0.0);
        // An older file: one index, 32-float vectors.
        let old: AgentCounters = serde_json::from_str(r#"{"comm":"cluster","k":16}"#).unwrap();
        assert_eq!((old.msg_indices, old.hidden), (1, 32));
        assert_eq!(old.eval_message_bits(), 4.0);
    }
}
