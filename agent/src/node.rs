//! The agent's bus loop: wait for the own observation and the others'
//! previous messages (silence after the message deadline, counted), step the learner,
//! publish the message — on the discrete topic only the step and the cluster indices —
//! and the action; announce updates; write metrics and checkpoints; leave cleanly.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use agent::checkpoint::{self, CheckpointState};
use agent::comm::{discrete_input, latent_input, Heard};
use agent::config::{AgentConfig, CommMode, Origin};
use agent::learner::{Learner, LearnerSpec, Observed, UpdateStats};
use agent::metrics::MetricsWriter;
use anyhow::{bail, Context, Result};
use bus::zenoh::pubsub::{Publisher, Subscriber};
use bus::zenoh::{Session, Wait};
use bus::FaultLog;
use bus::StepWindow;
use protocol::counters::PhaseCounters;
use protocol::{
    decode, encode_into, Act, AgentState, Centroids, Control, Expect, Keys, Latent, Msg, Obs,
    Phase, Role, RunInfo, Status, TrainStats,
};
use rand::{Rng, SeedableRng};
use serde::Serialize;

/// How a CentroidComm agent talks at evaluation.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum CentroidEval {
    /// Send the frozen centres once, then only indices on the discrete topic (the paper).
    Indices,
    /// Keep sending the centroid vectors on the latent topic, as in training.
    Vectors,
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
    #[command(flatten)]
    pub cfg: AgentConfig,
    #[command(flatten)]
    pub zenoh: bus::ZenohArgs,
}

/// What reaches the step loop (the main thread). Observations the receive thread could
/// step itself never come here (see [`Core::try_step`]).
enum Event {
    /// An observation the receive thread left to the step loop (an update, a phase
    /// switch, an injected delay, messages still missing, or the loop was busy).
    Obs(Obs),
    /// A message the step loop waits for has arrived.
    Wake,
    /// A peer's liveliness token appeared where it was absent.
    PeerJoined(usize),
    EnvAlive(bool),
    Shutdown(String),
    Signal,
    /// A step on the receive thread failed.
    Failed(String),
}

/// The last few messages of one peer, by step.
#[derive(Default)]
struct Inbox<T> {
    recent: VecDeque<(u64, T)>,
}

impl<T> Inbox<T> {
    fn put(&mut self, step: u64, v: T) {
        self.recent.push_back((step, v));
        while self.recent.len() > 4 {
            self.recent.pop_front();
        }
    }
    fn get(&self, step: u64) -> Option<&T> {
        self.recent
            .iter()
            .rev()
            .find(|(s, _)| *s == step)
            .map(|(_, v)| v)
    }
}

/// What the receive callbacks write and the step reads: the others' recent messages,
/// their frozen centres and whether they are there. Locked briefly, by both.
struct Mailbox {
    me: usize,
    mode: CommMode,
    inbox: Vec<Inbox<Vec<u8>>>,
    latent: Vec<Inbox<Vec<f32>>>,
    /// The other agents' frozen centres (CentroidComm evaluation).
    centres: Vec<Option<Vec<f32>>>,
    alive: Vec<bool>,
    /// The step loop holds an observation back until the messages of its previous step
    /// are in: a callback that adds one wakes it.
    waiting: bool,
}

impl Mailbox {
    fn new(me: usize, n: usize, mode: CommMode) -> Self {
        Self {
            me,
            mode,
            inbox: (0..n).map(|_| Inbox::default()).collect(),
            latent: (0..n).map(|_| Inbox::default()).collect(),
            centres: vec![None; n],
            alive: vec![false; n],
            waiting: false,
        }
    }

    /// Whether every present peer's message of `step` is in.
    fn have_messages(&self, step: u64) -> bool {
        (0..self.alive.len())
            .filter(|&j| j != self.me && self.alive[j])
            .all(|j| match self.mode {
                CommMode::Cluster | CommMode::ClusterSpherical => self.inbox[j].get(step).is_some(),
                CommMode::Latent => self.latent[j].get(step).is_some(),
                CommMode::Centroid => {
                    self.latent[j].get(step).is_some()
                        || (self.inbox[j].get(step).is_some() && self.centres[j].is_some())
                }
                CommMode::None | CommMode::Random => true,
            })
    }

    /// Whether every other agent's liveliness token is in sight.
    fn all_in_sight(&self) -> bool {
        (0..self.alive.len()).all(|j| j == self.me || self.alive[j])
    }

