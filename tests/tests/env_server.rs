//! The real `env-server serve` binary, driven from the test through a real zenoh session
//! by scripted agents that answer every observation with random actions,
//! and the binary's command line.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use bus::zenoh::liveliness::LivelinessToken;
use bus::zenoh::pubsub::Subscriber;
use bus::zenoh::{Session, Wait};
use e2e::*;
use protocol::{
    decode, encode, Act, AgentState, Control, EnvCounters, EpisodeStats, Expect, Keys, Msg, Obs,
    Phase, Role, RunInfo, Status, HEADER_LEN,
};
use rand::Rng;

const COPIES: usize = 4;
const DEADLINE: Duration = Duration::from_millis(100);

/// `env-server serve` flags of these tests (run id and listen endpoint are added by
/// [`start_env_server`]): ClosedRooms, 4 copies, `lock_steps` steps of training, no
/// evaluation, a 100 ms step deadline.
fn serve_args(lock_steps: u64, run_dir: &std::path::Path) -> Vec<String> {
    [
        "--env",
        "closedrooms",
        "--copies",
        &COPIES.to_string(),
        "--train-steps",
        &(lock_steps * COPIES as u64).to_string(),
        "--eval-episodes",
        "0",
        "--step-deadline-ms",
        &DEADLINE.as_millis().to_string(),
        "--run-dir",
        run_dir.to_str().expect("utf-8 temp path"),
    ]
    .map(String::from)
    .to_vec()
}

fn start(scratch: &Scratch, run: &str, lock_steps: u64) -> EnvServer {
    let args = serve_args(lock_steps, &scratch.join("run"));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    start_env_server(scratch.path(), "env-server", run, &args)
}

/// The run info from the server's queryable (what a real agent asks first).
fn query_info(b: &Bus, keys: &Keys) -> RunInfo {
    let end = Instant::now() + START_TIMEOUT;
    loop {
        let replies = b
            .session()
            .get(keys.info())
            .timeout(Duration::from_millis(500))
            .wait()
            .expect("info query");
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                return decode::<RunInfo>(&sample.payload().to_bytes(), &Expect::default())
                    .expect("the run info reply decodes");
            }
        }
        assert!(
            Instant::now() < end,
            "no reply on {} within {START_TIMEOUT:?}",
            keys.info()
        );
    }
}

/// What the scripted agent does with one observation.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Reply {
    /// Answer with random actions for the observed step.
    Answer,
    /// Do not answer.
    Silent,
}

/// A scripted agent's liveliness token, which its script may drop and declare again.
struct Presence {
    session: Session,
    key: String,
    token: Option<LivelinessToken>,
}

impl Presence {
    fn appear(&mut self) {
        if self.token.is_none() {
            self.token =
                Some(bus::alive(&self.session, self.key.clone()).expect("liveliness token"));
        }
    }
    fn vanish(&mut self) {
        if let Some(t) = self.token.take() {
            t.undeclare()
                .wait()
                .expect("undeclaring the liveliness token");
        }
    }
}

/// One observation as a scripted agent saw it.
#[derive(Clone, Debug)]
struct Seen {
    step: u64,
    at: Instant,
    missed: bool,
    phase: Phase,
    answered: bool,
    /// Episodes that ended at the previous step, and how many of them succeeded.
    ended: u64,
    succeeded: u64,
}

/// A scripted agent k: holds (or not) the liveliness token of agent k, subscribes to its
/// observations and answers each as its script says, on `keys.act(k)`.
struct Scripted {
    k: usize,
    stop: Arc<AtomicBool>,
    presence: Arc<Mutex<Presence>>,
    seen: Arc<Mutex<Vec<Seen>>>,
    errors: Arc<Mutex<Vec<String>>>,
    thread: Option<JoinHandle<()>>,
    sub: Option<Subscriber<()>>,
}

