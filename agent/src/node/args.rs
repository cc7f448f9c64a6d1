//! The agent binary's flags and the node's configuration built from them.

use std::path::PathBuf;
use std::time::Duration;

use bus::StepWindow;
use protocol::{Obs, Phase};

use crate::config::{AgentConfig, Origin};

/// How a CentroidComm agent talks at evaluation.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum CentroidEval {
    /// Send the frozen centres once, then only indices on the discrete topic (the paper).
    Indices,
    /// Keep sending the centroid vectors on the latent topic, as in training.
    Vectors,
}

impl CentroidEval {
    /// The flag's value.
    pub fn as_str(self) -> &'static str {
        match self {
            CentroidEval::Indices => "indices",
            CentroidEval::Vectors => "vectors",
        }
    }
}

/// Flags of the agent binary.
#[derive(clap::Parser, Debug)]
#[command(
    name = "agent",
    version = bus::build_info::version(env!("CARGO_PKG_VERSION")),
    about = "One ClusterComm agent process"
)]
pub struct Args {
    /// Run id: every key of the run is under cc/<run>/.
    #[arg(long, default_value = "default")]
    pub run: String,
    /// This agent's id (0-based, below the number of agents).
    #[arg(long)]
    pub id: usize,
    /// Folder for this agent's metrics.csv and checkpoints [default: ./agent-<id>].
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Resume from the newest checkpoint in the run folder.
    #[arg(long)]
    pub resume: bool,
    /// With --resume: go on from exactly this checkpoint of the run folder's
    /// checkpoints/ (e.g. ckpt-00000012), an error naming the file if it cannot be read
    /// [default: the newest readable one]. `launcher eval` names the one it checked.
    #[arg(long, value_name = "NAME", requires = "resume")]
    pub checkpoint: Option<String>,
    /// Start from a teammate's newest checkpoint in DIR (its run folder or its
    /// checkpoints folder): its weights, Adam moments and codebook, with this agent's own
    /// counters and randomness. For an agent that joins a running team; with --resume,
    /// this agent's own checkpoint comes first. Without a readable checkpoint in DIR the
    /// agent says so and starts fresh.
    #[arg(long, value_name = "DIR")]
    pub init_from: Option<PathBuf>,
    /// Seed of this agent's randomness (the id is added).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Milliseconds to wait, after an observation, for the other agents' previous messages
    /// before hearing silence.
    #[arg(long, default_value_t = 200)]
    pub msg_deadline_ms: u64,
    /// Seconds to wait for the env server to answer the run-info query.
    #[arg(long, default_value_t = 120)]
    pub join_timeout_s: u64,
    /// Seconds the env server may stay out of sight (its liveliness token gone: it
    /// exited, or the link to it is down) before this agent gives up on the run, saves its
    /// checkpoint and leaves; 0 waits for it forever. A run that ended while this agent
    /// was cut off would otherwise keep it waiting for a Shutdown that was already sent.
    #[arg(long, default_value_t = 600)]
    pub env_gone_timeout_s: u64,
    /// Write a checkpoint every N updates.
    #[arg(long, default_value_t = 10)]
    pub checkpoint_every: u64,
    /// CentroidComm at evaluation: `indices` sends the frozen centres once and then only
    /// indices on the discrete topic (the paper); `vectors` keeps sending vectors.
    #[arg(long, value_enum, default_value = "indices")]
    pub centroid_eval: CentroidEval,
    /// Fault injection: hold this agent's outgoing messages and actions back by this many
    /// milliseconds at every step inside --fault-delay-window.
    #[arg(long, default_value_t = 0)]
    pub fault_delay_ms: u64,
    /// Training env steps FROM..TO (k/M suffixes; either side open) of --fault-delay-ms.
    #[arg(long, default_value = "..")]
    pub fault_delay_window: StepWindow,
    /// Fault injection: lose this share (0..1) of this agent's messages (discrete topic, or
    /// the latent topic for the vector modes) inside --fault-drop-window.
    #[arg(long, default_value_t = 0.0)]
    pub fault_drop: f64,
    /// Training env steps FROM..TO of --fault-drop.
    #[arg(long, default_value = "..")]
    pub fault_drop_window: StepWindow,
    /// At evaluation, write every cluster index this agent sends to
    /// DIR/messages-agent-<id>.csv (`step,copy,sender,index`; vectors are not written).
    #[arg(long, value_name = "DIR")]
    pub record_messages: Option<PathBuf>,
    #[command(flatten)]
    pub cfg: AgentConfig,
    #[command(flatten)]
    pub zenoh: bus::ZenohArgs,
}

