//! The agent node in-process: a recording bus, a real learner, and the hand-off between
//! the receive thread (the test's thread calling the [`Inlet`]) and the step loop.

use std::sync::{Arc, Condvar, Mutex};
use std::thread::{self, ThreadId};
use std::time::{Duration, Instant};

use clap::Parser;
use protocol::{
    decode, Act, AgentState, CommMode, Control, Expect, Msg, Obs, ObsKind, Phase, RunInfo, Space,
    Status,
};

use super::*;
use crate::config::Origin;

/// A bus that records what is put and hands the inlet to the test.
struct FakeBus {
    info: RunInfo,
    inlet: Mutex<Option<Inlet>>,
    puts: Mutex<Vec<(Topic, Vec<u8>, ThreadId)>>,
    changed: Condvar,
}

impl AgentBus for FakeBus {
    fn run_info(&self, _timeout: Duration) -> Result<RunInfo> {
        Ok(self.info.clone())
    }
    fn attach(&self, inlet: Inlet, _expect: &Expect) -> Result<Box<dyn Any>> {
        *lock(&self.inlet) = Some(inlet);
        self.changed.notify_all();
        Ok(Box::new(()))
    }
    fn put(&self, topic: Topic, payload: &[u8]) {
        lock(&self.puts).push((topic, payload.to_vec(), thread::current().id()));
        self.changed.notify_all();
    }
    fn malformed(&self) -> u64 {
        0
    }
    fn fault(&self, _key: &str, _error: &dyn std::fmt::Display) {}
}

impl FakeBus {
    /// Waits (at most 20 s) until `ready` holds of the puts so far, and returns them.
    fn wait_for(
        &self,
        what: &str,
        ready: impl Fn(&[(Topic, Vec<u8>, ThreadId)]) -> bool,
    ) -> Vec<(Topic, Vec<u8>, ThreadId)> {
        let end = Instant::now() + Duration::from_secs(20);
        let mut puts = lock(&self.puts);
        while !ready(&puts) {
            let left = end.saturating_duration_since(Instant::now());
            assert!(!left.is_zero(), "timed out waiting for {what}");
            puts = self.changed.wait_timeout(puts, left).unwrap().0;
        }
        puts.clone()
    }

    /// The steps of the actions put so far, with the thread that put each.
    fn acts(&self) -> Vec<(u64, ThreadId)> {
        lock(&self.puts)
            .iter()
            .filter(|(t, ..)| *t == Topic::Act)
            .map(|(_, p, id)| (decode::<Act>(p, &Expect::default()).unwrap().step, *id))
            .collect()
    }
}

/// A running agent 0 of 2 (2 copies of 4 cells, 5 actions) in `mode` on a fake bus.
struct Agent {
    bus: Arc<FakeBus>,
    inlet: Inlet,
    cancel: Cancel,
    dir: tempfile::TempDir,
    handle: Option<thread::JoinHandle<Result<()>>>,
}

fn start(mode: CommMode, flags: &[&str]) -> Agent {
    let dir = tempfile::tempdir().unwrap();
    let mut argv = vec![
        "agent".to_string(),
        "--id=0".into(),
        format!("--comm={}", mode.as_str()),
        format!("--run-dir={}", dir.path().display()),
    ];
    argv.extend(flags.iter().map(|f| f.to_string()));
    let args = Args::try_parse_from(argv).unwrap();
    let bus = Arc::new(FakeBus {
        info: RunInfo {
            env: "closedrooms".into(),
            agents: 2,
            copies: 2,
            obs_kind: ObsKind::Cells,
            spaces: two_spaces(),
            max_steps: 10,
            train_steps: 10_000,
            comm: Some(mode),
            k: None,
        },
        inlet: Mutex::new(None),
        puts: Mutex::new(Vec::new()),
        changed: Condvar::new(),
    });
    let cancel = Cancel::new();
    let handle = {
        let (bus, cancel) = (bus.clone(), cancel.clone());
        thread::spawn(move || run(args.to_config(Origin::Flag), bus, &cancel))
    };
    let inlet = {
        let mut slot = lock(&bus.inlet);
        while slot.is_none() {
            slot = bus.changed.wait(slot).unwrap();
        }
        slot.clone().unwrap()
    };
    inlet.on_env(true);
    Agent {
        bus,
        inlet,
        cancel,
        dir,
        handle: Some(handle),
    }
}

impl Agent {
    /// Cancels the agent and returns what `run` returned.
    fn stop(&mut self) -> Result<()> {
        self.cancel.cancel();
        self.join()
    }

    fn join(&mut self) -> Result<()> {
        self.handle.take().unwrap().join().unwrap()
    }

    fn counters(&self) -> serde_json::Value {
        let text = std::fs::read_to_string(self.dir.path().join("counters.json")).unwrap();
        serde_json::from_str(&text).unwrap()
    }
}

/// A training observation of `step` for 2 copies of 4 cells.
fn obs(step: u64) -> Obs {
    Obs {
        step,
        phase: Phase::Train,
        obs: vec![1, 0, 0, 1, 0, 1, 1, 0],
        rewards: vec![0.0; 2],
        dones: vec![false; 2],
        truncated: vec![false; 2],
        final_obs: Vec::new(),
        dense: Vec::new(),
        final_dense: Vec::new(),
        successes: vec![false; 2],
        missed: false,
    }
}

