//! The payloads of the bus and their validation.

use serde::{Deserialize, Serialize};

use crate::codec::{DecodeError, Expect, Kind, Payload};
use crate::{CommMode, MAX_AGENTS, MAX_COPIES, MAX_INDICES, MAX_K, MAX_OBS_DIM, SILENCE};

/// Whether the env server is training or evaluating; agents learn only in `Train`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Phase {
    /// Agents learn from what they collect.
    Train,
    /// Agents act with their trained policies and do not learn.
    Eval,
}

impl Phase {
    /// The phase's name in the run folder's files: `train` or `eval`.
    pub fn as_str(self) -> &'static str {
        match self {
            Phase::Train => "train",
            Phase::Eval => "eval",
        }
    }
}

/// `cc/<run>/obs/<k>`: agent k's observations of step `step` for all B copies, with its
/// rewards and the done flags of the previous step.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Obs {
    /// Step number t (0 for the first observation of the run or phase).
    pub step: u64,
    /// Training or evaluation.
    pub phase: Phase,
    /// B × obs_dim one-hot cells, copy-major (encoded as one byte string: the same wire
    /// bytes as a sequence, written and read in one copy instead of one call per byte);
    /// empty in a run of vector observations ([`ObsKind::Dense`]).
    #[serde(with = "serde_bytes")]
    pub obs: Vec<u8>,
    /// Agent k's reward of step t−1, one per copy (zeros at t = 0).
    pub rewards: Vec<f32>,
    /// Whether copy b's episode ended at step t−1 (so `obs` of b starts a new episode).
    pub dones: Vec<bool>,
    /// Whether copy b's episode that ended at step t−1 was cut by the step limit (a
    /// truncation: the episode could have gone on) rather than terminated by the task
    /// (goal reached, all food eaten, a failure). False where `dones[b]` is false. A
    /// learner bootstraps a truncated step with the value of [`Obs::final_obs`].
    pub truncated: Vec<bool>,
    /// The last observation of every truncated episode, before the auto-reset replaced it
    /// in `obs` (as Gymnasium's vector environments hand over the final observation): one
    /// frame of obs_dim cells per truncated copy, in copy order (empty in a run of vector
    /// observations).
    #[serde(with = "serde_bytes")]
    pub final_obs: Vec<u8>,
    /// B × obs_dim vector observations, copy-major, in a run of [`ObsKind::Dense`]
    /// observations (an environment served by the PettingZoo host); empty in a run of
    /// cells. Exactly one of `obs` and `dense` carries the frames.
    pub dense: Vec<f32>,
    /// The final vector observation of every truncated episode, obs_dim values per
    /// truncated copy, in copy order (the `final_obs` of a run of vector observations).
    pub final_dense: Vec<f32>,
    /// Whether copy b's episode that ended at step t−1 was a success (false where
    /// `dones[b]` is false). The agents count their training success rate from these, so
    /// that they need no second subscription (and no second wake-up) per lock-step.
    pub successes: Vec<bool>,
    /// Whether agent k's action for step t−1 missed the deadline and became the no-op.
    pub missed: bool,
}

impl Obs {
    /// The frames of this step and the final frames of the truncated copies, of whichever
    /// kind the run sends.
    pub fn frames(&self) -> (Frames<'_>, Frames<'_>) {
        if self.dense.is_empty() && self.final_dense.is_empty() {
            (Frames::Cells(&self.obs), Frames::Cells(&self.final_obs))
        } else {
            (Frames::Dense(&self.dense), Frames::Dense(&self.final_dense))
        }
    }
}

/// A borrowed run of frames: one-hot cells or vector observations.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Frames<'a> {
    /// One-hot cells, 0 or 1 each.
    Cells(&'a [u8]),
    /// Vector observations.
    Dense(&'a [f32]),
}

impl Frames<'_> {
    /// Number of values.
    pub fn len(&self) -> usize {
        match self {
            Frames::Cells(c) => c.len(),
            Frames::Dense(d) => d.len(),
        }
    }

    /// Whether there are no values.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Writes values `from..from + out.len()` into `out` as `f32`.
    pub fn copy_to(&self, from: usize, out: &mut [f32]) {
        let n = out.len();
        match self {
            Frames::Cells(c) => {
                for (x, &y) in out.iter_mut().zip(&c[from..from + n]) {
                    *x = y as f32;
                }
            }
            Frames::Dense(d) => out.copy_from_slice(&d[from..from + n]),
        }
    }

    /// Whether values `from..to` are all zero.
    pub fn all_zero(&self, from: usize, to: usize) -> bool {
        match self {
            Frames::Cells(c) => c[from..to].iter().all(|&x| x == 0),
            Frames::Dense(d) => d[from..to].iter().all(|&x| x == 0.0),
        }
    }
}

