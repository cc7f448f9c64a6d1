//! The agent's bus loop (DESIGN §4): wait for the own observation and the others'
//! previous messages (silence after the message deadline, counted), step the learner,
//! publish the message — on the discrete topic only the step and the cluster indices —
//! and the action; announce updates; write metrics and checkpoints; leave cleanly.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender};
use std::sync::Arc;
use std::time::{Duration, Instant};

use agent::checkpoint::{self, CheckpointState};
use agent::comm::{discrete_input, latent_input};
use agent::config::{AgentConfig, CommMode};
use agent::learner::{Learner, LearnerSpec, UpdateStats};
use agent::metrics::MetricsWriter;
use anyhow::{bail, Context, Result};
use bus::zenoh::pubsub::{Publisher, Subscriber};
use bus::zenoh::{Session, Wait};
use bus::FaultLog;
use protocol::{
    decode, encode_into, Act, AgentState, Control, EpisodeStats, Expect, Keys, Latent, Msg, Obs,
    Phase, Role, RunInfo, Status, TrainStats,
};

/// Flags of the agent binary.
#[derive(clap::Parser, Debug)]
#[command(name = "agent", version, about = "One ClusterComm agent process")]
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
    /// Write a checkpoint every N updates.
    #[arg(long, default_value_t = 10)]
    pub checkpoint_every: u64,
    #[command(flatten)]
    pub cfg: AgentConfig,
    #[command(flatten)]
    pub zenoh: bus::ZenohArgs,
}

enum Event {
    Obs(Obs),
    Msg { from: usize, msg: Msg },
    Latent { from: usize, msg: Latent },
    Peer { agent: usize, alive: bool },
    Episodes(EpisodeStats),
    Shutdown(String),
    Signal,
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

struct Pubs {
    act: Publisher<'static>,
    msg: Publisher<'static>,
    latent: Publisher<'static>,
    status: Publisher<'static>,
    train: Publisher<'static>,
    buf: Vec<u8>,
    // Outgoing payloads, refilled each step so that their buffers are reused.
    msg_out: Msg,
    latent_out: Latent,
    act_out: Act,
    msgs_sent: u64,
    bytes_msg: u64,
    bytes_latent: u64,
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

fn subscribe(
    session: &Session,
    keys: &Keys,
    me: usize,
    expect: &Expect,
    tx: &Sender<Event>,
    faults: &Arc<FaultLog>,
) -> Result<Vec<Subscriber<()>>> {
    let n = expect.agents.unwrap_or(0);
    let stats = Expect {
        agents: expect.agents,
        copies: expect.copies,
        ..Default::default()
    };
    let t = [
        tx.clone(),
        tx.clone(),
        tx.clone(),
        tx.clone(),
        tx.clone(),
        tx.clone(),
    ];
    let [t0, t1, t2, t3, t4, t5] = t;
    Ok(vec![
        bus::subscribe(
            session,
            keys.obs(me),
            expect.clone(),
            faults.clone(),
            move |_, o: Obs| {
                let _ = t0.send(Event::Obs(o));
            },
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
                    let _ = t1.send(Event::Msg { from, msg });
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
                    let _ = t2.send(Event::Latent { from, msg });
                }
            },
        )?,
        bus::subscribe(
            session,
            keys.episodes(),
            stats,
            faults.clone(),
            move |_, st: EpisodeStats| {
                let _ = t3.send(Event::Episodes(st));
            },
        )?,
        bus::subscribe(
            session,
            keys.control(),
            Expect::default(),
            faults.clone(),
            move |_, c: Control| {
                let Control::Shutdown { reason } = c;
                let _ = t4.send(Event::Shutdown(reason));
            },
        )?,
        bus::watch_agents(session, keys, n, move |agent, alive| {
            let _ = t5.send(Event::Peer { agent, alive });
        })?,
    ])
}

/// Runs one agent until the env server says the run is over or a signal arrives.
pub fn run(args: Args) -> Result<()> {
    let keys = Keys::new(&args.run)?;
    let me = args.id;
    let run_dir = args
        .run_dir
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("agent-{me}")));
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let ckpt_dir = run_dir.join("checkpoints");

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
        match checkpoint::load(&ckpt_dir)? {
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
                learner.restore(&tensors, state.learner)?;
                tracing::info!(agent = me, path = %path.display(), update = learner.updates(), "resumed");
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
    let _subs = subscribe(&session, &keys, me, &expect, &tx, &faults)?;
    let pubr = |key: String| bus::publisher(&session, key).map_err(|e| anyhow::anyhow!("{e}"));
    let mut pubs = Pubs {
        act: pubr(keys.act(me))?,
        msg: pubr(keys.msg(me))?,
        latent: pubr(keys.latent(me))?,
        status: pubr(keys.status(me))?,
        train: pubr(keys.train_stats(me))?,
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
    };
    let token = bus::alive(&session, keys.alive(Role::Agent(me)))?;
    tracing::info!(agent = me, run = %args.run, env = %info.env, comm = cfg.base.comm.as_str(), k = cfg.k, copies = spec.copies, "joined");

    let mut node = Node::new(&args, learner, run_dir.clone(), ckpt_dir, n)?;
    let result = node.run_loop(&rx, &mut pubs, faults.as_ref(), &cancel);
    // Leave cleanly whatever happened: checkpoint, metrics, a last status.
    if let Err(e) = node.checkpoint() {
        tracing::error!(agent = me, error = %e, "final checkpoint failed");
    }
    node.metrics.sync().ok();
    pubs.status(me, AgentState::Leaving, node.last_step);
    drop(token);
    drop(_subs);
    bus::close(session, Duration::from_secs(2));
    tracing::info!(agent = me, updates = node.learner.updates(), "left");
    result
}