    /// Whether observation `obs` may be stepped: nobody talks; or it is the first step of
    /// a phase and every peer is in sight (a peer declares its subscriptions before its
    /// token, so a message sent before its token is seen may reach nobody: at the start
    /// of a run the links between agents come up after the env server has seen them all);
    /// or its previous step's messages are in.
    fn ready(&self, obs: &Obs) -> bool {
        if !self.mode.communicates() {
            return true;
        }
        match obs.step.checked_sub(1) {
            None => self.all_in_sight(),
            Some(prev) => self.have_messages(prev),
        }
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // A panic while locked leaves data that is still consistent for our uses (counters,
    // inboxes): carry on rather than poison the process.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

struct Pubs {
    act: Publisher<'static>,
    msg: Publisher<'static>,
    latent: Publisher<'static>,
    status: Publisher<'static>,
    train: Publisher<'static>,
    centroids: Publisher<'static>,
    buf: Vec<u8>,
    // Outgoing payloads, refilled each step so that their buffers are reused.
    msg_out: Msg,
    latent_out: Latent,
    act_out: Act,
    msgs_sent: u64,
    bytes_msg: u64,
    bytes_latent: u64,
    /// What went out, per phase (`counters.json`).
    counters: [PhaseCounters; 2],
}

/// What an observation payload tells the learner.
fn observed(obs: &Obs) -> Observed<'_> {
    Observed {
        frame: &obs.obs,
        rewards: &obs.rewards,
        dones: &obs.dones,
        truncated: &obs.truncated,
        final_obs: &obs.final_obs,
        missed: obs.missed,
    }
}

fn phase_ix(p: Phase) -> usize {
    match p {
        Phase::Train => 0,
        Phase::Eval => 1,
    }
}

impl Pubs {
    fn status(&mut self, agent: usize, state: AgentState, step: u64) {
        encode_into(
            &Status {
                agent: agent as u16,
                state,
                step,
            },
            &mut self.buf,
        );
        bus::put(&self.status, &self.buf);
    }
}

fn query_info(session: &Session, keys: &Keys, timeout: Duration) -> Result<RunInfo> {
    let start = Instant::now();
    let mut last_log = Instant::now();
    loop {
        let replies = session
            .get(keys.info())
            .timeout(Duration::from_millis(500))
            .wait()
            .map_err(|e| anyhow::anyhow!("info query: {e}"))?;
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                match decode::<RunInfo>(&sample.payload().to_bytes(), &Expect::default()) {
                    Ok(info) => return Ok(info),
                    Err(e) => tracing::warn!(error = %e, "bad run info reply"),
                }
            }
        }
        if start.elapsed() > timeout {
            bail!(
                "no env server answered on {} within {timeout:?}: is `env-server serve --run {}` running and reachable (--connect)?",
                keys.info(),
                keys.run()
            );
        }
        if last_log.elapsed() > Duration::from_secs(5) {
            tracing::info!(key = %keys.info(), "waiting for the env server");
            last_log = Instant::now();
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// Declares the agent's subscriptions. Messages go straight into the mailbox; the
/// observation is stepped right here on zenoh's receive thread when it can be (no
/// hand-off to the step loop on the lock-step's critical path), else it goes to the
/// step loop.
fn subscribe(
    session: &Session,
    keys: &Keys,
    expect: &Expect,
    shared: &Shared,
    faults: &Arc<FaultLog>,
) -> Result<Vec<Subscriber<()>>> {
    let me = shared.me;
    let n = expect.agents.unwrap_or(0);
    // One handle per callback.
    let [s0, s1, s2, s3, s4, s5, s6] = std::array::from_fn(|_| shared.clone());
    let step_faults = faults.clone();
    Ok(vec![
        bus::subscribe(
            session,
            keys.obs(me),
            expect.clone(),
            faults.clone(),
            move |_, o: Obs| s0.on_obs(o, &step_faults),
        )?,
        bus::subscribe_agents(
            session,
            keys.all("msg"),
            keys,
            n,
            expect.clone(),
            faults.clone(),
            move |from, msg: Msg| {
                if from != me {
                    s1.deliver(|m| m.inbox[from].put(msg.step, msg.indices));
                }
            },
        )?,
        bus::subscribe_agents(
            session,
            keys.all("latent"),
            keys,
            n,
            expect.clone(),
            faults.clone(),
            move |from, msg: Latent| {
                if from != me {
                    s2.deliver(|m| m.latent[from].put(msg.step, msg.values));
                }
            },
        )?,
        bus::subscribe_agents(
            session,
            keys.all("centroids"),
            keys,
            n,
            expect.clone(),
            faults.clone(),
            move |from, c: Centroids| {
                if from != me {
                    tracing::info!(agent = me, from, k = c.k, "received centres");
                    s3.deliver(|m| m.centres[from] = Some(c.centres));
                }
            },
        )?,
        bus::subscribe(
            session,
            keys.control(),
            Expect::default(),
            faults.clone(),
            move |_, c: Control| {
                let Control::Shutdown { reason } = c;
                s4.send(Event::Shutdown(reason));
            },
        )?,
        bus::watch_agents(session, keys, n, move |agent, alive| {
            let (joined, wake) = {
                let mut m = lock(&s5.mailbox);
                let was = std::mem::replace(&mut m.alive[agent], alive);
                // A peer gone while the step loop waits for messages: it need not wait
                // for that peer's any more; a peer come into sight: the first step may
                // be waiting for it.
                (alive && !was, alive != was && m.waiting)
            };
            if joined {
                s5.send(Event::PeerJoined(agent));
            }
            if wake {
                s5.send(Event::Wake);
            }
        })?,
        bus::watch_env(session, keys, move |alive| {
            s6.send(Event::EnvAlive(alive));
        })?,
    ])
}

/// What the receive callbacks share with the step loop.
#[derive(Clone)]
struct Shared {
    me: usize,
    core: Arc<Mutex<Core>>,
    mailbox: Arc<Mutex<Mailbox>>,
    /// Observations sent to the step loop and not yet received by it: while any is in
    /// flight, newer ones must follow it there (steps stay in order).
    queued: Arc<AtomicUsize>,
    tx: Sender<Event>,
}

impl Shared {
    fn send(&self, ev: Event) {
        // The receiver lives until the agent leaves; after that nothing needs the event.
        let _ = self.tx.send(ev);
    }

    /// Adds a message to the mailbox and wakes the step loop if it waits for one.
    fn deliver(&self, put: impl FnOnce(&mut Mailbox)) {
        let wake = {
            let mut m = lock(&self.mailbox);
            put(&mut m);
            m.waiting
        };
        if wake {
            self.send(Event::Wake);
        }
    }

    /// An observation arrived: step it here if nothing stands in the way, else hand it
    /// to the step loop.
    fn on_obs(&self, o: Obs, faults: &FaultLog) {
        let o = match self.core.try_lock() {
            Ok(mut c) if self.queued.load(Ordering::Acquire) == 0 => match c.try_step(o, faults) {
                Fast::Done => return,
                Fast::Failed(e) => {
                    self.send(Event::Failed(e));
                    return;
                }
                Fast::Forward(o) => {
                    self.queued.fetch_add(1, Ordering::AcqRel);
                    o
                }
            },
            _ => {
                self.queued.fetch_add(1, Ordering::AcqRel);
                o
            }
        };
        self.send(Event::Obs(o));
    }
}

/// The step loop's state, shared with the observation callback.
struct Core {
    node: Node,
    pubs: Pubs,
    /// The step loop holds an observation (waiting for messages).
    main_pending: bool,
    /// The agent is leaving (or a step failed): every observation goes to the step loop.
    stopped: bool,
    /// Lock-steps stepped on the receive thread and by the step loop.
    fast_steps: u64,
    slow_steps: u64,
}

/// What [`Core::try_step`] did.
enum Fast {
    Done,
    Forward(Obs),
    Failed(String),
}

impl Core {
    /// Steps `o` on the calling (receive) thread if it is an ordinary acting step whose
    /// messages are all in; anything slow or unusual goes to the step loop.
    fn try_step(&mut self, o: Obs, faults: &FaultLog) -> Fast {
        if self.stopped || self.main_pending || !self.node.plain_step(&o) {
            return Fast::Forward(o);
        }
        match self.node.step(&o, &mut self.pubs, faults) {
            Ok(()) => {
                self.fast_steps += 1;
                Fast::Done
            }
            Err(e) => {
                self.stopped = true;
                Fast::Failed(format!("{e:#}"))
            }
        }
    }
}

/// The step loop: control events, and the observations the receive thread left to it
/// (updates, the switch to evaluation, injected delays, and observations whose
/// messages are late, held until they come or the message deadline passes).
fn run_loop(
    shared: &Shared,
    rx: &Receiver<Event>,
    faults: &FaultLog,
    cancel: &AtomicBool,
) -> Result<()> {
    let mut pending: Option<(Obs, Instant)> = None;
    loop {
        if cancel.load(Ordering::Relaxed) {
            lock(&shared.core).stopped = true;
            return Ok(());
        }
        let wait = pending.as_ref().map_or(Duration::from_secs(1), |(_, d)| {
            d.saturating_duration_since(Instant::now())
        });
        let mut next = match rx.recv_timeout(wait) {
            Ok(ev) => Some(ev),
            Err(RecvTimeoutError::Timeout) => None,
            Err(RecvTimeoutError::Disconnected) => bail!("the receive path closed"),
        };
        let mut core = shared
            .core
            .lock()
            .map_err(|_| anyhow::anyhow!("a step panicked on the receive thread"))?;
        let c = &mut *core;
        if c.node
            .pending_shutdown
            .as_ref()
            .is_some_and(|(t, _)| t.elapsed() > SHUTDOWN_GRACE)
        {
            c.node.pending_shutdown = None;
            faults.record(
                "control",
                &"a Shutdown while the env server is still running (forged?): ignored",
            );
        }
        if let Some(reason) = c.node.env_gone_too_long() {
            tracing::warn!(agent = c.node.me, reason, "leaving");
            c.stopped = true;
            return Ok(());
        }
        // This event and everything queued behind it.
        while let Some(ev) = next.take() {
            match ev {
                Event::Obs(o) => {
                    shared.queued.fetch_sub(1, Ordering::AcqRel);
                    // An older observation than the held one is ignored; a newer one
                    // replaces it, and the held one's rewards and episodes are kept.
                    if pending.as_ref().is_none_or(|(p, _)| p.step <= o.step) {
                        if let Some((p, _)) = pending.take().filter(|(p, _)| p.step < o.step) {
                            tracing::debug!(
                                agent = c.node.me,
                                skipped = p.step,
                                "fell behind; skipping an observation"
                            );
                            if let Err(e) = c.node.skip(&p, &mut c.pubs) {
                                c.stopped = true;
                                return Err(e);
                            }
                        }
                        pending = Some((o, Instant::now() + c.node.msg_deadline));
                    }
                }
                Event::Failed(e) => bail!("{e}"),
                ev => {
                    if let Some(reason) = c.node.absorb(ev) {
                        tracing::info!(agent = c.node.me, reason, "leaving");
                        // Decided under the lock: no step on the receive thread after it.
                        c.stopped = true;
                        return Ok(());
                    }
                }
            }
            next = rx.try_recv().ok();
        }
        if let Some((obs, deadline)) = &pending {
            // Check and ask to be woken under one lock: a message cannot slip between.
            let ready = {
                let mut m = lock(&shared.mailbox);
                let ready = m.ready(obs) || Instant::now() >= *deadline;
                m.waiting = !ready;
                ready
            };
            if ready {
                if let Some((obs, _)) = pending.take() {
                    if let Err(e) = c.node.step(&obs, &mut c.pubs, faults) {
                        c.stopped = true;
                        return Err(e);
                    }
                    c.slow_steps += 1;
                }
            }
        }
        c.main_pending = pending.is_some();
    }
}

/// Runs one agent until the env server says the run is over or a signal arrives.
/// `comm_origin`: where `args.cfg.comm` came from (for a mismatch with the run's).
pub fn run(args: Args, comm_origin: Origin) -> Result<()> {
    bus::build_info::log_start("agent");
    let keys = Keys::new(&args.run)?;
    let me = args.id;
    let run_dir = args
        .run_dir
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("agent-{me}")));
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let ckpt_dir = run_dir.join(protocol::layout::CHECKPOINTS);