/// Agent 1's cluster indices of `step`.
fn msg(step: u64) -> Msg {
    Msg {
        step,
        indices: vec![1, 0],
    }
}

fn me() -> ThreadId {
    thread::current().id()
}

#[test]
fn a_plain_observation_is_stepped_on_the_thread_it_arrives_on() {
    let mut a = start(CommMode::None, &[]);
    a.inlet.on_obs(obs(0));
    a.inlet.on_obs(obs(1));
    // Stepped before on_obs returned, on this thread.
    assert_eq!(a.bus.acts(), vec![(0, me()), (1, me())]);
    a.stop().unwrap();
    let c = a.counters();
    assert_eq!(c["train"]["steps"], 2);
    assert_eq!(c["train"]["msg_payloads"], 0, "NoComm sends no message");
}

#[test]
fn an_observation_waits_for_its_messages_in_the_step_loop() {
    let mut a = start(CommMode::Cluster, &["--msg-deadline-ms=20000"]);
    a.inlet.on_obs(obs(0));
    assert!(
        a.bus.acts().is_empty(),
        "step 0 waits until agent 1 is in sight"
    );
    a.inlet.on_peer(1, true);
    a.bus.wait_for("the action of step 0", |p| {
        p.iter().any(|(t, ..)| *t == Topic::Act)
    });
    // Step 1 needs agent 1's message of step 0.
    a.inlet.on_obs(obs(1));
    thread::sleep(Duration::from_millis(100));
    assert_eq!(
        a.bus.acts().len(),
        1,
        "step 1 was stepped without its message"
    );
    a.inlet.on_msg(1, msg(0));
    a.bus.wait_for("the action of step 1", |p| {
        p.iter().filter(|(t, ..)| *t == Topic::Act).count() == 2
    });
    let acts = a.bus.acts();
    assert!(
        acts.iter().all(|(_, id)| *id != me()),
        "the step loop steps both"
    );
    // Step 2's message is in before it arrives: stepped right here again.
    a.inlet.wait_open();
    a.inlet.on_msg(1, msg(1));
    a.inlet.on_obs(obs(2));
    assert_eq!(a.bus.acts().last(), Some(&(2, me())));
    a.stop().unwrap();
    let c = a.counters();
    assert_eq!(c["train"]["steps"], 3);
    assert_eq!(c["train"]["msg_payloads"], 3);
    assert_eq!(c["train"]["silences_received"], 0);
}

#[test]
fn a_message_that_does_not_come_is_heard_as_silence_at_the_deadline() {
    let mut a = start(CommMode::Cluster, &["--msg-deadline-ms=150"]);
    a.inlet.on_peer(1, true);
    a.inlet.on_obs(obs(0));
    let held = Instant::now();
    a.inlet.on_obs(obs(1));
    a.bus.wait_for("the action of step 1", |p| {
        p.iter().filter(|(t, ..)| *t == Topic::Act).count() == 2
    });
    assert!(
        held.elapsed() >= Duration::from_millis(150),
        "stepped before the deadline"
    );
    a.stop().unwrap();
    assert_eq!(a.counters()["train"]["silences_received"], 1);
}

#[test]
fn a_newer_observation_replaces_a_held_one_which_is_skipped() {
    let mut a = start(CommMode::Cluster, &["--msg-deadline-ms=20000"]);
    a.inlet.on_peer(1, true);
    a.inlet.on_obs(obs(0));
    a.inlet.on_obs(obs(1));
    // Step 2's messages are in, but step 1 is held: 2 must not overtake it here.
    a.inlet.on_msg(1, msg(1));
    a.inlet.on_obs(obs(2));
    a.bus.wait_for("the action of step 2", |p| {
        p.iter().filter(|(t, ..)| *t == Topic::Act).count() == 2
    });
    let acts = a.bus.acts();
    assert_eq!(acts.iter().map(|(s, _)| *s).collect::<Vec<_>>(), vec![0, 2]);
    assert_ne!(
        acts[1].1,
        me(),
        "step 2 went to the step loop behind step 1"
    );
    a.stop().unwrap();
    assert_eq!(a.counters()["train"]["steps"], 2, "step 1 was skipped");
}

#[test]
fn an_update_runs_in_the_step_loop_and_writes_a_metrics_row() {
    let mut a = start(CommMode::None, &["--num-steps=2", "--num-minibatches=1"]);
    a.inlet.on_obs(obs(0));
    a.inlet.on_obs(obs(1));
    a.inlet.on_obs(obs(2));
    let puts = a.bus.wait_for("the update's statistics", |p| {
        p.iter().any(|(t, ..)| *t == Topic::TrainStats)
    });
    let acts = a.bus.acts();
    assert_eq!(acts.len(), 3);
    assert_eq!(acts[1].1, me());
    assert_ne!(acts[2].1, me(), "the update left the receive thread");
    let states: Vec<AgentState> = puts
        .iter()
        .filter(|(t, ..)| *t == Topic::Status)
        .map(|(_, p, _)| decode::<Status>(p, &Expect::default()).unwrap().state)
        .collect();
    assert_eq!(states, vec![AgentState::Updating, AgentState::Acting]);
    // The next plain step is the receive thread's again.
    a.inlet.wait_open();
    a.inlet.on_obs(obs(3));
    assert_eq!(a.bus.acts().last(), Some(&(3, me())));
    a.stop().unwrap();
    let rows = std::fs::read_to_string(a.dir.path().join("metrics.csv")).unwrap();
    assert_eq!(rows.lines().count(), 2, "a header and one row:\n{rows}");
}

