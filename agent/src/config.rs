//! Every hyperparameter of an agent, declared once with its default and a one-line help
//! (CleanRL style). Values that depend on the environment are `Option`s resolved by
//! [`AgentConfig::resolve`]; derived sizes are computed, not stored.

use serde::{Deserialize, Serialize};

/// How an agent communicates (DESIGN §6).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CommMode {
    /// NoComm: no channel, no message encoder.
    None,
    /// LatentComm: the observation encoder's output itself (32 floats, latent topic).
    Latent,
    /// ClusterComm: the index of the nearest Mini-Batch K-Means centroid (discrete topic).
    Cluster,
    /// ClusterComm (spherical): the same after ScaleNorm r·x/‖x‖ with learned r.
    ClusterSpherical,
    /// CentroidComm: the nearest centroid vector (latent topic).
    Centroid,
    /// Random: uniform random actions, no learning.
    Random,
}

impl CommMode {
    /// The name used on the command line and in reports.
    pub fn as_str(self) -> &'static str {
        match self {
            CommMode::None => "none",
            CommMode::Latent => "latent",
            CommMode::Cluster => "cluster",
            CommMode::ClusterSpherical => "cluster-spherical",
            CommMode::Centroid => "centroid",
            CommMode::Random => "random",
        }
    }
    /// Whether agents receive messages (and so have a message encoder).
    pub fn communicates(self) -> bool {
        !matches!(self, CommMode::None | CommMode::Random)
    }
    /// Whether messages are cluster indices on the discrete topic.
    pub fn discrete(self) -> bool {
        matches!(self, CommMode::Cluster | CommMode::ClusterSpherical)
    }
    /// Whether the agent keeps a K-Means codebook.
    pub fn uses_codebook(self) -> bool {
        matches!(
            self,
            CommMode::Cluster | CommMode::ClusterSpherical | CommMode::Centroid
        )
    }
    /// Whether the agent learns at all.
    pub fn learns(self) -> bool {
        self != CommMode::Random
    }
}

/// Hyperparameters of one agent.
#[derive(clap::Args, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AgentConfig {
    /// Communication mode.
    #[arg(long, value_enum, default_value = "cluster")]
    pub comm: CommMode,
    /// Codebook size K [default: 8 for bottleneck and closedrooms, 16 for redbluedoors and lbf].
    #[arg(long)]
    pub k: Option<usize>,
    /// Frames stacked in the observation.
    #[arg(long, default_value_t = 3)]
    pub frames: usize,
    /// Hidden width of the observation and message encoders.
    #[arg(long, default_value_t = 32)]
    pub hidden: usize,
    /// Adam learning rate [default: 2.5e-3 for closedrooms and bottleneck with 2 agents,
    /// 1e-3 otherwise].
    #[arg(long)]
    pub learning_rate: Option<f64>,
    /// Anneal the learning rate linearly to 0 over the training budget.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub anneal_lr: bool,
    /// Steps per copy in one rollout [default: 32 for closedrooms, 64 for bottleneck, 128 otherwise].
    #[arg(long)]
    pub num_steps: Option<usize>,
    /// Discount factor γ.
    #[arg(long, default_value_t = 0.99)]
    pub gamma: f64,
    /// GAE λ.
    #[arg(long, default_value_t = 0.95)]
    pub gae_lambda: f64,
    /// Minibatches per epoch.
    #[arg(long, default_value_t = 4)]
    pub num_minibatches: usize,
    /// Epochs per update.
    #[arg(long, default_value_t = 4)]
    pub update_epochs: usize,
    /// Normalise advantages per minibatch.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub norm_adv: bool,
    /// Surrogate clipping coefficient.
    #[arg(long, default_value_t = 0.2)]
    pub clip_coef: f64,
    /// Clip the value loss too.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub clip_vloss: bool,
    /// Entropy bonus coefficient [default: 0.03 for closedrooms, 0.01 for bottleneck with 2
    /// agents, 0.05 for bottleneck with 3-4 agents, 0.02 for redbluedoors and lbf].
    #[arg(long)]
    pub ent_coef: Option<f64>,
    /// Value loss coefficient.
    #[arg(long, default_value_t = 0.5)]
    pub vf_coef: f64,
    /// Global gradient-norm clip.
    #[arg(long, default_value_t = 0.5)]
    pub max_grad_norm: f64,
    /// Stop the epochs early when approx-KL exceeds this (off when absent).
    #[arg(long)]
    pub target_kl: Option<f64>,
    /// Mini-batch size of the K-Means online updates.
    #[arg(long, default_value_t = 256)]
    pub kmeans_batch: usize,
    /// Factor applied to the codebook's counts before each update (1.0: Sculley's exact
    /// 1/n learning rates; below 1 the centres keep following drifting features, at the
    /// cost of index stability).
    #[arg(long, default_value_t = 1.0)]
    pub kmeans_decay: f64,
    /// Re-seed codebook centres that stayed empty for three updates.
    #[arg(long)]
    pub kmeans_reseed: bool,
    /// Probe samples used to measure index churn per codebook update.
    #[arg(long, default_value_t = 512)]
    pub churn_probe: usize,
    /// Sample actions in evaluation (false: take the most likely action).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub eval_sample: bool,
    /// Where the PPO update runs: cpu, or cuda / cuda:N (needs a CUDA libtorch, installed
    /// by `CLUSTERCOMM_TORCH=cuda ./run.sh …`, and a GPU it can see). Acting always runs
    /// on the CPU, in the agent's plain-f32 copy of the network.
    ///
    /// Given twice, the last one counts (the launcher's own, then a user's `--agent-arg`).
    #[arg(long, default_value = "cpu", overrides_with = "device")]
    #[serde(default = "cpu")]
    pub device: String,
}

