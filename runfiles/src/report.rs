//! `env-stats.json`: what an env server's run did, as the env server writes it and the
//! launcher reads it for `summary.json` and the benchmarks.

use protocol::build::BuildInfo;
use protocol::EnvCounters;
use serde::{Deserialize, Serialize};

/// Mean reward, success rate and steps over a set of episodes.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    /// Episodes counted.
    pub episodes: u64,
    /// Mean over episodes of the mean over agents of the return.
    pub mean_reward: f64,
    /// Share of successful episodes.
    pub success_rate: f64,
    /// Mean episode length.
    pub mean_steps: f64,
}

/// Lock-step latency figures (obs published → all actions in), in microseconds.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Latency {
    /// Steps measured (acting steps only: steps during which nobody updated).
    pub samples: u64,
    /// Median.
    pub p50_us: f64,
    /// 99th percentile.
    pub p99_us: f64,
}

/// What a serve run did; written to `env-stats.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ServeReport {
    /// Environment name.
    pub env: String,
    /// Agents N.
    pub agents: usize,
    /// Copies B.
    pub copies: usize,
    /// Lock-steps done.
    pub steps: u64,
    /// Env steps done in training (steps × copies).
    pub train_env_steps: u64,
    /// Wall time of the training phase.
    pub train_seconds: f64,
    /// All training episodes.
    pub train: EpisodeSummary,
    /// The training episodes that ended in the last tenth of the training lock-steps (at
    /// least the last episode).
    pub train_last: EpisodeSummary,
    /// Evaluation episodes (None when skipped or interrupted before).
    pub eval: Option<EpisodeSummary>,
    /// Final counters.
    pub counters: EnvCounters,
    /// Lock-step latency while every agent was acting.
    pub lockstep: Latency,
    /// Whether the run was interrupted before its end.
    pub interrupted: bool,
    /// Wall time of the evaluation phase from the end of its first lock-step (which carries
    /// the agents' switch to evaluation) to its end, seconds.
    #[serde(default)]
    pub eval_seconds: f64,
    /// Lock-steps done within `eval_seconds`: acting-only env steps per second are
    /// `eval_lock_steps × copies / eval_seconds`.
    #[serde(default)]
    pub eval_lock_steps: u64,
    /// Peak resident memory of the env-server process (`VmHWM`), KiB; 0 where unknown.
    #[serde(default)]
    pub peak_rss_kb: u64,
    /// CPU time of the env-server process over the whole run (user + system, every
    /// thread), seconds; 0 where unknown or written before it was recorded.
    #[serde(default)]
    pub cpu_seconds: f64,
    /// The build of the env server that ran (the env server's `ServeConfig::build`); unknown in reports
    /// written before builds were recorded here.
    #[serde(default)]
    pub build: BuildInfo,
    /// Open teams (`--max-agents`): who was a member at the start and every change after;
    /// absent for a fixed team.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub membership: Option<Membership>,
    /// This env server took over a run whose earlier env server died
    /// (`env-server serve --take-over`): the lock-step it went on from. Its counters and
    /// latencies cover only its own part of the run; `episodes.csv` holds all of it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub took_over_at: Option<u64>,
    /// Episodes in flight when the earlier env server died (one per copy at a take-over,
    /// in training): cut, never finished, and in no row of `episodes.csv`.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub cut_episodes: u64,
}

/// The membership of an open team over a run, as the env server saw it: an agent is a
/// member while its liveliness token is in sight and it has not announced that it leaves.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Membership {
    /// Places in the world (`--max-agents`): agent ids `0..capacity`.
    pub capacity: usize,
    /// The members when the first lock-step went out.
    pub start: Vec<usize>,
    /// Every join and leave after that, in order.
    pub changes: Vec<MembershipChange>,
}

/// One agent joining or leaving a running team.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MembershipChange {
    /// The agent.
    pub agent: usize,
    /// Joined (true) or left (false).
    pub joined: bool,
    /// The lock-step open when the env server saw it.
    pub lock_step: u64,
    /// Training env steps done by then (lock-steps × copies).
    pub env_steps: u64,
    /// Phase then: `train` or `eval`.
    pub phase: String,
    /// In the transition (the episode length in lock-steps from the change on: every copy
    /// has started an episode with the new team by its end), the lock-steps closed by a
    /// deadline because a present agent had not answered.
    pub stalled_lock_steps: u64,
    /// The slowest lock-step of the transition (observations out to the last action
    /// in, or the deadline), milliseconds.
    pub slowest_lock_step_ms: f64,
    /// Lock-steps the transition has lasted (the episode length, less where the run
    /// ended first).
    pub transition_lock_steps: u64,
}

fn is_zero(x: &u64) -> bool {
    *x == 0
}
