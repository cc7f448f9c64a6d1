//! The lock-step server of DESIGN §4, independent of the transport.
//!
//! [`run`] steps a [`VecEnv`] for the agents that talk to it through a [`ServerBus`]
//! (outgoing payloads) and a channel of [`Event`]s (incoming actions, statuses and
//! presence changes, already decoded and validated by the receive path). It publishes each
//! agent only its own observation, steps when every present agent has answered or its
//! deadline passed (a missing action becomes the no-op and is counted), waits for agents
//! that announced an update (bounded by the update timeout), and does not wait for agents
//! that vanished from liveliness. The zenoh side lives in [`crate::zenoh_bus`].

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

use protocol::{
    encode, encode_into, AgentState, Control, EnvCounters, Episode, EpisodeStats, Obs, Phase,
};
use serde::Serialize;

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

/// Mean reward, success rate and steps over a set of episodes.
#[derive(Clone, Debug, Default, PartialEq, Serialize, serde::Deserialize)]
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

/// Lock-step latency figures (obs published → all actions in), in microseconds.
#[derive(Clone, Debug, Default, PartialEq, Serialize, serde::Deserialize)]
pub struct Latency {
    /// Steps measured (acting steps only: steps during which nobody updated).
    pub samples: u64,
    /// Median.
    pub p50_us: f64,
    /// 99th percentile.
    pub p99_us: f64,
}

/// What a serve run did; written to `env-stats.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, serde::Deserialize)]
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
}

/// Per-agent bookkeeping of the step loop.
#[derive(Clone, Copy, Debug)]
struct Peer {
    present: bool,
    state: AgentState,
    /// When the current state began (an agent back from an update gets a fresh deadline).
    since: Instant,
}