impl Scripted {
    fn spawn(
        b: &Bus,
        keys: &Keys,
        k: usize,
        info: &RunInfo,
        present: bool,
        mut script: impl FnMut(&Obs, &mut Presence) -> Reply + Send + 'static,
    ) -> Self {
        let session = b.session().clone();
        let expect = Expect {
            agents: Some(info.agents as usize),
            copies: Some(info.copies as usize),
            obs_dim: Some(info.spaces[0].obs_dim as usize),
            ..Default::default()
        };
        let errors: Arc<Mutex<Vec<String>>> = Arc::default();
        let (tx, rx) = mpsc::channel::<(Obs, Instant)>();
        let errs = errors.clone();
        let sub = session
            .declare_subscriber(keys.obs(k))
            .callback(move |s| {
                let at = Instant::now();
                match decode::<Obs>(&s.payload().to_bytes(), &expect) {
                    Ok(o) => {
                        let _ = tx.send((o, at));
                    }
                    Err(e) => errs.lock().unwrap().push(format!("obs of agent {k}: {e}")),
                }
            })
            .wait()
            .expect("obs subscriber");
        let act = bus::publisher(&session, keys.act(k)).expect("act publisher");
        let mut presence = Presence {
            session,
            key: keys.alive(Role::Agent(k)),
            token: None,
        };
        if present {
            presence.appear();
        }
        let presence = Arc::new(Mutex::new(presence));
        let seen: Arc<Mutex<Vec<Seen>>> = Arc::default();
        let stop = Arc::new(AtomicBool::new(false));
        let (p, sn, st) = (presence.clone(), seen.clone(), stop.clone());
        let (copies, actions) = (info.copies as usize, info.spaces[0].actions);
        let thread = std::thread::spawn(move || {
            let mut rng = rand::rng();
            while !st.load(Ordering::Relaxed) {
                let Ok((obs, at)) = rx.recv_timeout(Duration::from_millis(20)) else {
                    continue;
                };
                let reply = script(&obs, &mut p.lock().unwrap());
                if reply == Reply::Answer {
                    let a = Act {
                        step: obs.step,
                        actions: (0..copies)
                            .map(|_| rng.random_range(0..actions) as u8)
                            .collect(),
                    };
                    bus::put(&act, &encode(&a));
                }
                sn.lock().unwrap().push(Seen {
                    step: obs.step,
                    at,
                    missed: obs.missed,
                    phase: obs.phase,
                    answered: reply == Reply::Answer,
                    ended: obs.dones.iter().filter(|&&d| d).count() as u64,
                    succeeded: obs.successes.iter().filter(|&&s| s).count() as u64,
                });
            }
        });
        Self {
            k,
            stop,
            presence,
            seen,
            errors,
            thread: Some(thread),
            sub: Some(sub),
        }
    }

    fn appear(&self) {
        self.presence.lock().unwrap().appear();
    }

    fn seen(&self) -> Vec<Seen> {
        self.seen.lock().unwrap().clone()
    }

    fn last_step(&self) -> Option<u64> {
        self.seen.lock().unwrap().last().map(|s| s.step)
    }

    /// Stops answering, joins the thread and returns what it saw (asserting that every
    /// observation decoded).
    fn finish(mut self) -> Vec<Seen> {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            t.join().expect("scripted agent thread");
        }
        if let Some(s) = self.sub.take() {
            let _ = s.undeclare().wait();
        }
        let errors = self.errors.lock().unwrap().clone();
        assert!(
            errors.is_empty(),
            "agent {}: observations that did not decode: {errors:?}",
            self.k
        );
        self.seen()
    }
}