impl Payload for Obs {
    const KIND: Kind = Kind::Obs;
    fn validate(&self, e: &Expect) -> Result<(), DecodeError> {
        check_step(self.step, e)?;
        let dense = !self.dense.is_empty() || !self.final_dense.is_empty();
        if dense && (!self.obs.is_empty() || !self.final_obs.is_empty()) {
            return Err(DecodeError::MixedFrames);
        }
        match e.obs_kind {
            Some(ObsKind::Cells) if dense => return Err(DecodeError::MixedFrames),
            Some(ObsKind::Dense) if !self.obs.is_empty() || !self.final_obs.is_empty() => {
                return Err(DecodeError::MixedFrames)
            }
            _ => {}
        }
        let (frames, finals) = self.frames();
        if let (Some(b), Some(d)) = (e.copies, e.obs_dim) {
            check_len("obs", b * d, frames.len())?;
        }
        if let Some(b) = e.copies {
            check_len("rewards", b, self.rewards.len())?;
            check_len("dones", b, self.dones.len())?;
        }
        check_len("successes", self.dones.len(), self.successes.len())?;
        check_len("truncated", self.dones.len(), self.truncated.len())?;
        if let Some(c) = self
            .successes
            .iter()
            .zip(&self.dones)
            .position(|(&s, &d)| s && !d)
        {
            return Err(DecodeError::SuccessWithoutDone(c));
        }
        if let Some(c) = self
            .truncated
            .iter()
            .zip(&self.dones)
            .zip(&self.successes)
            .position(|((&t, &d), &s)| t && (!d || s))
        {
            return Err(DecodeError::TruncatedWithoutDone(c));
        }
        let cut = self.truncated.iter().filter(|&&t| t).count();
        match e.obs_dim {
            Some(d) => check_len("final_obs", cut * d, finals.len())?,
            None if cut == 0 => check_len("final_obs", 0, finals.len())?,
            None => {
                if !finals.len().is_multiple_of(cut) {
                    return Err(DecodeError::BatchLength {
                        field: "final_obs",
                        expected: finals.len().next_multiple_of(cut),
                        got: finals.len(),
                    });
                }
            }
        }
        check_bounded("obs", frames.len(), MAX_COPIES * MAX_OBS_DIM)?;
        check_bounded("final_obs", finals.len(), MAX_COPIES * MAX_OBS_DIM)?;
        check_bounded("rewards", self.rewards.len(), MAX_COPIES)?;
        check_finite("rewards", &self.rewards)?;
        check_finite("dense", &self.dense)?;
        check_finite("final_dense", &self.final_dense)
    }
}

/// `cc/<run>/act/<k>`: agent k's action for step `step`, one per copy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Act {
    /// The step these actions answer.
    pub step: u64,
    /// One action per copy.
    #[serde(with = "serde_bytes")]
    pub actions: Vec<u8>,
}

impl Payload for Act {
    const KIND: Kind = Kind::Act;
    fn validate(&self, e: &Expect) -> Result<(), DecodeError> {
        check_step(self.step, e)?;
        check_bounded("actions", self.actions.len(), MAX_COPIES)?;
        if let Some(b) = e.copies {
            check_len("actions", b, self.actions.len())?;
        }
        if let Some(a) = e.actions {
            if let Some(&bad) = self.actions.iter().find(|&&x| x as usize >= a) {
                return Err(DecodeError::ActionOutOfRange {
                    action: bad,
                    actions: a,
                });
            }
        }
        Ok(())
    }
}