/// Runs the lock-step loop until the budget is spent or `cancel` is set.
pub fn run(
    cfg: &ServeConfig,
    bus: &dyn ServerBus,
    events: &Receiver<Event>,
    cancel: &AtomicBool,
) -> Result<ServeReport> {
    let mut venv = VecEnv::new(&cfg.env, cfg.copies, cfg.seed)?;
    let spec = venv.spec().clone();
    let n = spec.agents;
    let b = cfg.copies;
    let noop = spec.noop_action;
    if cfg.train_steps == 0 && cfg.eval_episodes == 0 {
        return Err(Error::InvalidConfig(
            "nothing to do: both the training budget and the evaluation episodes are 0".into(),
        ));
    }
    let mut episodes_out = EpisodeWriter::open(cfg.run_dir.as_ref(), n)?;

    let now = Instant::now();
    let mut peers = vec![
        Peer {
            present: false,
            state: AgentState::Acting,
            since: now,
        };
        n
    ];
    wait_for_agents(cfg, events, &mut peers, cancel)?;

    let mut counters = EnvCounters {
        missed_actions: vec![0; n],
        absent_steps: vec![0; n],
        ..Default::default()
    };
    let mut report = ServeReport {
        env: spec.name.as_str().to_owned(),
        agents: n,
        copies: b,
        ..Default::default()
    };

    let train_lock_steps = cfg.train_steps.div_ceil(b as u64);
    let mut phase = if train_lock_steps > 0 {
        Phase::Train
    } else {
        Phase::Eval
    };
    venv.reset_all();
    let mut dones = vec![phase == Phase::Eval; b];
    // Whether the episode that ended in each copy at the last step was a success.
    let mut successes = vec![false; b];
    let mut rewards = vec![vec![0.0f32; b]; n];
    let mut missed = vec![false; n];
    let mut actions = vec![noop; b * n];
    let mut answered = vec![false; n];
    let mut buf = Vec::with_capacity(b * spec.obs_dim + 64);
    let mut obs = Obs {
        step: 0,
        phase,
        obs: Vec::with_capacity(b * spec.obs_dim),
        rewards: Vec::with_capacity(b),
        dones: Vec::with_capacity(b),
        successes: Vec::with_capacity(b),
        missed: false,
    };
    let mut train_acc = Acc::default();
    // The last tenth of the training lock-steps, for `train_last`, and the very last
    // episode in case none ended in it (constant memory, whatever the budget).
    let tail_from = train_lock_steps - train_lock_steps / 10;
    let mut train_tail = Acc::default();
    let mut train_final: Option<(f64, bool, u32)> = None;
    let mut eval_acc = Acc::default();
    let mut eval_active: Vec<bool> = Vec::new();
    let mut eval_started = 0u64;
    let mut latencies = LatencyHist::default();
    // Finished episodes not yet on the bus: they go out with the counters' cadence (or
    // when a payload would be full, or at a phase change), not one payload per lock-step.
    let mut outbox = EpisodeOutbox::new(phase);
    let train_start = Instant::now();
    // Set at the end of the first evaluation lock-step; the steps after it are counted.
    let mut eval_clock: Option<Instant> = None;
    let mut last_counters = Instant::now();
    let mut step: u64 = 0;
    let mut closing_rounds: u64 = 0;
    if phase == Phase::Eval {
        (eval_active, eval_started) = start_eval(b, cfg.eval_episodes);
    }

    loop {
        if cancel.load(Ordering::Relaxed) {
            report.interrupted = true;
            break;
        }
        // 1. Publish each agent its own observation.
        for k in 0..n {
            obs.step = step;
            obs.phase = phase;
            obs.obs.clear();
            obs.obs.extend_from_slice(venv.obs(k));
            obs.rewards.clear();
            obs.rewards.extend_from_slice(&rewards[k]);
            obs.dones.clear();
            obs.dones.extend_from_slice(&dones);
            obs.successes.clear();
            obs.successes.extend_from_slice(&successes);
            obs.missed = missed[k];
            encode_into(&obs, &mut buf);
            bus.obs(k, &buf);
        }
        let published = Instant::now();
        if outbox.due(cfg.counters_every, b) {
            outbox.flush(bus);
        }
        // 2. Collect actions until everyone present answered or their deadline passed.
        answered.iter_mut().for_each(|a| *a = false);
        actions.iter_mut().for_each(|a| *a = noop);
        let mut anyone_updated = false;
        loop {
            let now = Instant::now();
            let mut next: Option<Instant> = None;
            let mut waiting = false;
            for (k, p) in peers.iter().enumerate() {
                if answered[k] || !p.present {
                    continue;
                }
                let due = match p.state {
                    AgentState::Updating => p.since + cfg.update_timeout,
                    AgentState::Acting => published.max(p.since) + cfg.step_deadline,
                    AgentState::Leaving => continue,
                };
                if due > now {
                    waiting = true;
                    next = Some(next.map_or(due, |d: Instant| d.min(due)));
                }
            }
            if !waiting {
                break;
            }
            let timeout = next.map_or(Duration::ZERO, |d| d.saturating_duration_since(now));
            match events.recv_timeout(timeout) {
                Ok(ev) => handle_event(
                    ev,
                    step,
                    &mut peers,
                    &mut answered,
                    &mut actions,
                    n,
                    &mut counters,
                    &mut anyone_updated,
                ),
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => {
                    return Err(Error::Zenoh("the receive path closed".into()))
                }
            }
            if cancel.load(Ordering::Relaxed) {
                break;
            }
        }
        if !anyone_updated && peers.iter().all(|p| p.state == AgentState::Acting) {
            latencies.record(published.elapsed().as_micros().min(u32::MAX as u128) as u32);
        }
        for k in 0..n {
            missed[k] = false;
            if !answered[k] {
                if peers[k].present && peers[k].state != AgentState::Leaving {
                    counters.missed_actions[k] += 1;
                    missed[k] = true;
                    tracing::debug!(agent = k, step, "action missed the deadline; no-op");
                } else {
                    counters.absent_steps[k] += 1;
                }
            }
        }
        // The observation after the last training step closes the agents' last rollout
        // (its rewards and dones complete the final transition and trigger the update);
        // the actions that answer it are not applied.
        if phase == Phase::Train && step >= train_lock_steps {
            report.train_seconds = train_start.elapsed().as_secs_f64();
            report.train_env_steps = counters.env_steps;
            // Step numbers stay monotonic on the bus; the counters count env steps only.
            step += 1;
            closing_rounds += 1;
            if cfg.eval_episodes == 0 {
                break;
            }
            tracing::info!(step, "training budget spent; evaluating");
            phase = Phase::Eval;
            venv.reset_all();
            dones.iter_mut().for_each(|d| *d = true);
            successes.iter_mut().for_each(|s| *s = false);
            rewards
                .iter_mut()
                .for_each(|r| r.iter_mut().for_each(|x| *x = 0.0));
            missed.iter_mut().for_each(|m| *m = false);
            (eval_active, eval_started) = start_eval(b, cfg.eval_episodes);
            continue;
        }
        // 3. Step every copy.
        let records = venv.step(&actions);
        let mut finished = Vec::new();
        successes.iter_mut().for_each(|s| *s = false);
        for r in records {
            successes[r.copy] = r.success;
            let ep = Episode {
                copy: r.copy as u32,
                returns: r.returns.clone(),
                success: r.success,
                steps: r.steps,
            };
            match phase {
                Phase::Train => {
                    train_acc.add(&r.returns, r.success, r.steps);
                    if step >= tail_from {
                        train_tail.add(&r.returns, r.success, r.steps);
                    }
                    let mean = r.returns.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
                    train_final = Some((mean, r.success, r.steps));
                    finished.push(ep);
                }
                Phase::Eval => {
                    if eval_active[r.copy] {
                        eval_acc.add(&r.returns, r.success, r.steps);
                        finished.push(ep);
                        if eval_started < cfg.eval_episodes {
                            eval_started += 1;
                        } else {
                            eval_active[r.copy] = false;
                        }
                    }
                }
            }
        }
        counters.episodes += finished.len() as u64;
        if !finished.is_empty() {
            episodes_out.write(step, phase, &finished)?;
            // For the launcher and other observers (the agents read the outcomes from
            // their observations' flags), batched and sent after the next observations,
            // off the lock-step's critical path.
            outbox.add(bus, step, phase, finished);
        }
        let r = venv.rewards();
        for (k, rk) in rewards.iter_mut().enumerate() {
            for (c, x) in rk.iter_mut().enumerate() {
                *x = r[c * n + k];
            }
        }
        dones.copy_from_slice(venv.dones());
        step += 1;
        counters.step = step - closing_rounds;
        if phase == Phase::Train {
            counters.env_steps += b as u64;
        }
        counters.malformed = bus.malformed();
        if last_counters.elapsed() >= cfg.counters_every {
            bus.counters(&encode(&counters));
            last_counters = Instant::now();
            episodes_out.flush()?;
        }
        // 4. The end of the evaluation.
        if phase == Phase::Eval {
            match eval_clock {
                None => eval_clock = Some(Instant::now()),
                Some(_) => report.eval_lock_steps += 1,
            }
            let out_of_time = cfg
                .eval_time_limit
                .zip(eval_clock)
                .is_some_and(|(limit, t)| t.elapsed() >= limit);
            if eval_acc.n >= cfg.eval_episodes || out_of_time {
                break;
            }
        }
    }
    outbox.flush(bus);
    if phase == Phase::Train && report.train_seconds == 0.0 {
        report.train_seconds = train_start.elapsed().as_secs_f64();
        report.train_env_steps = counters.env_steps;
    }
    if let Some(t) = eval_clock {
        report.eval_seconds = t.elapsed().as_secs_f64();
    }
    report.steps = step - closing_rounds;
    report.train = train_acc.summary();
    report.train_last = match train_final {
        Some((r, s, t)) if train_tail.n == 0 => {
            let mut last = Acc::default();
            last.add(&[r as f32], s, t);
            last.summary()
        }
        _ => train_tail.summary(),
    };
    if phase == Phase::Eval && !report.interrupted {
        report.eval = Some(eval_acc.summary());
    }
    counters.malformed = bus.malformed();
    report.counters = counters.clone();
    report.lockstep = Latency {
        samples: latencies.len(),
        p50_us: latencies.quantile(0.5).unwrap_or(0.0),
        p99_us: latencies.quantile(0.99).unwrap_or(0.0),
    };
    report.peak_rss_kb = peak_rss_kb();
    bus.counters(&encode(&counters));
    let reason = if report.interrupted {
        "interrupted"
    } else {
        "done"
    };
    bus.control(&encode(&Control::Shutdown {
        reason: reason.into(),
    }));
    episodes_out.flush()?;
    if let Some(dir) = &cfg.run_dir {
        write_json_atomic(&dir.join("env-stats.json"), &report)?;
    }
    Ok(report)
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

#[allow(clippy::too_many_arguments)]
fn handle_event(
    ev: Event,
    step: u64,
    peers: &mut [Peer],
    answered: &mut [bool],
    actions: &mut [u8],
    n: usize,
    counters: &mut EnvCounters,
    anyone_updated: &mut bool,
) {
    match ev {
        Event::Act {
            agent,
            step: s,
            actions: a,
        } => {
            if s != step {
                counters.late_actions += 1;
                return;
            }
            if agent >= n || answered[agent] {
                return;
            }
            for (c, &x) in a.iter().enumerate() {
                actions[c * n + agent] = x;
            }
            answered[agent] = true;
            // An answer proves presence, even before the liveliness token arrives.
            if !peers[agent].present {
                peers[agent].present = true;
                peers[agent].state = AgentState::Acting;
                peers[agent].since = Instant::now();
            }
        }
        Event::Status { agent, state } => {
            if let Some(p) = peers.get_mut(agent) {
                if state == AgentState::Updating {
                    *anyone_updated = true;
                }
                p.state = state;
                p.since = Instant::now();
            }
        }
        Event::Presence { agent, alive } => {
            if let Some(p) = peers.get_mut(agent) {
                if p.present != alive {
                    tracing::info!(agent, alive, step, "agent presence changed");
                }
                p.present = alive;
                p.state = AgentState::Acting;
                p.since = Instant::now();
            }
        }
    }
}

fn wait_for_agents(
    cfg: &ServeConfig,
    events: &Receiver<Event>,
    peers: &mut [Peer],
    cancel: &AtomicBool,
) -> Result<()> {
    let start = Instant::now();
    let mut last_log = Instant::now();
    let missing = |peers: &[Peer]| -> Vec<usize> {
        (0..peers.len()).filter(|&k| !peers[k].present).collect()
    };
    while !peers.iter().all(|p| p.present) {
        if cancel.load(Ordering::Relaxed) {
            return Ok(());
        }
        if let Some(t) = cfg.join_timeout {
            if start.elapsed() > t {
                return Err(Error::InvalidConfig(format!(
                    "agents {:?} did not join within {t:?}",
                    missing(peers)
                )));
            }
        }
        if last_log.elapsed() > Duration::from_secs(5) {
            tracing::info!(missing = ?missing(peers), "waiting for agents to join");
            last_log = Instant::now();
        }
        match events.recv_timeout(Duration::from_millis(100)) {
            Ok(Event::Presence { agent, alive }) => {
                if let Some(p) = peers.get_mut(agent) {
                    p.present = alive;
                }
            }
            Ok(Event::Status { agent, state }) => {
                if let Some(p) = peers.get_mut(agent) {
                    p.state = state;
                }
            }
            Ok(Event::Act { .. }) | Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => {
                return Err(Error::Zenoh("the receive path closed".into()))
            }
        }
    }
    tracing::info!(agents = peers.len(), "all agents present");
    Ok(())
}

/// Peak resident memory of this process (`VmHWM` in `/proc/self/status`), KiB; 0 where
/// the kernel does not say (not Linux).
fn peak_rss_kb() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("VmHWM:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        })
        .unwrap_or(0)
}

/// Writes `value` as pretty JSON to `path` atomically (temp file, fsync, rename).
pub fn write_json_atomic<T: Serialize>(path: &std::path::Path, value: &T) -> Result<()> {
    use std::io::Write;
    let tmp = path.with_extension("json.tmp");
    let mut f = std::fs::File::create(&tmp)?;
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| Error::InvalidConfig(format!("cannot serialise report: {e}")))?;
    f.write_all(text.as_bytes())?;
    f.write_all(b"\n")?;
    f.sync_all()?;
    std::fs::rename(&tmp, path)?;
    Ok(())
}

