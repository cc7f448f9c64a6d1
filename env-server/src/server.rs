//! The lock-step server, independent of the transport.
//!
//! A [`Server`] steps a [`VecEnv`] for the agents that talk to it through a [`ServerBus`]
//! (outgoing payloads) and [`Server::handle`] (incoming actions, statuses and presence
//! changes as [`Event`]s, already decoded and validated by the receive path). It publishes
//! each agent only its own observation, steps when every present agent has answered or
//! its deadline passed (a missing action becomes the no-op and is counted), waits for
//! agents that announced an update (bounded by the update timeout), and does not wait for
//! agents that vanished from liveliness. The zenoh side lives in [`crate::zenoh_bus`].
//!
//! The state sits behind one lock. The action that completes an ordinary round closes it
//! on the receive thread that delivered it (step, then the next observations), so the
//! lock-step has no thread hand-off on the env side; [`Server::run`]'s step loop handles
//! the rest: joining, deadlines, agents that update or vanish, the end of the run.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use protocol::{
    encode, encode_into, AgentState, Control, EnvCounters, Episode, EpisodeStats, Obs, Phase,
};
use serde::Serialize;

use protocol::build::BuildInfo;
pub use runfiles::report::{EpisodeSummary, Latency, Membership, MembershipChange, ServeReport};

use crate::envs::EnvConfig;
use crate::latency::LatencyHist;
use crate::vec_env::VecEnv;
use crate::{Error, Result};

/// Everything `serve` needs to know.
#[derive(Clone, Debug, Serialize)]
pub struct ServeConfig {
    /// The environment.
    pub env: EnvConfig,
    /// Parallel copies B.
    pub copies: usize,
    /// Seed of all the env randomness.
    pub seed: u64,
    /// Training budget in env steps (lock-steps × copies); 0 skips training.
    pub train_steps: u64,
    /// Training lock-steps an earlier server of this run already did: a resumed run
    /// (`launcher up --resume`) counts on from here to the same budget, keeps the rows of
    /// `episodes.csv` before it (and their episodes in the training figures) and draws
    /// its worlds from a seed of its own. 0: a run from its start.
    #[serde(skip_serializing_if = "is_zero")]
    pub start_step: u64,
    /// This server takes over a run whose agents are still running (the earlier env
    /// server died): it keeps every row of `episodes.csv`, waits a moment for each
    /// present agent's [`protocol::Status`] (which carries the last step it acted on) and
    /// goes on from the step after the newest of them, or from `start_step` if that is
    /// later, so that step numbers on the bus never go back. Every copy starts a new
    /// episode (the first observation has every done flag set: the episodes in flight
    /// were cut, and are counted in [`ServeReport::cut_episodes`]).
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub take_over: bool,
    /// Evaluation episodes after training; 0 skips evaluation.
    pub eval_episodes: u64,
    /// How long an acting agent may take to answer an observation.
    pub step_deadline: Duration,
    /// How long an agent that announced an update may take.
    pub update_timeout: Duration,
    /// How long to wait for all agents to be present at the start (`None`: forever).
    pub join_timeout: Option<Duration>,
    /// Where to write `episodes.csv` and `env-stats.json` (`None`: nowhere).
    pub run_dir: Option<PathBuf>,
    /// How often to publish [`EnvCounters`].
    pub counters_every: Duration,
    /// End the evaluation after this much wall time (counted from the end of its first
    /// lock-step) even when episodes remain: `launcher bench` runs acting-only phases of a
    /// fixed length this way. `None`: only the episode count ends it.
    pub eval_time_limit: Option<Duration>,
    /// The build of this env server, for `env-stats.json`.
    pub build: BuildInfo,
    /// Write copy 0's state at every evaluation lock-step to this JSON-lines file
    /// ([`FrameWriter`]; `launcher replay` draws it).
    pub record_frames: Option<PathBuf>,
    /// Write every copy's ground truth per agent ([`crate::envs::Env::truth`]) at every
    /// evaluation lock-step to this CSV file ([`TruthWriter`]; `launcher analyze` reads it).
    pub record_truth: Option<PathBuf>,
    /// Open team: the run starts once agents `0..n` are present (`env.agents` is then the
    /// capacity, `--max-agents`), and from then on the members follow liveliness: an
    /// agent that appears gets a body in each copy at that copy's next episode start, one
    /// that leaves or vanishes loses it the same way. `None`: a fixed team, every agent
    /// waited for at the start and kept in the world when it vanishes (it acts the no-op).
    pub open_team: Option<usize>,
}

fn is_zero(x: &u64) -> bool {
    *x == 0
}

/// The seed of the worlds of a run that starts at lock-step `start_step`: `seed` itself
/// for a run from its start, another one for each resumption (a resumed run must not
/// replay the episodes its first lock-steps saw).
pub fn world_seed(seed: u64, start_step: u64) -> u64 {
    if start_step == 0 {
        seed
    } else {
        seed ^ start_step.wrapping_mul(0x9E37_79B9_7F4A_7C15)
    }
}

/// What the receive path hands to the step loop.
#[derive(Clone, Debug, PartialEq)]
pub enum Event {
    /// Agent `agent` answered with actions for `step`.
    Act {
        /// Sender (from the key, validated).
        agent: usize,
        /// The step answered.
        step: u64,
        /// One action per copy (validated: length B, each < |A|).
        actions: Vec<u8>,
    },
    /// Agent `agent` announced a state.
    Status {
        /// Sender.
        agent: usize,
        /// Its new state.
        state: AgentState,
        /// The step it is at (the last it acted on).
        step: u64,
    },
    /// Agent `agent` appeared in (true) or vanished from (false) liveliness.
    Presence {
        /// Which agent.
        agent: usize,
        /// Present or gone.
        alive: bool,
    },
}

/// Outgoing side of the server.
pub trait ServerBus {
    /// Publishes an encoded [`Obs`] to agent `agent`.
    fn obs(&self, agent: usize, payload: &[u8]);
    /// Publishes an encoded [`EpisodeStats`].
    fn episodes(&self, payload: &[u8]);
    /// Publishes encoded [`EnvCounters`].
    fn counters(&self, payload: &[u8]);
    /// Publishes an encoded [`Control`].
    fn control(&self, payload: &[u8]);
    /// Bad payloads dropped by the receive path so far.
    fn malformed(&self) -> u64;
}

#[derive(Default)]
struct Acc {
    n: u64,
    reward: f64,
    success: u64,
    steps: u64,
}

impl Acc {
    fn add(&mut self, returns: &[f32], success: bool, steps: u32) {
        self.n += 1;
        self.reward += returns.iter().map(|&r| r as f64).sum::<f64>() / returns.len().max(1) as f64;
        self.success += success as u64;
        self.steps += steps as u64;
    }
    fn summary(&self) -> EpisodeSummary {
        let n = self.n.max(1) as f64;
        EpisodeSummary {
            episodes: self.n,
            mean_reward: self.reward / n,
            success_rate: self.success as f64 / n,
            mean_steps: self.steps as f64 / n,
        }
    }
}

/// Per-agent bookkeeping of the step loop.
#[derive(Clone, Copy, Debug)]
struct Peer {
    present: bool,
    state: AgentState,
    /// When the current state began (an agent back from an update gets a fresh deadline).
    since: Instant,
}

/// Where the server is in its run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Stage {
    /// Waiting for every agent to be present.
    Joining,
    /// Lock-stepping: a round (observations out, actions coming in) is open.
    Stepping,
    /// The run ended (budget spent, interrupted or failed); events are ignored.
    Done,
}

/// The lock-step server. The receive path hands it each event with
/// [`Server::handle`]; [`Server::run`] (the step loop, on the caller's thread) waits for the
/// agents, handles deadlines, phase changes and the end. An ordinary round is closed by
/// the event that completes it: the last action steps the copies and publishes the next
/// observations on the receive thread, with no hand-off to the step loop.
pub struct Server {
    core: Mutex<Core>,
    wake: Condvar,
    bus: Arc<dyn ServerBus + Send + Sync>,
    cancel: Arc<AtomicBool>,
}

impl Server {
    /// Builds the environment and the run folder's `episodes.csv` for `cfg`, publishing
    /// through `bus`; `cancel` ends the run early (as interrupted).
    pub fn new(
        cfg: &ServeConfig,
        bus: Arc<dyn ServerBus + Send + Sync>,
        cancel: Arc<AtomicBool>,
    ) -> Result<Self> {
        Ok(Self {
            core: Mutex::new(Core::new(cfg)?),
            wake: Condvar::new(),
            bus,
            cancel,
        })
    }

