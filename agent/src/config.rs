//! Every hyperparameter of an agent, declared once with its default and a one-line help
//! (CleanRL style). Values that depend on the environment are `Option`s resolved by
//! [`AgentConfig::resolve`]; derived sizes are computed, not stored.

use serde::{Deserialize, Serialize};

pub use protocol::CommMode;

/// How rewards are rescaled for learning (the returns that are reported stay raw).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RewardNorm {
    /// Learn from the rewards as the environment gives them.
    #[default]
    None,
    /// Divide by the running standard deviation of the rewards seen (no shift).
    Scale,
    /// Subtract the running mean and divide by the running standard deviation of the
    /// rewards seen, as EPyMARL's `standardise_rewards`.
    Standardise,
}

/// How the message encoder takes the other agents' messages.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MsgEncoder {
    /// The paper's: the N − 1 messages concatenated, so the network is made for one team
    /// size.
    #[default]
    Concat,
    /// Any number of senders: each heard message embedded by one shared layer, the
    /// embeddings averaged over the senders heard, plus ln(1 + their count); a silent
    /// sender counts as absent. A checkpoint then fits a team of any size.
    Set,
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
    /// Indices per message M (cluster and cluster-spherical): z is split into M equal
    /// parts, each quantised by its own K-Means codebook (product quantisation), so a
    /// message costs M·⌈log2 K⌉ bits per env copy. 1 is the paper's single index.
    #[arg(long, default_value_t = 1)]
    #[serde(default = "one")]
    pub msg_indices: usize,
    /// Message encoder: `concat` (the paper's, one team size) or `set` (any number of
    /// senders, invariant to their order).
    #[arg(long, value_enum, default_value = "concat")]
    #[serde(default)]
    pub msg_encoder: MsgEncoder,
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
    /// Rescale rewards for learning by running statistics of the rewards this agent saw
    /// [default: standardise for lbf, none otherwise].
    #[arg(long, value_enum)]
    #[serde(default)]
    pub reward_norm: Option<RewardNorm>,
    /// Standardise every observation input by running statistics of this agent's
    /// training frames, clipped to ±10 (CleanRL's `NormalizeObservation` for vector
    /// observations; frozen in evaluation, kept in checkpoints).
    #[arg(long)]
    #[serde(default)]
    pub obs_norm: bool,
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
    /// agents, 0.05 for bottleneck with 3, 0.01 with 4, 0.02 for redbluedoors and lbf].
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

fn one() -> usize {
    1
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

/// Where a value of an agent's configuration came from, for messages.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Origin {
    /// Given on the agent's command line.
    Flag,
    /// The agent's default.
    Default,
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
    /// Reward rescaling for learning.
    #[serde(default)]
    pub reward_norm: RewardNorm,
}

