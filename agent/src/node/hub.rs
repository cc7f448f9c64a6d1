//! The hand-off between the bus's receive thread and the step loop.
//!
//! Both threads may step an observation: the receive thread right where it arrives (no
//! thread hop on the lock-step's critical path) when it is an ordinary step whose
//! messages are in, and the step loop everything else (updates, the switch to
//! evaluation, injected delays, observations waiting for late messages). Who steps next
//! is one [`Turn`] in the [`Gate`], under one lock with the mailbox, the observations
//! queued for the step loop and its control events; whoever holds the turn is the only
//! thread that locks the [`Node`], so that lock is never contended.
//!
//! Lock order: the node before the gate. A step holds the node and takes the gate
//! briefly (to read the mailbox); nobody takes the node while holding the gate, and the
//! gate is never held across a step.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, Weak};
use std::time::{Duration, Instant};

use protocol::{Centroids, CommMode, Control, Latent, Msg, Obs, Phase};

use super::args::FaultPlan;
use super::mailbox::Mailbox;
use super::step::{Node, Stepper};
use super::AgentBus;
use crate::{Error, Result};

/// Locks `m`, carrying on after a panic elsewhere: the data behind our locks (counters,
/// inboxes, the turn) stays consistent for our uses, and a step that panicked is caught
/// by [`Mutex::is_poisoned`] on the node at exit.
pub(crate) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Who steps the next observation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Turn {
    /// No observation waits anywhere: the receive thread steps the next one itself if
    /// it is plain and its messages are in, else hands it to the step loop.
    Open,
    /// The receive thread is stepping one; arrivals queue for the step loop.
    Receiver,
    /// The step loop owns the observations (queued ones, and perhaps one it holds for
    /// its messages); arrivals queue behind them, so steps stay in order.
    StepLoop,
    /// The agent is leaving: nothing more is stepped.
    Closed,
}

/// What the receive thread needs to know of the node to step an observation itself,
/// refreshed by whoever stepped last.
#[derive(Clone, Copy, Debug)]
pub(crate) struct FastRule {
    /// The node is in evaluation.
    pub(crate) in_eval: bool,
    /// The next training step runs a PPO update.
    pub(crate) update_due: bool,
    /// Copies B per lock-step.
    pub(crate) copies: usize,
    /// The injected faults (a delayed step sleeps).
    pub(crate) faults: FaultPlan,
}

impl FastRule {
    /// The rule of `learner` in (or out of) evaluation.
    pub(crate) fn of(learner: &crate::learner::Learner, in_eval: bool, faults: FaultPlan) -> Self {
        Self {
            in_eval,
            update_due: learner.will_update(true),
            copies: learner.spec().copies,
            faults,
        }
    }

    /// Whether `obs` may run on the receive thread: no update, no switch of phase, no
    /// injected delay (each of those blocks for a while, which the bus's threads must
    /// not).
    fn plain(&self, obs: &Obs) -> bool {
        let train = obs.phase == Phase::Train;
        train != self.in_eval
            && !(train && self.update_due)
            && !self.faults.delays(obs, self.copies)
    }
}

/// A control event for the step loop.
#[derive(Debug)]
enum Event {
    /// The env server ended the run.
    Shutdown(String),
    /// The env server's liveliness token appeared or went.
    EnvAlive(bool),
    /// A step on the receive thread failed.
    Failed(Error),
}

/// Everything the two threads share, under one lock.
pub(crate) struct Gate {
    pub(crate) mailbox: Mailbox,
    pub(crate) turn: Turn,
    /// Observations for the step loop, in arrival order.
    queue: VecDeque<Obs>,
    events: VecDeque<Event>,
    rule: FastRule,
    /// A peer came into sight since the last step (CentroidComm evaluation sends its
    /// centres again).
    pub(crate) peer_joined: bool,
    /// The next observation's done flags end no episode this process took part in: it is
    /// this process's first, or the first of an env server that took over the run (the
    /// episodes its predecessor had in flight were cut, and are counted there).
    pub(crate) fresh_episodes: bool,
}

/// The gate and the step loop's wake-up.
pub(crate) struct Hub {
    pub(crate) gate: Mutex<Gate>,
    wake: Condvar,
}