    /// Takes one event from the receive path. An action that completes an ordinary round
    /// closes it here (steps the copies, publishes the next observations); anything that
    /// can change what the step loop waits for wakes it.
    pub fn handle(&self, ev: Event) {
        let Ok(mut c) = self.core.lock() else {
            return;
        };
        let act = matches!(ev, Event::Act { .. });
        c.absorb(ev);
        if !act {
            drop(c);
            self.wake.notify_one();
            return;
        }
        if c.stage != Stage::Stepping
            || c.failed.is_some()
            || self.cancel.load(Ordering::Relaxed)
            || c.next_deadline(Instant::now()).is_some()
        {
            // Still waiting (the step loop's deadline stands), or not stepping.
            return;
        }
        match c.advance(&*self.bus) {
            Ok(true) => {
                c.fast_rounds += 1;
                return;
            }
            Ok(false) => c.stage = Stage::Done,
            Err(e) => c.failed = Some(e),
        }
        drop(c);
        self.wake.notify_one();
    }

    /// Runs the lock-step loop until the budget is spent or `cancel` is set, and returns
    /// (and writes to the run folder) what the run did.
    pub fn run(&self) -> Result<ServeReport> {
        let bus = &*self.bus;
        let mut c = self.lock()?;
        let start = Instant::now();
        let mut last_log = start;
        let need = c.cfg.open_team.unwrap_or(c.n);
        while c.peers[..need].iter().any(|p| !p.present) && !self.cancel.load(Ordering::Relaxed) {
            let missing: Vec<usize> = (0..need).filter(|&k| !c.peers[k].present).collect();
            if let Some(t) = c.cfg.join_timeout {
                if start.elapsed() > t {
                    return Err(Error::InvalidConfig(format!(
                        "agents {missing:?} did not join within {t:?}"
                    )));
                }
            }
            if last_log.elapsed() > Duration::from_secs(5) {
                tracing::info!(?missing, "waiting for agents to join");
                last_log = Instant::now();
            }
            c = self.wait(c, Duration::from_millis(100))?;
        }
        if c.cfg.take_over {
            // Each running agent announces the step it is at when it sees this server.
            let asked = Instant::now();
            while asked.elapsed() < TAKE_OVER_WAIT
                && !self.cancel.load(Ordering::Relaxed)
                && (0..c.n).any(|k| c.peers[k].present && c.heard_steps[k].is_none())
            {
                c = self.wait(c, Duration::from_millis(20))?;
            }
            c.take_over();
        }
        if self.cancel.load(Ordering::Relaxed) {
            c.train_start = Instant::now();
        } else {
            tracing::info!(agents = need, "all agents present");
            c.start(bus);
        }
        loop {
            if let Some(e) = c.failed.take() {
                c.stage = Stage::Done;
                return Err(e);
            }
            if self.cancel.load(Ordering::Relaxed) {
                c.report.interrupted = true;
                break;
            }
            if c.stage == Stage::Done {
                break;
            }
            let now = Instant::now();
            match c.next_deadline(now) {
                Some(due) => c = self.wait(c, due.saturating_duration_since(now))?,
                None => {
                    match c.advance(bus) {
                        Ok(true) => {}
                        Ok(false) => break,
                        Err(e) => {
                            // No receive thread may close a round after this one failed.
                            c.stage = Stage::Done;
                            return Err(e);
                        }
                    }
                    c.slow_rounds += 1;
                    // Let the receive path in between rounds that wait for nobody (every
                    // agent gone): a returning agent is seen at once.
                    drop(c);
                    std::thread::yield_now();
                    c = self.lock()?;
                }
            }
        }
        c.stage = Stage::Done;
        tracing::debug!(
            on_receive_thread = c.fast_rounds,
            in_step_loop = c.slow_rounds,
            "lock-steps closed"
        );
        c.finish(bus)
    }

    fn lock(&self) -> Result<MutexGuard<'_, Core>> {
        self.core
            .lock()
            .map_err(|_| Error::Zenoh("a lock-step panicked on the receive thread".into()))
    }

    /// Waits up to `d` for [`Server::handle`] to wake the step loop (the cancel flag is
    /// looked at at least every 100 ms).
    fn wait<'a>(&self, c: MutexGuard<'a, Core>, d: Duration) -> Result<MutexGuard<'a, Core>> {
        let d = d.min(Duration::from_millis(100));
        match self.wake.wait_timeout(c, d) {
            Ok((c, _)) => Ok(c),
            Err(_) => Err(Error::Zenoh(
                "a lock-step panicked on the receive thread".into(),
            )),
        }
    }
}

/// The server's state: the copies, the agents' answers, the counters and the figures.
struct Core {
    cfg: ServeConfig,
    stage: Stage,
    venv: VecEnv,
    n: usize,
    b: usize,
    noop: u8,
    peers: Vec<Peer>,
    counters: EnvCounters,
    report: ServeReport,
    train_lock_steps: u64,
    phase: Phase,
    dones: Vec<bool>,
    /// Whether the episode that ended in each copy at the last step was a success.
    successes: Vec<bool>,
    /// Whether the episode that ended in each copy at the last step was cut by the step
    /// limit (or by the end of the training budget).
    truncated: Vec<bool>,
    /// Per agent: the final frames of the truncated episodes, in copy order.
    final_obs: Vec<Vec<u8>>,
    rewards: Vec<Vec<f32>>,
    missed: Vec<bool>,
    actions: Vec<u8>,
    answered: Vec<bool>,
    anyone_updated: bool,
    /// When the open round's observations went out.
    published: Instant,
    buf: Vec<u8>,
    obs: Obs,
    train_acc: Acc,
    /// The last tenth of the training lock-steps, for `train_last`, and the very last
    /// episode in case none ended in it (constant memory, whatever the budget).
    tail_from: u64,
    train_tail: Acc,
    train_final: Option<(f64, bool, u32)>,
    eval_acc: Acc,
    eval_active: Vec<bool>,
    eval_started: u64,
    latencies: LatencyHist,
    /// Finished episodes not yet on the bus: they go out with the counters' cadence (or
    /// when a payload would be full, or at a phase change), not one payload per lock-step.
    outbox: EpisodeOutbox,
    train_start: Instant,
    /// Set at the end of the first evaluation lock-step; the steps after it are counted.
    eval_clock: Option<Instant>,
    last_counters: Instant,
    step: u64,
    closing_rounds: u64,
    episodes_out: EpisodeWriter,
    /// Copy 0's states in evaluation (`--record-frames`).
    frames: Option<FrameWriter>,
    truth: Option<TruthWriter>,
    /// Open teams: who has (or gets, at each copy's next episode start) a body.
    members: Vec<bool>,
    /// Open teams: the changes whose transition is still running, as indices into
    /// `report.membership`'s changes, with the lock-step their transition ends at.
    transitions: Vec<(usize, u64)>,
    /// A round closed on the receive thread failed; the step loop returns it.
    failed: Option<Error>,
    fast_rounds: u64,
    slow_rounds: u64,
    /// While joining: the step of each agent's last [`Event::Status`] (a take-over goes on
    /// after the newest).
    heard_steps: Vec<Option<u64>>,
}