/// Faults injected into this agent on purpose (robustness experiments). They act on
/// training env steps only: evaluation measures the policy.
#[derive(Clone, Copy, Debug)]
pub struct FaultPlan {
    /// How long each step inside `delay_window` is held back.
    pub delay: Duration,
    /// Training env steps of the delay.
    pub delay_window: StepWindow,
    /// Share (0..1) of messages lost inside `drop_window`.
    pub drop: f64,
    /// Training env steps of the losses.
    pub drop_window: StepWindow,
}

impl FaultPlan {
    /// Whether the injected delay applies to `obs` (B copies per lock-step).
    pub fn delays(&self, obs: &Obs, copies: usize) -> bool {
        obs.phase == Phase::Train
            && !self.delay.is_zero()
            && self.delay_window.contains(obs.step * copies as u64)
    }
}

/// Everything [`crate::node::run`] needs besides the bus: who this agent is, where its
/// files go, its deadlines, its faults and its learner's configuration.
#[derive(Clone, Debug)]
pub struct NodeConfig {
    /// Run id (every key of the run is under `cc/<run>/`).
    pub run: String,
    /// This agent's id.
    pub id: usize,
    /// Folder for metrics.csv, counters.json and checkpoints.
    pub run_dir: PathBuf,
    /// Resume from the newest checkpoint in `run_dir`.
    pub resume: bool,
    /// With `resume`, exactly this checkpoint folder of `run_dir/checkpoints` (the one
    /// an evaluation names in its summary), not the newest readable one.
    pub checkpoint: Option<String>,
    /// Otherwise start from a teammate's newest checkpoint in this folder.
    pub init_from: Option<PathBuf>,
    /// Seed of this agent's randomness (the id is added).
    pub seed: u64,
    /// How long an observation waits for the others' previous messages.
    pub msg_deadline: Duration,
    /// How long to wait for the env server's run info.
    pub join_timeout: Duration,
    /// How long the env server may stay out of sight (`None`: forever).
    pub env_gone_timeout: Option<Duration>,
    /// A checkpoint every this many updates (at least 1).
    pub checkpoint_every: u64,
    /// How a CentroidComm agent talks at evaluation.
    pub centroid_eval: CentroidEval,
    /// Faults injected on purpose.
    pub faults: FaultPlan,
    /// Where to write the indices sent at evaluation (`--record-messages`).
    pub record_messages: Option<PathBuf>,
    /// The learner's configuration, before it is resolved for the run's environment.
    pub cfg: AgentConfig,
    /// Where `cfg.comm` came from (for a mismatch with the run's).
    pub comm_origin: Origin,
}

impl Args {
    /// The node's configuration; `comm_origin` says whether `--comm` was given.
    pub fn to_config(&self, comm_origin: Origin) -> NodeConfig {
        NodeConfig {
            run: self.run.clone(),
            id: self.id,
            run_dir: self
                .run_dir
                .clone()
                .unwrap_or_else(|| PathBuf::from(format!("agent-{}", self.id))),
            resume: self.resume,
            checkpoint: self.checkpoint.clone(),
            init_from: self.init_from.clone(),
            seed: self.seed,
            msg_deadline: Duration::from_millis(self.msg_deadline_ms),
            join_timeout: Duration::from_secs(self.join_timeout_s),
            env_gone_timeout: (self.env_gone_timeout_s > 0)
                .then(|| Duration::from_secs(self.env_gone_timeout_s)),
            checkpoint_every: self.checkpoint_every.max(1),
            centroid_eval: self.centroid_eval,
            faults: FaultPlan {
                delay: Duration::from_millis(self.fault_delay_ms),
                delay_window: self.fault_delay_window,
                drop: self.fault_drop.clamp(0.0, 1.0),
                drop_window: self.fault_drop_window,
            },
            record_messages: self.record_messages.clone(),
            cfg: self.cfg.clone(),
            comm_origin,
        }
    }
}