impl AgentConfig {
    /// `--msg-indices`: 1 to [`protocol::MAX_MSG_INDICES`], a divisor of `--hidden`, and
    /// above 1 only where messages are cluster indices.
    fn check_msg_indices(&self) -> crate::Result<()> {
        let m = self.msg_indices;
        let max = protocol::MAX_MSG_INDICES;
        let fail = |why: String| Err(crate::Error::Config(why));
        if !(1..=max).contains(&m) {
            return fail(format!(
                "--msg-indices must be between 1 and {max}, got {m}"
            ));
        }
        if m > 1 && !self.comm.discrete() {
            return fail(format!(
                "--msg-indices {m} splits a cluster index into parts; --comm {} sends {}: \
                 use --comm cluster or cluster-spherical, or leave --msg-indices at 1",
                self.comm,
                if self.comm.communicates() {
                    "vectors"
                } else {
                    "no messages"
                }
            ));
        }
        if !self.hidden.is_multiple_of(m) {
            return fail(format!(
                "--msg-indices {m} must divide --hidden {} (z is split into equal parts)",
                self.hidden
            ));
        }
        Ok(())
    }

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
        self.check_msg_indices()?;
        if self.msg_encoder == MsgEncoder::Set && !self.comm.communicates() {
            return Err(crate::Error::Config(format!(
                "--msg-encoder set encodes messages; --comm {} has none: leave it at concat",
                self.comm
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
            reward_norm: self.reward_norm.unwrap_or(if env == "lbf" {
                RewardNorm::Standardise
            } else {
                RewardNorm::None
            }),
            k,
            learning_rate: self.learning_rate.unwrap_or(if small && !crowded {
                2.5e-3
            } else {
                1e-3
            }),
            num_steps,
            ent_coef: self
                .ent_coef
                .unwrap_or(if env == "bottleneck" && agents == 4 {
                    // Tuning seeds 100–103: with 0.05 the policy's entropy stays near 1.35 of
                    // 1.61 and the four agents rarely line up through the gap (NoComm
                    // 0.80 ± 0.02 success); 0.01 solved every seed (NoComm 0.97 ± 0.05,
                    // ClusterComm ≥ 0.995).
                    0.01
                } else if crowded {
                    0.05
                } else if env == "closedrooms" {
                    // Tuning seeds 100–129, ClusterComm, commit 154e22e: with 0.01 four of
                    // 30 let the listener's entropy collapse onto "go to a random corner"
                    // before the speaker's codebook separates the four goals (0.50–0.52
                    // success); with 0.03 all 30 reach ≥ 0.999, and 29 of 30 on the final
                    // numerics of 7f61879 (docs/RESULTS.md, Tuning).
                    0.03
                } else if small {
                    0.01
                } else {
                    0.02
                }),
        })
    }
}

impl Resolved {
    /// Checks this agent's communication mode and codebook size against its run's, as
    /// the env server serves them in `protocol::RunInfo` (`None`: not told, not checked).
    /// K counts only where this agent keeps a codebook. `env` is the run's environment and
    /// `comm_origin` says where this agent's `--comm` came from (both for the message).
    pub fn check_run(
        &self,
        env: &str,
        comm_origin: Origin,
        run_comm: Option<CommMode>,
        run_k: Option<u16>,
    ) -> crate::Result<()> {
        let mine = self.base.comm;
        let mut differ = Vec::new();
        if let Some(theirs) = run_comm.filter(|&c| c != mine) {
            let from = match comm_origin {
                Origin::Flag => "its --comm".to_owned(),
                Origin::Default => "its default: no --comm given".to_owned(),
            };
            differ.push(format!(
                "its communication mode is {mine} ({from}), the run's is {theirs}"
            ));
        }
        let k_differs = run_k.filter(|&k| self.base.comm.uses_codebook() && k as usize != self.k);
        if let Some(theirs) = k_differs {
            let from = match self.base.k {
                Some(_) => "its --k".to_owned(),
                None => format!("its default for {env}: no --k given"),
            };
            differ.push(format!(
                "its codebook size K is {} ({from}), the run's is {theirs}",
                self.k
            ));
        }
        if differ.is_empty() {
            return Ok(());
        }
        let mut fix = Vec::new();
        if let Some(c) = run_comm.filter(|&c| c != mine) {
            fix.push(format!("--comm {c}"));
        }
        if let Some(k) = k_differs {
            fix.push(format!("--k {k}"));
        }
        Err(crate::Error::RunMismatch(format!(
            "{}. The run's values are those of the env server's run information (`env-server \
             serve --comm/--k`, which `launcher up` sets from its --comm and the agents' --k). \
             Every agent of a run needs the same mode and K: start this one with {} (with the \
             launcher, an --agent-arg reaches every agent), or the env server with this \
             agent's values",
            differ.join("; "),
            fix.join(" ")
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::{AgentConfig, CommMode, Origin};
    use clap::Parser;

    #[test]
    fn an_agent_that_differs_from_its_run_says_what_and_where_from() {
        let cfg = AgentConfig::default().resolve("closedrooms", 2).unwrap();
        // Matching values, or none served: nothing to say.
        cfg.check_run(
            "closedrooms",
            Origin::Default,
            Some(CommMode::Cluster),
            Some(8),
        )
        .unwrap();
        cfg.check_run("closedrooms", Origin::Default, None, None)
            .unwrap();
        let msg = cfg
            .check_run(
                "closedrooms",
                Origin::Default,
                Some(CommMode::Latent),
                Some(4),
            )
            .unwrap_err()
            .to_string();
        for part in [
            "communication mode is cluster (its default: no --comm given), the run's is latent",
            "K is 8 (its default for closedrooms: no --k given), the run's is 4",
            "start this one with --comm latent --k 4",
        ] {
            assert!(msg.contains(part), "{part:?} missing: {msg}");
        }
        let given = AgentConfig {
            comm: CommMode::Latent,
            k: Some(4),
            ..AgentConfig::default()
        }
        .resolve("closedrooms", 2)
        .unwrap();
        let msg = given
            .check_run(
                "closedrooms",
                Origin::Flag,
                Some(CommMode::Cluster),
                Some(4),
            )
            .unwrap_err()
            .to_string();
        assert!(msg.contains("is latent (its --comm)"), "{msg}");
        assert!(!msg.contains("codebook"), "{msg}");
        // K matters only to an agent with a codebook.
        given
            .check_run("closedrooms", Origin::Flag, Some(CommMode::Latent), Some(8))
            .unwrap();
        let centroid = AgentConfig {
            comm: CommMode::Centroid,
            k: Some(4),
            ..AgentConfig::default()
        }
        .resolve("closedrooms", 2)
        .unwrap();
        let msg = centroid
            .check_run(
                "closedrooms",
                Origin::Flag,
                Some(CommMode::Centroid),
                Some(8),
            )
            .unwrap_err()
            .to_string();
        assert!(msg.contains("K is 4 (its --k), the run's is 8"), "{msg}");
        assert!(msg.contains("start this one with --k 8"), "{msg}");
    }

    #[test]
    fn the_entropy_bonus_depends_on_the_environment_and_the_team() {
        let ent = |env: &str, n: usize| AgentConfig::default().resolve(env, n).unwrap().ent_coef;
        assert_eq!(ent("bottleneck", 2), 0.01);
        assert_eq!(ent("bottleneck", 3), 0.05);
        assert_eq!(ent("bottleneck", 4), 0.01);
        assert_eq!(ent("closedrooms", 2), 0.03);
        assert_eq!(ent("lbf", 2), 0.02);
        let given = AgentConfig {
            ent_coef: Some(0.2),
            ..AgentConfig::default()
        };
        assert_eq!(given.resolve("bottleneck", 4).unwrap().ent_coef, 0.2);
    }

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

    #[test]
    fn msg_indices_are_checked() {
        let with = |comm, m, hidden| AgentConfig {
            comm,
            msg_indices: m,
            hidden,
            ..AgentConfig::default()
        };
        let ok = with(CommMode::Cluster, 4, 32)
            .resolve("closedrooms", 2)
            .unwrap();
        assert_eq!(ok.base.msg_indices, 4);
        assert!(with(CommMode::ClusterSpherical, 2, 32)
            .resolve("closedrooms", 2)
            .is_ok());
        let err = |c: AgentConfig| c.resolve("closedrooms", 2).unwrap_err().to_string();
        assert!(err(with(CommMode::Latent, 2, 32)).contains("use --comm cluster"));
        assert!(err(with(CommMode::Centroid, 2, 32)).contains("--comm centroid sends vectors"));
        assert!(err(with(CommMode::Cluster, 3, 32)).contains("must divide --hidden 32"));
        assert!(err(with(CommMode::Cluster, 0, 32)).contains("between 1 and 8"));
        assert!(err(with(CommMode::Cluster, 9, 36)).contains("between 1 and 8"));
        // The paper's single index is valid everywhere.
        assert!(with(CommMode::Latent, 1, 32)
            .resolve("closedrooms", 2)
            .is_ok());
    }
}