/// `episodes.csv`: one whole row per finished episode.
struct EpisodeWriter {
    out: Option<std::io::BufWriter<std::fs::File>>,
}

impl EpisodeWriter {
    fn open(dir: Option<&PathBuf>, agents: usize) -> Result<Self> {
        use std::io::Write;
        let Some(dir) = dir else {
            return Ok(Self { out: None });
        };
        std::fs::create_dir_all(dir)?;
        let mut f = std::io::BufWriter::new(std::fs::File::create(dir.join("episodes.csv"))?);
        let mut header = String::from("step,phase,copy,success,steps,mean_return");
        for k in 0..agents {
            header.push_str(&format!(",return_{k}"));
        }
        writeln!(f, "{header}")?;
        Ok(Self { out: Some(f) })
    }

    fn write(&mut self, step: u64, phase: Phase, eps: &[Episode]) -> Result<()> {
        use std::io::Write;
        let Some(f) = &mut self.out else {
            return Ok(());
        };
        let phase = match phase {
            Phase::Train => "train",
            Phase::Eval => "eval",
        };
        for e in eps {
            let mean = e.returns.iter().sum::<f32>() / e.returns.len().max(1) as f32;
            let mut line = format!(
                "{step},{phase},{},{},{},{mean:.5}",
                e.copy, e.success as u8, e.steps
            );
            for r in &e.returns {
                line.push_str(&format!(",{r:.5}"));
            }
            line.push('\n');
            f.write_all(line.as_bytes())?;
        }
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
}