fn cpu() -> String {
    "cpu".into()
}

/// Reads a `--device` value: `cpu`, `cuda` (GPU 0) or `cuda:N`.
pub fn parse_device(s: &str) -> crate::Result<tch::Device> {
    let bad = || {
        crate::Error::Config(format!(
            "--device must be cpu, cuda or cuda:N (N a GPU index), got {s:?}"
        ))
    };
    match s {
        "cpu" => Ok(tch::Device::Cpu),
        "cuda" => Ok(tch::Device::Cuda(0)),
        _ => {
            let n = s.strip_prefix("cuda:").ok_or_else(bad)?;
            n.parse::<usize>().map(tch::Device::Cuda).map_err(|_| bad())
        }
    }
}

impl Default for AgentConfig {
    fn default() -> Self {
        use clap::Parser;
        #[derive(clap::Parser)]
        struct P {
            #[command(flatten)]
            c: AgentConfig,
        }
        P::parse_from(["agent"]).c
    }
}

/// An [`AgentConfig`] with every environment-dependent value filled in.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Resolved {
    /// The flags as given.
    pub base: AgentConfig,
    /// Codebook size K.
    pub k: usize,
    /// Learning rate.
    pub learning_rate: f64,
    /// Rollout length per copy.
    pub num_steps: usize,
    /// Entropy coefficient.
    pub ent_coef: f64,
}

impl AgentConfig {
    /// Fills the environment-dependent defaults for environment `env` with `agents` agents.
    pub fn resolve(&self, env: &str, agents: usize) -> crate::Result<Resolved> {
        let small = matches!(env, "bottleneck" | "closedrooms");
        // Measured here: 3-4 agents in the bottleneck collapse their entropy before they
        // find the team solution with the 2-agent settings.
        let crowded = env == "bottleneck" && agents >= 3;
        let k = self
            .k
            .unwrap_or_else(|| protocol::defaults::codebook_size(env));
        if !(2..=protocol::MAX_K).contains(&k) {
            return Err(crate::Error::Config(format!(
                "--k must be between 2 and {}, got {k}",
                protocol::MAX_K
            )));
        }
        let num_steps = self
            .num_steps
            .unwrap_or_else(|| protocol::defaults::rollout_steps(env));
        if num_steps == 0 || self.num_minibatches == 0 || self.update_epochs == 0 {
            return Err(crate::Error::Config(
                "--num-steps, --num-minibatches and --update-epochs must be at least 1".into(),
            ));
        }
        if !(0.0..=1.0).contains(&self.kmeans_decay) || self.kmeans_decay == 0.0 {
            return Err(crate::Error::Config(format!(
                "--kmeans-decay must be in (0, 1], got {}",
                self.kmeans_decay
            )));
        }
        parse_device(&self.device)?;
        if self.frames == 0 || self.hidden == 0 {
            return Err(crate::Error::Config(
                "--frames and --hidden must be at least 1".into(),
            ));
        }
        Ok(Resolved {
            base: self.clone(),
            k,
            learning_rate: self.learning_rate.unwrap_or(if small && !crowded {
                2.5e-3
            } else {
                1e-3
            }),
            num_steps,
            ent_coef: self.ent_coef.unwrap_or(if crowded {
                0.05
            } else if env == "closedrooms" {
                // Measured: with 0.01 one seed in five lets the listener's entropy collapse
                // onto "go to a random corner" before the speaker's codebook separates the
                // four goals (0.47 success); 0.03 solved seeds 0–6.
                0.03
            } else if small {
                0.01
            } else {
                0.02
            }),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::AgentConfig;
    use clap::Parser;

    #[derive(clap::Parser)]
    struct P {
        #[command(flatten)]
        c: AgentConfig,
    }

    /// The launcher passes its own `--device` first and a user's `--agent-arg` after it.
    #[test]
    fn a_repeated_device_takes_the_last_value() {
        let c = P::try_parse_from(["agent", "--device=cuda", "--device", "cpu"]).unwrap();
        assert_eq!(c.c.device, "cpu");
        assert_eq!(P::parse_from(["agent"]).c.device, "cpu");
    }
}
