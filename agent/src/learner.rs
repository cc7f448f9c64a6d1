//! One agent's learner: its network, optimiser, codebook and rollout, with no I/O.
//!
//! The binary calls [`Learner::step`] once per lock-step with the agent's own observation
//! frame, its reward and the done flags of the previous step, and the message input built
//! from what the other agents sent ([`crate::comm`]). The learner stacks frames, finishes
//! the previous transition, runs a PPO update when the rollout is full (CleanRL's order:
//! bootstrap value → GAE in reverse → flatten → epochs over shuffled minibatches → debug
//! statistics), refits the codebook with that rollout's representations, and finally
//! picks the actions and the message of this step. An observation the binary does not act
//! on (a newer one overtook it) goes to [`Learner::skip`] instead, which keeps its
//! rewards, done flags and frames.

use std::time::Instant;

use protocol::Frames;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};
use tch::{nn, Device, Tensor};

use crate::adam::Adam;
use crate::comm::{msg_in_dim, set_shape};
use crate::config::{CommMode, Resolved, RewardNorm};
use crate::fastnet::ActNet;
use crate::hostnet::HostNet;
use crate::kmeans::{churn, Codebook, ProductCodebook};
use crate::net::{with_torch_rng, NetShape, Policy};
use crate::ppo::{
    explained_variance, gae, host_losses, HostLosses, HostMinibatch, LossCoefs, Transitions,
};
use crate::sparse::SparseRows;
use crate::{Error, Result};

/// What the learner must know about its place in the run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LearnerSpec {
    /// This agent's id.
    pub agent: usize,
    /// Agents N.
    pub agents: usize,
    /// Copies B.
    pub copies: usize,
    /// One frame's observation length.
    pub obs_dim: usize,
    /// Actions |A|.
    pub actions: usize,
    /// The action the env applies when this agent's action misses the deadline.
    #[serde(default)]
    pub noop: u8,
    /// Training budget in env steps (for learning-rate annealing).
    pub total_steps: u64,
    /// Seed of this agent's randomness.
    pub seed: u64,
    /// The environment can leave this agent without a body in a copy (an open team's
    /// LBF, [`protocol::defaults::takes_open_teams`]): an all-zero frame then means no
    /// body there, and those steps are no samples of the policy and silent. False
    /// elsewhere: frames of the other environments (and of the referential game) are
    /// read as they are, zeros included.
    #[serde(default)]
    pub may_lack_body: bool,
}

/// Statistics of one PPO update, named as in CleanRL where CleanRL has a name.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateStats {
    /// Update number (1 for the first).
    pub update: u64,
    /// Env steps this agent has acted in (steps × copies).
    pub global_step: u64,
    /// Episodes finished in this agent's copies so far.
    pub episodes: u64,
    /// Mean return of the episodes finished since the last update (NaN if none).
    pub episodic_return: f64,
    /// Mean length of those episodes (NaN if none).
    pub episodic_length: f64,
    /// Learning rate used.
    pub learning_rate: f64,
    /// Value loss (last epoch mean).
    pub value_loss: f64,
    /// Policy loss.
    pub policy_loss: f64,
    /// Entropy.
    pub entropy: f64,
    /// −log ratio mean.
    pub old_approx_kl: f64,
    /// Schulman's approx-KL.
    pub approx_kl: f64,
    /// Clip fraction over all minibatches.
    pub clipfrac: f64,
    /// Explained variance of the values.
    pub explained_variance: f64,
    /// Share of the probe set whose index changed at this update (NaN before the codebook).
    pub index_churn: f64,
    /// Centres used by the messages of this rollout.
    pub codebook_usage: f64,
    /// Entropy (bits) of the indices sent in this rollout.
    pub message_entropy: f64,
    /// Centres re-seeded so far.
    pub codebook_reseeds: f64,
    /// Wall time of the update (PPO epochs and codebook).
    pub update_ms: f64,
    /// Mean entropy (nats) of the policy over the states of this rollout, when it acted.
    pub policy_entropy: f64,
    /// Share of each action among those the policy picked in this rollout.
    pub action_share: Vec<f64>,
    /// Running mean and standard deviation of the rewards used by `--reward-norm`.
    pub reward_mean: f64,
    /// See `reward_mean`.
    pub reward_std: f64,
}

impl UpdateStats {
    /// The column names of [`UpdateStats::named`] for a policy over `actions` actions.
    pub fn columns(actions: usize) -> Vec<String> {
        let placeholder = UpdateStats {
            action_share: vec![f64::NAN; actions],
            ..UpdateStats::default()
        };
        placeholder.named().into_iter().map(|(k, _)| k).collect()
    }

    /// The statistics as `(name, value)` with CleanRL's metric names (and `policy/…`,
    /// `comm/…` for what CleanRL does not have).
    pub fn named(&self) -> Vec<(String, f64)> {
        let mut out: Vec<(String, f64)> = [
            ("charts/episodic_return", self.episodic_return),
            ("charts/episodic_length", self.episodic_length),
            ("charts/episodes", self.episodes as f64),
            ("charts/learning_rate", self.learning_rate),
            ("losses/value_loss", self.value_loss),
            ("losses/policy_loss", self.policy_loss),
            ("losses/entropy", self.entropy),
            ("losses/old_approx_kl", self.old_approx_kl),
            ("losses/approx_kl", self.approx_kl),
            ("losses/clipfrac", self.clipfrac),
            ("losses/explained_variance", self.explained_variance),
            ("comm/index_churn", self.index_churn),
            ("comm/codebook_usage", self.codebook_usage),
            ("comm/message_entropy", self.message_entropy),
            ("comm/codebook_reseeds", self.codebook_reseeds),
            ("time/update_ms", self.update_ms),
            ("policy/entropy", self.policy_entropy),
            ("policy/reward_mean", self.reward_mean),
            ("policy/reward_std", self.reward_std),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        for (a, &share) in self.action_share.iter().enumerate() {
            out.push((format!("policy/action_share_{a}"), share));
        }
        out
    }
}

/// Running mean and variance of every observation input, for `--obs-norm` (as
/// Gymnasium's `NormalizeObservation`, which CleanRL uses for vector observations): the
/// batch-parallel update of its `RunningMeanStd` from a count of 1e-4, and inputs
/// standardised by them and clipped to ±10. Updated by training frames only.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObsNorm {
    /// Frames seen (from 1e-4, Gymnasium's epsilon).
    pub count: f64,
    /// Mean of each input.
    pub mean: Vec<f64>,
    /// Variance of each input.
    pub var: Vec<f64>,
}

impl ObsNorm {
    /// Statistics of frames of `dim` values, none seen.
    pub fn new(dim: usize) -> Self {
        Self {
            count: 1e-4,
            mean: vec![0.0; dim],
            var: vec![1.0; dim],
        }
    }

    /// Adds a batch of frames (`frames.len()` a multiple of the frame length).
    pub fn update(&mut self, frames: &[f32]) {
        let d = self.mean.len();
        let n = frames.len() / d.max(1);
        if n == 0 {
            return;
        }
        let nf = n as f64;
        let total = self.count + nf;
        for i in 0..d {
            let col = frames[i..].iter().step_by(d).take(n).map(|&x| x as f64);
            let bmean = col.clone().sum::<f64>() / nf;
            let bvar = col.map(|x| (x - bmean) * (x - bmean)).sum::<f64>() / nf;
            let delta = bmean - self.mean[i];
            let m2 = self.var[i] * self.count + bvar * nf + delta * delta * self.count * nf / total;
            self.mean[i] += delta * nf / total;
            self.var[i] = m2 / total;
        }
        self.count = total;
    }

    /// Standardises one frame in place.
    pub fn apply(&self, frame: &mut [f32]) {
        for ((x, &m), &v) in frame.iter_mut().zip(&self.mean).zip(&self.var) {
            *x = (((*x as f64 - m) / (v + 1e-8).sqrt()).clamp(-10.0, 10.0)) as f32;
        }
    }
}

/// Running mean and variance of a stream of rewards (Welford), for `--reward-norm`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RewardStats {
    /// Rewards seen.
    pub count: u64,
    /// Their mean.
    pub mean: f64,
    /// Sum of squared deviations from the mean.
    pub m2: f64,
}

impl RewardStats {
    /// Adds one reward.
    pub fn push(&mut self, x: f32) {
        let x = x as f64;
        self.count += 1;
        let d = x - self.mean;
        self.mean += d / self.count as f64;
        self.m2 += d * (x - self.mean);
    }

    /// The sample standard deviation, floored so that a constant stream divides by ~1e-4
    /// rather than by zero.
    pub fn std(&self) -> f64 {
        let var = if self.count > 1 {
            self.m2 / (self.count - 1) as f64
        } else {
            0.0
        };
        var.max(1e-8).sqrt()
    }

    /// `reward` (the discounted sum of `span` env steps' rewards, Σ_{j<span} γ^j r_j)
    /// rescaled as `norm` says, with each of its env steps' rewards standardised alike.
    pub fn apply(&self, norm: RewardNorm, reward: f32, span: u32, gamma: f64) -> f32 {
        match norm {
            RewardNorm::None => reward,
            RewardNorm::Scale => (reward as f64 / self.std()) as f32,
            RewardNorm::Standardise => {
                let weight: f64 = (0..span).map(|j| gamma.powi(j as i32)).sum();
                ((reward as f64 - self.mean * weight) / self.std()) as f32
            }
        }
    }
}

/// One minibatch's rows of a rollout on the host, and the gradients of its losses with
/// respect to the logits and the values; reused over an update's minibatches.
#[derive(Debug, Default)]
struct MinibatchBuf {
    action: Vec<i64>,
    old_logprob: Vec<f32>,
    advantages: Vec<f32>,
    old_value: Vec<f32>,
    returns: Vec<f32>,
    chosen: Vec<f32>,
    logits: Vec<f32>,
    new_value: Vec<f32>,
    d_logits: Vec<f32>,
    d_value: Vec<f32>,
    /// The message inputs of the rows, for the host pass.
    msg: Vec<f32>,
}

/// A minibatch's forward pass, kept for its backward pass.
enum Pass<'a> {
    /// On the host ([`HostNet`]).
    Host(Box<HostNet>),
    /// libtorch's graph: φ_o, the logits and the values.
    Torch(crate::net::SparseEncoding<'a>, Tensor, Tensor),
}

impl MinibatchBuf {
    /// Copies the rows `mb` of the rollout (and of its advantages and returns) and sizes
    /// the gradients for `actions` logits a row.
    fn gather(
        &mut self,
        r: &Rollout,
        adv: &[f32],
        ret: &[f32],
        mb: &[i64],
        actions: usize,
        chosen: bool,
    ) {
        fn pick<T: Copy>(dst: &mut Vec<T>, src: &[T], mb: &[i64]) {
            dst.clear();
            dst.extend(mb.iter().map(|&i| src[i as usize]));
        }
        pick(&mut self.action, &r.actions, mb);
        pick(&mut self.old_logprob, &r.logprobs, mb);
        pick(&mut self.advantages, adv, mb);
        pick(&mut self.old_value, &r.values, mb);
        pick(&mut self.returns, ret, mb);
        if chosen {
            pick(&mut self.chosen, &r.chosen, mb);
        }
        self.d_logits.resize(mb.len() * actions, 0.0);
        self.d_value.resize(mb.len(), 0.0);
    }
}