    let cancel = Arc::new(AtomicBool::new(false));
    let (tx, rx) = std::sync::mpsc::channel::<Event>();
    {
        let (c, t) = (cancel.clone(), tx.clone());
        bus::on_signals(move || {
            c.store(true, Ordering::Relaxed);
            let _ = t.send(Event::Signal);
        })
        .context("installing signal handlers")?;
    }

    let session = bus::open(&args.zenoh).context("opening the zenoh session")?;
    let info = query_info(&session, &keys, Duration::from_secs(args.join_timeout_s))?;
    let n = info.agents as usize;
    if me >= n {
        bail!(
            "--id {me} is out of range: run {} has {n} agents (ids 0..{n})",
            args.run
        );
    }
    let cfg = args.cfg.resolve(&info.env, info.agents as usize)?;
    if info.comm.is_none() || info.k.is_none() {
        tracing::info!(
            agent = me,
            "the env server names no communication mode or K for the run (env-server serve \
             --comm/--k): this agent's are not checked against the others'"
        );
    }
    cfg.check_run(&info.env, comm_origin, info.comm, info.k)
        .map_err(|e| anyhow::anyhow!("agent {me} of run {}: {e}", args.run))?;
    let spec = LearnerSpec {
        agent: me,
        agents: n,
        copies: info.copies as usize,
        obs_dim: info.obs_dim as usize,
        actions: info.actions as usize,
        noop: info.noop_action,
        total_steps: info.train_steps,
        seed: args.seed.wrapping_mul(1000).wrapping_add(me as u64),
    };
    let mut learner = Learner::new(cfg.clone(), spec.clone())?;
    if args.resume {
        match checkpoint::load_to_resume(&ckpt_dir, info.train_steps > 0)? {
            Some((path, tensors, state)) => {
                if state.spec.agents != spec.agents
                    || state.spec.obs_dim != spec.obs_dim
                    || state.spec.actions != spec.actions
                    || state.config.base.comm != cfg.base.comm
                {
                    bail!(
                        "checkpoint {} was trained for {} agents, obs {} and comm {}; this run has {n} agents, obs {} and comm {}",
                        path.display(),
                        state.spec.agents,
                        state.spec.obs_dim,
                        state.config.base.comm.as_str(),
                        spec.obs_dim,
                        cfg.base.comm.as_str()
                    );
                }
                learner
                    .restore(&tensors, state.learner)
                    .map_err(|e| anyhow::anyhow!("resuming from {}: {e}", path.display()))?;
                let dropped = MetricsWriter::drop_rows_after(
                    &run_dir.join("metrics.csv"),
                    "update",
                    learner.updates() as f64,
                )?;
                tracing::info!(agent = me, path = %path.display(), update = learner.updates(), dropped_metrics_rows = dropped, "resumed");
            }
            None => {
                tracing::info!(agent = me, dir = %ckpt_dir.display(), "no checkpoint to resume from; starting fresh")
            }
        }
    }
    std::fs::write(
        run_dir.join("agent-config.json"),
        serde_json::to_vec_pretty(&serde_json::json!({
            "run": args.run, "id": me, "config": cfg, "spec": spec, "info": {
                "env": info.env, "agents": n, "copies": info.copies, "obs_dim": info.obs_dim,
                "actions": info.actions, "train_steps": info.train_steps },
            "parameters": learner.parameter_count(),
        }))?,
    )?;