impl Hub {
    /// The hub of agent `me` in a team of `n` talking in `mode`.
    pub(crate) fn new(me: usize, n: usize, mode: CommMode, rule: FastRule) -> Self {
        Self {
            gate: Mutex::new(Gate {
                mailbox: Mailbox::new(me, n, mode),
                turn: Turn::Open,
                queue: VecDeque::new(),
                events: VecDeque::new(),
                rule,
                peer_joined: false,
                fresh_episodes: true,
            }),
            wake: Condvar::new(),
        }
    }

    fn event(&self, ev: Event) {
        lock(&self.gate).events.push_back(ev);
        self.wake.notify_one();
    }
}

/// Stops a running agent from another thread (a signal handler): it leaves as after a
/// Shutdown, saving its checkpoint and counters.
#[derive(Clone, Default)]
pub struct Cancel(Arc<CancelState>);

#[derive(Default)]
struct CancelState {
    cancelled: AtomicBool,
    hub: Mutex<Weak<Hub>>,
}

impl Cancel {
    /// A token that has not been cancelled.
    pub fn new() -> Self {
        Self::default()
    }

    /// Asks the agent to leave and wakes its step loop.
    pub fn cancel(&self) {
        self.0.cancelled.store(true, Ordering::SeqCst);
        if let Some(hub) = lock(&self.0.hub).upgrade() {
            // Under the gate: the step loop checks the flag and waits under it, so the
            // wake-up cannot fall between the two.
            let _gate = lock(&hub.gate);
            hub.wake.notify_all();
        }
    }

    /// Whether [`Cancel::cancel`] was called.
    pub fn is_cancelled(&self) -> bool {
        self.0.cancelled.load(Ordering::SeqCst)
    }

    pub(crate) fn bind(&self, hub: &Arc<Hub>) {
        *lock(&self.0.hub) = Arc::downgrade(hub);
    }
}

/// The receive side of a running agent: the bus edge calls these from its receive
/// threads with payloads it has decoded and validated.
#[derive(Clone)]
pub struct Inlet {
    me: usize,
    hub: Arc<Hub>,
    node: Arc<Mutex<Node>>,
}

impl Inlet {
    pub(crate) fn new(me: usize, hub: Arc<Hub>, node: Arc<Mutex<Node>>) -> Self {
        Self { me, hub, node }
    }

    /// This agent's observation: stepped right here when the turn is open and nothing
    /// stands in the way, else queued for the step loop.
    pub fn on_obs(&self, obs: Obs) {
        let mut gate = lock(&self.hub.gate);
        match gate.turn {
            Turn::Closed => return,
            Turn::Open if gate.rule.plain(&obs) && gate.mailbox.ready(&obs) => {
                gate.turn = Turn::Receiver;
            }
            turn => {
                if turn == Turn::Open {
                    gate.turn = Turn::StepLoop;
                }
                gate.queue.push_back(obs);
                drop(gate);
                self.hub.wake.notify_one();
                return;
            }
        }
        drop(gate);
        let (result, rule) = {
            let mut node = lock(&self.node);
            let result = node.step(&obs);
            if result.is_ok() {
                node.counters.count(Stepper::Receiver);
            }
            (result, node.rule())
        };
        let mut gate = lock(&self.hub.gate);
        gate.rule = rule;
        match result {
            Ok(()) if gate.turn == Turn::Receiver && gate.queue.is_empty() => {
                gate.turn = Turn::Open;
            }
            Ok(()) => {
                if gate.turn == Turn::Receiver {
                    gate.turn = Turn::StepLoop;
                }
                drop(gate);
                self.hub.wake.notify_one();
            }
            Err(e) => {
                gate.turn = Turn::Closed;
                gate.events.push_back(Event::Failed(e));
                drop(gate);
                self.hub.wake.notify_one();
            }
        }
    }