/// Rollout storage, step-major: entry `t * B + b`.
#[derive(Debug, Default)]
struct Rollout {
    /// The stacked frames by their non-zero cells (one-hot: a dozen times smaller than
    /// the dense rows).
    obs: SparseRows,
    msg: Vec<f32>,
    actions: Vec<i64>,
    logprobs: Vec<f32>,
    /// 1 where the env applied the action the policy chose, 0 where it applied the no-op
    /// instead (the action missed the deadline): left out of the policy loss.
    chosen: Vec<f32>,
    values: Vec<f32>,
    /// Rewards of the transitions whose next observation has come: the discounted sum
    /// over the env steps the transition spans.
    rewards: Vec<f32>,
    /// The episode ended after the transition (terminated or truncated).
    terminal: Vec<bool>,
    /// Value of the final observation where the step limit cut the episode, else 0.
    bootstrap: Vec<f32>,
    /// Env steps each transition spans (1, or more after skipped observations).
    span: Vec<u32>,
    indices: Vec<u8>,
    /// Actions picked per action value, and the summed entropy of the policies they were
    /// drawn from, for the update's statistics.
    action_counts: Vec<u64>,
    entropy_sum: f64,
    steps: usize,
}

impl Rollout {
    fn clear(&mut self) {
        self.obs.clear();
        self.msg.clear();
        self.actions.clear();
        self.logprobs.clear();
        self.chosen.clear();
        self.values.clear();
        self.rewards.clear();
        self.terminal.clear();
        self.bootstrap.clear();
        self.span.clear();
        self.indices.clear();
        self.action_counts.iter_mut().for_each(|c| *c = 0);
        self.entropy_sum = 0.0;
        self.steps = 0;
    }
}

/// What one observation tells the learner, besides the message input.
#[derive(Clone, Copy, Debug)]
pub struct Observed<'a> {
    /// B × obs_dim values of this step: one-hot cells or vectors.
    pub frame: Frames<'a>,
    /// This agent's rewards of the previous step, one per copy.
    pub rewards: &'a [f32],
    /// Whether each copy's episode ended at the previous step.
    pub dones: &'a [bool],
    /// Whether each copy's episode that ended was cut by the step limit.
    pub truncated: &'a [bool],
    /// The final frame of every truncated episode, obs_dim values each, in copy order.
    pub final_obs: Frames<'a>,
    /// The env replaced this agent's previous actions by the no-op (they missed the
    /// deadline).
    pub missed: bool,
    /// Every episode that ended here was cut rather than played out (a new env server
    /// took over the run): the transitions end, but the episodes are not counted.
    pub cut: bool,
}

/// Counters and randomness that a checkpoint restores.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LearnerState {
    /// Updates done.
    pub update: u64,
    /// Env steps acted in (steps × copies).
    pub global_step: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// Adam's step count.
    pub adam_t: u64,
    /// The agent's random generator.
    pub rng: Pcg64Mcg,
    /// The codebook (if the mode has one); with `--msg-indices M`, that of part 0.
    pub codebook: Option<Codebook>,
    /// Parts 1 … M−1's codebooks (`--msg-indices M`; empty for the paper's single index).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub more_codebooks: Vec<Codebook>,
    /// Running reward statistics for `--reward-norm`.
    #[serde(default)]
    pub reward_stats: RewardStats,
    /// Running observation statistics for `--obs-norm`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obs_norm: Option<ObsNorm>,
}

/// The libtorch device of a `--device` value, if this libtorch can use it here.
fn usable_device(s: &str) -> Result<Device> {
    let device = crate::config::parse_device(s)?;
    if let Device::Cuda(i) = device {
        if !tch::Cuda::is_available() {
            return Err(Error::Config(format!(
                "--device {s}: libtorch sees no CUDA device here (a CPU-only libtorch, or no \
                 GPU or driver); use --device cpu (the default), or install a CUDA libtorch \
                 with CLUSTERCOMM_TORCH=cuda ./run.sh … on a machine with a GPU"
            )));
        }
        let n = tch::Cuda::device_count();
        if i as i64 >= n {
            return Err(Error::Config(format!(
                "--device {s}: libtorch sees {n} CUDA device(s) here: use cuda:0 to cuda:{}",
                n - 1
            )));
        }
    }
    Ok(device)
}

/// `data` as a `rows × cols` tensor on `device` (`to_device` is a no-op on the CPU).
fn matrix(data: &[f32], rows: usize, cols: usize, device: Device) -> Tensor {
    Tensor::from_slice(data)
        .view([rows as i64, cols as i64])
        .to_device(device)
}

/// The rollout's bookkeeping between two observations: what the next observation's
/// rewards and done flags finish. [`Learner::step`] and [`Learner::skip`] observe (any
/// state → `Idle`), then a training action stores a transition (→ `Awaiting`) and a skip
/// after a stored transition chains onto it (→ `Folding`); the switch to evaluation
/// drops the waiting transition (→ `Idle`) and a restore starts over (→ `Fresh`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Chain {
    /// No observation yet: the first one fills every frame stack.
    Fresh,
    /// No stored action waits for rewards (evaluation, the modes that store no rollout,
    /// or the step after a dropped rollout).
    Idle,
    /// The last training action is stored; the next observation's rewards and done flags
    /// finish its transition.
    Awaiting,
    /// The last observation was skipped after a stored transition: the next one's rewards
    /// (of the no-op the env applied) fold into that transition, one env step longer.
    Folding,
}

/// One agent's learner.
pub struct Learner {
    cfg: Resolved,
    spec: LearnerSpec,
    mode: CommMode,
    obs_in: usize,
    msg_in: usize,
    vs: nn::VarStore,
    /// Where the network's parameters live and the PPO update runs (`--device`).
    device: Device,
    net: Policy,
    /// The acting copy of `net`, refreshed after every update and restore.
    fast: ActNet,
    opt: Adam,
    codebook: Option<ProductCodebook>,
    rng: Pcg64Mcg,
    frames: Vec<f32>,
    /// The newest frame of each copy as `f32` (standardised under `--obs-norm`), B ×
    /// obs_dim, before it is stacked.
    current: Vec<f32>,
    /// `--obs-norm`'s statistics.
    obs_norm: Option<ObsNorm>,
    /// Per copy: this agent has no body there in the newest frame (all zeros; only where
    /// [`LearnerSpec::may_lack_body`], else always false). Set as the frame is stacked.
    bodiless: Vec<bool>,
    /// Where the rollout's bookkeeping stands between observations.
    chain: Chain,
    rollout: Rollout,
    reward_stats: RewardStats,
    ep_return: Vec<f32>,
    ep_len: Vec<u32>,
    finished: Vec<(f32, u32)>,
    /// The churn probe set: the first observations of the first update's rollout.
    probe: Option<SparseRows>,
    update: u64,
    global_step: u64,
    episodes: u64,
    // Outputs of the last step, reused.
    actions: Vec<u8>,
    indices: Vec<u8>,
    latent: Vec<f32>,
    // Scratch of the acting forward pass.
    z: Vec<f32>,
    probs: Vec<f32>,
    values: Vec<f32>,
}

impl Learner {
    /// A fresh learner (libtorch with one thread: N agent processes share the cores; the
    /// update on `--device`, the CPU by default).
    pub fn new(cfg: Resolved, spec: LearnerSpec) -> Result<Self> {
        if spec.agent >= spec.agents
            || spec.copies == 0
            || spec.actions == 0
            || spec.obs_dim == 0
            || spec.noop as usize >= spec.actions
        {
            return Err(Error::Config(format!("impossible learner spec {spec:?}")));
        }
        tch::set_num_threads(1);
        let device = usable_device(&cfg.base.device)?;
        let mode = cfg.base.comm;
        let hidden = cfg.base.hidden;
        let obs_in = cfg.base.frames * spec.obs_dim;
        let m = cfg.base.msg_indices;
        let msg_in = msg_in_dim(mode, spec.agents, cfg.k, m, hidden);
        let mut vs = nn::VarStore::new(Device::Cpu);
        let shape = NetShape {
            obs_in: obs_in as i64,
            msg_in: msg_in as i64,
            hidden: hidden as i64,
            actions: spec.actions as i64,
            spherical: mode == CommMode::ClusterSpherical,
            set: match cfg.base.msg_encoder {
                crate::config::MsgEncoder::Concat => None,
                crate::config::MsgEncoder::Set => set_shape(mode, cfg.k, m, hidden),
            },
        };
        // Initialised on the CPU whatever the device, so that a seed gives the same
        // network everywhere; then moved.
        let net = with_torch_rng(spec.seed as i64, || Policy::new(&vs.root(), shape));
        if device != Device::Cpu {
            vs.set_device(device);
        }
        let fast = ActNet::from_vars(&vs.variables(), shape)?;
        let opt = Adam::new(vs.variables().into_iter().collect());
        let codebook = match mode.uses_codebook() {
            false => None,
            true => {
                let mut pc = ProductCodebook::new(cfg.k, hidden, m).ok_or_else(|| {
                    Error::Config(format!("--msg-indices {m} must divide --hidden {hidden}"))
                })?;
                for c in pc.parts_mut() {
                    c.batch = cfg.base.kmeans_batch.max(1);
                    c.decay = cfg.base.kmeans_decay;
                    c.reseed = cfg.base.kmeans_reseed;
                }
                Some(pc)
            }
        };
        let b = spec.copies;
        Ok(Self {
            rng: Pcg64Mcg::seed_from_u64(spec.seed),
            frames: vec![0.0; b * obs_in],
            current: vec![0.0; b * spec.obs_dim],
            obs_norm: cfg.base.obs_norm.then(|| ObsNorm::new(spec.obs_dim)),
            bodiless: vec![false; b],
            chain: Chain::Fresh,
            rollout: Rollout {
                action_counts: vec![0; spec.actions],
                obs: SparseRows::new(obs_in)?,
                ..Rollout::default()
            },
            reward_stats: RewardStats::default(),
            ep_return: vec![0.0; b],
            ep_len: vec![0; b],
            finished: Vec::new(),
            probe: None,
            update: 0,
            global_step: 0,
            episodes: 0,
            actions: vec![0; b],
            indices: vec![protocol::SILENCE; b * m],
            latent: vec![0.0; b * hidden],
            z: vec![0.0; b * hidden],
            probs: vec![0.0; b * spec.actions],
            values: vec![0.0; b],
            cfg,
            spec,
            mode,
            obs_in,
            msg_in,
            vs,
            device,
            net,
            fast,
            opt,
            codebook,
        })
    }