impl Core {
    fn new(cfg: &ServeConfig) -> Result<Self> {
        let venv = VecEnv::new(&cfg.env, cfg.copies, world_seed(cfg.seed, cfg.start_step))?;
        let spec = venv.spec().clone();
        let n = spec.agents;
        let b = cfg.copies;
        if cfg.train_steps == 0 && cfg.eval_episodes == 0 {
            return Err(Error::InvalidConfig(
                "nothing to do: both the training budget and the evaluation episodes are 0".into(),
            ));
        }
        if let Some(start) = cfg.open_team {
            cfg.env.name.open_team()?;
            if start == 0 || start > n {
                return Err(Error::InvalidConfig(format!(
                    "an open team starts with 1 to {n} agents (the capacity), got {start}"
                )));
            }
        }
        let (episodes_out, kept) = EpisodeWriter::open(cfg, n)?;
        let frames = match &cfg.record_frames {
            Some(p) => Some(FrameWriter::create(p)?),
            None => None,
        };
        let truth = match &cfg.record_truth {
            Some(p) => Some(TruthWriter::create(p)?),
            None => None,
        };
        let now = Instant::now();
        let train_lock_steps = cfg.train_steps.div_ceil(b as u64);
        // A resumed run starts where the one before it left off (an evaluation, if that
        // one had spent its budget).
        let start_step = cfg.start_step.min(train_lock_steps);
        let phase = if train_lock_steps > start_step {
            Phase::Train
        } else {
            Phase::Eval
        };
        Ok(Self {
            cfg: cfg.clone(),
            stage: Stage::Joining,
            n,
            b,
            noop: spec.noop_action,
            peers: vec![
                Peer {
                    present: false,
                    state: AgentState::Acting,
                    since: now,
                };
                n
            ],
            counters: EnvCounters {
                missed_actions: vec![0; n],
                absent_steps: vec![0; n],
                step: start_step,
                env_steps: start_step * b as u64,
                episodes: kept.train.n,
                ..Default::default()
            },
            report: ServeReport {
                env: spec.name.as_str().to_owned(),
                agents: n,
                copies: b,
                build: cfg.build.clone(),
                membership: cfg.open_team.map(|_| Membership {
                    capacity: n,
                    ..Default::default()
                }),
                ..Default::default()
            },
            train_lock_steps,
            phase,
            // The first observation starts every episode; from a later step than 0 (a
            // resumed run, a take-over) it also ends those the agents were in.
            dones: vec![phase == Phase::Eval || start_step > 0 || cfg.take_over; b],
            successes: vec![false; b],
            truncated: vec![false; b],
            final_obs: vec![Vec::with_capacity(b * spec.obs_dim); n],
            rewards: vec![vec![0.0f32; b]; n],
            missed: vec![false; n],
            actions: vec![spec.noop_action; b * n],
            answered: vec![false; n],
            anyone_updated: false,
            published: now,
            buf: Vec::with_capacity(b * spec.obs_dim + 64),
            obs: Obs {
                step: 0,
                phase,
                obs: Vec::with_capacity(b * spec.obs_dim),
                rewards: Vec::with_capacity(b),
                dones: Vec::with_capacity(b),
                successes: Vec::with_capacity(b),
                truncated: Vec::with_capacity(b),
                final_obs: Vec::with_capacity(b * spec.obs_dim),
                dense: Vec::new(),
                final_dense: Vec::new(),
                missed: false,
            },
            train_acc: kept.train,
            tail_from: train_lock_steps - train_lock_steps / 10,
            train_tail: kept.tail,
            train_final: kept.last,
            eval_acc: Acc::default(),
            eval_active: Vec::new(),
            eval_started: 0,
            latencies: LatencyHist::default(),
            outbox: EpisodeOutbox::new(phase),
            train_start: now,
            eval_clock: None,
            last_counters: now,
            step: start_step,
            closing_rounds: 0,
            episodes_out,
            frames,
            truth,
            members: vec![cfg.open_team.is_none(); n],
            transitions: Vec::new(),
            failed: None,
            fast_rounds: 0,
            slow_rounds: 0,
            heard_steps: vec![None; n],
            venv,
        })
    }

    /// A take-over ([`ServeConfig::take_over`]): goes on from the step after the newest
    /// the agents announced (or the configured start, if later), in evaluation if the
    /// training budget was spent by then; the episodes in flight were cut.
    fn take_over(&mut self) {
        let heard = self.heard_steps.iter().flatten().max().map(|&s| s + 1);
        let from = self.step;
        self.step = self.step.max(heard.unwrap_or(0));
        let train_lock_steps = self.train_lock_steps;
        if self.phase == Phase::Train && self.step >= train_lock_steps {
            self.phase = Phase::Eval;
            self.outbox = EpisodeOutbox::new(Phase::Eval);
            self.report.train_env_steps = train_lock_steps * self.b as u64;
        }
        self.counters.step = self.step;
        self.counters.env_steps = self.step.min(train_lock_steps) * self.b as u64;
        if self.phase == Phase::Train {
            self.report.cut_episodes = self.b as u64;
        }
        self.report.took_over_at = Some(self.step);
        tracing::info!(
            step = self.step,
            configured = from,
            heard = ?self.heard_steps,
            phase = self.phase.as_str(),
            "taking over the run"
        );
    }

    /// Everyone is present: the first observations go out.
    fn start(&mut self, bus: &dyn ServerBus) {
        self.stage = Stage::Stepping;
        if self.cfg.open_team.is_some() {
            for (m, p) in self.members.iter_mut().zip(&self.peers) {
                *m = p.present && p.state != AgentState::Leaving;
            }
            self.venv.set_members(&self.members);
            if let Some(ms) = &mut self.report.membership {
                ms.start = (0..self.n).filter(|&k| self.members[k]).collect();
                tracing::info!(members = ?ms.start, capacity = self.n, "open team");
            }
        }
        self.venv.reset_all();
        if self.phase == Phase::Eval {
            (self.eval_active, self.eval_started) = start_eval(self.b, self.cfg.eval_episodes);
        }
        self.train_start = Instant::now();
        self.last_counters = Instant::now();
        self.publish(bus);
    }

    /// Opens a round: publishes each agent its own observation.
    fn publish(&mut self, bus: &dyn ServerBus) {
        if let (Some(f), Phase::Eval) = (&mut self.frames, self.phase) {
            let (done, success) = (self.dones[0], self.successes[0]);
            if let Err(e) = f.write(self.step, &self.venv, &self.rewards, done, success) {
                tracing::warn!(error = %e, "recording a frame failed; no more frames");
                self.frames = None;
            }
        }
        if let (Some(f), Phase::Eval) = (&mut self.truth, self.phase) {
            if let Err(e) = f.write(self.step, &self.venv) {
                tracing::warn!(error = %e, "recording the ground truth failed; no more of it");
                self.truth = None;
            }
        }
        let obs = &mut self.obs;
        for k in 0..self.n {
            obs.step = self.step;
            obs.phase = self.phase;
            obs.obs.clear();
            obs.obs.extend_from_slice(self.venv.obs(k));
            obs.rewards.clear();
            obs.rewards.extend_from_slice(&self.rewards[k]);
            obs.dones.clear();
            obs.dones.extend_from_slice(&self.dones);
            obs.successes.clear();
            obs.successes.extend_from_slice(&self.successes);
            obs.truncated.clear();
            obs.truncated.extend_from_slice(&self.truncated);
            obs.final_obs.clear();
            obs.final_obs.extend_from_slice(&self.final_obs[k]);
            obs.missed = self.missed[k];
            encode_into(obs, &mut self.buf);
            bus.obs(k, &self.buf);
        }
        self.published = Instant::now();
        if self.outbox.due(self.cfg.counters_every, self.b) {
            self.outbox.flush(bus);
        }
        self.answered.iter_mut().for_each(|a| *a = false);
        let noop = self.noop;
        self.actions.iter_mut().for_each(|a| *a = noop);
        self.anyone_updated = false;
    }

    /// When the open round must be closed at the latest if some agent present has not
    /// answered (its deadline); `None` once everyone present answered or every deadline
    /// passed.
    fn next_deadline(&self, now: Instant) -> Option<Instant> {
        let mut next: Option<Instant> = None;
        for (k, p) in self.peers.iter().enumerate() {
            if self.answered[k] || !p.present {
                continue;
            }
            let due = match p.state {
                AgentState::Updating => p.since + self.cfg.update_timeout,
                AgentState::Acting => self.published.max(p.since) + self.cfg.step_deadline,
                AgentState::Leaving => continue,
            };
            if due > now {
                next = Some(next.map_or(due, |d: Instant| d.min(due)));
            }
        }
        next
    }

    /// Applies an event of the receive path.
    fn absorb(&mut self, ev: Event) {
        match self.stage {
            Stage::Done => {}
            Stage::Joining => match ev {
                Event::Presence { agent, alive } => {
                    if let Some(p) = self.peers.get_mut(agent) {
                        p.present = alive;
                    }
                }
                Event::Status { agent, state, step } => {
                    if let Some(p) = self.peers.get_mut(agent) {
                        p.state = state;
                        self.heard_steps[agent] = Some(step);
                    }
                }
                Event::Act { .. } => {}
            },
            Stage::Stepping => {
                if self.absorb_stepping(ev) && self.cfg.open_team.is_some() {
                    self.sync_members();
                }
            }
        }
    }