impl Drop for Scripted {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// `seen` covers exactly the steps `0..=steps`, in order: `steps` env steps, plus the
/// observation after the last one, which closes the agents' last rollout.
fn assert_every_step(seen: &[Seen], steps: u64, who: &str) {
    let got: Vec<u64> = seen.iter().map(|s| s.step).collect();
    let want: Vec<u64> = (0..=steps).collect();
    assert!(
        got == want,
        "{who} should have seen the observations of steps 0..={steps} once each, in order; got {} \
         observations: first {:?}, last {:?}",
        got.len(),
        got.first(),
        got.last()
    );
}

/// Time the server spent on step t as seen by a receiver: obs(t) → obs(t+1).
fn step_time(seen: &[Seen], t: u64) -> Duration {
    let at = |s: u64| {
        seen.iter()
            .find(|x| x.step == s)
            .unwrap_or_else(|| panic!("no observation of step {s}"))
            .at
    };
    at(t + 1).duration_since(at(t))
}

fn step_times(seen: &[Seen], steps: std::ops::Range<u64>) -> Vec<Duration> {
    steps.map(|t| step_time(seen, t)).collect()
}

fn mean(xs: &[Duration]) -> Duration {
    xs.iter().sum::<Duration>() / xs.len().max(1) as u32
}

/// Checks of env-stats.json that hold for every run of these tests.
fn read_report(scratch: &Scratch, lock_steps: u64) -> serde_json::Value {
    let r = read_json(&scratch.join("run/env-stats.json"));
    assert_eq!(r["env"], "closedrooms", "{r:#}");
    assert_eq!(json_u64(&r, "/agents"), 2);
    assert_eq!(json_u64(&r, "/copies"), COPIES as u64);
    assert_eq!(json_u64(&r, "/steps"), lock_steps, "lock-steps done");
    assert_eq!(json_u64(&r, "/counters/step"), lock_steps);
    assert_eq!(json_u64(&r, "/train_env_steps"), lock_steps * COPIES as u64);
    assert_eq!(
        json_u64(&r, "/counters/env_steps"),
        lock_steps * COPIES as u64
    );
    assert!(
        json_u64(&r, "/counters/episodes") > 0,
        "no episode finished: {r:#}"
    );
    assert_eq!(
        json_u64(&r, "/train/episodes"),
        json_u64(&r, "/counters/episodes"),
        "every episode of a training-only run is a training episode"
    );
    assert!(r["eval"].is_null(), "no evaluation was asked for: {r:#}");
    assert_eq!(r["interrupted"], false, "{r:#}");
    r
}

#[test]
fn scripted_agents_complete_episodes_and_stats_arrive() {
    const STEPS: u64 = 300;
    let scratch = Scratch::new("healthy");
    let run = run_id("healthy");
    let keys = Keys::new(&run).unwrap();
    let mut env = start(&scratch, &run, STEPS);

    let info = query_info(&env.bus, &keys);
    assert_eq!(info.env, "closedrooms");
    assert_eq!((info.agents, info.copies), (2, COPIES as u32));
    assert_eq!(info.train_steps, STEPS * COPIES as u64);
    assert_eq!(
        info.spaces[0].actions, 5,
        "ClosedRooms: stay, right, down, left, up"
    );
    assert!(info.spaces[0].obs_dim > 0 && info.spaces[0].noop_action < 5);

    let episodes = env.bus.record(&keys.episodes());
    let counters = env.bus.record(&keys.env_counters());
    let control = env.bus.record(&keys.control());
    let a0 = Scripted::spawn(&env.bus, &keys, 0, &info, true, |_, _| Reply::Answer);
    let a1 = Scripted::spawn(&env.bus, &keys, 1, &info, false, |_, _| Reply::Answer);

    // Agent 1 has no liveliness token yet: the server must not start.
    std::thread::sleep(Duration::from_millis(600));
    assert!(
        a0.seen().is_empty() && a1.seen().is_empty(),
        "the server published observations before every agent was present"
    );
    assert!(
        env.child.try_status().is_none(),
        "env-server exited while waiting for agents"
    );
    a1.appear();

    env.child.expect_success(RUN_TIMEOUT);
    let (s0, s1) = (a0.finish(), a1.finish());
    assert_every_step(&s0, STEPS, "agent 0");
    assert_every_step(&s1, STEPS, "agent 1");
    for s in s0.iter().chain(&s1) {
        assert_eq!(s.phase, Phase::Train, "step {}", s.step);
        assert!(
            !s.missed,
            "step {}: an answered action was reported missed",
            s.step
        );
    }

    let r = read_report(&scratch, STEPS);
    assert_eq!(json_u64s(&r, "/counters/missed_actions"), [0, 0], "{r:#}");
    assert_eq!(json_u64s(&r, "/counters/absent_steps"), [0, 0], "{r:#}");
    assert_eq!(json_u64(&r, "/counters/malformed"), 0, "{r:#}");
    assert!(json_u64(&r, "/lockstep/samples") > 0, "{r:#}");
    let total_episodes = json_u64(&r, "/counters/episodes");

    // Episode stats on the bus: all decode, and add up to the server's count.
    let expect = Expect {
        agents: Some(2),
        copies: Some(COPIES),
        max_step: Some(STEPS - 1),
        ..Default::default()
    };
    let (mut n, mut wins) = (0, 0);
    for item in episodes.snapshot() {
        let st = decode::<EpisodeStats>(&item.bytes, &expect)
            .unwrap_or_else(|e| panic!("episode stats do not decode: {e}"));
        assert_eq!(st.phase, Phase::Train);
        assert!(
            !st.episodes.is_empty(),
            "empty episode stats at step {}",
            st.step
        );
        for ep in &st.episodes {
            assert!(
                (1..=16).contains(&ep.steps),
                "ClosedRooms episodes last 1..=16 steps: {ep:?}"
            );
            assert!(
                ep.steps as u64 <= st.step + 1,
                "episode longer than the run so far: {ep:?}"
            );
        }
        n += st.episodes.len() as u64;
        wins += st.episodes.iter().filter(|e| e.success).count() as u64;
    }
    // The observations carry the same outcomes (the agents count their success rate
    // from them): every episode ends in some observation's done flags, each agent sees it.
    for (s, who) in [(&s0, "agent 0"), (&s1, "agent 1")] {
        let ended: u64 = s.iter().map(|x| x.ended).sum();
        let succeeded: u64 = s.iter().map(|x| x.succeeded).sum();
        assert_eq!(
            (ended, succeeded),
            (n, wins),
            "{who}: episodes (ended, succeeded) in the observations vs on {}",
            keys.episodes()
        );
    }
    assert_eq!(
        n,
        total_episodes,
        "episodes on {} vs env-stats.json",
        keys.episodes()
    );

    // episodes.csv: a header and one row per episode.
    let csv_text = std::fs::read_to_string(scratch.join("run/episodes.csv")).unwrap();
    assert_eq!(
        csv_text.lines().count() as u64,
        total_episodes + 1,
        "episodes.csv rows"
    );

    // The final counters and the shutdown reach the bus.
    let last = counters
        .snapshot()
        .last()
        .cloned()
        .expect("no EnvCounters were published");
    let last = decode::<EnvCounters>(
        &last.bytes,
        &Expect {
            agents: Some(2),
            ..Default::default()
        },
    )
    .expect("EnvCounters decode");
    assert_eq!(last.step, STEPS);
    assert_eq!(last.episodes, total_episodes);
    assert_eq!(last.missed_actions, [0, 0]);
    let shutdowns: Vec<Control> = control
        .snapshot()
        .iter()
        .map(|c| decode::<Control>(&c.bytes, &Expect::default()).expect("Control decodes"))
        .collect();
    assert!(
        matches!(shutdowns.as_slice(), [Control::Shutdown { reason }] if reason == "done"),
        "expected one Shutdown {{ reason: \"done\" }}, got {shutdowns:?}"
    );
}

#[test]
fn an_agent_that_stops_answering_costs_only_the_step_deadline() {
    const STOP_AT: u64 = 30; // agent 1 answers steps 0..STOP_AT, then stays silent
    const STEPS: u64 = 50;
    let scratch = Scratch::new("deadline");
    let run = run_id("deadline");
    let keys = Keys::new(&run).unwrap();
    let mut env = start(&scratch, &run, STEPS);
    let info = query_info(&env.bus, &keys);
    let a0 = Scripted::spawn(&env.bus, &keys, 0, &info, true, |_, _| Reply::Answer);
    let a1 = Scripted::spawn(&env.bus, &keys, 1, &info, true, |o, _| {
        if o.step < STOP_AT {
            Reply::Answer
        } else {
            Reply::Silent
        }
    });
    env.child.expect_success(RUN_TIMEOUT);
    let (s0, s1) = (a0.finish(), a1.finish());
    assert_every_step(&s0, STEPS, "agent 0");
    assert_every_step(&s1, STEPS, "agent 1");

    // While both answer, a step takes a round trip; once agent 1 is silent (but still
    // present), every step waits for the deadline — and not much longer.
    let fast = step_times(&s0, 0..STOP_AT - 1);
    let slow = step_times(&s0, STOP_AT..STEPS - 1);
    eprintln!(
        "[e2e] step times: answered median {:?}; one agent silent: median {:?}, min {:?}, max {:?}",
        median(&fast),
        median(&slow),
        slow.iter().min().unwrap(),
        slow.iter().max().unwrap()
    );
    assert!(
        median(&fast) < Duration::from_millis(40),
        "healthy steps: median {:?}",
        median(&fast)
    );
    for (i, d) in slow.iter().enumerate() {
        let t = STOP_AT + i as u64;
        assert!(
            *d >= DEADLINE * 9 / 10,
            "step {t} took {d:?}: less than the {DEADLINE:?} deadline"
        );
        assert!(
            *d < Duration::from_secs(1),
            "step {t} took {d:?}: far more than the deadline"
        );
    }
    let m = median(&slow);
    assert!(
        m < DEADLINE * 2,
        "steps with a silent agent: median {m:?}, deadline {DEADLINE:?}"
    );

    let skipped = s1.iter().filter(|s| !s.answered).count() as u64;
    assert_eq!(skipped, STEPS + 1 - STOP_AT);
    let r = read_report(&scratch, STEPS);
    let missed = json_u64s(&r, "/counters/missed_actions");
    assert_eq!(missed[0], 0, "agent 0 answered every step: {r:#}");
    assert!(
        missed[1].abs_diff(skipped) <= 1,
        "agent 1 skipped {skipped} steps, the server counted {} missed actions",
        missed[1]
    );
    assert_eq!(
        json_u64s(&r, "/counters/absent_steps"),
        [0, 0],
        "agent 1 kept its token: {r:#}"
    );
    // Each observation tells its agent whether its previous action was missed: agent 1
    // hears it for every counted miss but the one of the last step (no observation follows).
    let flagged = s1.iter().filter(|s| s.missed).count() as u64;
    assert_eq!(
        flagged + 1,
        missed[1],
        "missed flags in agent 1's observations"
    );
    assert!(
        s0.iter().all(|s| !s.missed),
        "agent 0 was told it missed a step"
    );
    assert!(
        s1.iter().filter(|s| s.step > STOP_AT).all(|s| s.missed),
        "agent 1 should be told of every missed step after step {STOP_AT}"
    );
}

#[test]
fn a_vanished_agent_is_not_waited_for_and_is_back_when_it_returns() {
    const VANISH_AT: u64 = 20; // agent 1 drops its token at this step and stops answering
    const RETURN_AT: u64 = 60; // ... declares a new token here, still silent
    const SILENT_PRESENT: u64 = 4; // ... for this many steps, then answers again
    const STEPS: u64 = 120;
    let scratch = Scratch::new("vanish");
    let run = run_id("vanish");
    let keys = Keys::new(&run).unwrap();
    let mut env = start(&scratch, &run, STEPS);
    let info = query_info(&env.bus, &keys);
    let a0 = Scripted::spawn(&env.bus, &keys, 0, &info, true, |_, _| Reply::Answer);
    let a1 = Scripted::spawn(&env.bus, &keys, 1, &info, true, |o, p| match o.step {
        s if s < VANISH_AT => Reply::Answer,
        s if s < RETURN_AT => {
            p.vanish();
            Reply::Silent
        }
        s if s < RETURN_AT + SILENT_PRESENT => {
            p.appear();
            Reply::Silent
        }
        _ => Reply::Answer,
    });
    env.child.expect_success(RUN_TIMEOUT);
    let (s0, s1) = (a0.finish(), a1.finish());
    assert_every_step(&s0, STEPS, "agent 0");
    assert_every_step(&s1, STEPS, "agent 1");

    // Gone: the server does not wait for it (steps go at agent 0's pace, not the deadline).
    let gone = step_times(&s0, VANISH_AT + 1..RETURN_AT - 1);
    eprintln!(
        "[e2e] step times while agent 1 was gone: median {:?}, mean {:?}, max {:?}",
        median(&gone),
        mean(&gone),
        gone.iter().max().unwrap()
    );
    assert!(
        median(&gone) < Duration::from_millis(30) && mean(&gone) < DEADLINE / 2,
        "steps while agent 1 was gone: median {:?}, mean {:?} (deadline {DEADLINE:?})",
        median(&gone),
        mean(&gone)
    );
    // Back (a new token, no answers yet): the server waits for it again.
    for t in RETURN_AT + 1..RETURN_AT + SILENT_PRESENT {
        let d = step_time(&s0, t);
        assert!(
            d >= DEADLINE * 9 / 10 && d < Duration::from_secs(1),
            "step {t} took {d:?}: agent 1 is back and silent, so the server should wait the {DEADLINE:?} deadline"
        );
    }

    let r = read_report(&scratch, STEPS);
    let missed = json_u64s(&r, "/counters/missed_actions");
    let absent = json_u64s(&r, "/counters/absent_steps");
    eprintln!("[e2e] missed {missed:?}, absent {absent:?}");
    assert_eq!(
        (missed[0], absent[0]),
        (0, 0),
        "agent 0 answered every step: {r:#}"
    );
    let gone_steps = RETURN_AT - VANISH_AT;
    assert!(
        absent[1].abs_diff(gone_steps) <= 1,
        "agent 1 was gone for {gone_steps} steps; absent_steps[1] = {}",
        absent[1]
    );
    assert!(
        missed[1].abs_diff(SILENT_PRESENT) <= 1,
        "agent 1 was present and silent for {SILENT_PRESENT} steps; missed_actions[1] = {}",
        missed[1]
    );
    let unanswered = s1.iter().filter(|s| !s.answered).count() as u64;
    assert_eq!(unanswered, gone_steps + SILENT_PRESENT);
    assert!(
        (absent[1] + missed[1]).abs_diff(unanswered) <= 1,
        "every unanswered step is either absent or missed: {unanswered} vs {} + {}",
        absent[1],
        missed[1]
    );
    // Once it answers again, its actions count: no miss is reported to it any more.
    let flagged: Vec<u64> = s1.iter().filter(|s| s.missed).map(|s| s.step).collect();
    assert_eq!(
        flagged.len() as u64,
        missed[1],
        "missed flags in agent 1's observations: {flagged:?}"
    );
    assert!(
        flagged
            .iter()
            .all(|&t| t == VANISH_AT + 1 || (t > RETURN_AT && t <= RETURN_AT + SILENT_PRESENT)),
        "misses reported to agent 1 at steps {flagged:?}"
    );
    assert!(
        env.child.stderr().contains("agent presence changed"),
        "the server should log presence changes\n{}",
        env.child.log_tail(20)
    );
}

#[test]
fn garbage_on_the_act_topic_is_counted_and_the_server_keeps_stepping() {
    const STEPS: u64 = 400;
    const GARBAGE_AT: u64 = 20;
    let scratch = Scratch::new("garbage");
    let run = run_id("garbage");
    let keys = Keys::new(&run).unwrap();
    let mut env = start(&scratch, &run, STEPS);
    let info = query_info(&env.bus, &keys);
    let a0 = Scripted::spawn(&env.bus, &keys, 0, &info, true, |_, _| Reply::Answer);
    let a1 = Scripted::spawn(&env.bus, &keys, 1, &info, true, |_, _| Reply::Answer);
    assert!(
        wait_until(RUN_TIMEOUT, || a0
            .last_step()
            .is_some_and(|s| s >= GARBAGE_AT)),
        "the run did not reach step {GARBAGE_AT}\n{}",
        env.child.log_tail(20)
    );
    let step = a0.last_step().unwrap();

    // What the server decodes act payloads against.
    let server_expect = Expect {
        agents: Some(2),
        copies: Some(COPIES),
        actions: Some(info.spaces[0].actions as usize),
        ..Default::default()
    };
    let valid = |step: u64| Act {
        step,
        actions: vec![0; COPIES],
    };
    let good = encode(&valid(step));
    let mut bad: Vec<Vec<u8>> = vec![
        vec![],                                         // empty
        vec![b'C'],                                     // shorter than a header
        b"CC\x09\x02\x00\x04\x00\x00\x00\x00".to_vec(), // unknown version
        b"XY\x01\x02\x00\x04\x00\x00\x00\x00".to_vec(), // bad magic
        b"CC\x01\x63\x00".to_vec(),                     // unknown kind
        encode(&Msg {
            step,
            indices: vec![0; COPIES],
        }), // a valid payload of the wrong kind
        good[..good.len() - 1].to_vec(),                // truncated
        good[..good.len() / 2].to_vec(),
        good[..HEADER_LEN].to_vec(),
        good[..HEADER_LEN + 1].to_vec(),
        [good.as_slice(), &[0]].concat(), // trailing byte
        encode(&Act {
            step,
            actions: vec![0; COPIES - 1],
        }), // batch too short
        encode(&Act {
            step,
            actions: vec![0; COPIES + 1],
        }), // batch too long
        encode(&Act {
            step,
            actions: vec![1, 2, info.spaces[0].actions as u8, 0],
        }), // action out of range
        encode(&Act {
            step,
            actions: vec![255; COPIES],
        }),
        encode(&Act {
            step: u64::MAX,
            actions: vec![0; COPIES],
        }), // step out of range
    ];
    let mut rng = rand::rng();
    for _ in 0..12 {
        let len = rng.random_range(1..200);
        let mut g: Vec<u8> = (0..len).map(|_| rng.random()).collect();
        if rng.random_bool(0.5) && g.len() > HEADER_LEN {
            g[..HEADER_LEN].copy_from_slice(b"CC\x01\x02"); // a valid header, random body
        }
        bad.push(g);
    }
    for g in &bad {
        assert!(
            decode::<Act>(g, &server_expect).is_err(),
            "a garbage payload decodes: {g:?}"
        );
    }
    let act0 = bus::publisher(env.bus.session(), keys.act(0)).unwrap();
    for g in &bad {
        bus::put(&act0, g);
    }
    // Keys that name no agent of the run: a valid payload and garbage.
    let out_of_range = bus::publisher(env.bus.session(), format!("cc/{run}/act/7")).unwrap();
    let not_a_number = bus::publisher(env.bus.session(), format!("cc/{run}/act/x")).unwrap();
    bus::put(&out_of_range, &good);
    bus::put(&out_of_range, &bad[3]);
    bus::put(&not_a_number, &good);
    // A status on agent 0's key that claims to be agent 1's, and a garbage status.
    let status0 = bus::publisher(env.bus.session(), keys.status(0)).unwrap();
    bus::put(
        &status0,
        &encode(&Status {
            agent: 1,
            state: AgentState::Acting,
            step,
        }),
    );
    bus::put(&status0, &[0xff; 9]);
    let sent_bad = bad.len() as u64 + 5;
    // Valid actions for a step long done: late, not malformed.
    bus::put(&act0, &encode(&valid(0)));
    bus::put(&act0, &encode(&valid(1)));
    let sent_at = a0.last_step().unwrap();

    env.child.expect_success(RUN_TIMEOUT);
    let (s0, s1) = (a0.finish(), a1.finish());
    assert!(
        sent_at + 50 < STEPS,
        "the garbage went out too late (step {sent_at}) to test anything"
    );
    assert_every_step(&s0, STEPS, "agent 0");
    assert_every_step(&s1, STEPS, "agent 1");
    let r = read_report(&scratch, STEPS);
    assert_eq!(
        json_u64(&r, "/counters/malformed"),
        sent_bad,
        "every bad payload is counted once (nothing else sent bad ones): {r:#}"
    );
    assert!(
        json_u64(&r, "/counters/late_actions") >= 2,
        "stale actions are late: {r:#}"
    );
    assert_eq!(
        json_u64s(&r, "/counters/missed_actions"),
        [0, 0],
        "garbage must not stall or replace the agents' answers: {r:#}"
    );
    // Logged, but rate-limited.
    let lines = env
        .child
        .stderr()
        .lines()
        .filter(|l| l.contains("dropped a bad payload"))
        .count();
    assert!(
        lines >= 1,
        "bad payloads should be logged\n{}",
        env.child.log_tail(20)
    );
    assert!(
        (lines as u64) < sent_bad / 4,
        "{lines} log lines for {sent_bad} bad payloads: the log is not rate-limited"
    );
}

#[test]
fn help_is_printed() {
    let scratch = Scratch::new("help");
    let bin = env_server_bin();
    let top = run_cli(&bin, &["--help"], scratch.path(), "help");
    assert!(top.status.success(), "{top:?}");
    for sub in ["serve", "rollout", "render", "bench"] {
        assert!(
            top.stdout.contains(sub),
            "`env-server --help` does not list {sub}:\n{}",
            top.stdout
        );
    }
    let serve = run_cli(&bin, &["serve", "--help"], scratch.path(), "serve-help");
    assert!(serve.status.success(), "{serve:?}");
    for flag in [
        "--env",
        "--run",
        "--copies",
        "--train-steps",
        "--eval-episodes",
        "--step-deadline-ms",
        "--run-dir",
        "--listen",
        "--connect",
        "--mode",
    ] {
        assert!(
            serve.stdout.contains(flag),
            "`env-server serve --help` lacks {flag}:\n{}",
            serve.stdout
        );
    }
}

#[test]
fn bad_input_fails_clearly() {
    let scratch = Scratch::new("badcli");
    let bin = env_server_bin();
    let run = |name: &str, args: &[&str]| {
        let out = run_cli(&bin, args, scratch.path(), name);
        assert!(
            !out.status.success(),
            "`env-server {}` should fail: {out:?}",
            args.join(" ")
        );
        out.stderr
    };
    let err = run("unknown-env", &["rollout", "--env", "nope"]);
    assert!(err.contains("nope"), "{err}");
    for name in ["bottleneck", "closedrooms", "redbluedoors", "lbf"] {
        assert!(
            err.contains(name),
            "the error should name the valid env {name}:\n{err}"
        );
    }
    for args in [
        &["rollout", "--env", "bottleneck", "--agents", "5"][..],
        &[
            "serve",
            "--env",
            "bottleneck",
            "--agents",
            "5",
            "--run",
            "x",
        ][..],
    ] {
        let err = run("five-agents", args);
        assert!(
            err.contains("bottleneck") && err.contains('5') && err.contains("agents"),
            "`{}` should say bottleneck does not take 5 agents:\n{err}",
            args.join(" ")
        );
    }
    let err = run(
        "three-agents-closedrooms",
        &["rollout", "--env", "closedrooms", "--agents", "3"],
    );
    assert!(err.contains("closedrooms") && err.contains('3'), "{err}");
    for (name, args) in [
        (
            "copies-serve",
            &["serve", "--env", "closedrooms", "--copies", "0"][..],
        ),
        (
            "copies-bench",
            &["bench", "--env", "closedrooms", "--copies", "0"][..],
        ),
    ] {
        let err = run(name, args);
        assert!(
            err.contains("--copies"),
            "`{}` should name --copies:\n{err}",
            args.join(" ")
        );
    }
    let err = run(
        "bad-run-id",
        &["serve", "--env", "closedrooms", "--run", "a/b"],
    );
    assert!(err.contains("run id"), "{err}");
    let listen = loopback(free_port());
    let err = run(
        "nothing-to-do",
        &[
            "serve",
            "--env",
            "closedrooms",
            "--train-steps",
            "0",
            "--eval-episodes",
            "0",
            "--listen",
            &listen,
        ],
    );
    assert!(err.contains("nothing to do"), "{err}");
    let err = run(
        "no-such-flag",
        &["serve", "--env", "closedrooms", "--bogus"],
    );
    assert!(err.contains("--bogus"), "{err}");
    let err = run(
        "zero-episodes",
        &["rollout", "--env", "closedrooms", "--episodes", "0"],
    );
    assert!(err.contains("--episodes"), "{err}");
}

#[test]
fn rollout_prints_json() {
    let scratch = Scratch::new("rollout");
    let bin = env_server_bin();
    let args = [
        "rollout",
        "--env",
        "closedrooms",
        "--episodes",
        "200",
        "--seed",
        "1",
        "--json",
    ];
    let out = run_cli(&bin, &args, scratch.path(), "rollout");
    assert!(out.status.success(), "{out:?}");
    let v: serde_json::Value = serde_json::from_str(out.stdout.trim())
        .unwrap_or_else(|e| panic!("stdout is not one JSON object ({e}):\n{}", out.stdout));
    let keys: Vec<&str> = v
        .as_object()
        .expect("a JSON object")
        .keys()
        .map(String::as_str)
        .collect();
    for k in [
        "env",
        "agents",
        "episodes",
        "mean_reward",
        "success_rate",
        "mean_steps",
    ] {
        assert!(keys.contains(&k), "missing key {k} in {v}");
    }
    assert_eq!(v["env"], "closedrooms");
    assert_eq!(v["agents"], 2);
    assert_eq!(v["episodes"], 200);
    let f = |k: &str| {
        v[k].as_f64()
            .unwrap_or_else(|| panic!("{k} is not a number: {v}"))
    };
    assert!((0.0..=1.0).contains(&f("success_rate")), "{v}");
    assert!(
        (0.0..=1.0).contains(&f("mean_reward")),
        "ClosedRooms rewards are in [0, 1]: {v}"
    );
    assert!(
        (1.0..=16.0).contains(&f("mean_steps")),
        "ClosedRooms episodes last 1..=16 steps: {v}"
    );
    // A random policy does not solve ClosedRooms (the paper's Random row is far below 0.5).
    assert!(f("success_rate") < 0.5, "{v}");
    // Same seed, same result.
    let again = run_cli(&bin, &args, scratch.path(), "rollout-again");
    assert_eq!(
        out.stdout, again.stdout,
        "the rollout is not reproducible with the same seed"
    );
}

#[test]
fn render_png_draws_the_last_state_of_every_environment() {
    let scratch = Scratch::new("render-png");
    let bin = env_server_bin();
    for env in ["closedrooms", "bottleneck", "redbluedoors", "lbf"] {
        let path = scratch.join(format!("{env}.png"));
        let path_s = path.display().to_string();
        let out = run_cli(
            &bin,
            &["render", "--env", env, "--steps", "3", "--png", &path_s],
            scratch.path(),
            &format!("render-{env}"),
        );
        assert!(out.status.success(), "{env}: {}", out.stderr);
        assert!(out.stdout.contains("drew step 3"), "{}", out.stdout);
        let mut decoder = png::Decoder::new(std::fs::File::open(&path).expect("the PNG"));
        decoder.set_transformations(png::Transformations::EXPAND);
        let reader = decoder.read_info().expect("a PNG");
        let info = reader.info();
        // A grid of 36-pixel cells and the legend's panel beside it.
        assert!(
            info.width > 420 + 5 * 36 && info.height >= 5 * 36,
            "{env}: {}×{}",
            info.width,
            info.height
        );
    }
}