    let expect = Expect {
        agents: Some(n),
        copies: Some(spec.copies),
        k: Some(cfg.k),
        obs_dim: Some(spec.obs_dim),
        latent_dim: Some(cfg.base.hidden),
        ..Default::default()
    };
    let faults = Arc::new(FaultLog::new("agent", Duration::from_secs(2)));
    let mailbox = Arc::new(Mutex::new(Mailbox::new(me, n, cfg.base.comm)));
    let pubr = |key: String| bus::publisher(&session, key).map_err(|e| anyhow::anyhow!("{e}"));
    let pubs = Pubs {
        act: pubr(keys.act(me))?,
        msg: pubr(keys.msg(me))?,
        latent: pubr(keys.latent(me))?,
        status: pubr(keys.status(me))?,
        train: pubr(keys.train_stats(me))?,
        centroids: pubr(keys.centroids(me))?,
        buf: Vec::with_capacity(4096),
        msg_out: Msg {
            step: 0,
            indices: Vec::with_capacity(spec.copies),
        },
        latent_out: Latent {
            step: 0,
            dim: cfg.base.hidden as u16,
            values: Vec::with_capacity(spec.copies * cfg.base.hidden),
        },
        act_out: Act {
            step: 0,
            actions: Vec::with_capacity(spec.copies),
        },
        msgs_sent: 0,
        bytes_msg: 0,
        bytes_latent: 0,
        counters: [PhaseCounters::default(); 2],
    };
    let node = Node::new(
        &args,
        learner,
        run_dir.clone(),
        ckpt_dir,
        n,
        mailbox.clone(),
    )?;
    let shared = Shared {
        me,
        core: Arc::new(Mutex::new(Core {
            node,
            pubs,
            main_pending: false,
            stopped: false,
            fast_steps: 0,
            slow_steps: 0,
        })),
        mailbox,
        queued: Arc::new(AtomicUsize::new(0)),
        tx: tx.clone(),
    };
    drop(tx);
    let _subs = subscribe(&session, &keys, &expect, &shared, &faults)?;
    let token = bus::alive(&session, keys.alive(Role::Agent(me)))?;
    tracing::info!(agent = me, run = %args.run, env = %info.env, comm = cfg.base.comm.as_str(), k = cfg.k, copies = spec.copies, "joined");

    let result = run_loop(&shared, &rx, faults.as_ref(), &cancel);
    // Leave cleanly whatever happened: checkpoint, metrics, a last status. A step that
    // panicked may have left the learner half-updated: no checkpoint of that.
    let panicked = shared.core.is_poisoned();
    let mut core = lock(&shared.core);
    core.stopped = true;
    let Core {
        node,
        pubs,
        fast_steps,
        slow_steps,
        ..
    } = &mut *core;
    if panicked {
        tracing::error!(
            agent = me,
            "a step panicked: no final checkpoint (the last one stays)"
        );
    } else if let Err(e) = node.checkpoint() {
        tracing::error!(agent = me, error = %e, "final checkpoint failed");
    }
    node.metrics.sync().ok();
    if let Err(e) = node.write_counters(pubs, faults.as_ref()) {
        tracing::error!(agent = me, error = %e, "writing counters.json failed");
    }
    pubs.status(me, AgentState::Leaving, node.last_step);
    tracing::info!(
        agent = me,
        updates = node.learner.updates(),
        receive_thread_steps = *fast_steps,
        step_loop_steps = *slow_steps,
        "left"
    );
    drop(core);
    drop(token);
    drop(_subs);
    bus::close(session, Duration::from_secs(2));
    result
}

