//! One lock-step of the agent: the message input from the mailbox, the learner's step,
//! the action and the message out; skipped observations; the metrics row after an
//! update; checkpoints and `counters.json`. Runs on whichever thread holds the turn.

use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use protocol::{
    encode_into, Act, AgentState, Centroids, CommMode, Latent, Msg, Obs, Phase, Status, TrainStats,
};
use rand::{Rng, SeedableRng};
use runfiles::counters::{AgentCounters, InjectedFaults, PhaseCounters};

use super::args::{CentroidEval, FaultPlan, NodeConfig};
use super::hub::{lock, FastRule, Hub};
use super::{AgentBus, Topic};
use crate::checkpoint::{self, CheckpointState};
use crate::comm::{discrete_input, latent_input, Heard};
use crate::learner::{Learner, Observed, UpdateStats};
use crate::Result;
use runfiles::metrics::MetricsWriter;
use runfiles::tensorboard::EventWriter;

/// Training episodes and successes seen in the observations since the last metrics row.
#[derive(Clone, Copy, Debug, Default)]
struct EpisodeTally {
    successes: u64,
    episodes: u64,
}

/// What an observation payload tells the learner.
/// What the learner takes of `obs`; `cut`: its done flags end episodes that a take-over
/// of the env server cut (see [`Observed::cut`]).
fn observed(obs: &Obs, cut: bool) -> Observed<'_> {
    let (frame, final_obs) = obs.frames();
    Observed {
        frame,
        rewards: &obs.rewards,
        dones: &obs.dones,
        truncated: &obs.truncated,
        final_obs,
        missed: obs.missed,
        cut,
    }
}

fn phase_ix(p: Phase) -> usize {
    match p {
        Phase::Train => 0,
        Phase::Eval => 1,
    }
}

/// Which thread stepped an observation (counted for the log at exit).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Stepper {
    /// The bus's receive thread, right where the observation arrived.
    Receiver,
    /// The step loop.
    StepLoop,
}

/// The counters of one agent, the only ones: `counters.json` and the metrics rows are
/// both built from them.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Counters {
    /// What went out and came in, per phase (training, evaluation).
    pub(crate) phase: [PhaseCounters; 2],
    /// Lock-steps stepped on the receive thread and by the step loop.
    pub(crate) receive_thread_steps: u64,
    pub(crate) step_loop_steps: u64,
}

impl Counters {
    /// Both phases together (the metrics rows count from the start of the process).
    fn total(&self) -> PhaseCounters {
        let [a, b] = self.phase;
        a + b
    }

    pub(crate) fn count(&mut self, by: Stepper) {
        match by {
            Stepper::Receiver => self.receive_thread_steps += 1,
            Stepper::StepLoop => self.step_loop_steps += 1,
        }
    }
}

/// Outgoing payloads, refilled each step so that their buffers are reused.
struct Outbox {
    buf: Vec<u8>,
    msg: Msg,
    latent: Latent,
    act: Act,
}

/// The metrics columns after the update statistics.
const EXTRA_COLUMNS: [&str; 9] = [
    "charts/success_rate",
    "charts/SPS",
    "comm/silences_received",
    "comm/msgs_sent",
    "comm/bytes_msg",
    "comm/bytes_latent",
    "net/malformed",
    "env/missed_actions",
    "time/wall_s",
];

/// The agent's state between steps: its learner, its metrics and checkpoints, what it
/// sends and what it has counted.
pub(crate) struct Node {
    me: usize,
    mode: CommMode,
    k: usize,
    /// Indices per discrete message M.
    msg_indices: usize,
    hidden: usize,
    pub(crate) learner: Learner,
    pub(crate) metrics: MetricsWriter,
    /// The metrics rows' scalars for TensorBoard, beside metrics.csv.
    pub(crate) board: EventWriter,
    bus: Arc<dyn AgentBus>,
    /// The mailbox lives in the hub's gate, written by the receive callbacks.
    hub: Arc<Hub>,
    ckpt_dir: PathBuf,
    run_dir: PathBuf,
    checkpoint_every: u64,
    /// The other agents' ids, in order (the message input's slots).
    others: Vec<usize>,
    centroid_eval: CentroidEval,
    /// CentroidComm evaluation: this agent sends indices (its centres went out).
    send_indices: bool,
    /// Send the centres again at the next step (a peer (re)joined).
    announce_centres: bool,
    faults: FaultPlan,
    fault_rng: rand_pcg::Pcg64,
    /// `--record-messages`: the folder, and the file once the evaluation began.
    record_dir: Option<PathBuf>,
    recorded: Option<std::io::BufWriter<std::fs::File>>,
    out: Outbox,
    msg_in: Vec<f32>,
    /// The message input of truncated copies' final observations (what was heard before
    /// the reset silenced it); only those rows are read.
    final_msg_in: Vec<f32>,
    /// B false flags: no copy is fresh (for [`Node::final_msg_in`]).
    no_fresh: Vec<bool>,
    in_eval: bool,
    /// Whether this process has run training steps (so there is something to save).
    trained: bool,
    /// The update of the last checkpoint this process wrote.
    saved_update: Option<u64>,
    pub(crate) last_step: u64,
    pub(crate) counters: Counters,
    /// Training episodes finished since the last metrics row (from the observations'
    /// done and success flags).
    episode_tally: EpisodeTally,
    last_update_at: Instant,
    last_update_step: u64,
    started: Instant,
}