    /// Open teams: makes the members those present and not leaving; a change takes effect
    /// in each copy at its next episode start, and is logged with its transition.
    fn sync_members(&mut self) {
        let mut changed = false;
        for k in 0..self.n {
            let p = &self.peers[k];
            let member = p.present && p.state != AgentState::Leaving;
            if member == self.members[k] {
                continue;
            }
            self.members[k] = member;
            changed = true;
            let lock_step = self.step - self.closing_rounds;
            tracing::info!(
                agent = k,
                joined = member,
                lock_step,
                "team membership changed"
            );
            if let Some(ms) = &mut self.report.membership {
                ms.changes.push(MembershipChange {
                    agent: k,
                    joined: member,
                    lock_step,
                    env_steps: self.counters.env_steps,
                    phase: self.phase.as_str().to_owned(),
                    ..Default::default()
                });
                let until = self.step + self.venv.spec().max_steps as u64;
                self.transitions.push((ms.changes.len() - 1, until));
            }
        }
        if changed {
            self.venv.set_members(&self.members);
        }
    }

    /// Applies an event while stepping; returns whether an agent's presence or state may
    /// have changed (the membership of an open team follows those).
    fn absorb_stepping(&mut self, ev: Event) -> bool {
        let n = self.n;
        match ev {
            Event::Act {
                agent,
                step: s,
                actions: a,
            } => {
                if s != self.step {
                    self.counters.late_actions += 1;
                    return false;
                }
                if agent >= n || self.answered[agent] {
                    return false;
                }
                for (c, &x) in a.iter().enumerate() {
                    self.actions[c * n + agent] = x;
                }
                self.answered[agent] = true;
                // An answer proves presence, even before the liveliness token arrives.
                let p = &mut self.peers[agent];
                if p.present {
                    return false;
                }
                p.present = true;
                p.state = AgentState::Acting;
                p.since = Instant::now();
                true
            }
            Event::Status { agent, state, .. } => {
                if let Some(p) = self.peers.get_mut(agent) {
                    if state == AgentState::Updating {
                        self.anyone_updated = true;
                    }
                    p.state = state;
                    p.since = Instant::now();
                }
                true
            }
            Event::Presence { agent, alive } => {
                if let Some(p) = self.peers.get_mut(agent) {
                    if p.present != alive {
                        tracing::info!(agent, alive, step = self.step, "agent presence changed");
                    }
                    p.present = alive;
                    p.state = AgentState::Acting;
                    p.since = Instant::now();
                }
                true
            }
        }
    }

    /// Closes the open round and, if the run goes on, opens the next (publishes). Returns
    /// whether it goes on.
    fn advance(&mut self, bus: &dyn ServerBus) -> Result<bool> {
        let on = self.close_round(bus)?;
        if on {
            self.publish(bus);
        }
        Ok(on)
    }

    /// Closes the open round (everyone answered or their deadlines passed): counts the
    /// missing actions, steps every copy, switches to evaluation at the end of the
    /// training budget. Returns whether the run goes on (the caller then publishes).
    fn close_round(&mut self, bus: &dyn ServerBus) -> Result<bool> {
        let n = self.n;
        let b = self.b;
        if !self.anyone_updated && self.peers.iter().all(|p| p.state == AgentState::Acting) {
            self.latencies
                .record(self.published.elapsed().as_micros().min(u32::MAX as u128) as u32);
        }
        if !self.transitions.is_empty() {
            self.note_transitions();
        }
        for k in 0..n {
            self.missed[k] = false;
            if !self.answered[k] {
                if self.peers[k].present && self.peers[k].state != AgentState::Leaving {
                    self.counters.missed_actions[k] += 1;
                    self.missed[k] = true;
                    tracing::debug!(
                        agent = k,
                        step = self.step,
                        "action missed the deadline; no-op"
                    );
                } else {
                    self.counters.absent_steps[k] += 1;
                }
            }
        }
        // The observation after the last training step closes the agents' last rollout
        // (its rewards and dones complete the final transition and trigger the update);
        // the actions that answer it are not applied.
        if self.phase == Phase::Train && self.step >= self.train_lock_steps {
            self.report.train_seconds = self.train_start.elapsed().as_secs_f64();
            self.report.train_env_steps = self.counters.env_steps;
            // Step numbers stay monotonic on the bus; the counters count env steps only.
            self.step += 1;
            self.closing_rounds += 1;
            if self.cfg.eval_episodes == 0 {
                return Ok(false);
            }
            tracing::info!(step = self.step, "training budget spent; evaluating");
            self.phase = Phase::Eval;
            // The end of the budget cuts every training episode: the agents bootstrap
            // their last transition from the state it was in (its actions are not applied).
            for (k, fin) in self.final_obs.iter_mut().enumerate() {
                fin.clear();
                fin.extend_from_slice(self.venv.obs(k));
            }
            self.truncated.iter_mut().for_each(|t| *t = true);
            self.venv.reset_all();
            self.dones.iter_mut().for_each(|d| *d = true);
            self.successes.iter_mut().for_each(|s| *s = false);
            self.rewards
                .iter_mut()
                .for_each(|r| r.iter_mut().for_each(|x| *x = 0.0));
            self.missed.iter_mut().for_each(|m| *m = false);
            (self.eval_active, self.eval_started) = start_eval(b, self.cfg.eval_episodes);
            return Ok(true);
        }
        // Step every copy.
        let records = self.venv.step(&self.actions);
        let mut finished = Vec::new();
        self.successes.iter_mut().for_each(|s| *s = false);
        for r in records {
            self.successes[r.copy] = r.success;
            let ep = Episode {
                copy: r.copy as u32,
                returns: r.returns.clone(),
                success: r.success,
                steps: r.steps,
            };
            match self.phase {
                Phase::Train => {
                    self.train_acc.add(&r.returns, r.success, r.steps);
                    if self.step >= self.tail_from {
                        self.train_tail.add(&r.returns, r.success, r.steps);
                    }
                    let mean = r.returns.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
                    self.train_final = Some((mean, r.success, r.steps));
                    finished.push(ep);
                }
                Phase::Eval => {
                    if self.eval_active[r.copy] {
                        self.eval_acc.add(&r.returns, r.success, r.steps);
                        finished.push(ep);
                        if self.eval_started < self.cfg.eval_episodes {
                            self.eval_started += 1;
                        } else {
                            self.eval_active[r.copy] = false;
                        }
                    }
                }
            }
        }
        self.counters.episodes += finished.len() as u64;
        if !finished.is_empty() {
            self.episodes_out.write(self.step, self.phase, &finished)?;
            // For the launcher and other observers (the agents read the outcomes from
            // their observations' flags), batched and sent after the next observations,
            // off the lock-step's critical path.
            self.outbox.add(bus, self.step, self.phase, finished);
        }
        let r = self.venv.rewards();
        for (k, rk) in self.rewards.iter_mut().enumerate() {
            for (c, x) in rk.iter_mut().enumerate() {
                *x = r[c * n + k];
            }
        }
        self.dones.copy_from_slice(self.venv.dones());
        self.truncated.copy_from_slice(self.venv.truncated());
        for (k, fin) in self.final_obs.iter_mut().enumerate() {
            fin.clear();
            fin.extend_from_slice(self.venv.final_obs(k));
        }
        self.step += 1;
        self.counters.step = self.step - self.closing_rounds;
        if self.phase == Phase::Train {
            self.counters.env_steps += b as u64;
        }
        self.counters.malformed = bus.malformed();
        if self.last_counters.elapsed() >= self.cfg.counters_every {
            bus.counters(&encode(&self.counters));
            self.last_counters = Instant::now();
            self.episodes_out.flush()?;
        }
        // The end of the evaluation.
        if self.phase == Phase::Eval {
            match self.eval_clock {
                None => self.eval_clock = Some(Instant::now()),
                Some(_) => self.report.eval_lock_steps += 1,
            }
            let out_of_time = self
                .cfg
                .eval_time_limit
                .zip(self.eval_clock)
                .is_some_and(|(limit, t)| t.elapsed() >= limit);
            if self.eval_acc.n >= self.cfg.eval_episodes || out_of_time {
                return Ok(false);
            }
        }
        Ok(true)
    }

    /// Open teams: adds the round being closed to the transitions of the membership changes
    /// that are still under way.
    fn note_transitions(&mut self) {
        let stalled = (0..self.n).any(|k| {
            let p = &self.peers[k];
            !self.answered[k] && p.present && p.state == AgentState::Acting
        });
        let ms = self.published.elapsed().as_secs_f64() * 1e3;
        let step = self.step;
        let Some(m) = &mut self.report.membership else {
            return;
        };
        self.transitions.retain(|&(i, until)| {
            if let Some(c) = m.changes.get_mut(i) {
                c.transition_lock_steps += 1;
                c.stalled_lock_steps += stalled as u64;
                c.slowest_lock_step_ms = c.slowest_lock_step_ms.max(ms);
            }
            step + 1 < until
        });
    }

