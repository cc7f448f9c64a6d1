//! The agent on the bus: join the run, then at every lock-step wait for the own
//! observation and the others' previous messages (silence after the message deadline,
//! counted), step the learner, publish the action and the message (on the discrete topic
//! only the step and the cluster indices); announce updates; write metrics and
//! checkpoints; leave cleanly.
//!
//! The shape is the env server's: [`run`] is written against the [`AgentBus`] trait
//! (the zenoh edge is [`ZenohAgentBus`]), and the bus hands what it hears to an
//! [`Inlet`]. Seams: `mailbox` (what the peers said), `hub` (who steps an observation:
//! the receive thread or the step loop, and the lock order), `step` (one lock-step of
//! the learner and what goes out) and `zenoh_edge`.

mod args;
mod hub;
mod mailbox;
mod step;
#[cfg(test)]
mod tests;
mod zenoh_edge;

use std::any::Any;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use protocol::{AgentState, Expect, RunInfo};

pub use args::{Args, CentroidEval, FaultPlan, NodeConfig};
pub use hub::{Cancel, Inlet};
pub use zenoh_edge::ZenohAgentBus;

use crate::checkpoint;
use crate::learner::{Learner, LearnerSpec};
use crate::{Error, Result};
use hub::{lock, step_loop, Hub, Watch};
use runfiles::metrics::MetricsWriter;
use step::Node;

/// An agent's outgoing topics.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Topic {
    /// Actions, to the env server.
    Act,
    /// Cluster indices (the discrete topic).
    Msg,
    /// Vectors (LatentComm, CentroidComm in training).
    Latent,
    /// Frozen centres (CentroidComm evaluation).
    Centroids,
    /// Acting / updating / leaving.
    Status,
    /// Each update's statistics.
    TrainStats,
}

/// What the agent needs of its bus. Payloads are encoded already; a put that fails is
/// logged by the bus, not returned (a lost statistic must not stop a run; a lost action
/// is the env server's missed deadline).
pub trait AgentBus: Send + Sync {
    /// The run's description from its env server, waiting up to `timeout` for one to
    /// answer.
    fn run_info(&self, timeout: Duration) -> Result<RunInfo>;
    /// Starts handing the run's traffic for this agent to `inlet` (payloads validated
    /// against `expect`; bad ones counted in [`AgentBus::malformed`]) and announces the
    /// agent (its liveliness token, after its subscriptions). Both last while the
    /// returned guard is held.
    fn attach(&self, inlet: Inlet, expect: &Expect) -> Result<Box<dyn Any>>;
    /// Publishes `payload` on `topic`.
    fn put(&self, topic: Topic, payload: &[u8]);
    /// Bad payloads dropped so far.
    fn malformed(&self) -> u64;
    /// Counts and logs one bad input that got past decoding (a forged control message).
    fn fault(&self, key: &str, error: &dyn std::fmt::Display);
}