/// `cc/<run>/msg/<k>`, **the discrete topic**: a step number and M cluster indices per
/// env copy (or [`SILENCE`]), nothing else; M is 1 (the paper) unless the agents run with
/// `--msg-indices M`. The sender is named by the key. On the wire the indices are
/// bit-packed at the width their largest value needs (⌈log2 K⌉ bits for a codebook of K
/// centres, so M·⌈log2 K⌉ bits per copy), see [`packed`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Msg {
    /// The step at which the sender computed these messages.
    pub step: u64,
    /// M indices per copy, copy-major (copy b's part p at `b·M + p`), each < K or
    /// [`SILENCE`].
    #[serde(with = "packed")]
    pub indices: Vec<u8>,
}

/// The wire form of [`Msg::indices`]: `(code, count, bytes)` where the low nibble of
/// `code` is the width w (1..=8 bits per index) and bit 4 says that the all-ones value of
/// w bits stands for [`SILENCE`]; `count` indices follow, LSB first, in ⌈count·w/8⌉ bytes
/// whose padding bits are zero. K = 8 costs 3 bits per copy, K = 16 four.
pub mod packed {
    use serde::de::Error as _;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    use crate::{MAX_INDICES, SILENCE};

    fn bits(x: u32) -> u32 {
        32 - x.leading_zeros()
    }

    /// The width and the silence flag for `indices`.
    pub fn width(indices: &[u8]) -> (u32, bool) {
        let silence = indices.contains(&SILENCE);
        let max = indices
            .iter()
            .filter(|&&i| i != SILENCE)
            .max()
            .copied()
            .unwrap_or(0) as u32;
        let w = if silence { bits(max + 1) } else { bits(max) };
        (w.clamp(1, 8), silence)
    }

    /// Packs `indices` at width `w`, appending to `out`.
    pub fn pack(indices: &[u8], w: u32, silence: bool, out: &mut Vec<u8>) {
        let ones = (1u32 << w) - 1;
        let (mut acc, mut n) = (0u32, 0u32);
        for &i in indices {
            let v = if silence && i == SILENCE {
                ones
            } else {
                i as u32
            };
            acc |= v << n;
            n += w;
            while n >= 8 {
                out.push(acc as u8);
                acc >>= 8;
                n -= 8;
            }
        }
        if n > 0 {
            out.push(acc as u8);
        }
    }

    /// Unpacks `count` indices of width `w`; `None` if the bytes do not fit exactly.
    pub fn unpack(bytes: &[u8], count: usize, w: u32, silence: bool) -> Option<Vec<u8>> {
        if !(1..=8).contains(&w) || bytes.len() != (count * w as usize).div_ceil(8) {
            return None;
        }
        let ones = (1u32 << w) - 1;
        let mut out = Vec::with_capacity(count);
        let (mut acc, mut n) = (0u32, 0u32);
        let mut it = bytes.iter();
        for _ in 0..count {
            while n < w {
                acc |= (*it.next()? as u32) << n;
                n += 8;
            }
            let v = acc & ones;
            acc >>= w;
            n -= w;
            out.push(if silence && v == ones {
                SILENCE
            } else {
                v as u8
            });
        }
        // Padding bits must be zero: one encoding per message.
        (acc == 0).then_some(out)
    }

    /// Serde: writes the packed form.
    pub fn serialize<S: Serializer>(indices: &[u8], s: S) -> Result<S::Ok, S::Error> {
        let (w, silence) = width(indices);
        let mut bytes = Vec::with_capacity((indices.len() * w as usize).div_ceil(8));
        pack(indices, w, silence, &mut bytes);
        let code = w as u8 | if silence { 0x10 } else { 0 };
        (
            code,
            indices.len() as u32,
            serde_bytes::ByteBuf::from(bytes),
        )
            .serialize(s)
    }

    /// Serde: reads and checks the packed form.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u8>, D::Error> {
        let (code, count, bytes): (u8, u32, serde_bytes::ByteBuf) = Deserialize::deserialize(d)?;
        if code & !0x1f != 0 {
            return Err(D::Error::custom(format!("bad index code {code:#x}")));
        }
        let count = count as usize;
        if count > MAX_INDICES {
            return Err(D::Error::custom(format!(
                "{count} indices (at most {MAX_INDICES})"
            )));
        }
        unpack(&bytes, count, (code & 0x0f) as u32, code & 0x10 != 0).ok_or_else(|| {
            D::Error::custom(format!(
                "{} bytes do not hold {count} indices of {} bits",
                bytes.len(),
                code & 0x0f
            ))
        })
    }
}