    /// Copies the network's weights into the acting copy.
    fn refresh_fast(&mut self) -> Result<()> {
        self.fast = ActNet::from_vars(&self.vs.variables(), self.fast.shape())?;
        Ok(())
    }

    /// Whether the acting copy runs its AVX2 build (the same bits as the portable one).
    pub fn simd(&self) -> bool {
        self.fast.wide()
    }

    /// Length of the message input [`Learner::step`] expects per copy.
    pub fn msg_in(&self) -> usize {
        self.msg_in
    }
    /// The resolved configuration.
    pub fn config(&self) -> &Resolved {
        &self.cfg
    }
    /// The spec.
    pub fn spec(&self) -> &LearnerSpec {
        &self.spec
    }
    /// Updates done.
    pub fn updates(&self) -> u64 {
        self.update
    }
    /// Env steps acted in.
    pub fn global_step(&self) -> u64 {
        self.global_step
    }
    /// The codebook, if the mode has one and sends one index per message (CentroidComm's
    /// centres; `--msg-indices 1`).
    pub fn codebook(&self) -> Option<&Codebook> {
        match self.codebook.as_ref().map(|pc| pc.parts()) {
            Some([one]) => Some(one),
            _ => None,
        }
    }

    /// The codebooks of all M parts of a message, if the mode has them.
    pub fn codebooks(&self) -> Option<&ProductCodebook> {
        self.codebook.as_ref()
    }
    /// Actions chosen at the last step, one per copy.
    pub fn actions(&self) -> &[u8] {
        &self.actions
    }
    /// Cluster indices of the last step (discrete modes and centroid), or silence.
    pub fn indices(&self) -> &[u8] {
        &self.indices
    }
    /// Vector messages of the last step (latent: φ_o's output; centroid: nearest centroid).
    pub fn latent(&self) -> &[f32] {
        &self.latent
    }

    /// Whether the next training [`Learner::step`] will run a PPO update (so the caller can
    /// announce it first).
    pub fn will_update(&self, train: bool) -> bool {
        train && self.mode.learns() && self.rollout.steps >= self.cfg.num_steps
    }

    /// Drops a partly collected rollout (at the switch to evaluation).
    pub fn discard_rollout(&mut self) {
        self.rollout.clear();
        if self.chain != Chain::Fresh {
            self.chain = Chain::Idle;
        }
    }

    /// One lock-step: `o` is what the observation reports (see [`Observed`]); `msg` is
    /// the B × [`Learner::msg_in`] message input of this step, and `final_msg` the one
    /// each truncated copy's final observation would have had (read only for those rows:
    /// the messages heard before the reset silenced them). Returns the update's
    /// statistics when one ran.
    pub fn step(
        &mut self,
        o: &Observed<'_>,
        msg: &[f32],
        final_msg: &[f32],
        train: bool,
    ) -> Result<Option<UpdateStats>> {
        self.check_sizes(o, Some(msg.len()), final_msg.len())?;
        self.observe(o, final_msg, train);
        // 3. Update when the rollout is full.
        let b = self.spec.copies;
        let stats = if self.will_update(train) {
            let obs = matrix(&self.frames, b, self.obs_in, self.device);
            let msg_t = (self.msg_in > 0).then(|| matrix(msg, b, self.msg_in, self.device));
            Some(self.update(&obs, msg_t.as_ref())?)
        } else {
            None
        };
        // 4. Act and speak.
        self.act(msg, train);
        Ok(stats)
    }

    /// An observation this agent does not act on: a newer one came while it waited for
    /// this one's messages, so the env server has already applied the no-op for it. Its
    /// rewards and done flags finish the previous action's transition and count towards
    /// the episodes, and its frames go on the stack, as in [`Learner::step`]. No action is
    /// stored: the next observation's rewards and done flags (those of the no-op) fold
    /// into that same transition, discounted by the steps it already spans (γ^k for the
    /// k-th extra env step), for the copies whose episode had not ended (so a transition
    /// spans the skipped steps, and its value bootstrap, discounted by γ^span, is the
    /// next acted state's), and count towards the episodes. `final_msg` is the message
    /// input of truncated copies' final observations, as in [`Learner::step`]. An update
    /// that falls due waits for the next step (lost if that step is the switch to
    /// evaluation, which discards the rollout).
    pub fn skip(&mut self, o: &Observed<'_>, final_msg: &[f32], train: bool) -> Result<()> {
        self.check_sizes(o, None, final_msg.len())?;
        // Only where a stored transition is (or was) waiting: never in evaluation nor in
        // the modes that store no rollout.
        let chain = train && matches!(self.chain, Chain::Awaiting | Chain::Folding);
        self.observe(o, final_msg, train);
        if chain {
            self.chain = Chain::Folding;
        }
        Ok(())
    }

    fn check_sizes(&self, o: &Observed<'_>, msg: Option<usize>, final_msg: usize) -> Result<()> {
        let b = self.spec.copies;
        let d = self.spec.obs_dim;
        let cut = o.truncated.iter().filter(|&&t| t).count();
        let want_msg = b * self.msg_in;
        if o.frame.len() != b * d
            || o.rewards.len() != b
            || o.dones.len() != b
            || o.truncated.len() != b
            || o.final_obs.len() != cut * d
            || msg.is_some_and(|m| m != want_msg)
            || final_msg != want_msg
        {
            return Err(Error::Config(format!(
                "step input sizes: frame {} (want {}), rewards {}, dones {}, truncated {} (want \
                 {b}), final_obs {} (want {}), msg {}, final msg {final_msg} (want {want_msg})",
                o.frame.len(),
                b * d,
                o.rewards.len(),
                o.dones.len(),
                o.truncated.len(),
                o.final_obs.len(),
                cut * d,
                msg.map_or("not given".into(), |m| m.to_string()),
            )));
        }
        Ok(())
    }

    /// The values of the final observations of the truncated copies: each one's frame
    /// pushed on the copy's stack (as the next observation would have been), with its
    /// message input, through the acting copy of the network. Per copy, 0 where not cut;
    /// `None` (and no allocation, the common lock-step) when no copy was cut.
    fn final_values(&mut self, o: &Observed<'_>, final_msg: &[f32]) -> Option<Vec<f32>> {
        if !o.truncated.contains(&true) || self.mode == CommMode::Random {
            return None;
        }
        let b = self.spec.copies;
        let d = self.spec.obs_dim;
        let f = self.cfg.base.frames;
        let cut: Vec<usize> = (0..b).filter(|&c| o.truncated[c]).collect();
        let mut out = vec![0.0; b];
        let m = cut.len();
        let mut stacks = vec![0.0f32; m * f * d];
        let mut msgs = vec![0.0f32; m * self.msg_in];
        for (j, &c) in cut.iter().enumerate() {
            let dst = &mut stacks[j * f * d..(j + 1) * f * d];
            dst[..(f - 1) * d].copy_from_slice(&self.frames[c * f * d + d..(c + 1) * f * d]);
            let last = &mut dst[(f - 1) * d..];
            o.final_obs.copy_to(j * d, last);
            if let Some(norm) = &self.obs_norm {
                norm.apply(last);
            }
            msgs[j * self.msg_in..(j + 1) * self.msg_in]
                .copy_from_slice(&final_msg[c * self.msg_in..(c + 1) * self.msg_in]);
        }
        let h = self.cfg.base.hidden;
        let (mut z, mut p, mut v) = (
            vec![0.0; m * h],
            vec![0.0; m * self.spec.actions],
            vec![0.0; m],
        );
        self.fast.forward(&stacks, &msgs, m, &mut z, &mut p, &mut v);
        for (j, &c) in cut.iter().enumerate() {
            out[c] = v[j];
        }
        Some(out)
    }

    /// Steps 1 and 2 of a lock-step: the rewards and done flags of the previous step, and
    /// the frame stack.
    fn observe(&mut self, o: &Observed<'_>, final_msg: &[f32], train: bool) {
        let b = self.spec.copies;
        let d = self.spec.obs_dim;
        let (rewards, dones) = (o.rewards, o.dones);
        // 1. Finish the previous transition.
        let first = self.chain == Chain::Fresh;
        if self.chain == Chain::Awaiting {
            let boot = self.final_values(o, final_msg);
            let n = self.rollout.actions.len();
            if o.missed {
                // The env applied the no-op, not what the policy chose.
                self.rollout.chosen[n - b..]
                    .iter_mut()
                    .for_each(|w| *w = 0.0);
            }
            let base = self.rollout.rewards.len();
            self.rollout.rewards.extend_from_slice(rewards);
            self.rollout.terminal.extend_from_slice(dones);
            match &boot {
                Some(v) => self.rollout.bootstrap.extend_from_slice(v),
                None => self.rollout.bootstrap.extend(std::iter::repeat_n(0.0, b)),
            }
            self.rollout.span.extend(std::iter::repeat_n(1, b));
            debug_assert_eq!(base + b, self.rollout.steps * b);
            for &r in rewards {
                self.reward_stats.push(r);
            }
            self.tally(rewards, dones, !o.cut);
        } else if self.chain == Chain::Folding && train {
            // The observation after a skipped one: these are the rewards and done flags of
            // the no-op the env applied, one more env step of the last transition.
            let boot = self.final_values(o, final_msg);
            let gamma = self.cfg.base.gamma;
            let n = self.rollout.rewards.len();
            if n >= b && self.rollout.terminal.len() == n {
                for c in 0..b {
                    let i = n - b + c;
                    if !self.rollout.terminal[i] {
                        let k = self.rollout.span[i];
                        self.rollout.rewards[i] += gamma.powi(k as i32) as f32 * rewards[c];
                        self.rollout.span[i] = k + 1;
                        self.rollout.terminal[i] = dones[c];
                        self.rollout.bootstrap[i] = boot.as_ref().map_or(0.0, |v| v[c]);
                        self.reward_stats.push(rewards[c]);
                    }
                }
            }
            self.tally(rewards, dones, !o.cut);
        } else {
            // No stored action waits for these rewards: the first observation, evaluation,
            // or a mode that stores no rollout.
            self.tally(rewards, dones, false);
        }
        // 2. Stack frames (a new episode repeats its first frame).
        let f = self.cfg.base.frames;
        o.frame.copy_to(0, &mut self.current);
        if let Some(norm) = &mut self.obs_norm {
            if train {
                norm.update(&self.current);
            }
            for cur in self.current.chunks_exact_mut(d) {
                norm.apply(cur);
            }
        }
        for (c, &done) in dones.iter().enumerate().take(b) {
            let stack = &mut self.frames[c * f * d..(c + 1) * f * d];
            let cur = &self.current[c * d..(c + 1) * d];
            if self.spec.may_lack_body {
                // A frame of an agent with a body always has its own cell's bit.
                self.bodiless[c] = o.frame.all_zero(c * d, (c + 1) * d);
            }
            if done || first {
                for k in 0..f {
                    stack[k * d..(k + 1) * d].copy_from_slice(cur);
                }
            } else {
                stack.copy_within(d.., 0);
                stack[(f - 1) * d..].copy_from_slice(cur);
            }
        }
        self.chain = Chain::Idle;
    }