/// Runs one agent until the env server says the run is over, the env server stays
/// gone too long, or `cancel` is cancelled. Leaves cleanly whatever happened: a final
/// checkpoint (unless a step panicked), the metrics flushed, `counters.json`, and a last
/// status.
pub fn run(cfg: NodeConfig, bus: Arc<dyn AgentBus>, cancel: &Cancel) -> Result<()> {
    let me = cfg.id;
    std::fs::create_dir_all(&cfg.run_dir).map_err(|e| Error::at(&cfg.run_dir, e))?;
    let info = bus.run_info(cfg.join_timeout)?;
    let (learner, expect, config) = join(&cfg, &info)?;
    let n = info.agents as usize;
    let mode = learner.config().base.comm;
    let (k, copies) = (learner.config().k, learner.spec().copies);
    let hub = Arc::new(Hub::new(
        me,
        n,
        mode,
        hub::FastRule::of(&learner, false, cfg.faults),
    ));
    cancel.bind(&hub);
    let node = Arc::new(Mutex::new(Node::new(
        &cfg,
        learner,
        n,
        bus.clone(),
        hub.clone(),
        &config,
    )?));
    let attached = bus.attach(Inlet::new(me, hub.clone(), node.clone()), &expect)?;
    tracing::info!(agent = me, run = %cfg.run, env = %info.env, comm = mode.as_str(), k, copies, "joined");

    let mut watch = Watch::new(cfg.env_gone_timeout);
    let result = step_loop(
        me,
        &hub,
        &node,
        bus.as_ref(),
        cancel,
        cfg.msg_deadline,
        &mut watch,
    );
    // A step that panicked may have left the learner half-updated: no checkpoint of that.
    let panicked = node.is_poisoned();
    let mut n = lock(&node);
    if panicked {
        tracing::error!(
            agent = me,
            "a step panicked: no final checkpoint (the last one stays)"
        );
    } else if let Err(e) = n.checkpoint() {
        tracing::error!(agent = me, error = %e, "final checkpoint failed");
    }
    n.metrics.sync().ok();
    n.board.sync().ok();
    if let Err(e) = n.flush_recorded() {
        tracing::error!(agent = me, error = %e, "writing the recorded messages failed");
    }
    if let Err(e) = n.write_counters() {
        tracing::error!(agent = me, error = %e, "writing counters.json failed");
    }
    let last = n.last_step;
    n.status(AgentState::Leaving, last);
    tracing::info!(
        agent = me,
        updates = n.learner.updates(),
        receive_thread_steps = n.counters.receive_thread_steps,
        step_loop_steps = n.counters.step_loop_steps,
        "left"
    );
    drop(n);
    drop(attached);
    result
}

/// Checks that this agent fits the run `info` describes and builds its learner (resumed
/// from its newest checkpoint with `--resume`); writes `agent-config.json`. Returns the
/// learner, what the agent's payloads must fit, and the configuration written.
fn join(cfg: &NodeConfig, info: &RunInfo) -> Result<(Learner, Expect, serde_json::Value)> {
    let me = cfg.id;
    let n = info.agents as usize;
    if me >= n {
        return Err(Error::Join(format!(
            "--id {me} is out of range: run {} has {n} agents (ids 0..{n})",
            cfg.run
        )));
    }
    let lc = cfg.cfg.resolve(&info.env, n)?;
    if info.comm.is_none() || info.k.is_none() {
        tracing::info!(
            agent = me,
            "the env server names no communication mode or K for the run (env-server serve \
             --comm/--k): this agent's are not checked against the others'"
        );
    }
    lc.check_run(&info.env, cfg.comm_origin, info.comm, info.k)
        .map_err(|e| Error::Join(format!("agent {me} of run {}: {e}", cfg.run)))?;
    let space = info.space(me).ok_or_else(|| {
        Error::Join(format!(
            "run {} announces {} observation spaces for {n} agents",
            cfg.run,
            info.spaces.len()
        ))
    })?;
    let spec = LearnerSpec {
        agent: me,
        agents: n,
        copies: info.copies as usize,
        obs_dim: space.obs_dim as usize,
        actions: space.actions as usize,
        noop: space.noop_action,
        total_steps: info.train_steps,
        seed: cfg.seed.wrapping_mul(1000).wrapping_add(me as u64),
        may_lack_body: protocol::defaults::takes_open_teams(&info.env),
    };
    let mut learner = Learner::new(lc.clone(), spec.clone())?;
    let resumed = cfg.resume && resume(cfg, &mut learner, info)?;
    if let (false, Some(dir)) = (resumed, &cfg.init_from) {
        init_from(me, dir, &mut learner)?;
    }
    let config = serde_json::json!({
        "run": cfg.run, "id": me, "config": lc, "spec": spec, "info": {
            "env": info.env, "agents": n, "copies": info.copies, "obs_kind": info.obs_kind,
            "obs_dim": spec.obs_dim, "actions": spec.actions, "train_steps": info.train_steps },
        "parameters": learner.parameter_count(),
    });
    runfiles::write_json_atomic(&cfg.run_dir.join("agent-config.json"), &config)?;
    let expect = Expect {
        agents: Some(n),
        copies: Some(spec.copies),
        k: Some(lc.k),
        msg_indices: Some(lc.base.msg_indices),
        obs_dim: Some(spec.obs_dim),
        obs_kind: Some(info.obs_kind),
        latent_dim: Some(lc.base.hidden),
        ..Default::default()
    };
    Ok((learner, expect, config))
}