impl Payload for Msg {
    const KIND: Kind = Kind::Msg;
    fn validate(&self, e: &Expect) -> Result<(), DecodeError> {
        check_step(self.step, e)?;
        check_bounded("indices", self.indices.len(), MAX_INDICES)?;
        if let Some(b) = e.copies {
            check_len(
                "indices",
                b * e.msg_indices.unwrap_or(1),
                self.indices.len(),
            )?;
        }
        let k = e.k.unwrap_or(MAX_K);
        if let Some(&bad) = self
            .indices
            .iter()
            .find(|&&i| i != SILENCE && i as usize >= k)
        {
            return Err(DecodeError::IndexOutOfRange { index: bad, k });
        }
        Ok(())
    }
}

/// `cc/<run>/latent/<k>`: continuous vectors for the LatentComm and CentroidComm
/// baselines, B × dim floats. Kept off the discrete topic.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Latent {
    /// The step at which the sender computed these vectors.
    pub step: u64,
    /// Vector length per copy.
    pub dim: u16,
    /// B × dim values, copy-major.
    pub values: Vec<f32>,
}

impl Payload for Latent {
    const KIND: Kind = Kind::Latent;
    fn validate(&self, e: &Expect) -> Result<(), DecodeError> {
        check_step(self.step, e)?;
        check_bounded("values", self.values.len(), MAX_COPIES * 1024)?;
        if let Some(d) = e.latent_dim {
            check_len("dim", d, self.dim as usize)?;
        }
        if let Some(b) = e.copies {
            check_len("values", b * self.dim as usize, self.values.len())?;
        }
        check_finite("values", &self.values)
    }
}

/// `cc/<run>/centroids/<k>`: agent k's K-Means centres, frozen for evaluation. A
/// CentroidComm agent sends them once when evaluation starts (and again when a peer
/// (re)joins) and from then on sends only indices on the discrete topic; a receiver looks
/// the vector up in the sender's centres, which is exactly the vector it would have sent.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Centroids {
    /// Number of centres K.
    pub k: u16,
    /// Vector length.
    pub dim: u16,
    /// K × dim values, row-major.
    pub centres: Vec<f32>,
}

impl Payload for Centroids {
    const KIND: Kind = Kind::Centroids;
    fn validate(&self, e: &Expect) -> Result<(), DecodeError> {
        check_bounded("centres", self.centres.len(), MAX_K * 1024)?;
        if let Some(k) = e.k {
            check_len("k", k, self.k as usize)?;
        }
        if let Some(d) = e.latent_dim {
            check_len("dim", d, self.dim as usize)?;
        }
        check_len(
            "centres",
            self.k as usize * self.dim as usize,
            self.centres.len(),
        )?;
        check_finite("centres", &self.centres)
    }
}

/// What an agent is doing, so that the env server knows whom to wait for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum AgentState {
    /// Acting: the short step deadline applies.
    Acting,
    /// Running a PPO update: the env waits (bounded by the update timeout).
    Updating,
    /// Leaving the run on purpose (after a checkpoint).
    Leaving,
}

/// `cc/<run>/status/<k>`: an agent's announcement of its state.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Status {
    /// Agent id.
    pub agent: u16,
    /// What the agent is doing now.
    pub state: AgentState,
    /// The step the agent is at.
    pub step: u64,
}

impl Payload for Status {
    const KIND: Kind = Kind::Status;
    fn validate(&self, e: &Expect) -> Result<(), DecodeError> {
        check_agent(self.agent as usize, e)?;
        check_step(self.step, e)
    }
}

/// One finished episode of one copy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    /// Which copy.
    pub copy: u32,
    /// Per-agent return of the episode.
    pub returns: Vec<f32>,
    /// Whether the team succeeded.
    pub success: bool,
    /// Steps the episode took.
    pub steps: u32,
}

/// `cc/<run>/stats/episodes`: episodes that ended since the previous report, of one phase
/// (the env server sends them a few times a second, not at every step).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeStats {
    /// Env step (per copy) at which the last of them ended.
    pub step: u64,
    /// Training or evaluation.
    pub phase: Phase,
    /// The finished episodes.
    pub episodes: Vec<Episode>,
}