    /// Waits (at most 10 s) until the turn is open again, the step loop done with what
    /// it was handed.
    #[cfg(test)]
    pub(crate) fn wait_open(&self) {
        let end = Instant::now() + Duration::from_secs(10);
        while lock(&self.hub.gate).turn != Turn::Open {
            assert!(Instant::now() < end, "the turn stayed with the step loop");
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// Puts a peer's message into the mailbox (`put`), waking the step loop if it may
    /// wait for it.
    fn deliver(&self, from: usize, put: impl FnOnce(&mut Mailbox)) {
        if from == self.me {
            return;
        }
        let mut gate = lock(&self.hub.gate);
        put(&mut gate.mailbox);
        let wake = gate.turn == Turn::StepLoop;
        drop(gate);
        if wake {
            self.hub.wake.notify_one();
        }
    }

    /// Agent `from`'s cluster indices of one step.
    pub fn on_msg(&self, from: usize, msg: Msg) {
        self.deliver(from, |m| m.inbox[from].put(msg.step, msg.indices));
    }

    /// Agent `from`'s vectors of one step.
    pub fn on_latent(&self, from: usize, msg: Latent) {
        self.deliver(from, |m| m.latent[from].put(msg.step, msg.values));
    }

    /// Agent `from`'s frozen centres.
    pub fn on_centroids(&self, from: usize, c: Centroids) {
        if from != self.me {
            tracing::info!(agent = self.me, from, k = c.k, "received centres");
        }
        self.deliver(from, |m| m.centres[from] = Some(c.centres));
    }

    /// A control message of the env server.
    pub fn on_control(&self, c: Control) {
        let Control::Shutdown { reason } = c;
        self.hub.event(Event::Shutdown(reason));
    }

    /// Agent `agent`'s liveliness token appeared (`alive`) or went.
    pub fn on_peer(&self, agent: usize, alive: bool) {
        let mut gate = lock(&self.hub.gate);
        let Some(was) = gate
            .mailbox
            .alive
            .get_mut(agent)
            .map(|a| std::mem::replace(a, alive))
        else {
            return;
        };
        // A peer come into sight: the first step may be waiting for it, and CentroidComm
        // sends its centres again; a peer gone: no need to wait for its messages.
        gate.peer_joined |= alive && !was;
        let wake = alive != was && gate.turn == Turn::StepLoop;
        drop(gate);
        if wake {
            self.hub.wake.notify_one();
        }
    }

    /// The env server's liveliness token appeared (`alive`) or went.
    pub fn on_env(&self, alive: bool) {
        self.hub.event(Event::EnvAlive(alive));
    }
}

/// How long after a Shutdown the env server's token must be gone for the Shutdown to count.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(5);

/// The step loop's view of the env server: whether it is there, and a Shutdown waiting
/// for it to go.
pub(crate) struct Watch {
    env_alive: bool,
    /// The env server's token has been in sight before.
    env_seen: bool,
    /// An env server came back (after one was gone) and has not been told this agent's
    /// step yet.
    env_returned: bool,
    /// Since when the env server's token has been gone (after it was there).
    env_gone_since: Option<Instant>,
    /// How long it may stay gone before the agent leaves (`None`: forever).
    env_gone_timeout: Option<Duration>,
    /// A Shutdown heard while the env server was still there, and when: it is obeyed
    /// once the env server's token goes (the env server exits right after its Shutdown),
    /// and ignored as forged if the env server is still there after a few seconds.
    pending_shutdown: Option<(Instant, String)>,
}

impl Watch {
    pub(crate) fn new(env_gone_timeout: Option<Duration>) -> Self {
        Self {
            env_alive: false,
            env_seen: false,
            env_returned: false,
            env_gone_since: None,
            env_gone_timeout,
            pending_shutdown: None,
        }
    }

    /// Applies one control event; returns `Some(reason)` when the agent should leave.
    fn absorb(&mut self, ev: Event) -> Result<Option<String>> {
        match ev {
            Event::Shutdown(reason) => {
                if !self.env_alive {
                    return Ok(Some(reason));
                }
                self.pending_shutdown = Some((Instant::now(), reason));
            }
            Event::EnvAlive(alive) => {
                if alive && self.env_seen && !self.env_alive {
                    self.env_returned = true;
                }
                self.env_seen |= alive;
                self.env_alive = alive;
                self.env_gone_since = (!alive).then(Instant::now);
                if !alive {
                    if let Some((_, reason)) = self.pending_shutdown.take() {
                        return Ok(Some(reason));
                    }
                }
            }
            Event::Failed(e) => return Err(e),
        }
        Ok(None)
    }

    /// Drops a Shutdown that the env server outlived (forged?); `Some(reason)` once the
    /// env server has been gone for longer than its timeout.
    fn check(&mut self, bus: &dyn AgentBus) -> Option<String> {
        if self
            .pending_shutdown
            .as_ref()
            .is_some_and(|(t, _)| t.elapsed() > SHUTDOWN_GRACE)
        {
            self.pending_shutdown = None;
            bus.fault(
                "control",
                &"a Shutdown while the env server is still running (forged?): ignored",
            );
        }
        let (since, limit) = (self.env_gone_since?, self.env_gone_timeout?);
        (since.elapsed() > limit).then(|| {
            format!(
                "the env server has been out of sight for {} s (--env-gone-timeout-s): the \
                 run ended or its host is gone",
                limit.as_secs()
            )
        })
    }
}

/// The step loop: control events, and the observations the receive thread left to it,
/// held until their messages come or the message deadline passes. Returns when the
/// agent should leave (the turn is then closed).
pub(crate) fn step_loop(
    me: usize,
    hub: &Hub,
    node: &Mutex<Node>,
    bus: &dyn AgentBus,
    cancel: &Cancel,
    msg_deadline: Duration,
    watch: &mut Watch,
) -> Result<()> {
    let mut held: Option<(Obs, Instant)> = None;
    let mut gate = lock(&hub.gate);
    loop {
        let leave = |gate: &mut Gate, reason: &str| {
            tracing::info!(agent = me, reason, "leaving");
            gate.turn = Turn::Closed;
        };
        while let Some(ev) = gate.events.pop_front() {
            match watch.absorb(ev) {
                Ok(None) => {}
                Ok(Some(reason)) => {
                    leave(&mut gate, &reason);
                    return Ok(());
                }
                Err(e) => {
                    gate.turn = Turn::Closed;
                    return Err(e);
                }
            }
        }
        if cancel.is_cancelled() {
            leave(&mut gate, "signal");
            return Ok(());
        }
        if let Some(reason) = watch.check(bus) {
            tracing::warn!(agent = me, reason, "leaving");
            gate.turn = Turn::Closed;
            return Ok(());
        }
        if std::mem::take(&mut watch.env_returned) {
            // A new env server takes over: it goes on after the step this agent is at,
            // and its first observation cuts the episodes this agent was in.
            gate.fresh_episodes = true;
            drop(gate);
            {
                let mut n = lock(node);
                let step = n.last_step;
                tracing::info!(
                    agent = me,
                    step,
                    "the env server is back; announcing the step"
                );
                n.status(protocol::AgentState::Acting, step);
            }
            gate = lock(&hub.gate);
            continue;
        }
        // Observations, in order: an older one than the held one is ignored; a newer one
        // replaces it, and the held one is skipped (its rewards and episodes are kept).
        let mut skipped = Vec::new();
        if gate.turn == Turn::StepLoop {
            while let Some(o) = gate.queue.pop_front() {
                if held.as_ref().is_none_or(|(p, _)| p.step <= o.step) {
                    if let Some((p, _)) = held.take().filter(|(p, _)| p.step < o.step) {
                        skipped.push(p);
                    }
                    held = Some((o, Instant::now() + msg_deadline));
                }
            }
        }
        let ready = held
            .as_ref()
            .is_some_and(|(o, deadline)| gate.mailbox.ready(o) || Instant::now() >= *deadline);
        if ready || !skipped.is_empty() {
            let stepping = if ready { held.take() } else { None };
            drop(gate);
            let (result, rule) = {
                let mut n = lock(node);
                let mut result = skipped.iter().try_for_each(|p| n.skip(p));
                if let (Ok(()), Some((o, _))) = (&result, &stepping) {
                    result = n.step(o);
                    if result.is_ok() {
                        n.counters.count(Stepper::StepLoop);
                    }
                }
                (result, n.rule())
            };
            gate = lock(&hub.gate);
            gate.rule = rule;
            if let Err(e) = result {
                gate.turn = Turn::Closed;
                return Err(e);
            }
            continue;
        }
        if gate.turn == Turn::StepLoop && held.is_none() && gate.queue.is_empty() {
            gate.turn = Turn::Open;
        }
        let wait = held.as_ref().map_or(Duration::from_secs(1), |(_, d)| {
            d.saturating_duration_since(Instant::now())
        });
        gate = hub
            .wake
            .wait_timeout(gate, wait)
            .unwrap_or_else(|p| p.into_inner())
            .0;
    }
}