/// Training episodes and successes seen in the observations since the last metrics row.
#[derive(Clone, Copy, Debug, Default)]
struct EpisodeTally {
    successes: u64,
    episodes: u64,
}

/// How long after a Shutdown the env server's token must be gone for the Shutdown to count.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(5);

/// Faults injected into this agent on purpose (robustness experiments).
struct FaultPlan {
    delay: Duration,
    delay_window: StepWindow,
    drop: f64,
    drop_window: StepWindow,
}

/// Peak resident memory of this process (VmHWM), MiB; `None` where /proc is missing.
fn peak_rss_mb() -> Option<f64> {
    runfiles::peak_rss_kb().map(|kb| kb as f64 / 1024.0)
}

struct Node {
    me: usize,
    mode: CommMode,
    k: usize,
    hidden: usize,
    learner: Learner,
    metrics: MetricsWriter,
    ckpt_dir: PathBuf,
    checkpoint_every: u64,
    msg_deadline: Duration,
    /// The other agents' ids, in order (the message input's slots).
    others: Vec<usize>,
    /// The others' messages, written by the receive callbacks.
    mailbox: Arc<Mutex<Mailbox>>,
    centroid_eval: CentroidEval,
    /// CentroidComm evaluation: this agent sends indices (its centres went out).
    send_indices: bool,
    /// Send the centres again at the next step (a peer (re)joined).
    announce_centres: bool,
    faults: FaultPlan,
    fault_rng: rand_pcg::Pcg64,
    run_dir: PathBuf,
    msg_in: Vec<f32>,
    /// The message input of truncated copies' final observations (what was heard before
    /// the reset silenced it); only those rows are read.
    final_msg_in: Vec<f32>,
    /// B false flags: no copy is fresh (for [`Node::final_msg_in`]).
    no_fresh: Vec<bool>,
    in_eval: bool,
    /// Whether this process has run training steps (so there is something to save).
    trained: bool,
    /// Whether the env server's liveliness token is present.
    env_alive: bool,
    /// Since when the env server's token has been gone (after it was there).
    env_gone_since: Option<Instant>,
    /// How long it may stay gone before the agent leaves (`None`: forever).
    env_gone_timeout: Option<Duration>,
    /// The update of the last checkpoint this process wrote.
    saved_update: Option<u64>,
    /// A Shutdown heard while the env server was still there, and when: it is obeyed
    /// once the env server's token goes (the env server exits right after its Shutdown),
    /// and ignored as forged if the env server is still there after a few seconds.
    pending_shutdown: Option<(Instant, String)>,
    last_step: u64,
    // Counters for the metrics rows.
    silences: u64,
    missed: u64,
    /// Training episodes finished since the last metrics row (from the observations'
    /// done and success flags).
    episode_tally: EpisodeTally,
    last_update_at: Instant,
    last_update_step: u64,
    started: Instant,
}

impl Node {
    fn new(
        args: &Args,
        learner: Learner,
        run_dir: PathBuf,
        ckpt_dir: PathBuf,
        n: usize,
        mailbox: Arc<Mutex<Mailbox>>,
    ) -> Result<Self> {
        let mut columns: Vec<String> = vec!["global_step".into(), "update".into()];
        columns.extend(UpdateStats::columns(learner.spec().actions));
        columns.extend(
            [
                "charts/success_rate",
                "charts/SPS",
                "comm/silences_received",
                "comm/msgs_sent",
                "comm/bytes_msg",
                "comm/bytes_latent",
                "net/malformed",
                "env/missed_actions",
                "time/wall_s",
            ]
            .map(String::from),
        );
        let metrics = MetricsWriter::open(&run_dir.join("metrics.csv"), columns)?;
        let cfg = learner.config().clone();
        Ok(Self {
            me: args.id,
            mode: cfg.base.comm,
            k: cfg.k,
            hidden: cfg.base.hidden,
            msg_in: vec![0.0; learner.msg_in() * learner.spec().copies],
            final_msg_in: vec![0.0; learner.msg_in() * learner.spec().copies],
            no_fresh: vec![false; learner.spec().copies],
            learner,
            metrics,
            ckpt_dir,
            checkpoint_every: args.checkpoint_every.max(1),
            msg_deadline: Duration::from_millis(args.msg_deadline_ms),
            others: (0..n).filter(|&j| j != args.id).collect(),
            mailbox,
            centroid_eval: args.centroid_eval,
            send_indices: false,
            announce_centres: false,
            faults: FaultPlan {
                delay: Duration::from_millis(args.fault_delay_ms),
                delay_window: args.fault_delay_window,
                drop: args.fault_drop.clamp(0.0, 1.0),
                drop_window: args.fault_drop_window,
            },
            fault_rng: rand_pcg::Pcg64::seed_from_u64(
                args.seed.wrapping_mul(7919).wrapping_add(args.id as u64),
            ),
            run_dir: run_dir.clone(),
            in_eval: false,
            trained: false,
            env_alive: false,
            env_gone_since: None,
            env_gone_timeout: (args.env_gone_timeout_s > 0)
                .then(|| Duration::from_secs(args.env_gone_timeout_s)),
            saved_update: None,
            pending_shutdown: None,
            last_step: 0,
            silences: 0,
            missed: 0,
            episode_tally: EpisodeTally::default(),
            last_update_at: Instant::now(),
            last_update_step: 0,
            started: Instant::now(),
        })
    }