impl Payload for EpisodeStats {
    const KIND: Kind = Kind::Episodes;
    fn validate(&self, e: &Expect) -> Result<(), DecodeError> {
        check_step(self.step, e)?;
        check_bounded("episodes", self.episodes.len(), MAX_COPIES)?;
        for ep in &self.episodes {
            check_bounded("returns", ep.returns.len(), MAX_AGENTS)?;
            if let Some(n) = e.agents {
                check_len("returns", n, ep.returns.len())?;
            }
            if let Some(b) = e.copies {
                if ep.copy as usize >= b {
                    return Err(DecodeError::BatchLength {
                        field: "copy",
                        expected: b,
                        got: ep.copy as usize,
                    });
                }
            }
            check_finite("returns", &ep.returns)?;
        }
        Ok(())
    }
}

/// `cc/<run>/stats/env`: the env server's counters, published periodically.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EnvCounters {
    /// Steps done (per copy).
    pub step: u64,
    /// Env steps done (steps × copies).
    pub env_steps: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// Per agent: actions that missed the deadline and became the no-op (per step, not copy).
    pub missed_actions: Vec<u64>,
    /// Per agent: steps at which the agent was absent from liveliness.
    pub absent_steps: Vec<u64>,
    /// Payloads that failed to decode or validate.
    pub malformed: u64,
    /// Actions that arrived for a step already done.
    pub late_actions: u64,
}

impl Payload for EnvCounters {
    const KIND: Kind = Kind::EnvCounters;
    fn validate(&self, e: &Expect) -> Result<(), DecodeError> {
        check_bounded("missed_actions", self.missed_actions.len(), MAX_AGENTS)?;
        check_bounded("absent_steps", self.absent_steps.len(), MAX_AGENTS)?;
        if let Some(n) = e.agents {
            check_len("missed_actions", n, self.missed_actions.len())?;
            check_len("absent_steps", n, self.absent_steps.len())?;
        }
        Ok(())
    }
}

/// `cc/<run>/stats/train/<k>`: an agent's statistics after a PPO update, named as in
/// CleanRL (`losses/value_loss`, `charts/SPS`, …).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainStats {
    /// Agent id.
    pub agent: u16,
    /// Update number (1 for the first).
    pub update: u64,
    /// Env steps this agent has seen (steps × copies).
    pub global_step: u64,
    /// Named values.
    pub values: Vec<(String, f64)>,
}

/// Longest metric name accepted in [`TrainStats`].
pub const MAX_METRIC_NAME: usize = 64;
/// Most metrics accepted in one [`TrainStats`].
pub const MAX_METRICS: usize = 64;

impl Payload for TrainStats {
    const KIND: Kind = Kind::TrainStats;
    fn validate(&self, e: &Expect) -> Result<(), DecodeError> {
        check_agent(self.agent as usize, e)?;
        check_bounded("values", self.values.len(), MAX_METRICS)?;
        for (name, _) in &self.values {
            check_bounded("metric name", name.len(), MAX_METRIC_NAME)?;
        }
        Ok(())
    }
}

/// `cc/<run>/info` (a zenoh queryable of the env server): what an agent needs to know
/// to join a run, so that agents on other hosts need only the run id and their own id.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    /// Environment name (`bottleneck`, `closedrooms`, `redbluedoors`, `lbf`).
    pub env: String,
    /// Agents N.
    pub agents: u16,
    /// Copies B.
    pub copies: u32,
    /// What a frame is: one-hot cells (the gridworlds) or a vector (the PettingZoo host).
    pub obs_kind: ObsKind,
    /// Each agent's observation and action space, one per agent id (in an open team, one
    /// per seat of the capacity): a speaker and a listener may differ.
    pub spaces: Vec<Space>,
    /// Episode length limit.
    pub max_steps: u32,
    /// Training budget in env steps (lock-steps × copies).
    pub train_steps: u64,
    /// The run's communication mode (`cluster`, `latent`, …: the agents' `--comm`), as
    /// the env server was told (`--comm`; the launcher always tells it); `None` where it
    /// was not told, and then the agents check nothing. An agent with another mode
    /// refuses to join.
    pub comm: Option<CommMode>,
    /// The run's codebook size K (the agents' `--k`), as the env server was told; `None`
    /// where it was not told. An agent with a codebook and another K refuses to join.
    pub k: Option<u16>,
}