    /// The end of the run: the last episodes and counters, the shutdown, `env-stats.json`.
    fn finish(&mut self, bus: &dyn ServerBus) -> Result<ServeReport> {
        self.outbox.flush(bus);
        let report = &mut self.report;
        if self.phase == Phase::Train && report.train_seconds == 0.0 {
            report.train_seconds = self.train_start.elapsed().as_secs_f64();
            report.train_env_steps = self.counters.env_steps;
        }
        if let Some(t) = self.eval_clock {
            report.eval_seconds = t.elapsed().as_secs_f64();
        }
        report.steps = self.step - self.closing_rounds;
        report.train = self.train_acc.summary();
        report.train_last = match self.train_final {
            Some((r, s, t)) if self.train_tail.n == 0 => {
                let mut last = Acc::default();
                last.add(&[r as f32], s, t);
                last.summary()
            }
            _ => self.train_tail.summary(),
        };
        if self.phase == Phase::Eval && !report.interrupted {
            report.eval = Some(self.eval_acc.summary());
        }
        self.counters.malformed = bus.malformed();
        report.counters = self.counters.clone();
        report.lockstep = Latency {
            samples: self.latencies.len(),
            p50_us: self.latencies.quantile(0.5).unwrap_or(0.0),
            p99_us: self.latencies.quantile(0.99).unwrap_or(0.0),
        };
        report.peak_rss_kb = peak_rss_kb();
        report.cpu_seconds = runfiles::cpu_seconds().unwrap_or(0.0);
        bus.counters(&encode(&self.counters));
        let reason = if report.interrupted {
            "interrupted"
        } else {
            "done"
        };
        bus.control(&encode(&Control::Shutdown {
            reason: reason.into(),
        }));
        self.episodes_out.flush()?;
        self.episodes_out
            .finish(report.train_env_steps, report.eval.as_ref())?;
        if let Some(f) = &mut self.frames {
            f.flush()?;
        }
        if let Some(f) = &mut self.truth {
            f.flush()?;
        }
        if let Some(dir) = &self.cfg.run_dir {
            write_json_atomic(&dir.join("env-stats.json"), &*report)?;
        }
        Ok(report.clone())
    }
}

/// Finished episodes waiting to go on the bus as one [`EpisodeStats`] (one phase each).
struct EpisodeOutbox {
    episodes: Vec<Episode>,
    phase: Phase,
    step: u64,
    sent: Instant,
    buf: Vec<u8>,
}

impl EpisodeOutbox {
    fn new(phase: Phase) -> Self {
        Self {
            episodes: Vec::new(),
            phase,
            step: 0,
            sent: Instant::now(),
            buf: Vec::new(),
        }
    }

    /// Adds the episodes that ended at `step` (sending what waits first if it is of the
    /// other phase).
    fn add(&mut self, bus: &dyn ServerBus, step: u64, phase: Phase, finished: Vec<Episode>) {
        if phase != self.phase {
            self.flush(bus);
            self.phase = phase;
        }
        self.step = step;
        self.episodes.extend(finished);
    }

    /// Whether to send now: `every` has passed since the last payload, or one more step
    /// of `copies` episodes could overflow a payload ([`protocol::MAX_COPIES`] episodes).
    fn due(&self, every: Duration, copies: usize) -> bool {
        !self.episodes.is_empty()
            && (self.sent.elapsed() >= every || self.episodes.len() + copies > protocol::MAX_COPIES)
    }

    fn flush(&mut self, bus: &dyn ServerBus) {
        if self.episodes.is_empty() {
            return;
        }
        let stats = EpisodeStats {
            step: self.step,
            phase: self.phase,
            episodes: std::mem::take(&mut self.episodes),
        };
        encode_into(&stats, &mut self.buf);
        bus.episodes(&self.buf);
        self.sent = Instant::now();
    }
}

fn start_eval(copies: usize, episodes: u64) -> (Vec<bool>, u64) {
    let active: Vec<bool> = (0..copies).map(|c| (c as u64) < episodes).collect();
    let started = (copies as u64).min(episodes);
    (active, started)
}

/// Peak resident memory of this process (`VmHWM`), KiB; 0 where the kernel does not say
/// (not Linux).
fn peak_rss_kb() -> u64 {
    runfiles::peak_rss_kb().unwrap_or(0)
}

/// Writes `value` as pretty JSON to `path` atomically and durably
/// ([`runfiles::write_json_atomic`]).
fn write_json_atomic<T: Serialize>(path: &std::path::Path, value: &T) -> Result<()> {
    runfiles::write_json_atomic(path, value)?;
    Ok(())
}

/// One evaluation lock-step of copy 0 as `--record-frames` writes it: one JSON object
/// per line.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct Frame {
    /// The evaluation lock-step (0 at the start of the evaluation).
    pub step: u64,
    /// The grid as text, one string per row ([`VecEnv::render`]: `#` wall, `.` floor,
    /// `G` goal, `R`/`B` closed and `r`/`b` open doors, `F` food, digits the agents).
    pub grid: Vec<String>,
    /// Each agent's view, one string per row (`?` for cells it cannot see).
    pub views: Vec<Vec<String>>,
    /// Each agent's reward of the previous step.
    pub rewards: Vec<f32>,
    /// Whether the previous step ended the episode (this grid starts a new one).
    pub done: bool,
    /// Whether that episode was a success.
    pub success: bool,
}

impl Frame {
    /// Copy 0 of `venv` as it is now, with each agent's `rewards` of the previous step.
    pub fn capture(venv: &VecEnv, step: u64, rewards: Vec<f32>, done: bool, success: bool) -> Self {
        let lines = |t: String| t.lines().map(str::to_owned).collect::<Vec<_>>();
        Self {
            step,
            grid: lines(venv.render(0)),
            views: (0..venv.spec().agents)
                .map(|k| lines(venv.render_view(0, k)))
                .collect(),
            rewards,
            done,
            success,
        }
    }
}

/// Writes [`Frame`]s of copy 0, one line each.
struct FrameWriter {
    out: std::io::BufWriter<std::fs::File>,
}

impl FrameWriter {
    fn create(path: &std::path::Path) -> Result<Self> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        Ok(Self {
            out: std::io::BufWriter::new(std::fs::File::create(path)?),
        })
    }

    fn write(
        &mut self,
        step: u64,
        venv: &VecEnv,
        rewards: &[Vec<f32>],
        done: bool,
        success: bool,
    ) -> Result<()> {
        use std::io::Write;
        let rewards = rewards.iter().map(|r| r.first().copied().unwrap_or(0.0));
        let frame = Frame::capture(venv, step, rewards.collect(), done, success);
        let mut line = serde_json::to_string(&frame).map_err(std::io::Error::other)?;
        line.push('\n');
        self.out.write_all(line.as_bytes())?;
        Ok(())
    }

    fn flush(&mut self) -> Result<()> {
        use std::io::Write;
        self.out.flush()?;
        Ok(())
    }
}

/// Writes the ground truth of every copy and agent at each evaluation lock-step:
/// `step,copy,agent,<variables>` (the environment's [`crate::envs::Env::truth`] names), the
/// state each agent observes at that step, so a row joins the message the agent sends in
/// reply to it (`messages-agent-<k>.csv`: the same step, copy and sender).
struct TruthWriter {
    out: std::io::BufWriter<std::fs::File>,
    header: bool,
    line: String,
}

impl TruthWriter {
    fn create(path: &std::path::Path) -> Result<Self> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        Ok(Self {
            out: std::io::BufWriter::new(std::fs::File::create(path)?),
            header: false,
            line: String::new(),
        })
    }

    fn write(&mut self, step: u64, venv: &VecEnv) -> Result<()> {
        use std::fmt::Write as _;
        use std::io::Write;
        let agents = venv.spec().agents;
        self.line.clear();
        for copy in 0..venv.copies() {
            for agent in 0..agents {
                let vars = venv.truth(copy, agent);
                if !self.header {
                    self.line.push_str("step,copy,agent");
                    for (name, _) in &vars {
                        let _ = write!(self.line, ",{name}");
                    }
                    self.line.push('\n');
                    self.header = true;
                }
                let _ = write!(self.line, "{step},{copy},{agent}");
                for (_, v) in &vars {
                    let _ = write!(self.line, ",{v}");
                }
                self.line.push('\n');
            }
        }
        self.out.write_all(self.line.as_bytes())?;
        Ok(())
    }

    fn flush(&mut self) -> Result<()> {
        use std::io::Write;
        self.out.flush()?;
        Ok(())
    }
}