    /// Saves the learner, if this process has trained it: an evaluation of a trained run
    /// leaves its checkpoints untouched (sampling advances the rng, and a second
    /// evaluation must start from the same state as the first).
    fn checkpoint(&mut self) -> Result<()> {
        // Nothing new since the last save (e.g. at the switch to evaluation and again at
        // exit): saving the same update again would replace the folder LATEST names.
        if !self.trained || self.saved_update == Some(self.learner.updates()) {
            return Ok(());
        }
        let (tensors, state) = self.learner.snapshot();
        let st = CheckpointState {
            version: 1,
            learner: state,
            config: self.learner.config().clone(),
            spec: self.learner.spec().clone(),
        };
        checkpoint::save(&self.ckpt_dir, self.learner.updates(), &tensors, &st)?;
        self.saved_update = Some(self.learner.updates());
        Ok(())
    }

    /// Applies one control event; returns `Some(reason)` when the agent should leave.
    fn absorb(&mut self, ev: Event) -> Option<String> {
        match ev {
            Event::PeerJoined(agent) => {
                if self.send_indices {
                    tracing::info!(
                        agent = self.me,
                        peer = agent,
                        "a peer joined: sending the centres again"
                    );
                    self.announce_centres = true;
                }
            }
            Event::Shutdown(reason) => {
                if !self.env_alive {
                    return Some(reason);
                }
                self.pending_shutdown = Some((Instant::now(), reason));
            }
            Event::EnvAlive(alive) => {
                self.env_alive = alive;
                self.env_gone_since = (!alive).then(Instant::now);
                if !alive {
                    if let Some((_, reason)) = self.pending_shutdown.take() {
                        return Some(reason);
                    }
                }
            }
            Event::Signal => return Some("signal".into()),
            Event::Obs(_) | Event::Wake | Event::Failed(_) => {}
        }
        None
    }

    /// `Some(reason)` once the env server has been gone for longer than
    /// `--env-gone-timeout-s`.
    fn env_gone_too_long(&self) -> Option<String> {
        let (since, limit) = (self.env_gone_since?, self.env_gone_timeout?);
        (since.elapsed() > limit).then(|| {
            format!(
                "the env server has been out of sight for {} s (--env-gone-timeout-s): the run ended or its host is gone",
                limit.as_secs()
            )
        })
    }

    /// Whether `obs` is an ordinary acting step that may run on the receive thread: no
    /// update, no switch to evaluation, no injected delay (each of those blocks for a
    /// while, which zenoh's threads must not), and every message it needs is in.
    fn plain_step(&self, obs: &Obs) -> bool {
        let train = obs.phase == Phase::Train;
        train != self.in_eval
            && !self.learner.will_update(train)
            && !self.delayed(obs)
            && lock(&self.mailbox).ready(obs)
    }