/// Starts `learner` from a teammate's newest checkpoint in `dir` (its run folder or its
/// checkpoints folder); without one, says so and leaves the learner fresh.
fn init_from(me: usize, dir: &std::path::Path, learner: &mut Learner) -> Result<()> {
    let sub = dir.join(protocol::layout::CHECKPOINTS);
    let ckpt_dir = if sub.is_dir() { sub } else { dir.to_owned() };
    let Some((path, tensors, state)) = checkpoint::load(&ckpt_dir)? else {
        tracing::warn!(agent = me, dir = %ckpt_dir.display(), "--init-from: no checkpoint there yet; starting fresh");
        return Ok(());
    };
    check_fits(learner, &path, &state)?;
    let from = state.spec.agent;
    let update = state.learner.update;
    learner
        .adopt(&tensors, state.learner)
        .map_err(|e| Error::Checkpoint(format!("--init-from {}: {e}", path.display())))?;
    tracing::info!(agent = me, from, path = %path.display(), teammate_update = update, "started from a teammate's checkpoint");
    Ok(())
}

/// Whether a checkpoint was trained for this agent's team size, observation, actions and
/// mode.
fn check_fits(
    learner: &Learner,
    path: &std::path::Path,
    state: &checkpoint::CheckpointState,
) -> Result<()> {
    let (spec, comm) = (learner.spec(), learner.config().base.comm);
    if state.spec.agents != spec.agents
        || state.spec.obs_dim != spec.obs_dim
        || state.spec.actions != spec.actions
        || state.config.base.comm != comm
    {
        return Err(Error::Checkpoint(format!(
            "checkpoint {} was trained for {} agents, obs {} and comm {}; this run has {} \
             agents, obs {} and comm {}",
            path.display(),
            state.spec.agents,
            state.spec.obs_dim,
            state.config.base.comm.as_str(),
            spec.agents,
            spec.obs_dim,
            comm.as_str()
        )));
    }
    Ok(())
}

/// Restores `learner` from the newest checkpoint in the run folder, if there is one,
/// and drops the metrics rows written after it. Returns whether it did.
fn resume(cfg: &NodeConfig, learner: &mut Learner, info: &RunInfo) -> Result<bool> {
    let me = cfg.id;
    let ckpt_dir = cfg.run_dir.join(protocol::layout::CHECKPOINTS);
    let loaded = match &cfg.checkpoint {
        Some(name) => Some(checkpoint::load_exact(&ckpt_dir, name)?),
        None => checkpoint::load_to_resume(&ckpt_dir, info.train_steps > 0)?,
    };
    let Some((path, tensors, state)) = loaded else {
        tracing::info!(agent = me, dir = %ckpt_dir.display(), "no checkpoint to resume from; starting fresh");
        return Ok(false);
    };
    check_fits(learner, &path, &state)?;
    learner
        .restore(&tensors, state.learner)
        .map_err(|e| Error::Checkpoint(format!("resuming from {}: {e}", path.display())))?;
    // Training goes on from here: rows written after this checkpoint are redone. An
    // evaluation (of an older checkpoint, maybe) leaves the run's rows alone.
    let dropped = if info.train_steps > 0 {
        MetricsWriter::drop_rows_after(
            &cfg.run_dir.join("metrics.csv"),
            "update",
            learner.updates() as f64,
        )?
    } else {
        0
    };
    tracing::info!(agent = me, path = %path.display(), update = learner.updates(), dropped_metrics_rows = dropped, "resumed");
    Ok(true)
}