impl Node {
    /// The node of `learner` in a team of `n`, publishing on `bus`; `config` (the
    /// resolved configuration, as `agent-config.json` holds it) goes into the event file
    /// as text.
    pub(crate) fn new(
        cfg: &NodeConfig,
        learner: Learner,
        n: usize,
        bus: Arc<dyn AgentBus>,
        hub: Arc<Hub>,
        config: &serde_json::Value,
    ) -> Result<Self> {
        let mut columns: Vec<String> = vec!["global_step".into(), "update".into()];
        columns.extend(UpdateStats::columns(learner.spec().actions));
        columns.extend(EXTRA_COLUMNS.map(String::from));
        let metrics = MetricsWriter::open(&cfg.run_dir.join("metrics.csv"), columns)?;
        let mut board = EventWriter::create(&cfg.run_dir)?;
        board.json_text("config", config)?;
        let lc = learner.config().clone();
        let b = learner.spec().copies;
        Ok(Self {
            me: cfg.id,
            mode: lc.base.comm,
            k: lc.k,
            msg_indices: lc.base.msg_indices,
            hidden: lc.base.hidden,
            msg_in: vec![0.0; learner.msg_in() * b],
            final_msg_in: vec![0.0; learner.msg_in() * b],
            no_fresh: vec![false; b],
            out: Outbox {
                buf: Vec::with_capacity(4096),
                msg: Msg {
                    step: 0,
                    indices: Vec::with_capacity(b * lc.base.msg_indices),
                },
                latent: Latent {
                    step: 0,
                    dim: lc.base.hidden as u16,
                    values: Vec::with_capacity(b * lc.base.hidden),
                },
                act: Act {
                    step: 0,
                    actions: Vec::with_capacity(b),
                },
            },
            learner,
            metrics,
            board,
            bus,
            hub,
            ckpt_dir: cfg.run_dir.join(protocol::layout::CHECKPOINTS),
            run_dir: cfg.run_dir.clone(),
            checkpoint_every: cfg.checkpoint_every.max(1),
            others: (0..n).filter(|&j| j != cfg.id).collect(),
            centroid_eval: cfg.centroid_eval,
            send_indices: false,
            announce_centres: false,
            faults: cfg.faults,
            fault_rng: rand_pcg::Pcg64::seed_from_u64(
                cfg.seed.wrapping_mul(7919).wrapping_add(cfg.id as u64),
            ),
            record_dir: cfg.record_messages.clone(),
            recorded: None,
            in_eval: false,
            trained: false,
            saved_update: None,
            last_step: 0,
            counters: Counters::default(),
            episode_tally: EpisodeTally::default(),
            last_update_at: Instant::now(),
            last_update_step: 0,
            started: Instant::now(),
        })
    }

    /// What the receive thread needs to know to step the next observation itself.
    pub(crate) fn rule(&self) -> FastRule {
        FastRule::of(&self.learner, self.in_eval, self.faults)
    }

    /// Publishes this agent's state.
    pub(crate) fn status(&mut self, state: AgentState, step: u64) {
        encode_into(
            &Status {
                agent: self.me as u16,
                state,
                step,
            },
            &mut self.out.buf,
        );
        self.bus.put(Topic::Status, &self.out.buf);
    }