struct Node {
    me: usize,
    n: usize,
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
    inbox: Vec<Inbox<Vec<u8>>>,
    latent_inbox: Vec<Inbox<Vec<f32>>>,
    alive: Vec<bool>,
    msg_in: Vec<f32>,
    in_eval: bool,
    last_step: u64,
    // Counters for the metrics rows.
    silences: u64,
    missed: u64,
    ep_success: (u64, u64),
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
    ) -> Result<Self> {
        let mut columns: Vec<String> = vec!["global_step".into(), "update".into()];
        columns.extend(
            UpdateStats::default()
                .named()
                .iter()
                .map(|(k, _)| k.to_string()),
        );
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
            n,
            mode: cfg.base.comm,
            k: cfg.k,
            hidden: cfg.base.hidden,
            msg_in: vec![0.0; learner.msg_in() * learner.spec().copies],
            learner,
            metrics,
            ckpt_dir,
            checkpoint_every: args.checkpoint_every.max(1),
            msg_deadline: Duration::from_millis(args.msg_deadline_ms),
            others: (0..n).filter(|&j| j != args.id).collect(),
            inbox: (0..n).map(|_| Inbox::default()).collect(),
            latent_inbox: (0..n).map(|_| Inbox::default()).collect(),
            alive: vec![false; n],
            in_eval: false,
            last_step: 0,
            silences: 0,
            missed: 0,
            ep_success: (0, 0),
            last_update_at: Instant::now(),
            last_update_step: 0,
            started: Instant::now(),
        })
    }

    fn checkpoint(&self) -> Result<()> {
        let (tensors, state) = self.learner.snapshot();
        let st = CheckpointState {
            version: 1,
            learner: state,
            config: self.learner.config().clone(),
            spec: self.learner.spec().clone(),
        };
        checkpoint::save(&self.ckpt_dir, self.learner.updates(), &tensors, &st)?;
        Ok(())
    }

    /// Applies one event; returns `Some(reason)` when the agent should leave.
    fn absorb(&mut self, ev: Event, pending_obs: &mut Option<Obs>) -> Option<String> {
        match ev {
            Event::Obs(o) => {
                if pending_obs.as_ref().is_none_or(|p| p.step <= o.step) {
                    *pending_obs = Some(o);
                }
            }
            Event::Msg { from, msg } => self.inbox[from].put(msg.step, msg.indices),
            Event::Latent { from, msg } => self.latent_inbox[from].put(msg.step, msg.values),
            Event::Peer { agent, alive } => self.alive[agent] = alive,
            Event::Episodes(st) => {
                if st.phase == Phase::Train {
                    for e in &st.episodes {
                        self.ep_success.0 += e.success as u64;
                        self.ep_success.1 += 1;
                    }
                }
            }
            Event::Shutdown(reason) => return Some(reason),
            Event::Signal => return Some("signal".into()),
        }
        None
    }

    fn have_messages(&self, step: u64) -> bool {
        (0..self.n)
            .filter(|&j| j != self.me && self.alive[j])
            .all(|j| match self.mode {
                CommMode::Cluster | CommMode::ClusterSpherical => self.inbox[j].get(step).is_some(),
                CommMode::Latent | CommMode::Centroid => self.latent_inbox[j].get(step).is_some(),
                CommMode::None | CommMode::Random => true,
            })
    }

    fn run_loop(
        &mut self,
        rx: &Receiver<Event>,
        pubs: &mut Pubs,
        faults: &FaultLog,
        cancel: &AtomicBool,
    ) -> Result<()> {
        let mut pending: Option<Obs> = None;
        loop {
            if cancel.load(Ordering::Relaxed) {
                return Ok(());
            }
            let obs = match pending.take() {
                Some(o) => o,
                None => match rx.recv_timeout(Duration::from_secs(1)) {
                    Ok(ev) => {
                        if let Some(reason) = self.absorb(ev, &mut pending) {
                            tracing::info!(agent = self.me, reason, "leaving");
                            return Ok(());
                        }
                        continue;
                    }
                    Err(RecvTimeoutError::Timeout) => continue,
                    Err(RecvTimeoutError::Disconnected) => bail!("the receive path closed"),
                },
            };
            // Drain what is queued: a newer observation supersedes this one.
            let mut obs = obs;
            while let Ok(ev) = rx.try_recv() {
                let mut newer = None;
                if let Some(reason) = self.absorb(ev, &mut newer) {
                    tracing::info!(agent = self.me, reason, "leaving");
                    return Ok(());
                }
                if let Some(o) = newer {
                    if o.step > obs.step {
                        tracing::debug!(
                            agent = self.me,
                            skipped = obs.step,
                            "fell behind; skipping an observation"
                        );
                        obs = o;
                    }
                }
            }
            // Wait for the others' messages of the previous step.
            if self.mode.communicates() && obs.step > 0 {
                let deadline = Instant::now() + self.msg_deadline;
                while !self.have_messages(obs.step - 1) {
                    let now = Instant::now();
                    if now >= deadline {
                        break;
                    }
                    match rx.recv_timeout(deadline - now) {
                        Ok(ev) => {
                            if let Some(reason) = self.absorb(ev, &mut pending) {
                                tracing::info!(agent = self.me, reason, "leaving");
                                return Ok(());
                            }
                        }
                        Err(RecvTimeoutError::Timeout) => break,
                        Err(RecvTimeoutError::Disconnected) => bail!("the receive path closed"),
                    }
                }
            }
            self.step(&obs, pubs, faults)?;
        }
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
        }
        if obs.missed {
            self.missed += 1;
        }
        // Message input from the others' messages of step t−1.
        let prev = t.checked_sub(1);
        match self.mode {
            CommMode::Cluster | CommMode::ClusterSpherical => {
                let rec: Vec<Option<&[u8]>> = self
                    .others
                    .iter()
                    .map(|&j| {
                        prev.and_then(|p| self.inbox[j].get(p))
                            .map(|v| v.as_slice())
                    })
                    .collect();
                self.silences += rec.iter().filter(|r| r.is_none()).count() as u64 * (t > 0) as u64;
                discrete_input(&mut self.msg_in, &rec, &obs.dones, b, self.k);
            }
            CommMode::Latent | CommMode::Centroid => {
                let rec: Vec<Option<&[f32]>> = self
                    .others
                    .iter()
                    .map(|&j| {
                        prev.and_then(|p| self.latent_inbox[j].get(p))
                            .map(|v| v.as_slice())
                    })
                    .collect();
                self.silences += rec.iter().filter(|r| r.is_none()).count() as u64 * (t > 0) as u64;
                latent_input(&mut self.msg_in, &rec, &obs.dones, b, self.hidden);
            }
            CommMode::None | CommMode::Random => {}
        }
        let train = obs.phase == Phase::Train;
        let updating = self.learner.will_update(train);
        if updating {
            pubs.status(self.me, AgentState::Updating, t);
        }
        let stats = self.learner.step(
            &obs.obs,
            &obs.rewards,
            &obs.dones,
            obs.missed,
            &self.msg_in,
            train,
        )?;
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
        // Speak, then act.
        match self.mode {
            CommMode::Cluster | CommMode::ClusterSpherical => {
                pubs.msg_out.step = t;
                pubs.msg_out.indices.clear();
                pubs.msg_out
                    .indices
                    .extend_from_slice(self.learner.indices());
                encode_into(&pubs.msg_out, &mut pubs.buf);
                bus::put(&pubs.msg, &pubs.buf);
                pubs.msgs_sent += 1;
                pubs.bytes_msg += pubs.buf.len() as u64;
            }
            CommMode::Latent | CommMode::Centroid => {
                pubs.latent_out.step = t;
                pubs.latent_out.values.clear();
                pubs.latent_out
                    .values
                    .extend_from_slice(self.learner.latent());
                encode_into(&pubs.latent_out, &mut pubs.buf);
                bus::put(&pubs.latent, &pubs.buf);
                pubs.msgs_sent += 1;
                pubs.bytes_latent += pubs.buf.len() as u64;
            }
            CommMode::None | CommMode::Random => {}
        }
        pubs.act_out.step = t;
        pubs.act_out.actions.clear();
        pubs.act_out
            .actions
            .extend_from_slice(self.learner.actions());
        encode_into(&pubs.act_out, &mut pubs.buf);
        bus::put(&pubs.act, &pubs.buf);
        if let Some(s) = stats {
            self.after_update(&s, pubs, faults)?;
        }
        Ok(())
    }

    fn after_update(&mut self, s: &UpdateStats, pubs: &mut Pubs, faults: &FaultLog) -> Result<()> {
        let now = Instant::now();
        let dt = now
            .duration_since(self.last_update_at)
            .as_secs_f64()
            .max(1e-9);
        let sps = (s.global_step - self.last_update_step) as f64 / dt;
        self.last_update_at = now;
        self.last_update_step = s.global_step;
        let success = if self.ep_success.1 > 0 {
            self.ep_success.0 as f64 / self.ep_success.1 as f64
        } else {
            f64::NAN
        };
        self.ep_success = (0, 0);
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
        let mut values: Vec<(String, f64)> =
            named.iter().map(|(k, v)| (k.to_string(), *v)).collect();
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