    /// An observation not acted on because a newer one came while it waited for its
    /// messages (the env server applied the no-op for it): its missed flag is counted, its
    /// finished training episodes go into the next metrics row, and the learner keeps its
    /// rewards, done flags and frames ([`Learner::skip`]; in evaluation only the frames
    /// and the episode resets matter). A training observation that arrives after the
    /// switch to evaluation is dropped: nothing of it is needed any more.
    fn skip(&mut self, obs: &Obs, pubs: &mut Pubs) -> Result<()> {
        let train = obs.phase == Phase::Train;
        if train && self.in_eval {
            return Ok(());
        }
        self.count_outcomes(obs, pubs);
        // Its messages never came: a truncated copy's final observation hears silence.
        if obs.truncated.contains(&true) {
            let b = self.learner.spec().copies;
            let others = self.others.len();
            match self.mode {
                CommMode::Cluster | CommMode::ClusterSpherical => {
                    let none: [Option<&[u8]>; protocol::MAX_AGENTS] = [None; protocol::MAX_AGENTS];
                    discrete_input(
                        &mut self.final_msg_in,
                        &none[..others],
                        &self.no_fresh,
                        b,
                        self.k,
                    );
                }
                CommMode::Latent | CommMode::Centroid => {
                    let none: [Option<Heard<'_>>; protocol::MAX_AGENTS] =
                        [None; protocol::MAX_AGENTS];
                    latent_input(
                        &mut self.final_msg_in,
                        &none[..others],
                        &self.no_fresh,
                        b,
                        self.hidden,
                    );
                }
                CommMode::None | CommMode::Random => {}
            }
        }
        self.learner
            .skip(&observed(obs), &self.final_msg_in, train)?;
        Ok(())
    }

    /// What an observation reports, whether this agent acts on it or skips it: a missed
    /// action (counted per phase), and the training episodes that ended (for the next
    /// metrics row).
    fn count_outcomes(&mut self, obs: &Obs, pubs: &mut Pubs) {
        if obs.missed {
            self.missed += 1;
            pubs.counters[phase_ix(obs.phase)].missed_actions += 1;
        }
        if obs.phase == Phase::Train {
            for (&done, &success) in obs.dones.iter().zip(&obs.successes) {
                self.episode_tally.episodes += done as u64;
                self.episode_tally.successes += success as u64;
            }
        }
    }

    /// Whether the injected delay applies to this step (training env steps only:
    /// evaluation measures the policy).
    fn delayed(&self, obs: &Obs) -> bool {
        let env_step = obs.step * self.learner.spec().copies as u64;
        obs.phase == Phase::Train
            && !self.faults.delay.is_zero()
            && self.faults.delay_window.contains(env_step)
    }

    fn step(&mut self, obs: &Obs, pubs: &mut Pubs, faults: &FaultLog) -> Result<()> {
        let b = self.learner.spec().copies;
        let t = obs.step;
        self.last_step = t;
        if obs.phase == Phase::Eval && !self.in_eval {
            self.in_eval = true;
            self.learner.discard_rollout();
            self.checkpoint()?;
            tracing::info!(agent = self.me, step = t, "evaluating (no learning)");
            if self.mode == CommMode::Centroid && self.centroid_eval == CentroidEval::Indices {
                if self.learner.codebook().is_some_and(|cb| cb.is_ready()) {
                    self.send_indices = true;
                    self.announce_centres = true;
                } else {
                    tracing::warn!(
                        agent = self.me,
                        "no fitted codebook to share; sending centroid vectors at evaluation"
                    );
                }
            }
        }
        let ph = phase_ix(obs.phase);
        pubs.counters[ph].steps += 1;
        pubs.counters[ph].env_steps += b as u64;
        self.count_outcomes(obs, pubs);
        // Message input from the others' messages of step t−1.
        let prev = t.checked_sub(1);
        let mut silent = 0;
        let mailbox = lock(&self.mailbox);
        match self.mode {
            CommMode::Cluster | CommMode::ClusterSpherical => {
                // On the stack: no allocation per step (N ≤ MAX_AGENTS, checked at join).
                let mut heard: [Option<&[u8]>; protocol::MAX_AGENTS] = [None; protocol::MAX_AGENTS];
                for (slot, &j) in heard.iter_mut().zip(&self.others) {
                    *slot = prev
                        .and_then(|p| mailbox.inbox[j].get(p))
                        .map(|v| v.as_slice());
                }
                let rec = &heard[..self.others.len()];
                silent = rec.iter().filter(|r| r.is_none()).count();
                discrete_input(&mut self.msg_in, rec, &obs.dones, b, self.k);
                if obs.truncated.contains(&true) {
                    discrete_input(&mut self.final_msg_in, rec, &self.no_fresh, b, self.k);
                }
            }
            CommMode::Latent | CommMode::Centroid => {
                let mut heard: [Option<Heard<'_>>; protocol::MAX_AGENTS] =
                    [None; protocol::MAX_AGENTS];
                let centroid = self.mode == CommMode::Centroid;
                for (slot, &j) in heard.iter_mut().zip(&self.others) {
                    *slot = prev.and_then(|p| {
                        if let Some(v) = mailbox.latent[j].get(p) {
                            return Some(Heard::Vectors(v));
                        }
                        match (mailbox.inbox[j].get(p), &mailbox.centres[j]) {
                            (Some(indices), Some(centres)) if centroid => {
                                Some(Heard::Indices { indices, centres })
                            }
                            _ => None,
                        }
                    });
                }
                let rec = &heard[..self.others.len()];
                silent = rec.iter().filter(|r| r.is_none()).count();
                latent_input(&mut self.msg_in, rec, &obs.dones, b, self.hidden);
                if obs.truncated.contains(&true) {
                    latent_input(&mut self.final_msg_in, rec, &self.no_fresh, b, self.hidden);
                }
            }
            CommMode::None | CommMode::Random => {}
        }
        drop(mailbox);
        if t > 0 {
            self.silences += silent as u64;
            pubs.counters[ph].silences_received += silent as u64;
        }
        let train = obs.phase == Phase::Train;
        self.trained |= train;
        let updating = self.learner.will_update(train);
        // The episodes of this update's row: those that ended up to this observation.
        let tally = if updating {
            std::mem::take(&mut self.episode_tally)
        } else {
            EpisodeTally::default()
        };
        if updating {
            pubs.status(self.me, AgentState::Updating, t);
        }
        let stats = self
            .learner
            .step(&observed(obs), &self.msg_in, &self.final_msg_in, train)?;
        if updating {
            pubs.status(self.me, AgentState::Acting, t);
        }
        tracing::trace!(
            agent = self.me,
            step = t,
            done0 = obs.dones[0],
            action0 = self.learner.actions()[0],
            index0 = self.learner.indices()[0],
            heard0 = ?self.msg_in.iter().take(self.k + 1).position(|&x| x > 0.5),
            "copy 0"
        );
        // Injected faults act on training env steps only: evaluation measures the policy.
        let env_step = t * b as u64;
        let delay = self.delayed(obs);
        let dropped = train
            && self.faults.drop > 0.0
            && self.faults.drop_window.contains(env_step)
            && self.fault_rng.random_bool(self.faults.drop);
        if delay {
            pubs.counters[ph].delayed += 1;
            std::thread::sleep(self.faults.delay);
        }
        if self.announce_centres {
            self.announce_centres = false;
            if let Some(cb) = self.learner.codebook() {
                encode_into(
                    &Centroids {
                        k: cb.k as u16,
                        dim: cb.dim as u16,
                        centres: cb.centres.clone(),
                    },
                    &mut pubs.buf,
                );
                bus::put(&pubs.centroids, &pubs.buf);
                pubs.counters[ph].centroid_payloads += 1;
                pubs.counters[ph].centroid_bytes += pubs.buf.len() as u64;
                tracing::info!(agent = self.me, bytes = pubs.buf.len(), "sent centres");
            }
        }
        // Act, then speak: the env server waits for the action (the lock-step's critical
        // path), the others need this message only after the env has stepped.
        pubs.act_out.step = t;
        pubs.act_out.actions.clear();
        pubs.act_out
            .actions
            .extend_from_slice(self.learner.actions());
        encode_into(&pubs.act_out, &mut pubs.buf);
        bus::put(&pubs.act, &pubs.buf);
        pubs.counters[ph].act_payloads += 1;
        pubs.counters[ph].act_bytes += pubs.buf.len() as u64;
        let discrete = match self.mode {
            CommMode::Cluster | CommMode::ClusterSpherical => Some(true),
            CommMode::Centroid if self.send_indices => Some(true),
            CommMode::Latent | CommMode::Centroid => Some(false),
            CommMode::None | CommMode::Random => None,
        };
        if dropped && discrete.is_some() {
            pubs.counters[ph].dropped += 1;
        } else if discrete == Some(true) {
            pubs.msg_out.step = t;
            pubs.msg_out.indices.clear();
            pubs.msg_out
                .indices
                .extend_from_slice(self.learner.indices());
            encode_into(&pubs.msg_out, &mut pubs.buf);
            bus::put(&pubs.msg, &pubs.buf);
            pubs.msgs_sent += 1;
            pubs.bytes_msg += pubs.buf.len() as u64;
            pubs.counters[ph].msg_payloads += 1;
            pubs.counters[ph].msg_bytes += pubs.buf.len() as u64;
        } else if discrete == Some(false) {
            pubs.latent_out.step = t;
            pubs.latent_out.values.clear();
            pubs.latent_out
                .values
                .extend_from_slice(self.learner.latent());
            encode_into(&pubs.latent_out, &mut pubs.buf);
            bus::put(&pubs.latent, &pubs.buf);
            pubs.msgs_sent += 1;
            pubs.bytes_latent += pubs.buf.len() as u64;
            pubs.counters[ph].latent_payloads += 1;
            pubs.counters[ph].latent_bytes += pubs.buf.len() as u64;
        }
        if let Some(s) = stats {
            self.after_update(&s, tally, pubs, faults)?;
        }
        Ok(())
    }

    /// `counters.json`: what this agent sent and heard, per phase, and its peak memory.
    fn write_counters(&self, pubs: &Pubs, faults: &FaultLog) -> Result<()> {
        let v = serde_json::json!({
            "agent": self.me,
            "comm": self.mode.as_str(),
            "copies": self.learner.spec().copies,
            "k": self.k,
            "train": pubs.counters[0],
            "eval": pubs.counters[1],
            "centroid_eval": if self.mode == CommMode::Centroid {
                serde_json::to_value(self.centroid_eval)?
            } else {
                serde_json::Value::Null
            },
            "sent_indices_at_eval": self.send_indices,
            "malformed_received": faults.count(),
            "faults": {
                "delay_ms": self.faults.delay.as_millis() as u64,
                "delay_window": self.faults.delay_window.to_string(),
                "drop": self.faults.drop,
                "drop_window": self.faults.drop_window.to_string(),
            },
            "peak_rss_mb": peak_rss_mb(),
            "build": bus::build_info::current(),
        });
        // An evaluation of a trained run (no training steps) keeps the training counters.
        let name = if pubs.counters[0].steps == 0 && pubs.counters[1].steps > 0 {
            "counters-eval.json"
        } else {
            "counters.json"
        };
        runfiles::write_json_atomic(&self.run_dir.join(name), &v)?;
        Ok(())
    }

    fn after_update(
        &mut self,
        s: &UpdateStats,
        tally: EpisodeTally,
        pubs: &mut Pubs,
        faults: &FaultLog,
    ) -> Result<()> {
        let now = Instant::now();
        let dt = now
            .duration_since(self.last_update_at)
            .as_secs_f64()
            .max(1e-9);
        let sps = (s.global_step - self.last_update_step) as f64 / dt;
        self.last_update_at = now;
        self.last_update_step = s.global_step;
        let success = if tally.episodes > 0 {
            tally.successes as f64 / tally.episodes as f64
        } else {
            f64::NAN
        };
        let mut row = vec![s.global_step as f64, s.update as f64];
        let named = s.named();
        row.extend(named.iter().map(|(_, v)| *v));
        let extra = [
            ("charts/success_rate", success),
            ("charts/SPS", sps),
            ("comm/silences_received", self.silences as f64),
            ("comm/msgs_sent", pubs.msgs_sent as f64),
            ("comm/bytes_msg", pubs.bytes_msg as f64),
            ("comm/bytes_latent", pubs.bytes_latent as f64),
            ("net/malformed", faults.count() as f64),
            ("env/missed_actions", self.missed as f64),
            ("time/wall_s", self.started.elapsed().as_secs_f64()),
        ];
        row.extend(extra.iter().map(|(_, v)| *v));
        self.metrics.row(&row)?;
        let mut values: Vec<(String, f64)> = named;
        values.extend(extra.iter().map(|(k, v)| (k.to_string(), *v)));
        encode_into(
            &TrainStats {
                agent: self.me as u16,
                update: s.update,
                global_step: s.global_step,
                values,
            },
            &mut pubs.buf,
        );
        bus::put(&pubs.train, &pubs.buf);
        tracing::debug!(
            agent = self.me,
            update = s.update,
            global_step = s.global_step,
            ret = s.episodic_return,
            success,
            sps,
            "update"
        );
        if s.update.is_multiple_of(self.checkpoint_every) {
            self.checkpoint()?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(step: u64) -> Obs {
        Obs {
            step,
            phase: Phase::Train,
            obs: vec![0; 2],
            rewards: vec![0.0],
            dones: vec![false],
            truncated: vec![false],
            final_obs: Vec::new(),
            successes: vec![false],
            missed: false,
        }
    }

    #[test]
    fn the_first_step_waits_until_every_peer_is_in_sight() {
        let mut m = Mailbox::new(0, 3, CommMode::Cluster);
        assert!(!m.ready(&obs(0)), "nobody in sight yet");
        m.alive[1] = true;
        assert!(!m.ready(&obs(0)), "agent 2 not in sight");
        m.alive[2] = true;
        assert!(m.ready(&obs(0)));
        // Without a channel nothing is waited for.
        assert!(Mailbox::new(0, 3, CommMode::None).ready(&obs(0)));
    }

    #[test]
    fn a_later_step_waits_for_the_messages_of_the_peers_in_sight_only() {
        let mut m = Mailbox::new(0, 3, CommMode::Cluster);
        m.alive[1] = true;
        assert!(!m.ready(&obs(5)), "agent 1's message of step 4 is missing");
        m.inbox[1].put(4, vec![3]);
        assert!(m.ready(&obs(5)), "agent 2 is out of sight: not waited for");
        m.alive[2] = true;
        assert!(!m.ready(&obs(5)));
        m.inbox[2].put(4, vec![1]);
        assert!(m.ready(&obs(5)));
    }
}