/// What frames a run's observations are.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum ObsKind {
    /// One-hot cells (`Obs::obs`), 0 or 1 each.
    Cells,
    /// Vectors of `f32` (`Obs::dense`).
    Dense,
}

/// One agent's observation and action space.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Space {
    /// Observation length per copy (one frame).
    pub obs_dim: u32,
    /// Actions |A|.
    pub actions: u16,
    /// The action the env applies for this agent when its action misses the deadline.
    pub noop_action: u8,
}

impl RunInfo {
    /// Agent `k`'s space, `None` past the team.
    pub fn space(&self, k: usize) -> Option<&Space> {
        self.spaces.get(k)
    }

    /// The most actions any agent has (the bound an env server that checks all agents
    /// alike uses).
    pub fn max_actions(&self) -> usize {
        self.spaces
            .iter()
            .map(|s| s.actions as usize)
            .max()
            .unwrap_or(0)
    }
}

impl Payload for RunInfo {
    const KIND: Kind = Kind::RunInfo;
    fn validate(&self, _e: &Expect) -> Result<(), DecodeError> {
        check_bounded("env", self.env.len(), 64)?;
        let agents = self.agents as usize;
        if agents == 0 || agents > MAX_AGENTS {
            return Err(DecodeError::AgentOutOfRange {
                agent: agents,
                agents: MAX_AGENTS,
            });
        }
        let copies = self.copies as usize;
        if copies == 0 || copies > MAX_COPIES {
            return Err(DecodeError::BatchLength {
                field: "copies",
                expected: MAX_COPIES,
                got: copies,
            });
        }
        check_len("spaces", agents, self.spaces.len())?;
        for s in &self.spaces {
            check_bounded("obs_dim", s.obs_dim as usize, MAX_OBS_DIM)?;
            if s.obs_dim == 0 {
                return Err(DecodeError::BatchLength {
                    field: "obs_dim",
                    expected: 1,
                    got: 0,
                });
            }
            if s.actions == 0 || s.actions > 256 || s.noop_action as u16 >= s.actions {
                return Err(DecodeError::ActionOutOfRange {
                    action: s.noop_action,
                    actions: s.actions as usize,
                });
            }
        }
        if let Some(k) = self.k {
            check_bounded("k", k as usize, crate::MAX_K)?;
        }
        Ok(())
    }
}

/// `cc/<run>/control`: run-wide commands.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Control {
    /// The run is over: agents save a checkpoint, flush metrics and exit.
    Shutdown {
        /// Why (for logs).
        reason: String,
    },
}

impl Payload for Control {
    const KIND: Kind = Kind::Control;
    fn validate(&self, _e: &Expect) -> Result<(), DecodeError> {
        match self {
            Control::Shutdown { reason } => check_bounded("reason", reason.len(), 1024),
        }
    }
}

fn check_len(field: &'static str, expected: usize, got: usize) -> Result<(), DecodeError> {
    if expected == got {
        Ok(())
    } else {
        Err(DecodeError::BatchLength {
            field,
            expected,
            got,
        })
    }
}

fn check_bounded(field: &'static str, got: usize, max: usize) -> Result<(), DecodeError> {
    if got <= max {
        Ok(())
    } else {
        Err(DecodeError::TooMany { field, got, max })
    }
}

fn check_step(step: u64, e: &Expect) -> Result<(), DecodeError> {
    let max = e.max_step.unwrap_or(crate::MAX_STEP - 1);
    if step <= max {
        Ok(())
    } else {
        Err(DecodeError::StepOutOfRange { step, max })
    }
}

fn check_agent(agent: usize, e: &Expect) -> Result<(), DecodeError> {
    let agents = e.agents.unwrap_or(MAX_AGENTS);
    if agent < agents {
        Ok(())
    } else {
        Err(DecodeError::AgentOutOfRange { agent, agents })
    }
}

fn check_finite(field: &'static str, xs: &[f32]) -> Result<(), DecodeError> {
    if xs.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(DecodeError::NonFinite(field))
    }
}