    /// Saves the learner, if this process has trained it: an evaluation of a trained run
    /// leaves its checkpoints untouched (sampling advances the rng, and a second
    /// evaluation must start from the same state as the first).
    pub(crate) fn checkpoint(&mut self) -> Result<()> {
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

    /// Writes the message input for "every peer silent" into the final-observation rows
    /// (a skipped observation's messages never came).
    fn silent_final_input(&mut self) {
        let b = self.learner.spec().copies;
        let others = self.others.len();
        if self.mode.discrete() {
            let none: [Option<&[u8]>; protocol::MAX_AGENTS] = [None; protocol::MAX_AGENTS];
            discrete_input(
                &mut self.final_msg_in,
                &none[..others],
                &self.no_fresh,
                b,
                self.k,
                self.msg_indices,
            );
        } else if self.mode.communicates() {
            let none: [Option<Heard<'_>>; protocol::MAX_AGENTS] = [None; protocol::MAX_AGENTS];
            latent_input(
                &mut self.final_msg_in,
                &none[..others],
                &self.no_fresh,
                b,
                self.hidden,
            );
        }
    }

    /// An observation not acted on because a newer one came while it waited for its
    /// messages (the env server applied the no-op for it): its missed flag is counted, its
    /// finished training episodes go into the next metrics row, and the learner keeps its
    /// rewards, done flags and frames ([`Learner::skip`]; in evaluation only the frames
    /// and the episode resets matter). A training observation that arrives after the
    /// switch to evaluation is dropped: nothing of it is needed any more.
    pub(crate) fn skip(&mut self, obs: &Obs) -> Result<()> {
        let train = obs.phase == Phase::Train;
        if train && self.in_eval {
            return Ok(());
        }
        tracing::debug!(
            agent = self.me,
            skipped = obs.step,
            "fell behind; skipping an observation"
        );
        let cut = std::mem::take(&mut lock(&self.hub.gate).fresh_episodes);
        self.count_outcomes(obs, cut);
        // Its messages never came: a truncated copy's final observation hears silence.
        if obs.truncated.contains(&true) {
            self.silent_final_input();
        }
        self.learner
            .skip(&observed(obs, cut), &self.final_msg_in, train)?;
        Ok(())
    }

    /// What an observation reports, whether this agent acts on it or skips it: a missed
    /// action (counted per phase), and the training episodes that ended (for the next
    /// metrics row). `cut`: its episodes were cut rather than played (the first
    /// observation of this process, or of an env server that took over the run: see
    /// [`super::hub::Gate::fresh_episodes`]), and are not counted.
    fn count_outcomes(&mut self, obs: &Obs, cut: bool) {
        if obs.missed {
            self.counters.phase[phase_ix(obs.phase)].missed_actions += 1;
        }
        if obs.phase == Phase::Train && !cut {
            for (&done, &success) in obs.dones.iter().zip(&obs.successes) {
                self.episode_tally.episodes += done as u64;
                self.episode_tally.successes += success as u64;
            }
        }
    }

    /// At the first evaluation observation: drop the partial rollout, save, and (for
    /// CentroidComm sending indices) share the frozen centres.
    fn enter_eval(&mut self, t: u64) -> Result<()> {
        self.in_eval = true;
        self.learner.discard_rollout();
        self.checkpoint()?;
        tracing::info!(agent = self.me, step = t, "evaluating (no learning)");
        if let Some(dir) = &self.record_dir {
            std::fs::create_dir_all(dir).map_err(|e| crate::Error::at(dir, e))?;
            let path = dir.join(format!("messages-agent-{}.csv", self.me));
            let mut f = std::io::BufWriter::new(
                std::fs::File::create(&path).map_err(|e| crate::Error::at(&path, e))?,
            );
            f.write_all(messages_header(self.msg_indices).as_bytes())?;
            self.recorded = Some(f);
        }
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
        Ok(())
    }

    /// The message input of step `t` from the peers' messages of step t−1, as the mailbox
    /// holds them; returns how many peers were silent, and whether the observation's
    /// episodes were cut ([`super::hub::Gate::fresh_episodes`], taken under the same lock).
    fn hear(&mut self, obs: &Obs) -> (usize, bool) {
        let b = self.learner.spec().copies;
        let prev = obs.step.checked_sub(1);
        let cut = obs.truncated.contains(&true);
        let mut gate = lock(&self.hub.gate);
        let fresh = std::mem::take(&mut gate.fresh_episodes);
        if std::mem::take(&mut gate.peer_joined) && self.send_indices {
            tracing::info!(agent = self.me, "a peer joined: sending the centres again");
            self.announce_centres = true;
        }
        let mailbox = &gate.mailbox;
        let silent = if self.mode.discrete() {
            // On the stack: no allocation per step (N ≤ MAX_AGENTS, checked at join).
            let mut heard: [Option<&[u8]>; protocol::MAX_AGENTS] = [None; protocol::MAX_AGENTS];
            for (slot, &j) in heard.iter_mut().zip(&self.others) {
                *slot = prev
                    .and_then(|p| mailbox.inbox[j].get(p))
                    .map(|v| v.as_slice());
            }
            let rec = &heard[..self.others.len()];
            let (k, m) = (self.k, self.msg_indices);
            discrete_input(&mut self.msg_in, rec, &obs.dones, b, k, m);
            if cut {
                discrete_input(&mut self.final_msg_in, rec, &self.no_fresh, b, k, m);
            }
            rec.iter().filter(|r| r.is_none()).count()
        } else if self.mode.communicates() {
            let mut heard: [Option<Heard<'_>>; protocol::MAX_AGENTS] = [None; protocol::MAX_AGENTS];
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
            latent_input(&mut self.msg_in, rec, &obs.dones, b, self.hidden);
            if cut {
                latent_input(&mut self.final_msg_in, rec, &self.no_fresh, b, self.hidden);
            }
            rec.iter().filter(|r| r.is_none()).count()
        } else {
            0
        };
        (silent, fresh)
    }

    /// Acts on `obs`: hears the peers, steps the learner (updating when the rollout is
    /// full), publishes the action and then the message, and writes the metrics row of an
    /// update.
    pub(crate) fn step(&mut self, obs: &Obs) -> Result<()> {
        let b = self.learner.spec().copies;
        let t = obs.step;
        self.last_step = t;
        if obs.phase == Phase::Eval && !self.in_eval {
            self.enter_eval(t)?;
        }
        let ph = phase_ix(obs.phase);
        self.counters.phase[ph].steps += 1;
        self.counters.phase[ph].env_steps += b as u64;
        let (silent, cut) = self.hear(obs);
        self.count_outcomes(obs, cut);
        if t > 0 {
            self.counters.phase[ph].silences_received += silent as u64;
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
            self.status(AgentState::Updating, t);
        }
        let stats =
            self.learner
                .step(&observed(obs, cut), &self.msg_in, &self.final_msg_in, train)?;
        if updating {
            self.status(AgentState::Acting, t);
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
        let dropped = train
            && self.faults.drop > 0.0
            && self.faults.drop_window.contains(env_step)
            && self.fault_rng.random_bool(self.faults.drop);
        if self.faults.delays(obs, b) {
            self.counters.phase[ph].delayed += 1;
            std::thread::sleep(self.faults.delay);
        }
        if self.announce_centres {
            self.announce_centres = false;
            self.send_centres(ph);
        }
        self.send_act(t, ph);
        self.send_message(t, ph, dropped)?;
        if let Some(s) = stats {
            self.after_update(&s, tally)?;
        }
        Ok(())
    }

    /// The frozen centres, on their own topic.
    fn send_centres(&mut self, ph: usize) {
        if let Some(cb) = self.learner.codebook() {
            encode_into(
                &Centroids {
                    k: cb.k as u16,
                    dim: cb.dim as u16,
                    centres: cb.centres.clone(),
                },
                &mut self.out.buf,
            );
            self.bus.put(Topic::Centroids, &self.out.buf);
            let c = &mut self.counters.phase[ph];
            c.centroid_payloads += 1;
            c.centroid_bytes += self.out.buf.len() as u64;
            tracing::info!(agent = self.me, bytes = self.out.buf.len(), "sent centres");
        }
    }

    /// The action first: the env server waits for it (the lock-step's critical path);
    /// the others need this step's message only after the env has stepped.
    fn send_act(&mut self, t: u64, ph: usize) {
        let out = &mut self.out;
        out.act.step = t;
        out.act.actions.clear();
        out.act.actions.extend_from_slice(self.learner.actions());
        encode_into(&out.act, &mut out.buf);
        self.bus.put(Topic::Act, &out.buf);
        let c = &mut self.counters.phase[ph];
        c.act_payloads += 1;
        c.act_bytes += out.buf.len() as u64;
    }

    /// Flushes the recorded messages, if any.
    pub(crate) fn flush_recorded(&mut self) -> Result<()> {
        if let Some(f) = &mut self.recorded {
            f.flush()?;
        }
        Ok(())
    }

    /// This step's message: indices on the discrete topic, vectors on the latent one, or
    /// nothing (no channel, or lost on purpose); at evaluation with `--record-messages`
    /// the indices also go to the file.
    fn send_message(&mut self, t: u64, ph: usize, dropped: bool) -> Result<()> {
        let discrete = match self.mode {
            CommMode::Centroid => Some(self.send_indices),
            m if m.discrete() => Some(true),
            m if m.communicates() => Some(false),
            _ => None,
        };
        let out = &mut self.out;
        let c = &mut self.counters.phase[ph];
        match discrete {
            Some(_) if dropped => c.dropped += 1,
            Some(true) => {
                out.msg.step = t;
                out.msg.indices.clear();
                out.msg.indices.extend_from_slice(self.learner.indices());
                encode_into(&out.msg, &mut out.buf);
                self.bus.put(Topic::Msg, &out.buf);
                c.msg_payloads += 1;
                c.msg_bytes += out.buf.len() as u64;
                // After the put: the file is off the lock-step's critical path.
                if let Some(f) = self.recorded.as_mut().filter(|_| ph == 1) {
                    let mut rows = String::with_capacity(16 * out.msg.indices.len());
                    for (copy, parts) in out.msg.indices.chunks(self.msg_indices).enumerate() {
                        rows.push_str(&format!("{t},{copy},{}", self.me));
                        for index in parts {
                            rows.push_str(&format!(",{index}"));
                        }
                        rows.push('\n');
                    }
                    f.write_all(rows.as_bytes())?;
                }
            }
            Some(false) => {
                out.latent.step = t;
                out.latent.values.clear();
                out.latent.values.extend_from_slice(self.learner.latent());
                encode_into(&out.latent, &mut out.buf);
                self.bus.put(Topic::Latent, &out.buf);
                c.latent_payloads += 1;
                c.latent_bytes += out.buf.len() as u64;
            }
            None => {}
        }
        Ok(())
    }

    /// `counters.json`: what this agent sent and heard, per phase, and its peak memory.
    pub(crate) fn write_counters(&self) -> Result<()> {
        let [train, eval] = self.counters.phase;
        AgentCounters {
            agent: self.me,
            comm: Some(self.mode),
            copies: self.learner.spec().copies,
            k: self.k,
            msg_indices: self.msg_indices,
            hidden: self.hidden,
            train,
            eval,
            centroid_eval: (self.mode == CommMode::Centroid)
                .then(|| self.centroid_eval.as_str().to_owned()),
            sent_indices_at_eval: self.send_indices,
            malformed_received: self.bus.malformed(),
            faults: InjectedFaults {
                delay_ms: self.faults.delay.as_millis() as u64,
                delay_window: self.faults.delay_window.to_string(),
                drop: self.faults.drop,
                drop_window: self.faults.drop_window.to_string(),
            },
            peak_rss_mb: runfiles::peak_rss_kb().map(|kb| kb as f64 / 1024.0),
            cpu_seconds: runfiles::cpu_seconds(),
            build: bus::build_info::current(),
            numerics: Some(crate::numerics::describe(self.learner.simd())),
        }
        .write(&self.run_dir)?;
        Ok(())
    }

    /// The metrics row and the training statistics of an update, and its checkpoint.
    fn after_update(&mut self, s: &UpdateStats, tally: EpisodeTally) -> Result<()> {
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
        let total = self.counters.total();
        let mut row = vec![s.global_step as f64, s.update as f64];
        let named = s.named();
        row.extend(named.iter().map(|(_, v)| *v));
        let extra = [
            success,
            sps,
            total.silences_received as f64,
            (total.msg_payloads + total.latent_payloads) as f64,
            total.msg_bytes as f64,
            total.latent_bytes as f64,
            self.bus.malformed() as f64,
            total.missed_actions as f64,
            self.started.elapsed().as_secs_f64(),
        ];
        row.extend(extra);
        self.metrics.row(&row)?;
        let named_values = named.iter().map(|(k, v)| (k.as_str(), *v));
        self.board.scalars(
            s.global_step,
            named_values.chain(EXTRA_COLUMNS.iter().copied().zip(extra)),
        )?;
        let mut values: Vec<(String, f64)> = named;
        values.extend(
            EXTRA_COLUMNS
                .iter()
                .zip(extra)
                .map(|(k, v)| (k.to_string(), v)),
        );
        encode_into(
            &TrainStats {
                agent: self.me as u16,
                update: s.update,
                global_step: s.global_step,
                values,
            },
            &mut self.out.buf,
        );
        self.bus.put(Topic::TrainStats, &self.out.buf);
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

/// The header of `messages-agent-<id>.csv`: `step,copy,sender,index` for one index per
/// message, `index_0 … index_{M-1}` for M.
pub fn messages_header(m: usize) -> String {
    let mut h = String::from("step,copy,sender");
    match m {
        1 => h.push_str(",index"),
        _ => (0..m).for_each(|p| h.push_str(&format!(",index_{p}"))),
    }
    h.push('\n');
    h
}