    /// Episode returns and lengths: adds the step's rewards when `count`, and at a done
    /// flag records the episode (when `count`) and starts the copy's next one.
    fn tally(&mut self, rewards: &[f32], dones: &[bool], count: bool) {
        for c in 0..self.spec.copies {
            if count {
                self.ep_return[c] += rewards[c];
                self.ep_len[c] += 1;
            }
            if dones[c] {
                if count {
                    self.finished.push((self.ep_return[c], self.ep_len[c]));
                    self.episodes += 1;
                }
                self.ep_return[c] = 0.0;
                self.ep_len[c] = 0;
            }
        }
    }

    /// Picks the actions and the message of this step from the stacked frames and `msg`,
    /// with the plain-f32 copy of the network ([`ActNet`]).
    fn act(&mut self, msg: &[f32], train: bool) {
        let b = self.spec.copies;
        let a = self.spec.actions;
        if self.mode == CommMode::Random {
            for x in self.actions.iter_mut() {
                *x = self.rng.random_range(0..a) as u8;
            }
            return;
        }
        self.fast.forward(
            &self.frames,
            msg,
            b,
            &mut self.z,
            &mut self.probs,
            &mut self.values,
        );
        let (z, probs, values) = (&self.z, &self.probs, &self.values);
        let sample = train || self.cfg.base.eval_sample;
        for c in 0..b {
            let p = &probs[c * a..(c + 1) * a];
            let act = if sample {
                let mut u: f32 = self.rng.random();
                let mut pick = a - 1;
                for (i, &pi) in p.iter().enumerate() {
                    u -= pi;
                    if u <= 0.0 {
                        pick = i;
                        break;
                    }
                }
                pick
            } else {
                p.iter()
                    .enumerate()
                    .max_by(|x, y| x.1.total_cmp(y.1))
                    .map_or(0, |(i, _)| i)
            };
            self.actions[c] = act as u8;
            if train {
                self.rollout.actions.push(act as i64);
                self.rollout
                    .logprobs
                    .push((p[act].max(1e-12) as f64).ln() as f32);
                // No body in this copy (an open team's member between its arrival and the
                // copy's next episode start): whatever it picks does nothing, so it is no
                // sample of the policy.
                let chosen = if self.bodiless[c] { 0.0 } else { 1.0 };
                self.rollout.chosen.push(chosen);
                self.rollout.values.push(values[c]);
                self.rollout.action_counts[act] += 1;
                self.rollout.entropy_sum -= p
                    .iter()
                    .filter(|&&pi| pi > 0.0)
                    .map(|&pi| pi as f64 * (pi as f64).ln())
                    .sum::<f64>();
            }
        }
        // The message of this step.
        let h = self.cfg.base.hidden;
        match self.mode {
            CommMode::Cluster | CommMode::ClusterSpherical => {
                if let Some(cb) = &self.codebook {
                    cb.assign(z, &mut self.indices);
                }
            }
            CommMode::Centroid => {
                if let Some(cb) = self.codebook.as_ref().map(|pc| &pc.parts()[0]) {
                    cb.assign(z, &mut self.indices);
                    for c in 0..b {
                        let dst = &mut self.latent[c * h..(c + 1) * h];
                        match cb.nearest(&z[c * h..(c + 1) * h]) {
                            Some(i) => dst.copy_from_slice(cb.centre(i)),
                            // Before the first fit the centroid is the representation itself.
                            None => dst.copy_from_slice(&z[c * h..(c + 1) * h]),
                        }
                    }
                }
            }
            CommMode::Latent => self.latent.copy_from_slice(z),
            CommMode::None | CommMode::Random => {}
        }
        // Without a body in a copy there is nothing to talk about there: silence.
        if self.spec.may_lack_body {
            let m = self.indices.len() / b.max(1);
            for (c, _) in self.bodiless.iter().enumerate().filter(|x| *x.1) {
                self.indices[c * m..(c + 1) * m].fill(protocol::SILENCE);
            }
        }
        if train {
            self.rollout.obs.push_dense(&self.frames);
            self.rollout.msg.extend_from_slice(msg);
            self.rollout.indices.extend_from_slice(&self.indices);
            self.rollout.steps += 1;
            self.chain = Chain::Awaiting;
            self.global_step += b as u64;
        }
    }

    /// The indices the probe set maps to now (None without a fitted codebook), by the
    /// acting copy `fast`: call it while that holds the weights in question.
    fn probe_indices(
        fast: &mut ActNet,
        probe: Option<&SparseRows>,
        codebook: Option<&ProductCodebook>,
    ) -> Option<Vec<u8>> {
        let (probe, cb) = (probe?, codebook?);
        if !cb.is_ready() {
            return None;
        }
        let mut z = vec![0.0; probe.rows() * fast.shape().hidden as usize];
        fast.encode_sparse(probe, &mut z);
        let mut out = Vec::new();
        cb.assign(&z, &mut out);
        Some(out)
    }