#[test]
fn a_shutdown_ends_the_run_once_the_env_server_is_gone() {
    let mut a = start(CommMode::None, &[]);
    a.inlet.on_obs(obs(0));
    a.inlet.on_control(Control::Shutdown {
        reason: "done".into(),
    });
    thread::sleep(Duration::from_millis(100));
    assert!(
        !a.handle.as_ref().unwrap().is_finished(),
        "left while the env server is there"
    );
    a.inlet.on_env(false);
    a.join().unwrap();
    let puts = lock(&a.bus.puts).clone();
    let last = puts.last().unwrap();
    assert_eq!(last.0, Topic::Status);
    assert_eq!(
        decode::<Status>(&last.1, &Expect::default()).unwrap().state,
        AgentState::Leaving
    );
    assert_eq!(a.counters()["train"]["steps"], 1);
    // Nothing is stepped after the agent left.
    a.inlet.on_obs(obs(1));
    assert_eq!(a.bus.acts().len(), 1);
}

#[test]
fn a_failed_step_on_the_receive_thread_ends_the_run_with_its_error() {
    let mut a = start(CommMode::None, &[]);
    let mut bad = obs(0);
    bad.rewards.pop();
    a.inlet.on_obs(bad);
    let err = a.join().unwrap_err().to_string();
    assert!(err.contains("step input sizes"), "{err}");
}

#[test]
fn an_agent_outside_the_team_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let args = Args::try_parse_from([
        "agent".to_string(),
        "--id=2".into(),
        format!("--run-dir={}", dir.path().display()),
    ])
    .unwrap();
    let bus = Arc::new(FakeBus {
        info: RunInfo {
            env: "closedrooms".into(),
            agents: 2,
            copies: 1,
            obs_kind: ObsKind::Cells,
            spaces: two_spaces(),
            max_steps: 10,
            train_steps: 100,
            comm: None,
            k: None,
        },
        inlet: Mutex::new(None),
        puts: Mutex::new(Vec::new()),
        changed: Condvar::new(),
    });
    let err = run(args.to_config(Origin::Default), bus, &Cancel::new())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("--id 2 is out of range") && err.contains("2 agents"),
        "{err}"
    );
}

/// When an env server comes back after one was gone, the agent announces the step it is
/// at (the new server goes on after it), and the first observation's done flags (every
/// episode cut by the take-over) are not counted as episodes the agent played.
#[test]
fn a_returning_env_server_hears_the_step_and_its_cut_episodes_are_not_counted() {
    let mut a = start(CommMode::None, &["--num-steps=3", "--num-minibatches=1"]);
    a.inlet.on_obs(obs(0));
    let mut o = obs(1);
    o.dones = vec![true, false];
    o.successes = vec![true, false];
    a.inlet.on_obs(o);
    a.inlet.on_env(false);
    a.inlet.on_env(true);
    let puts = a
        .bus
        .wait_for("the step announced to the new env server", |p| {
            p.iter().any(|(t, ..)| *t == Topic::Status)
        });
    let status: Vec<Status> = puts
        .iter()
        .filter(|(t, ..)| *t == Topic::Status)
        .map(|(_, p, _)| decode::<Status>(p, &Expect::default()).unwrap())
        .collect();
    assert_eq!(
        status.iter().map(|s| (s.state, s.step)).collect::<Vec<_>>(),
        vec![(AgentState::Acting, 1)]
    );
    a.inlet.wait_open();
    let mut o = obs(5);
    o.dones = vec![true, true];
    a.inlet.on_obs(o);
    a.inlet.on_obs(obs(6));
    a.bus.wait_for("the update's statistics", |p| {
        p.iter().any(|(t, ..)| *t == Topic::TrainStats)
    });
    a.stop().unwrap();
    let rows = std::fs::read_to_string(a.dir.path().join("metrics.csv")).unwrap();
    let header: Vec<&str> = rows.lines().next().unwrap().split(',').collect();
    let col = header.iter().position(|h| *h == "charts/episodes").unwrap();
    let row: Vec<&str> = rows.lines().nth(1).unwrap().split(',').collect();
    assert_eq!(row[col], "1", "only the episode played to its end:\n{rows}");
}

/// The observation and action spaces of both agents of the test runs: 4 cells, 5 actions.
fn two_spaces() -> Vec<Space> {
    let one = Space {
        obs_dim: 4,
        actions: 5,
        noop_action: 0,
    };
    vec![one; 2]
}