/// `episodes.csv`: one whole row per finished episode; and the team's curve in
/// TensorBoard.
struct EpisodeWriter {
    out: Option<std::io::BufWriter<std::fs::File>>,
    board: Option<TeamBoard>,
}

/// The team's training curve in an event file beside `episodes.csv`: the mean success,
/// episode length and return over windows of env steps (about 500 points per run, each
/// episode in one window), and the evaluation's figures at the end.
struct TeamBoard {
    events: runfiles::tensorboard::EventWriter,
    copies: u64,
    /// Env steps per window.
    window: u64,
    /// Where the current window ends.
    next: u64,
    acc: Acc,
}

/// Tags of an [`EpisodeSummary`]: success rate, episode length, mean return, episodes.
type SummaryTags = [&'static str; 4];
/// How long a take-over waits for the running agents to announce their steps.
const TAKE_OVER_WAIT: Duration = Duration::from_secs(3);

const TEAM_TAGS: SummaryTags = [
    "team/success_rate",
    "team/episode_length",
    "team/mean_return",
    "team/episodes",
];
const EVAL_TAGS: SummaryTags = [
    "eval/success_rate",
    "eval/episode_length",
    "eval/mean_return",
    "eval/episodes",
];

/// What of `episodes.csv` at `path` a run resumed at lock-step `start` keeps: the text
/// (`header`, then every whole training row of a lock-step before `start`) and those
/// episodes' figures (`tail_from`: the first lock-step of the budget's last tenth). A
/// header that is not `header` is an error: the file is another run's.
fn kept_rows(
    path: &std::path::Path,
    header: &str,
    start: u64,
    tail_from: u64,
) -> Result<(String, Kept)> {
    let text = std::fs::read_to_string(path)?;
    let mut lines = text.split_inclusive('\n');
    match lines.next() {
        Some(h) if h.trim_end() == header => {}
        _ => {
            return Err(Error::InvalidConfig(format!(
                "{} is not this run's (its header is not `{header}`): resume the run it \
                 belongs to, or start a new one",
                path.display()
            )))
        }
    }
    let mut out = format!("{header}\n");
    let mut kept = Kept::default();
    let width = header.split(',').count();
    for line in lines {
        // A row a kill cut short has no newline; it is done again.
        let Some(row) = line.strip_suffix('\n') else {
            break;
        };
        let f: Vec<&str> = row.split(',').collect();
        let parsed = (f.len() == width && f[1] == Phase::Train.as_str())
            .then(|| {
                let step: u64 = f[0].parse().ok()?;
                let success = f[3] == "1";
                let steps: u32 = f[4].parse().ok()?;
                let mean: f64 = f[5].parse().ok()?;
                Some((step, success, steps, mean))
            })
            .flatten();
        let Some((step, success, steps, mean)) = parsed else {
            continue;
        };
        if step >= start {
            continue;
        }
        let mean32 = [mean as f32];
        kept.train.add(&mean32, success, steps);
        if step >= tail_from {
            kept.tail.add(&mean32, success, steps);
        }
        kept.last = Some((mean, success, steps));
        out.push_str(line);
    }
    Ok((out, kept))
}

impl TeamBoard {
    /// `s` at `env_steps` under `tags`.
    fn summary(&mut self, env_steps: u64, tags: SummaryTags, s: &EpisodeSummary) -> Result<()> {
        let values = [
            s.success_rate,
            s.mean_steps,
            s.mean_reward,
            s.episodes as f64,
        ];
        self.events
            .scalars(env_steps, tags.into_iter().zip(values))?;
        Ok(())
    }

    /// Writes the current window's means at `env_steps`, if it holds an episode.
    fn point(&mut self, env_steps: u64) -> Result<()> {
        if self.acc.n == 0 {
            return Ok(());
        }
        let s = std::mem::take(&mut self.acc).summary();
        self.summary(env_steps, TEAM_TAGS, &s)
    }
}

/// The training episodes of `episodes.csv` that a resumed run keeps: all of them, those
/// of the last tenth of the budget, and the last one.
#[derive(Default)]
struct Kept {
    train: Acc,
    tail: Acc,
    last: Option<(f64, bool, u32)>,
}

impl EpisodeWriter {
    /// Opens `episodes.csv` and the team's event file in the run folder. A run from its
    /// start writes a new `episodes.csv`; a resumed one ([`ServeConfig::start_step`])
    /// keeps the whole training rows before its first lock-step, drops the rest (the
    /// lock-steps it does again, and a row a kill cut in half) and appends.
    fn open(cfg: &ServeConfig, agents: usize) -> Result<(Self, Kept)> {
        use std::io::Write;
        let Some(dir) = &cfg.run_dir else {
            let none = Self {
                out: None,
                board: None,
            };
            return Ok((none, Kept::default()));
        };
        std::fs::create_dir_all(dir)?;
        let mut header = String::from("step,phase,copy,success,steps,mean_return");
        for k in 0..agents {
            header.push_str(&format!(",return_{k}"));
        }
        let path = dir.join("episodes.csv");
        let copies = cfg.copies.max(1) as u64;
        let train_lock_steps = cfg.train_steps.div_ceil(copies);
        let start = cfg.start_step.min(train_lock_steps);
        // A take-over keeps every training row its predecessor wrote: nothing is done
        // again.
        let keep_before = if cfg.take_over {
            train_lock_steps
        } else {
            start
        };
        let (f, kept) = if keep_before > 0 && path.exists() {
            let tail_from = train_lock_steps - train_lock_steps / 10;
            let (text, kept) = kept_rows(&path, &header, keep_before, tail_from)?;
            runfiles::write_atomic(&path, text.as_bytes())?;
            let f = std::fs::OpenOptions::new().append(true).open(&path)?;
            (f, kept)
        } else {
            let mut f = std::fs::File::create(&path)?;
            writeln!(f, "{header}")?;
            (f, Kept::default())
        };
        let mut events = runfiles::tensorboard::EventWriter::create(dir)?;
        events.json_text("config", cfg)?;
        let window = (cfg.train_steps / 500).max(copies);
        let writer = Self {
            out: Some(std::io::BufWriter::new(f)),
            board: Some(TeamBoard {
                events,
                copies,
                window,
                // A resumed run's first window ends where the earlier run's next would.
                next: (start * copies / window + 1) * window,
                acc: Acc::default(),
            }),
        };
        Ok((writer, kept))
    }

    fn write(&mut self, step: u64, phase: Phase, eps: &[Episode]) -> Result<()> {
        use std::io::Write;
        let Some(f) = &mut self.out else {
            return Ok(());
        };
        let phase_name = phase.as_str();
        for e in eps {
            let mean = e.returns.iter().sum::<f32>() / e.returns.len().max(1) as f32;
            let mut line = format!(
                "{step},{phase_name},{},{},{},{mean:.5}",
                e.copy, e.success as u8, e.steps
            );
            for r in &e.returns {
                line.push_str(&format!(",{r:.5}"));
            }
            line.push('\n');
            f.write_all(line.as_bytes())?;
        }
        if let (Some(b), Phase::Train) = (&mut self.board, phase) {
            for e in eps {
                b.acc.add(&e.returns, e.success, e.steps);
            }
            let env_steps = (step + 1) * b.copies;
            if env_steps >= b.next {
                b.point(env_steps)?;
                b.next = env_steps + b.window;
            }
        }
        Ok(())
    }

    /// The last training window at `train_env_steps`, and the evaluation's figures there.
    fn finish(&mut self, train_env_steps: u64, eval: Option<&EpisodeSummary>) -> Result<()> {
        let Some(b) = &mut self.board else {
            return Ok(());
        };
        b.point(train_env_steps)?;
        if let Some(e) = eval {
            b.summary(train_env_steps, EVAL_TAGS, e)?;
        }
        b.events.sync()?;
        Ok(())
    }

    fn flush(&mut self) -> Result<()> {
        use std::io::Write;
        if let Some(f) = &mut self.out {
            f.flush()?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::cell::RefCell;

    use protocol::{decode, Expect};

    use super::*;

    /// Keeps what goes out on the episodes key.
    #[derive(Default)]
    struct Sent(RefCell<Vec<EpisodeStats>>);

    impl ServerBus for Sent {
        fn obs(&self, _: usize, _: &[u8]) {}
        fn episodes(&self, payload: &[u8]) {
            let st = decode::<EpisodeStats>(payload, &Expect::default())
                .unwrap_or_else(|e| panic!("the outbox sent a bad payload: {e}"));
            self.0.borrow_mut().push(st);
        }
        fn counters(&self, _: &[u8]) {}
        fn control(&self, _: &[u8]) {}
        fn malformed(&self) -> u64 {
            0
        }
    }

    fn episodes(n: usize) -> Vec<Episode> {
        (0..n)
            .map(|c| Episode {
                copy: c as u32,
                returns: vec![1.0, 0.0],
                success: c % 2 == 0,
                steps: 3,
            })
            .collect()
    }

    /// A training-only run of `env` in `copies` copies for `train_steps` env steps, with
    /// deadlines of 5 s (`open_team`: see [`ServeConfig::open_team`]).
    fn training(
        env: EnvConfig,
        copies: usize,
        train_steps: u64,
        open_team: Option<usize>,
    ) -> ServeConfig {
        ServeConfig {
            env,
            copies,
            seed: 1,
            train_steps,
            start_step: 0,
            take_over: false,
            eval_episodes: 0,
            step_deadline: Duration::from_secs(5),
            update_timeout: Duration::from_secs(5),
            join_timeout: Some(Duration::from_secs(10)),
            run_dir: None,
            counters_every: Duration::from_millis(250),
            eval_time_limit: None,
            record_frames: None,
            record_truth: None,
            open_team,
            build: BuildInfo::default(),
        }
    }

    /// Everything an observation is handed to the test with: agent, payload, thread.
    type Published = (usize, Obs, std::thread::ThreadId);

    /// A server for `cfg` whose observations come out of the returned receiver.
    fn on_wire(cfg: &ServeConfig) -> (Arc<Server>, std::sync::mpsc::Receiver<Published>) {
        let (tx, rx) = std::sync::mpsc::channel();
        let server = Server::new(
            cfg,
            Arc::new(Wire(Mutex::new(tx))),
            Arc::new(AtomicBool::new(false)),
        )
        .unwrap();
        (Arc::new(server), rx)
    }

    /// Hands every observation, with the thread that published it, to the test.
    struct Wire(Mutex<std::sync::mpsc::Sender<Published>>);

    impl ServerBus for Wire {
        fn obs(&self, agent: usize, payload: &[u8]) {
            let o = decode::<Obs>(payload, &Expect::default())
                .unwrap_or_else(|e| panic!("the server sent a bad observation: {e}"));
            if let Ok(tx) = self.0.lock() {
                let _ = tx.send((agent, o, std::thread::current().id()));
            }
        }
        fn episodes(&self, _: &[u8]) {}
        fn counters(&self, _: &[u8]) {}
        fn control(&self, _: &[u8]) {}
        fn malformed(&self) -> u64 {
            0
        }
    }

    /// The action that completes a round closes it on the thread that handed it in (the
    /// next observations go out from there); a missing action is closed by the step
    /// loop at its deadline, becomes the no-op and is counted.
    #[test]
    fn the_last_action_steps_on_its_own_thread_and_deadlines_on_the_step_loop() {
        use crate::envs::EnvName;
        let env = EnvConfig::new(EnvName::Bottleneck, Some(2)).unwrap();
        let mut cfg = training(env, 2, 2 * 4, None);
        cfg.seed = 3;
        cfg.step_deadline = Duration::from_millis(50);
        let (server, rx) = on_wire(&cfg);
        let looping = {
            let s = server.clone();
            std::thread::spawn(move || (std::thread::current().id(), s.run()))
        };
        for agent in 0..2 {
            server.handle(Event::Presence { agent, alive: true });
        }
        let me = std::thread::current().id();
        let next = || {
            let mut got: Vec<(usize, Obs, std::thread::ThreadId)> = (0..2)
                .map(|_| rx.recv_timeout(Duration::from_secs(5)).unwrap())
                .collect();
            got.sort_by_key(|g| g.0);
            assert_eq!(got[0].1.step, got[1].1.step, "one round at a time");
            got
        };
        let act = |agent: usize, step: u64| Event::Act {
            agent,
            step,
            actions: vec![0, 0],
        };
        // Step 0: published by the step loop once both agents are present.
        let r0 = next();
        assert_ne!(r0[0].2, me);
        // Both answer: the second action closes the round here.
        server.handle(act(0, 0));
        server.handle(act(1, 0));
        let r1 = next();
        assert_eq!((r1[0].1.step, r1[0].2, r1[1].2), (1, me, me));
        assert!(!r1[1].1.missed);
        // Agent 1 is silent: the step loop closes the round at the deadline.
        server.handle(act(0, 1));
        let r2 = next();
        assert_eq!(r2[0].1.step, 2);
        assert_ne!(r2[0].2, me, "a deadline is the step loop's");
        assert!(r2[1].1.missed && !r2[0].1.missed);
        // A late answer to step 1 is counted, not applied.
        server.handle(act(1, 1));
        for step in 2..4 {
            server.handle(act(0, step));
            server.handle(act(1, step));
            assert_eq!(next()[0].1.step, step + 1);
        }
        // The observation after the last training step closes the rollouts; its answers
        // end the run.
        server.handle(act(0, 4));
        server.handle(act(1, 4));
        let (loop_thread, report) = looping.join().unwrap();
        let report = report.unwrap();
        assert_ne!(loop_thread, me);
        assert_eq!(report.steps, 4);
        assert_eq!(report.train_env_steps, 8);
        assert_eq!(report.counters.missed_actions, vec![0, 1]);
        assert_eq!(report.counters.late_actions, 1);
        assert!(!report.interrupted);
    }

    /// A take-over goes on after the newest step the running agents announce (not from
    /// its own, older start), cuts every episode in flight, and keeps episodes.csv.
    #[test]
    fn a_take_over_goes_on_after_the_agents_newest_step_and_cuts_the_episodes() {
        use crate::envs::EnvName;
        let dir = tempfile::tempdir().unwrap();
        let env = EnvConfig::new(EnvName::Bottleneck, Some(2)).unwrap();
        let mut cfg = training(env, 2, 2 * 40, None);
        cfg.run_dir = Some(dir.path().to_owned());
        cfg.start_step = 10;
        cfg.take_over = true;
        let header = "step,phase,copy,success,steps,mean_return,return_0,return_1";
        let rows =
            format!("{header}\n3,train,0,1,4,0.50000,0.5,0.5\n14,train,1,0,16,0.00000,0,0\n");
        std::fs::write(dir.path().join("episodes.csv"), &rows).unwrap();
        let (server, rx) = on_wire(&cfg);
        let looping = {
            let s = server.clone();
            std::thread::spawn(move || s.run())
        };
        for agent in 0..2 {
            server.handle(Event::Presence { agent, alive: true });
        }
        // Agent 0 acted on step 16 before the old server died, agent 1 on 15.
        for (agent, step) in [(0, 16), (1, 15)] {
            server.handle(Event::Status {
                agent,
                state: AgentState::Acting,
                step,
            });
        }
        let first: Vec<Obs> = (0..2)
            .map(|_| rx.recv_timeout(Duration::from_secs(5)).unwrap().1)
            .collect();
        for o in &first {
            assert_eq!((o.step, o.phase), (17, Phase::Train));
            assert_eq!(o.dones, [true, true], "every episode in flight is cut");
            assert_eq!(o.successes, [false, false]);
            assert_eq!(o.truncated, [false, false]);
        }
        for step in 17..=40 {
            for agent in 0..2 {
                server.handle(Event::Act {
                    agent,
                    step,
                    actions: vec![0, 0],
                });
            }
        }
        let report = looping.join().unwrap().unwrap();
        assert_eq!(report.took_over_at, Some(17));
        assert_eq!(report.cut_episodes, 2);
        assert_eq!(report.train_env_steps, 80);
        assert_eq!(report.counters.missed_actions, vec![0, 0]);
        let text = std::fs::read_to_string(dir.path().join("episodes.csv")).unwrap();
        assert!(
            text.starts_with(&rows),
            "the earlier rows are kept:\n{text}"
        );
    }

    /// An open team of capacity 3 that starts with agents 0 and 1: agent 2's body enters
    /// each copy at its next episode start after it appears, agent 1's leaves the same
    /// way after it vanishes, and both changes are in the report with their transitions.
    #[test]
    fn an_open_team_takes_bodies_in_and_out_at_episode_starts() {
        use crate::envs::EnvName;
        let mut env = EnvConfig::new(EnvName::Lbf, Some(3)).unwrap();
        env.max_steps = Some(4);
        let cfg = training(env, 2, 2 * 20, Some(2));
        let (server, rx) = on_wire(&cfg);
        let looping = {
            let s = server.clone();
            std::thread::spawn(move || s.run())
        };
        // Two of three are enough to start.
        for agent in 0..2 {
            server.handle(Event::Presence { agent, alive: true });
        }
        let d = cfg.env.spec().obs_dim;
        // One round: every agent's observation; per agent and copy, whether it has a body.
        let round = || {
            let mut got: Vec<(usize, Obs)> = (0..3)
                .map(|_| {
                    let (k, o, _) = rx.recv_timeout(Duration::from_secs(5)).unwrap();
                    (k, o)
                })
                .collect();
            got.sort_by_key(|g| g.0);
            let step = got[0].1.step;
            let bodies: Vec<Vec<bool>> = got
                .iter()
                .map(|(_, o)| o.obs.chunks(d).map(|f| f.contains(&1)).collect())
                .collect();
            (step, bodies, got)
        };
        let act = |agent: usize, step: u64| Event::Act {
            agent,
            step,
            actions: vec![0, 0],
        };
        let (s0, b0, _) = round();
        assert_eq!(b0, [vec![true; 2], vec![true; 2], vec![false; 2]]);
        // Agent 2 appears during step 0: no body until the episodes end (4 lock-steps).
        server.handle(Event::Presence {
            agent: 2,
            alive: true,
        });
        let mut step = s0;
        let mut seen = Vec::new();
        for _ in 0..5 {
            for k in 0..3 {
                server.handle(act(k, step));
            }
            let (s, b, got) = round();
            step = s;
            seen.push(b[2].clone());
            if s == 4 {
                // The step that ended the episodes paid agent 2 nothing.
                assert_eq!(got[2].1.rewards, [0.0, 0.0]);
                assert!(got[2].1.dones.iter().all(|&x| x));
            }
        }
        assert_eq!(seen[..3], [vec![false; 2], vec![false; 2], vec![false; 2]]);
        assert_eq!(seen[3], vec![true; 2], "in at the episode start");
        // Agent 1 vanishes: it keeps its body to the end of the running episodes.
        server.handle(Event::Presence {
            agent: 1,
            alive: false,
        });
        let mut gone = Vec::new();
        while step < 20 {
            for k in [0, 2] {
                server.handle(act(k, step));
            }
            let (s, b, _) = round();
            step = s;
            gone.push(b[1].clone());
        }
        assert_eq!(gone[0], vec![true; 2]);
        assert_eq!(
            gone[gone.len() - 1],
            vec![false; 2],
            "out at the next episode start"
        );
        for k in [0, 2] {
            server.handle(act(k, step));
        }
        let report = looping.join().unwrap().unwrap();
        let m = report
            .membership
            .expect("an open team reports its membership");
        assert_eq!((m.capacity, m.start.clone()), (3, vec![0, 1]));
        let changes: Vec<(usize, bool, u64)> = m
            .changes
            .iter()
            .map(|c| (c.agent, c.joined, c.lock_step))
            .collect();
        assert_eq!(changes, [(2, true, 0), (1, false, 5)]);
        for c in &m.changes {
            assert_eq!(c.transition_lock_steps, 4, "{c:?}");
            assert_eq!(c.stalled_lock_steps, 0, "everyone present answered");
            assert_eq!(c.phase, "train");
        }
        // Absent agents are counted as such, not as missing their deadline.
        assert_eq!(report.counters.missed_actions, [0, 0, 0]);
        assert!(report.counters.absent_steps[1] > 0);
    }

    #[test]
    fn a_fixed_team_env_refuses_an_open_team() {
        use crate::envs::EnvName;
        let env = EnvConfig::new(EnvName::Bottleneck, Some(3)).unwrap();
        let cfg = training(env, 1, 10, Some(2));
        let (tx, _rx) = std::sync::mpsc::channel();
        let bus = Arc::new(Wire(Mutex::new(tx)));
        let err = Server::new(&cfg, bus, Arc::new(AtomicBool::new(false)))
            .err()
            .expect("refused");
        assert!(
            err.to_string().contains("bottleneck cannot take agents"),
            "{err}"
        );
    }

    #[test]
    fn the_episode_outbox_batches_by_time_size_and_phase() {
        let bus = Sent::default();
        let every = Duration::from_secs(3600);
        let mut o = EpisodeOutbox::new(Phase::Train);
        assert!(!o.due(Duration::ZERO, 16), "nothing to send");
        o.add(&bus, 1, Phase::Train, episodes(5));
        o.add(&bus, 2, Phase::Train, episodes(7));
        assert!(!o.due(every, 16), "neither time nor size is up");
        assert!(o.due(Duration::ZERO, 16), "time is up");
        // One more step of 4085 copies could overflow a payload of MAX_COPIES episodes.
        assert!(o.due(every, protocol::MAX_COPIES - 11));
        assert!(!o.due(every, protocol::MAX_COPIES - 12));
        // A phase change sends the other phase's episodes first.
        o.add(&bus, 3, Phase::Eval, episodes(2));
        o.flush(&bus);
        o.flush(&bus);
        let sent = bus.0.borrow();
        assert_eq!(sent.len(), 2, "an empty outbox sends nothing");
        assert_eq!(
            (sent[0].phase, sent[0].step, sent[0].episodes.len()),
            (Phase::Train, 2, 12)
        );
        assert_eq!(
            (sent[1].phase, sent[1].step, sent[1].episodes.len()),
            (Phase::Eval, 3, 2)
        );
        assert_eq!(
            sent[0].episodes[5..],
            episodes(7)[..],
            "in order, none lost"
        );
    }

    #[test]
    fn a_resumed_run_keeps_the_whole_training_rows_before_its_start() {
        use crate::envs::EnvName;
        let dir = std::env::temp_dir().join(format!("cc-resume-episodes-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut cfg = training(
            EnvConfig::new(EnvName::ClosedRooms, None).unwrap(),
            2,
            40,
            None,
        );
        cfg.run_dir = Some(dir.clone());
        cfg.start_step = 10;
        let path = dir.join("episodes.csv");
        let header = "step,phase,copy,success,steps,mean_return,return_0,return_1";
        // Rows before lock-step 10 stay (18 is in the last tenth of 20 lock-steps: no
        // such row here); 12 is done again; an evaluation row and a row cut by a kill go.
        std::fs::write(
            &path,
            format!(
                "{header}\n3,train,0,1,4,0.50000,0.5,0.5\n9,train,1,0,16,0.00000,0,0\n\
                 12,train,0,1,3,1.00000,1,1\n2,eval,0,1,3,1.0,1,1\n13,train,1,1"
            ),
        )
        .unwrap();
        let (mut w, kept) = EpisodeWriter::open(&cfg, 2).unwrap();
        assert_eq!(kept.train.n, 2);
        assert_eq!(kept.train.success, 1);
        assert_eq!(kept.train.steps, 20);
        assert_eq!(kept.tail.n, 0);
        assert_eq!(kept.last, Some((0.0, false, 16)));
        let ep = Episode {
            copy: 1,
            returns: vec![1.0, 1.0],
            success: true,
            steps: 5,
        };
        w.write(10, Phase::Train, &[ep]).unwrap();
        w.flush().unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(
            text,
            format!(
                "{header}\n3,train,0,1,4,0.50000,0.5,0.5\n9,train,1,0,16,0.00000,0,0\n\
                 10,train,1,1,5,1.00000,1.00000,1.00000\n"
            )
        );
        // Another run's file is not appended to.
        std::fs::write(&path, "a,b\n1,2\n").unwrap();
        let err = EpisodeWriter::open(&cfg, 2)
            .err()
            .expect("another run's file");
        assert!(err.to_string().contains("episodes.csv"), "{err}");
        // A run from its start writes a new file.
        cfg.start_step = 0;
        let (_, kept) = EpisodeWriter::open(&cfg, 2).unwrap();
        assert_eq!(kept.train.n, 0);
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            format!("{header}\n")
        );
        drop(w);
        std::fs::remove_dir_all(&dir).ok();
    }
}