    fn update(&mut self, next_obs: &Tensor, next_msg: Option<&Tensor>) -> Result<UpdateStats> {
        let start = Instant::now();
        let b = self.spec.copies;
        let t_steps = self.rollout.steps;
        let n = t_steps * b;
        let c = &self.cfg;
        // Bootstrap value → GAE in reverse.
        let next_values: Vec<f32> = tch::no_grad(|| {
            let z = self.net.encode_obs(next_obs);
            Vec::try_from(self.net.heads(&z, next_msg).1)
        })?;
        // Rewards rescaled for learning (`--reward-norm`); the reported returns stay raw.
        let gamma = c.base.gamma;
        let rewards: Vec<f32> = self
            .rollout
            .rewards
            .iter()
            .zip(&self.rollout.span)
            .map(|(&r, &k)| self.reward_stats.apply(c.reward_norm, r, k, gamma))
            .collect();
        let discount: Vec<f32> = self
            .rollout
            .span
            .iter()
            .map(|&k| gamma.powi(k as i32) as f32)
            .collect();
        let (adv, ret) = gae(
            Transitions {
                rewards: &rewards,
                values: &self.rollout.values,
                terminal: &self.rollout.terminal,
                bootstrap: &self.rollout.bootstrap,
                discount: &discount,
            },
            &next_values,
            b,
            c.base.gae_lambda as f32,
        );
        // Learning-rate annealing over the whole budget.
        let per_update = (c.num_steps * b) as u64;
        let num_updates = (self.spec.total_steps / per_update.max(1)).max(1);
        let frac = if c.base.anneal_lr {
            (1.0 - self.update as f64 / num_updates as f64).max(0.0)
        } else {
            1.0
        };
        let lr = c.learning_rate * frac.max(0.02);
        // Flatten.
        // On the update's device (`to_device` is a no-op on the CPU).
        let dev = self.device;
        // The forward and backward pass on the host where it covers the network; else
        // libtorch's, which wants the message inputs as one tensor.
        let host_pass = HostNet::covers(&self.net);
        let b_msg =
            (self.msg_in > 0 && !host_pass).then(|| matrix(&self.rollout.msg, n, self.msg_in, dev));
        // Only where some action was replaced by the no-op is there anything to mask.
        let any_missed = self.rollout.chosen.contains(&0.0);
        if self.probe.is_none() && self.codebook.is_some() {
            self.probe = Some(self.rollout.obs.head(c.base.churn_probe.max(1)));
        }
        // The acting copy still holds the weights before this update.
        let before =
            Self::probe_indices(&mut self.fast, self.probe.as_ref(), self.codebook.as_ref());
        let coefs = LossCoefs {
            clip_coef: c.base.clip_coef,
            clip_vloss: c.base.clip_vloss,
            ent_coef: c.ent_coef,
            vf_coef: c.base.vf_coef,
            norm_adv: c.base.norm_adv,
        };
        let mb_size = (n / c.base.num_minibatches).max(1);
        let actions = self.spec.actions;
        let mut clipfracs = Vec::new();
        let mut last: Option<HostLosses> = None;
        let mut order: Vec<i64> = (0..n as i64).collect();
        // The minibatch's rows of the rollout, and the loss's gradients, on the host.
        let mut mbuf = MinibatchBuf::default();
        'epochs: for _ in 0..c.base.update_epochs {
            for i in (1..n).rev() {
                order.swap(i, self.rng.random_range(0..=i));
            }
            for mb in order.chunks(mb_size) {
                mbuf.gather(&self.rollout, &adv, &ret, mb, actions, any_missed);
                mbuf.logits.resize(mb.len() * actions, 0.0);
                mbuf.new_value.resize(mb.len(), 0.0);
                // The forward pass: on the host where it covers the network (the CPU, the
                // paper's message encoder), else libtorch's with φ_o's first layer as a
                // sum of the weight rows of the non-zero cells.
                let pass = if host_pass {
                    let rows = self.rollout.obs.check_rows(mb)?;
                    mbuf.msg.clear();
                    for &r in &rows {
                        mbuf.msg.extend_from_slice(
                            &self.rollout.msg[r * self.msg_in..(r + 1) * self.msg_in],
                        );
                    }
                    let mut host = HostNet::of(&self.net)?;
                    host.forward(
                        &self.rollout.obs,
                        &rows,
                        &mbuf.msg,
                        &mut mbuf.logits,
                        &mut mbuf.new_value,
                    )?;
                    Pass::Host(Box::new(host))
                } else {
                    let enc = self.net.encode_obs_sparse(&self.rollout.obs, mb)?;
                    let mb_msg = b_msg
                        .as_ref()
                        .map(|m| m.index_select(0, &Tensor::from_slice(mb).to_device(dev)));
                    let (logits, new_value) = self.net.heads(&enc.z, mb_msg.as_ref());
                    logits.f_copy_data(&mut mbuf.logits, mb.len() * actions)?;
                    new_value.f_copy_data(&mut mbuf.new_value, mb.len())?;
                    Pass::Torch(enc, logits, new_value)
                };
                let l = host_losses(
                    &HostMinibatch {
                        logits: &mbuf.logits,
                        actions,
                        action: &mbuf.action,
                        old_logprob: &mbuf.old_logprob,
                        advantages: &mbuf.advantages,
                        new_value: &mbuf.new_value,
                        old_value: &mbuf.old_value,
                        returns: &mbuf.returns,
                        chosen: any_missed.then_some(mbuf.chosen.as_slice()),
                    },
                    coefs,
                    &mut mbuf.d_logits,
                    &mut mbuf.d_value,
                );
                self.opt.zero_grad();
                match pass {
                    Pass::Host(host) => host.backward(
                        &self.net,
                        &self.rollout.obs,
                        &mbuf.msg,
                        &mbuf.d_logits,
                        &mbuf.d_value,
                    )?,
                    Pass::Torch(enc, logits, new_value) => {
                        // Backpropagate the host's gradients: ∂/∂θ Σ logits ∘ G + Σ values ∘ g.
                        let g_logits = Tensor::from_slice(&mbuf.d_logits)
                            .view([mb.len() as i64, actions as i64])
                            .to_device(dev);
                        let g_value = Tensor::from_slice(&mbuf.d_value).to_device(dev);
                        let seed = (&logits * g_logits).sum(tch::Kind::Float)
                            + (&new_value * g_value).sum(tch::Kind::Float);
                        self.net.backward_sparse(&seed, &enc)?;
                    }
                }
                self.opt.clip_grad_norm(c.base.max_grad_norm);
                self.opt.step(lr);
                clipfracs.push(l.clipfrac);
                let kl = l.approx_kl;
                last = Some(l);
                if c.base.target_kl.is_some_and(|t| kl > t) {
                    break 'epochs;
                }
            }
        }
        let l = last.ok_or_else(|| Error::Config("empty rollout".into()))?;
        // The acting copy takes the new weights (the codebook refit below uses it too).
        self.refresh_fast()?;
        let ev = explained_variance(&self.rollout.values, &ret);
        // Refit the codebook with this rollout's representations (by the updated encoder).
        let (usage, msg_entropy) = match &self.codebook {
            Some(cb) => (
                cb.used(&self.rollout.indices) as f64,
                cb.usage_entropy(&self.rollout.indices),
            ),
            None => (f64::NAN, f64::NAN),
        };
        if self.codebook.is_some() {
            // By the updated weights, through the acting copy (sparse inputs: several times
            // cheaper than libtorch's dense pass over the whole rollout).
            let mut z = vec![0.0; n * self.cfg.base.hidden];
            self.fast.encode_sparse(&self.rollout.obs, &mut z);
            if let Some(cb) = self.codebook.as_mut() {
                cb.update(&z, &mut self.rng);
            }
        }
        let after =
            Self::probe_indices(&mut self.fast, self.probe.as_ref(), self.codebook.as_ref());
        let index_churn = match (&before, &after) {
            (Some(x), Some(y)) => churn(x, y),
            _ => f64::NAN,
        };
        self.update += 1;
        let (ret_mean, len_mean) = if self.finished.is_empty() {
            (f64::NAN, f64::NAN)
        } else {
            let k = self.finished.len() as f64;
            (
                self.finished.iter().map(|x| x.0 as f64).sum::<f64>() / k,
                self.finished.iter().map(|x| x.1 as f64).sum::<f64>() / k,
            )
        };
        self.finished.clear();
        let picked = self.rollout.action_counts.iter().sum::<u64>().max(1) as f64;
        let action_share = self
            .rollout
            .action_counts
            .iter()
            .map(|&k| k as f64 / picked)
            .collect();
        let policy_entropy = self.rollout.entropy_sum / n.max(1) as f64;
        self.rollout.clear();
        Ok(UpdateStats {
            policy_entropy,
            action_share,
            reward_mean: self.reward_stats.mean,
            reward_std: self.reward_stats.std(),
            update: self.update,
            global_step: self.global_step,
            episodes: self.episodes,
            episodic_return: ret_mean,
            episodic_length: len_mean,
            learning_rate: lr,
            value_loss: l.v_loss,
            policy_loss: l.pg_loss,
            entropy: l.entropy,
            old_approx_kl: l.old_approx_kl,
            approx_kl: l.approx_kl,
            clipfrac: clipfracs.iter().sum::<f64>() / clipfracs.len().max(1) as f64,
            explained_variance: ev,
            index_churn,
            codebook_usage: usage,
            message_entropy: msg_entropy,
            codebook_reseeds: self.codebook.as_ref().map_or(0.0, |c| c.reseeds() as f64),
            update_ms: start.elapsed().as_secs_f64() * 1e3,
        })
    }

    /// Everything a checkpoint holds: named tensors (parameters, Adam moments, probe set)
    /// and the state.
    pub fn snapshot(&self) -> (Vec<(String, Tensor)>, LearnerState) {
        let mut tensors: Vec<(String, Tensor)> = self
            .vs
            .variables()
            .into_iter()
            .map(|(k, v)| (format!("param/{k}"), v.detach()))
            .collect();
        tensors.extend(self.opt.state());
        if let Some(p) = &self.probe {
            let dense =
                Tensor::from_slice(&p.to_dense()).view([p.rows() as i64, self.obs_in as i64]);
            tensors.push(("probe".into(), dense));
        }
        // Checkpoints hold CPU tensors whatever the device (a no-op on the CPU).
        for (_, t) in tensors.iter_mut() {
            *t = t.to_device(Device::Cpu);
        }
        tensors.sort_by(|a, b| a.0.cmp(&b.0));
        let state = LearnerState {
            update: self.update,
            global_step: self.global_step,
            episodes: self.episodes,
            adam_t: self.opt.t,
            rng: self.rng.clone(),
            codebook: self.codebook.as_ref().map(|pc| pc.parts()[0].clone()),
            more_codebooks: self
                .codebook
                .as_ref()
                .map_or_else(Vec::new, |pc| pc.parts()[1..].to_vec()),
            reward_stats: self.reward_stats.clone(),
            obs_norm: self.obs_norm.clone(),
        };
        (tensors, state)
    }

    /// Restores a snapshot taken by [`Learner::snapshot`] of a learner of the same shape.
    pub fn restore(&mut self, tensors: &[(String, Tensor)], state: LearnerState) -> Result<()> {
        let vars = self.vs.variables();
        for (name, var) in &vars {
            let key = format!("param/{name}");
            let (_, t) = tensors
                .iter()
                .find(|(n, _)| *n == key)
                .ok_or_else(|| Error::Checkpoint(format!("missing tensor {key}")))?;
            if t.size() != var.size() {
                return Err(Error::Checkpoint(format!(
                    "{key}: shape {:?}, this agent needs {:?} (different env, comm mode or flags?)",
                    t.size(),
                    var.size()
                )));
            }
            let mut v = var.shallow_clone();
            tch::no_grad(|| v.copy_(t));
        }
        self.opt.load_state(tensors).map_err(Error::Checkpoint)?;
        self.opt.t = state.adam_t;
        self.probe = match tensors.iter().find(|(n, _)| n == "probe") {
            Some((_, t)) => {
                if t.dim() != 2 || t.size()[1] != self.obs_in as i64 {
                    return Err(Error::Checkpoint(format!(
                        "probe: shape {:?}, this agent needs [_, {}]",
                        t.size(),
                        self.obs_in
                    )));
                }
                let dense = Vec::<f32>::try_from(
                    t.to_device(Device::Cpu)
                        .to_kind(tch::Kind::Float)
                        .flatten(0, -1),
                )?;
                Some(SparseRows::from_dense(&dense, self.obs_in)?)
            }
            None => None,
        };
        if let (Some(pc), Some(first)) = (&self.codebook, state.codebook) {
            let mut parts = vec![first];
            parts.extend(state.more_codebooks);
            let cb = &pc.parts()[0];
            let saved = &parts[0];
            if cb.k != saved.k || cb.dim != saved.dim || parts.len() != pc.m() {
                return Err(Error::Checkpoint(format!(
                    "codebook K={} dim={} M={} in the checkpoint, this agent needs K={} dim={} \
                     M={} (--k, --hidden, --msg-indices)",
                    saved.k,
                    saved.dim,
                    parts.len(),
                    cb.k,
                    cb.dim,
                    pc.m()
                )));
            }
            // The saved codebook replaces this one, settings and all: flags that differ
            // would be ignored without a word.
            let differ = cb.setting_differences(saved);
            if !differ.is_empty() {
                return Err(Error::CodebookSettings(differ));
            }
            self.codebook = Some(ProductCodebook::from_parts(parts).ok_or_else(|| {
                Error::Checkpoint("the checkpoint's codebooks differ in K or length".into())
            })?);
        }
        self.update = state.update;
        self.global_step = state.global_step;
        self.episodes = state.episodes;
        self.rng = state.rng;
        self.reward_stats = state.reward_stats;
        match (&self.obs_norm, state.obs_norm) {
            (None, None) => {}
            (Some(mine), Some(saved)) if saved.mean.len() == mine.mean.len() => {
                self.obs_norm = Some(saved)
            }
            (mine, saved) => {
                return Err(Error::Checkpoint(format!(
                    "the checkpoint was trained {} --obs-norm{}, this agent runs {} it",
                    if saved.is_some() { "with" } else { "without" },
                    if saved.is_some() && mine.is_some() {
                        " of another observation length"
                    } else {
                        ""
                    },
                    if mine.is_some() { "with" } else { "without" },
                )))
            }
        }
        self.rollout.clear();
        self.chain = Chain::Fresh;
        self.refresh_fast()
    }

    /// Starts from a teammate's snapshot (`--init-from`): its weights, Adam moments, probe
    /// set and codebooks, with this learner's own counters, randomness and reward
    /// statistics (a newcomer has done no update of its own, and must not draw the same
    /// actions as the teammate it copies).
    pub fn adopt(&mut self, tensors: &[(String, Tensor)], state: LearnerState) -> Result<()> {
        let (rng, reward_stats) = (self.rng.clone(), self.reward_stats.clone());
        self.restore(tensors, state)?;
        (self.update, self.global_step, self.episodes) = (0, 0, 0);
        (self.rng, self.reward_stats) = (rng, reward_stats);
        Ok(())
    }

    /// Number of parameters (for logs).
    pub fn parameter_count(&self) -> i64 {
        self.vs.variables().values().map(|t| t.numel() as i64).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::AgentConfig;

    fn learner(noop: u8) -> Learner {
        let cfg = AgentConfig {
            comm: CommMode::None,
            ..AgentConfig::default()
        };
        learner_with(cfg, noop, 1)
    }

    /// A learner of agent 0 of 2, with 3 copies of 4 cells and 5 actions.
    fn learner_with(cfg: AgentConfig, noop: u8, seed: u64) -> Learner {
        Learner::new(cfg.resolve("closedrooms", 2).unwrap(), spec(noop, seed)).unwrap()
    }

    /// Agent 0 of 2, 3 copies of 4 cells, 5 actions.
    fn spec(noop: u8, seed: u64) -> LearnerSpec {
        LearnerSpec {
            agent: 0,
            agents: 2,
            copies: 3,
            obs_dim: 4,
            actions: 5,
            noop,
            total_steps: 1000,
            seed,
            may_lack_body: false,
        }
    }

    /// An observation of 3 copies with no truncated episode.
    fn seen<'a>(
        frame: &'a [u8],
        rewards: &'a [f32],
        dones: &'a [bool],
        missed: bool,
    ) -> Observed<'a> {
        Observed {
            frame: Frames::Cells(frame),
            rewards,
            dones,
            truncated: &[false; 3],
            final_obs: Frames::Cells(&[]),
            missed,
            cut: false,
        }
    }

    /// A training step of `l` (3 copies, no message encoder) with nothing truncated.
    fn plain_step(l: &mut Learner, frame: &[u8], rewards: &[f32], dones: &[bool], missed: bool) {
        let none = vec![0.0; 3 * l.msg_in()];
        l.step(&seen(frame, rewards, dones, missed), &none, &none, true)
            .unwrap();
    }

    /// `steps` training steps of made-up frames and messages (3 copies of 4 cells);
    /// returns the last message input.
    fn drive(l: &mut Learner, steps: u8) -> Vec<f32> {
        let mut msg = vec![0.0f32; 3 * l.msg_in()];
        for t in 0..steps {
            let frame: Vec<u8> = (0..12).map(|i| (i + t) % 3).collect();
            for (i, m) in msg.iter_mut().enumerate() {
                *m = (i + t as usize).is_multiple_of(9) as u8 as f32;
            }
            let o = seen(&frame, &[1.0, 0.0, -1.0], &[false; 3], false);
            l.step(&o, &msg, &msg, true).unwrap();
        }
        msg
    }

    /// `--msg-indices 2`: two indices per copy from two codebooks over the halves of z,
    /// both saved and restored; a one-index checkpoint keeps its old form.
    #[test]
    fn two_part_messages_are_sent_and_their_codebooks_checkpointed() {
        let pq = |m| AgentConfig {
            comm: CommMode::Cluster,
            msg_indices: m,
            num_steps: Some(8),
            ..AgentConfig::default()
        };
        let mut l = learner_with(pq(2), 0, 1);
        assert_eq!(
            l.msg_in(),
            2 * 9,
            "one sender, two one-hots over K = 8 and silence"
        );
        drive(&mut l, 10);
        let pc = l.codebooks().unwrap();
        assert_eq!((pc.m(), pc.k(), pc.dim()), (2, 8, 32));
        assert!(pc.is_ready(), "fitted at the first update");
        assert!(l.codebook().is_none(), "no single codebook to share");
        assert_eq!(l.indices().len(), 3 * 2);
        assert!(l.indices().iter().all(|&i| i < 8));
        let (tensors, state) = l.snapshot();
        assert_eq!(state.more_codebooks.len(), 1);
        let json = serde_json::to_string(&state).unwrap();
        let back: LearnerState = serde_json::from_str(&json).unwrap();
        let mut again = learner_with(pq(2), 0, 5);
        again.restore(&tensors, back).unwrap();
        assert_eq!(again.codebooks(), l.codebooks());
        let mut single = learner_with(pq(1), 0, 1);
        assert!(
            single.restore(&tensors, state).is_err(),
            "M = 1 cannot take M = 2"
        );
        drive(&mut single, 10);
        let json = serde_json::to_string(&single.snapshot().1).unwrap();
        assert!(
            !json.contains("more_codebooks"),
            "the paper's checkpoint form is unchanged"
        );
    }

    /// With `--msg-encoder set` the network does not depend on the team size: a
    /// checkpoint of agent 0 of 3 restores into agent 0 of 2 and of 4, which then act.
    #[test]
    fn a_set_encoder_checkpoint_fits_a_team_one_smaller_or_larger() {
        for comm in [CommMode::Cluster, CommMode::Latent] {
            let cfg = AgentConfig {
                comm,
                msg_encoder: crate::config::MsgEncoder::Set,
                num_steps: Some(8),
                ..AgentConfig::default()
            };
            let team = |agents: usize| {
                let spec = LearnerSpec {
                    agents,
                    ..spec(0, 1)
                };
                Learner::new(cfg.resolve("closedrooms", agents).unwrap(), spec).unwrap()
            };
            let mut three = team(3);
            drive(&mut three, 10);
            let (tensors, state) = three.snapshot();
            for agents in [2, 4] {
                let mut other = team(agents);
                assert_eq!(other.msg_in(), three.msg_in() / 2 * (agents - 1));
                other.restore(&tensors, state.clone()).unwrap_or_else(|e| {
                    panic!("{comm}: a checkpoint of 3 agents restores into {agents}: {e}")
                });
                drive(&mut other, 3);
                assert_eq!(other.actions().len(), 3);
            }
        }
        // The paper's concatenation is made for one team size.
        let concat = |agents: usize| {
            let cfg = AgentConfig {
                comm: CommMode::Cluster,
                ..AgentConfig::default()
            };
            let spec = LearnerSpec {
                agents,
                ..spec(0, 1)
            };
            Learner::new(cfg.resolve("closedrooms", agents).unwrap(), spec).unwrap()
        };
        let (tensors, state) = concat(3).snapshot();
        assert!(concat(4).restore(&tensors, state).is_err());
    }

    /// A resumed codebook keeps its own update settings: `--kmeans-*` flags that differ
    /// are refused, each named with both values, instead of being ignored.
    #[test]
    fn resuming_with_other_kmeans_flags_is_refused() {
        let cluster = |batch, decay, reseed| AgentConfig {
            comm: CommMode::Cluster,
            kmeans_batch: batch,
            kmeans_decay: decay,
            kmeans_reseed: reseed,
            ..AgentConfig::default()
        };
        let saved = learner_with(cluster(256, 1.0, false), 0, 1);
        let (tensors, state) = saved.snapshot();
        let mut same = learner_with(cluster(256, 1.0, false), 0, 2);
        same.restore(&tensors, state.clone())
            .expect("the same flags resume");
        let mut other = learner_with(cluster(64, 0.5, true), 0, 2);
        let err = other.restore(&tensors, state.clone()).unwrap_err();
        assert!(
            matches!(err, Error::CodebookSettings(ref d) if d.len() == 3),
            "{err}"
        );
        let msg = err.to_string();
        for part in [
            "--kmeans-batch 64, checkpoint 256",
            "--kmeans-decay 0.5, checkpoint 1",
            "--kmeans-reseed on, checkpoint off",
            "give the checkpoint's values (--kmeans-batch 256, --kmeans-decay 1, no --kmeans-reseed)",
            "no --resume",
        ] {
            assert!(msg.contains(part), "{part:?} missing: {msg}");
        }
        let mut one = learner_with(cluster(256, 1.0, true), 0, 2);
        let msg = one.restore(&tensors, state).unwrap_err().to_string();
        assert!(
            msg.contains("(--kmeans-reseed on, checkpoint off)"),
            "{msg}"
        );
        assert!(!msg.contains("--kmeans-batch"), "{msg}");
    }

    /// A copy whose frame is all zeros is one where this agent has no body (an open
    /// team's newcomer): left out of the policy loss, and silent there.
    #[test]
    fn a_copy_without_a_body_is_no_sample_and_stays_silent() {
        let cfg = AgentConfig {
            comm: CommMode::Cluster,
            num_steps: Some(4),
            ..AgentConfig::default()
        };
        let make = |may_lack_body| {
            let spec = LearnerSpec {
                may_lack_body,
                ..spec(0, 1)
            };
            let mut l = Learner::new(cfg.resolve("closedrooms", 2).unwrap(), spec).unwrap();
            drive(&mut l, 5);
            l
        };
        // Where the environment gives every agent a body always, zeros are a frame like
        // any other.
        let mut fixed = make(false);
        let mut zeros = [1u8; 12];
        zeros[4..8].fill(0);
        let none = vec![0.0f32; 3 * fixed.msg_in()];
        fixed
            .step(
                &seen(&zeros, &[0.0; 3], &[false; 3], false),
                &none,
                &none,
                true,
            )
            .unwrap();
        let n = fixed.rollout.chosen.len();
        assert_eq!(&fixed.rollout.chosen[n - 3..], &[1.0; 3]);
        assert!(fixed.indices()[1] < 8);
        let mut l = make(true);
        assert!(
            l.codebook().is_some_and(|c| c.is_ready()),
            "fitted at the update"
        );
        // Copy 1 has no body.
        let mut frame = [1u8; 12];
        frame[4..8].fill(0);
        let msg = vec![0.0f32; 3 * l.msg_in()];
        let o = seen(&frame, &[0.0; 3], &[false; 3], false);
        l.step(&o, &msg, &msg, true).unwrap();
        let n = l.rollout.chosen.len();
        assert_eq!(&l.rollout.chosen[n - 3..], &[1.0, 0.0, 1.0]);
        let sent = l.indices();
        assert_eq!(sent[1], protocol::SILENCE);
        assert!(sent[0] < 8 && sent[2] < 8, "{sent:?}");
    }

    /// `--init-from`: a newcomer takes a teammate's weights and codebook but keeps its own
    /// counters and randomness.
    #[test]
    fn a_newcomer_adopts_a_teammates_weights_and_keeps_its_own_counters() {
        let cfg = || AgentConfig {
            comm: CommMode::Cluster,
            num_steps: Some(4),
            ..AgentConfig::default()
        };
        let mut mate = learner_with(cfg(), 0, 1);
        drive(&mut mate, 9);
        assert_eq!(mate.updates(), 2);
        let (tensors, state) = mate.snapshot();
        let mut new = learner_with(cfg(), 0, 2);
        let rng_before = new.rng.clone();
        new.adopt(&tensors, state.clone()).unwrap();
        assert_eq!((new.updates(), new.global_step(), new.episodes), (0, 0, 0));
        assert_eq!(new.rng, rng_before, "its own randomness");
        assert_eq!(new.codebook(), mate.codebook(), "the teammate's codebook");
        let (mine, _) = new.snapshot();
        for ((a, x), (b, y)) in mine.iter().zip(&tensors) {
            assert_eq!(a, b);
            assert!(x.equal(y), "{a} is the teammate's");
        }
    }

    #[test]
    fn a_missed_step_is_left_out_of_the_policy_loss() {
        let mut l = learner(2);
        let frame = [1u8; 12];
        plain_step(&mut l, &frame, &[0.0; 3], &[true; 3], false);
        let sampled = l.rollout.actions.clone();
        assert_eq!(l.rollout.chosen, [1.0; 3]);
        // The next observation says those actions missed the deadline: the env applied
        // the no-op, which the policy did not choose.
        plain_step(&mut l, &frame, &[0.1; 3], &[false; 3], true);
        assert_eq!(&l.rollout.chosen[..3], &[0.0; 3]);
        assert_eq!(
            &l.rollout.actions[..3],
            &sampled[..],
            "what was sampled stays"
        );
        // A step that did not miss stays in.
        plain_step(&mut l, &frame, &[0.1; 3], &[false; 3], false);
        assert_eq!(&l.rollout.chosen[3..6], &[1.0; 3]);
    }

    #[test]
    fn a_skipped_observation_finishes_the_transition_and_keeps_its_episodes() {
        let mut l = learner(2);
        let gamma = l.cfg.base.gamma as f32;
        let frame = [1u8; 12];
        let none: [f32; 0] = [];
        // Step 0 acts: a transition waits for its rewards.
        plain_step(&mut l, &frame, &[0.0; 3], &[false; 3], false);
        let acted = l.rollout.actions.clone();
        // Step 1 is skipped for a newer one: its rewards finish step 0's transition, and
        // copy 0's episode ended there.
        l.skip(
            &seen(&frame, &[1.0, 2.0, 3.0], &[true, false, false], false),
            &none,
            true,
        )
        .unwrap();
        assert_eq!(l.rollout.rewards, [1.0, 2.0, 3.0]);
        assert_eq!(l.rollout.terminal, [true, false, false]);
        assert_eq!(l.rollout.span, [1, 1, 1]);
        assert_eq!(l.finished, [(1.0, 1)]);
        // Step 2's rewards and done flags are those of the no-op the env applied at step
        // 1: they fold into step 0's transition where its episode had not ended (copy 1's
        // ends on the no-op, so its transition is terminal), and count in the episodes;
        // the missed flag is about step 1, not step 0's action.
        plain_step(
            &mut l,
            &frame,
            &[10.0, 20.0, 30.0],
            &[false, true, false],
            true,
        );
        assert_eq!(
            l.rollout.rewards,
            [1.0, 2.0 + gamma * 20.0, 3.0 + gamma * 30.0]
        );
        assert_eq!(l.rollout.terminal, [true, true, false]);
        assert_eq!(l.rollout.span, [1, 2, 2]);
        assert_eq!(l.rollout.chosen, [1.0; 6], "step 0's actions were applied");
        assert_eq!(l.rollout.actions.len(), 6, "the actions of steps 0 and 2");
        assert_eq!(&l.rollout.actions[..3], &acted[..]);
        assert_eq!(l.finished, [(1.0, 1), (22.0, 2)]);
        assert_eq!(l.episodes, 2);
        // Step 3 finishes step 2's transition as usual.
        plain_step(&mut l, &frame, &[0.5; 3], &[false; 3], false);
        assert_eq!(&l.rollout.rewards[3..], &[0.5; 3]);
        assert_eq!((l.ep_return[2], l.ep_len[2]), (33.5, 3));
        assert_eq!((l.ep_return[0], l.ep_len[0]), (10.5, 2));
        // Wrong sizes are refused, as by step.
        assert!(l
            .skip(
                &seen(&frame[..4], &[0.0; 3], &[false; 3], false),
                &none,
                true
            )
            .is_err());
    }

    #[test]
    fn each_skipped_step_is_discounted_by_its_real_delay() {
        let mut l = learner(2);
        let g = l.cfg.base.gamma as f32;
        let frame = [1u8; 12];
        let none: [f32; 0] = [];
        plain_step(&mut l, &frame, &[0.0; 3], &[false; 3], false);
        // Two observations in a row are skipped: the transition of step 0 spans steps 0,
        // 1 and 2 (two no-ops), and the rewards of the k-th extra step weigh γ^k.
        l.skip(&seen(&frame, &[1.0; 3], &[false; 3], false), &none, true)
            .unwrap();
        l.skip(&seen(&frame, &[2.0; 3], &[false; 3], false), &none, true)
            .unwrap();
        plain_step(&mut l, &frame, &[4.0; 3], &[false; 3], false);
        let want = 1.0 + g * 2.0 + g * g * 4.0;
        for &r in &l.rollout.rewards {
            assert!((r - want).abs() < 1e-6, "{:?} vs {want}", l.rollout.rewards);
        }
        assert_eq!(l.rollout.span, [3, 3, 3]);
    }

    #[test]
    fn a_truncated_episode_bootstraps_from_its_real_final_observation() {
        let mut l = learner(2);
        let frame0: Vec<u8> = (0..12).map(|i| (i % 2) as u8).collect();
        plain_step(&mut l, &frame0, &[0.0; 3], &[false; 3], false);
        let stack0 = l.frames.clone();
        // Copy 1 was cut by the step limit: its final frame is [1, 1, 0, 0]; copy 2
        // terminated (no bootstrap); copy 0 goes on.
        let final_obs = [1u8, 1, 0, 0];
        let next = [0u8; 12];
        let o = Observed {
            frame: Frames::Cells(&next),
            rewards: &[0.5; 3],
            dones: &[false, true, true],
            truncated: &[false, true, false],
            final_obs: Frames::Cells(&final_obs),
            missed: false,
            cut: false,
        };
        l.step(&o, &[], &[], true).unwrap();
        // By hand: copy 1's stack before the reset, shifted by one frame, then the final
        // frame; its value through the acting copy.
        let (f, d) = (l.cfg.base.frames, 4);
        let mut stack: Vec<f32> = stack0[d * f + d..2 * d * f].to_vec();
        stack.extend(final_obs.iter().map(|&x| x as f32));
        let (mut z, mut p, mut v) = (vec![0.0; 32], vec![0.0; 5], vec![0.0; 1]);
        l.fast.forward(&stack, &[], 1, &mut z, &mut p, &mut v);
        assert_eq!(l.rollout.bootstrap, [0.0, v[0], 0.0]);
        assert!(v[0] != 0.0);
        assert_eq!(l.rollout.terminal, [false, true, true]);
        // The final frame must be one per truncated copy.
        let bad = Observed {
            final_obs: Frames::Cells(&[]),
            ..o
        };
        assert!(l.step(&bad, &[], &[], true).is_err());
    }

    #[test]
    fn reward_statistics_by_hand() {
        let mut st = RewardStats::default();
        for x in [1.0, 2.0, 3.0, 6.0] {
            st.push(x);
        }
        // Mean 3, sample variance (4 + 1 + 0 + 9) / 3 = 14/3.
        assert!((st.mean - 3.0).abs() < 1e-12);
        let sd = (14.0f64 / 3.0).sqrt();
        assert!((st.std() - sd).abs() < 1e-12);
        assert_eq!(st.apply(RewardNorm::None, 5.0, 1, 0.5), 5.0);
        assert!((st.apply(RewardNorm::Scale, 5.0, 1, 0.5) as f64 - 5.0 / sd).abs() < 1e-6);
        assert!((st.apply(RewardNorm::Standardise, 5.0, 1, 0.5) as f64 - 2.0 / sd).abs() < 1e-6);
        // Over two env steps at γ = 0.5 the mean is taken off each: 5 − 3·(1 + 0.5).
        assert!((st.apply(RewardNorm::Standardise, 5.0, 2, 0.5) as f64 - 0.5 / sd).abs() < 1e-6);
        // A constant stream divides by a small floor, not by zero.
        let mut c = RewardStats::default();
        c.push(1.0);
        c.push(1.0);
        assert!(c.apply(RewardNorm::Scale, 1.0, 1, 0.9).is_finite());
    }

    #[test]
    fn an_update_reports_the_policy_entropy_and_the_share_of_each_action() {
        let cfg = AgentConfig {
            comm: CommMode::None,
            num_steps: Some(4),
            ..AgentConfig::default()
        };
        let mut l = learner_with(cfg, 0, 3);
        let mut stats = None;
        for t in 0..5 {
            let frame: Vec<u8> = (0..12).map(|i| (i + t) % 2).collect();
            let o = seen(&frame, &[1.0; 3], &[false; 3], false);
            stats = l.step(&o, &[], &[], true).unwrap().or(stats);
        }
        let s = stats.expect("an update after 4 steps");
        assert_eq!(s.action_share.len(), 5);
        assert!((s.action_share.iter().sum::<f64>() - 1.0).abs() < 1e-9);
        // A fresh policy is close to uniform over 5 actions: entropy near ln 5.
        assert!(
            (s.policy_entropy - 5f64.ln()).abs() < 0.05,
            "{}",
            s.policy_entropy
        );
        let names: Vec<String> = s.named().into_iter().map(|(k, _)| k).collect();
        assert_eq!(names, UpdateStats::columns(5));
        assert!(names.contains(&"policy/action_share_4".to_string()));
        assert!(names.contains(&"policy/entropy".to_string()));
    }

    #[test]
    fn a_mode_without_a_rollout_counts_no_episodes_even_after_a_skip() {
        let cfg = AgentConfig {
            comm: CommMode::Random,
            ..AgentConfig::default()
        };
        let mut l = learner_with(cfg, 2, 1);
        let frame = [1u8; 12];
        for done in [false, true, false] {
            plain_step(&mut l, &frame, &[1.0; 3], &[done; 3], false);
        }
        l.skip(&seen(&frame, &[1.0; 3], &[true; 3], false), &[], true)
            .unwrap();
        plain_step(&mut l, &frame, &[1.0; 3], &[true; 3], false);
        assert!(l.finished.is_empty() && l.episodes == 0);
        assert!(l.rollout.rewards.is_empty());
    }

    #[test]
    fn the_acting_copy_follows_the_network_through_updates() {
        let cfg = AgentConfig {
            comm: CommMode::Cluster,
            num_steps: Some(4),
            ..AgentConfig::default()
        };
        let mut l = learner_with(cfg, 0, 5);
        let msg_in = l.msg_in();
        let before = l.fast.clone();
        let msg = drive(&mut l, 9);
        assert_eq!(l.updates(), 2);
        // The learned weights moved, and the acting copy moved with them.
        let (mut z0, mut p0, mut v0) = (vec![0.0; 3 * 32], vec![0.0; 15], vec![0.0; 3]);
        let mut stale = before;
        stale.forward(&l.frames, &msg, 3, &mut z0, &mut p0, &mut v0);
        let obs = Tensor::from_slice(&l.frames).view([3, l.obs_in as i64]);
        let m = Tensor::from_slice(&msg).view([3, msg_in as i64]);
        let want: Vec<f32> = tch::no_grad(|| {
            let z = l.net.encode_obs(&obs);
            Vec::try_from(l.net.heads(&z, Some(&m)).1).unwrap()
        });
        let (mut z, mut p, mut v) = (vec![0.0; 3 * 32], vec![0.0; 15], vec![0.0; 3]);
        l.fast.forward(&l.frames, &msg, 3, &mut z, &mut p, &mut v);
        for (fast, torch) in v.iter().zip(&want) {
            assert!((fast - torch).abs() < 1e-5, "{v:?} vs {want:?}");
        }
        assert!(
            v0.iter().zip(&want).any(|(a, b)| (a - b).abs() > 1e-4),
            "the updates changed nothing: {v0:?} vs {want:?}"
        );
    }

    /// The rollout and the probe set hold the stacked frames by their non-zero cells,
    /// values other than 1 included (the test frames have 2s), and a checkpoint carries
    /// the probe set as the dense rows it always held.
    #[test]
    fn the_rollout_and_the_probe_keep_the_frames_by_their_non_zero_cells() {
        let cfg = AgentConfig {
            comm: CommMode::Cluster,
            num_steps: Some(4),
            ..AgentConfig::default()
        };
        let mut l = learner_with(cfg.clone(), 0, 5);
        let msg = vec![0.0f32; 3 * l.msg_in()];
        let mut stacked = Vec::new();
        for t in 0..3u8 {
            let frame: Vec<u8> = (0..12).map(|i| (i + t) % 3).collect();
            let o = seen(&frame, &[0.0; 3], &[false; 3], false);
            l.step(&o, &msg, &msg, true).unwrap();
            stacked.extend_from_slice(&l.frames);
        }
        assert_eq!(l.rollout.obs.to_dense(), stacked);
        assert!(!l.rollout.obs.is_binary());
        drive(&mut l, 6);
        assert_eq!(l.updates(), 2);
        let probe = l.probe.as_ref().map(|p| p.to_dense()).unwrap();
        assert_eq!(probe.len(), 4 * 3 * l.obs_in);
        let (mut tensors, state) = l.snapshot();
        let mut r = learner_with(cfg, 0, 6);
        r.restore(&tensors, state.clone()).unwrap();
        assert_eq!(r.probe.as_ref().map(|p| p.to_dense()), Some(probe));
        for (name, t) in tensors.iter_mut() {
            if name == "probe" {
                *t = Tensor::zeros([2, l.obs_in as i64 + 1], tch::kind::FLOAT_CPU);
            }
        }
        let e = r.restore(&tensors, state).unwrap_err().to_string();
        assert!(e.contains("probe"), "{e}");
    }

    #[test]
    fn device_values_are_read_or_refused() {
        use crate::config::parse_device;
        assert_eq!(parse_device("cpu").unwrap(), Device::Cpu);
        assert_eq!(parse_device("cuda").unwrap(), Device::Cuda(0));
        assert_eq!(parse_device("cuda:1").unwrap(), Device::Cuda(1));
        for bad in ["gpu", "cuda:", "cuda:x", "CUDA", ""] {
            let e = parse_device(bad).unwrap_err().to_string();
            assert!(
                e.contains("--device must be cpu, cuda or cuda:N"),
                "{bad:?}: {e}"
            );
        }
        let cfg = AgentConfig {
            device: "gpu".into(),
            ..AgentConfig::default()
        };
        assert!(cfg.resolve("closedrooms", 2).is_err());
    }

    /// Where libtorch sees no GPU (the CPU build here and in CI), `--device cuda` is a
    /// clear error. Where it sees one, the update runs there and learns what the CPU
    /// update learns from the same rollout, up to float rounding.
    #[test]
    fn the_update_runs_on_cuda_where_there_is_one_and_says_why_not_elsewhere() {
        let cfg = |device: &str| AgentConfig {
            comm: CommMode::Cluster,
            num_steps: Some(4),
            device: device.into(),
            ..AgentConfig::default()
        };
        if !tch::Cuda::is_available() {
            let resolved = cfg("cuda").resolve("closedrooms", 2).unwrap();
            let e = Learner::new(resolved, spec(0, 5))
                .err()
                .map(|e| e.to_string());
            let e = e.unwrap_or_default();
            assert!(
                e.contains("--device cuda") && e.contains("CLUSTERCOMM_TORCH=cuda"),
                "{e}"
            );
            return;
        }
        let mut runs = Vec::new();
        for device in ["cpu", "cuda"] {
            let mut l = learner_with(cfg(device), 0, 5);
            let msg = drive(&mut l, 5);
            assert_eq!(l.updates(), 1);
            let (mut z, mut p, mut v) = (vec![0.0; 3 * 32], vec![0.0; 15], vec![0.0; 3]);
            l.fast.forward(&l.frames, &msg, 3, &mut z, &mut p, &mut v);
            runs.push((p, v));
        }
        let ((p_cpu, v_cpu), (p_gpu, v_gpu)) = (&runs[0], &runs[1]);
        for (a, b) in p_cpu.iter().zip(p_gpu).chain(v_cpu.iter().zip(v_gpu)) {
            assert!((a - b).abs() < 1e-3, "cpu {runs:?}");
        }
    }

    #[test]
    fn a_noop_outside_the_action_space_is_refused() {
        let cfg = AgentConfig::default().resolve("closedrooms", 2).unwrap();
        let spec = LearnerSpec {
            agent: 0,
            agents: 2,
            copies: 1,
            obs_dim: 4,
            actions: 5,
            noop: 5,
            total_steps: 1,
            seed: 0,
            may_lack_body: false,
        };
        assert!(Learner::new(cfg, spec).is_err());
    }

    #[test]
    fn obs_norm_keeps_gymnasiums_running_mean_and_variance() {
        // Two batches of 2-value frames; the statistics of all four frames, with
        // Gymnasium's prior of 1e-4 frames at mean 0 and variance 1.
        let mut n = ObsNorm::new(2);
        n.update(&[1.0, 10.0, 3.0, 10.0]);
        n.update(&[5.0, 20.0, 7.0, 20.0]);
        let (c, eps) = (4.0 + 1e-4, 1e-4);
        let mean = |xs: [f64; 4]| xs.iter().sum::<f64>() / c;
        let m = [mean([1.0, 3.0, 5.0, 7.0]), mean([10.0, 10.0, 20.0, 20.0])];
        let var = |xs: [f64; 4], m: f64| {
            (xs.iter().map(|x| (x - m) * (x - m)).sum::<f64>() + eps * (1.0 + m * m)) / c
        };
        let v = [
            var([1.0, 3.0, 5.0, 7.0], m[0]),
            var([10.0, 10.0, 20.0, 20.0], m[1]),
        ];
        for i in 0..2 {
            assert!((n.mean[i] - m[i]).abs() < 1e-9, "{:?} vs {m:?}", n.mean);
            assert!((n.var[i] - v[i]).abs() < 1e-9, "{:?} vs {v:?}", n.var);
        }
        let mut f = [n.mean[0] as f32, 1e9];
        n.apply(&mut f);
        assert!(f[0].abs() < 1e-5, "the mean maps to 0: {f:?}");
        assert_eq!(f[1], 10.0, "clipped to 10");
    }

    #[test]
    fn vector_frames_are_learned_from_and_normalised_and_the_statistics_are_kept() {
        let cfg = AgentConfig {
            comm: CommMode::None,
            obs_norm: true,
            ..AgentConfig::default()
        };
        let mut l = learner_with(cfg.clone(), 0, 3);
        let none = vec![0.0; 3 * l.msg_in()];
        let (rewards, dones) = ([0.5f32, -1.0, 0.0], [false; 3]);
        let frame: Vec<f32> = (0..12).map(|i| i as f32 * 0.25 - 1.0).collect();
        for _ in 0..3 {
            let o = Observed {
                frame: Frames::Dense(&frame),
                final_obs: Frames::Dense(&[]),
                ..seen(&[], &rewards, &dones, false)
            };
            l.step(&o, &none, &none, true).unwrap();
        }
        let norm = l.obs_norm.clone().expect("--obs-norm keeps statistics");
        assert!(
            norm.count > 8.9 && norm.count < 9.1,
            "3 steps of 3 frames: {}",
            norm.count
        );
        // The stacked frames are the standardised ones, not the raw values.
        let mut want = frame[..4].to_vec();
        norm.apply(&mut want);
        assert_eq!(
            &l.frames[l.frames.len() / 3 - 4..l.frames.len() / 3],
            &want[..]
        );
        // A wrong length is refused, not read past.
        let short = Observed {
            frame: Frames::Dense(&frame[..11]),
            final_obs: Frames::Dense(&[]),
            ..seen(&[], &rewards, &dones, false)
        };
        assert!(l.step(&short, &none, &none, true).is_err());
        // A checkpoint keeps the statistics; one without them does not fit this agent.
        let (tensors, state) = l.snapshot();
        let mut again = learner_with(cfg, 0, 4);
        again.restore(&tensors, state.clone()).unwrap();
        assert_eq!(again.obs_norm, Some(norm));
        let mut plain = learner(0);
        assert!(plain.restore(&tensors, state).is_err());
    }

    #[test]
    fn a_hand_computed_rollout_gives_the_losses_of_the_real_update() {
        // Two lock-steps of 3 copies, one epoch over one minibatch, no advantage
        // normalisation: the update's first (and only) losses are then −mean(A) (the
        // ratio is 1) and ½·mean(A²) (returns are A + V), with A the GAE computed here by
        // hand from the rewards, the done flags and the learner's own values.
        let (gamma, lambda) = (0.9, 0.8);
        let cfg = AgentConfig {
            comm: CommMode::None,
            num_steps: Some(2),
            num_minibatches: 1,
            update_epochs: 1,
            norm_adv: false,
            gamma,
            gae_lambda: lambda,
            ..AgentConfig::default()
        };
        let mut l = learner_with(cfg, 0, 11);
        let none = vec![0.0; 3 * l.msg_in()];
        let frame = |t: u8| -> Vec<u8> { (0..12).map(|i| (i * 7 + t) % 2).collect() };
        let rewards = [[1.0f32, 0.0, -1.0], [0.5, 2.0, 0.25]];
        let dones = [[false, true, false], [false, false, true]];
        plain_step(&mut l, &frame(0), &[0.0; 3], &[false; 3], false);
        let v0 = l.values.clone();
        plain_step(&mut l, &frame(1), &rewards[0], &dones[0], false);
        let v1 = l.values.clone();
        // The observation that fills the rollout: its values bootstrap the last step.
        let f2 = frame(2);
        l.observe(&seen(&f2, &rewards[1], &dones[1], false), &none, true);
        assert!(l.will_update(true));
        let (h, a) = (l.cfg.base.hidden, l.spec.actions);
        let (mut z, mut p, mut v2) = (vec![0.0; 3 * h], vec![0.0; 3 * a], vec![0.0; 3]);
        let frames = l.frames.clone();
        l.fast.forward(&frames, &none, 3, &mut z, &mut p, &mut v2);
        let mut adv = Vec::new();
        for c in 0..3 {
            let live = |d: bool| if d { 0.0 } else { 1.0 };
            let d1 = rewards[1][c] as f64 + gamma * v2[c] as f64 * live(dones[1][c]) - v1[c] as f64;
            let d0 = rewards[0][c] as f64 + gamma * v1[c] as f64 * live(dones[0][c]) - v0[c] as f64;
            adv.push(d0 + gamma * lambda * live(dones[0][c]) * d1);
            adv.push(d1);
        }
        let mean = |xs: &[f64]| xs.iter().sum::<f64>() / xs.len() as f64;
        let obs = matrix(&frames, 3, l.obs_in, l.device);
        let stats = l.update(&obs, None).unwrap();
        let want_pg = -mean(&adv);
        let want_v = 0.5 * mean(&adv.iter().map(|x| x * x).collect::<Vec<_>>());
        assert!(
            (stats.policy_loss - want_pg).abs() < 1e-5,
            "policy loss {} vs −mean(A) {want_pg} (A = {adv:?})",
            stats.policy_loss
        );
        assert!(
            (stats.value_loss - want_v).abs() < 1e-4 * want_v.max(1.0),
            "value loss {} vs ½·mean(A²) {want_v}",
            stats.value_loss
        );
    }
}
