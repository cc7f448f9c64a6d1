//! Hostile and broken input, end to end (every payload kind, every key).
//!
//! While a real run trains (`env-server serve` and two `agent` processes on ClosedRooms),
//! an outside zenoh session publishes on every key of the run: random garbage, truncated
//! and oversized payloads, valid payloads of the wrong kind, and well-formed forgeries that
//! validation must catch (agent id out of range, index ≥ K, wrong batch length, step out of
//! range, keys that name no agent, keys of other runs). A second, clean run with the same
//! seeds shares the bus. Then: every process exits 0, every bad payload is counted exactly
//! where the count is exact, the logs are rate-limited, and the hostile run's results equal
//! the clean run's bit for bit (runs are deterministic per seed when nothing invalid gets
//! in, and the generous deadlines below keep scheduling out of the results).
//!
//! The last two tests pin down forgeries that validation once let through (a step far
//! beyond the run, now refused by every decoder at `protocol::MAX_STEP`; a
//! `Control::Shutdown` from outside, now obeyed only once the env server's liveliness
//! token is gone).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use bus::zenoh::Wait;
use e2e::*;
use protocol::{
    decode, encode, Act, AgentState, Centroids, Control, Episode, EpisodeStats, Expect, Keys, Kind,
    Latent, Msg, Obs, Payload, Phase, Role, RunInfo, Status, TrainStats, HEADER_LEN, MAGIC,
    MAX_COPIES, MAX_PAYLOAD, SILENCE, VERSION,
};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

const COPIES: usize = 16;
const K: usize = 8;
const HIDDEN: usize = 32;
/// ClosedRooms rollouts are 32 steps × 16 copies.
const ROLLOUT: u64 = 32 * COPIES as u64;
/// Deadlines long enough that no step ever waits them out on a loaded machine: then only
/// what gets in (not when) decides the results.
const STEP_DEADLINE_MS: &str = "10000";
const MSG_DEADLINE_MS: &str = "5000";
/// Each agent waits this long before every training action (`--fault-delay-ms`): a floor
/// under a run's length, so the bursts land while the run is young on a fast machine too
/// (80 updates once took 4 s, and a slow third burst found the run almost over). Timing
/// only: what the agents learn does not change.
const STEP_DELAY_MS: &str = "3";
/// A step far beyond any run of these tests, but within the protocol's step range.
const FAR: u64 = 1 << 40;

/// One run: its env server (with a test session connected to it) and its two agents.
struct Run {
    tag: String,
    keys: Keys,
    env: EnvServer,
    agents: Vec<Child>,
}

impl Run {
    fn env_dir(&self, scratch: &Scratch) -> PathBuf {
        scratch.join(format!("{}-env", self.tag))
    }
    fn agent_dir(&self, scratch: &Scratch, k: usize) -> PathBuf {
        scratch.join(format!("{}-agent-{k}", self.tag))
    }
    fn report(&self, scratch: &Scratch) -> serde_json::Value {
        read_json(&self.env_dir(scratch).join("env-stats.json"))
    }
    /// Waits for the env server, then the agents, to exit with 0.
    fn finish(&mut self) {
        self.env.child.expect_success(RUN_TIMEOUT);
        for a in &mut self.agents {
            a.expect_success(START_TIMEOUT);
        }
    }
}

/// The flags of `env-server serve` for run folder `tag` (run id and endpoints apart).
fn serve_args(scratch: &Scratch, tag: &str, train_steps: u64, eval: u64) -> Vec<String> {
    [
        "--env",
        "closedrooms",
        "--copies",
        &COPIES.to_string(),
        "--train-steps",
        &train_steps.to_string(),
        "--eval-episodes",
        &eval.to_string(),
        "--step-deadline-ms",
        STEP_DEADLINE_MS,
        "--run-dir",
        &scratch.join(format!("{tag}-env")).display().to_string(),
    ]
    .map(String::from)
    .to_vec()
}

/// Starts run `tag` on the bus of `hub` (a test session that listens on `hub_ep`).
///
/// The agents start first and the env server last, so that the agents are linked to each
/// other and know each other's presence before the first step: when the env server starts
/// stepping as soon as it sees the agents' tokens, an agent's first messages can be lost
/// to a peer that has not yet declared its subscription or seen its token (a silence, or a
/// wait of the whole message deadline), which would make the first steps depend on timing
/// and the two runs incomparable. Until the env server is up, the hub answers the agents'
/// run-info query with what a short-lived env server with the same flags announced.
fn start_run(
    scratch: &Scratch,
    tag: &str,
    hub: &Bus,
    hub_ep: &str,
    train_steps: u64,
    eval: u64,
) -> Run {
    let run = run_id(tag);
    let keys = Keys::new(&run).expect("valid run id");
    let info = {
        let probe = start_env_server(
            scratch.path(),
            &format!("{tag}-probe"),
            &run,
            &serve_args(scratch, &format!("{tag}-probe"), train_steps, eval)
                .iter()
                .map(String::as_str)
                .collect::<Vec<_>>(),
        );
        query_run_info(&probe.bus, &keys)
    };
    let bytes = encode(&info);
    let queryable = hub
        .session()
        .declare_queryable(keys.info())
        .callback(move |q| {
            let _ = q.reply(q.key_expr().clone(), bytes.clone()).wait();
        })
        .wait()
        .expect("the hub's info queryable");
    let listen: Vec<String> = (0..2).map(|_| loopback(free_port())).collect();
    let mut agents: Vec<Child> = Vec::new();
    for k in 0..2 {
        let mut cmd = command(&agent_bin());
        cmd.args(["--run", &run, "--id", &k.to_string(), "--comm", "cluster"])
            .args(["--msg-deadline-ms", MSG_DEADLINE_MS])
            .args(["--fault-delay-ms", STEP_DELAY_MS])
            .arg("--run-dir")
            .arg(scratch.join(format!("{tag}-agent-{k}")))
            .args(["--connect", hub_ep, "--listen", &listen[k]]);
        if k == 1 {
            cmd.args(["--connect", &listen[0]]);
        }
        let mut child = Child::spawn(cmd, scratch.path(), &format!("{tag}-agent-{k}"));
        assert!(
            wait_until(START_TIMEOUT, || hub.is_alive(&keys.alive(Role::Agent(k)))
                || child.try_status().is_some()),
            "agent {k} of run {tag} did not join\n{}",
            child.log_tail(20)
        );
        agents.push(child);
    }
    // Let the agents' declarations and tokens reach each other.
    std::thread::sleep(Duration::from_millis(500));
    drop(queryable);
    let mut args = serve_args(scratch, tag, train_steps, eval);
    for ep in std::iter::once(hub_ep).chain(listen.iter().map(String::as_str)) {
        args.extend(["--connect".to_string(), ep.to_string()]);
    }
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let env = start_env_server(scratch.path(), &format!("{tag}-env-server"), &run, &args);
    Run {
        tag: tag.to_owned(),
        keys,
        env,
        agents,
    }
}

/// Who must count a bad payload.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Who {
    /// The env server, as malformed.
    Env,
    /// The env server, as a late action (a valid action for a step other than the current).
    EnvLate,
    /// Agent k only (its own observation key).
    Agent(usize),
    /// Both agents (keys every agent subscribes to).
    Agents,
    /// No process of the run subscribes to the key (the launcher's keys, other runs): it
    /// must change nothing.
    Nobody,
}

struct Shot {
    key: String,
    bytes: Vec<u8>,
    who: Who,
    what: String,
}

/// What the receivers of the run validate against, as they configure it.
struct Expects {
    env: Expect,
    agent: Expect,
    episodes: Expect,
}

fn expects(info: &RunInfo) -> Expects {
    Expects {
        env: Expect {
            agents: Some(2),
            copies: Some(COPIES),
            actions: Some(info.spaces[0].actions as usize),
            ..Default::default()
        },
        agent: Expect {
            agents: Some(2),
            copies: Some(COPIES),
            k: Some(K),
            obs_dim: Some(info.spaces[0].obs_dim as usize),
            latent_dim: Some(HIDDEN),
            ..Default::default()
        },
        episodes: Expect {
            agents: Some(2),
            copies: Some(COPIES),
            ..Default::default()
        },
    }
}

/// A header of `kind` followed by `body`.
fn with_header(kind: Kind, body: &[u8]) -> Vec<u8> {
    let mut b = MAGIC.to_vec();
    b.push(VERSION);
    b.push(kind as u8);
    b.extend_from_slice(body);
    b
}

/// Broken variants of the valid payload `good` of type `T` that no decoder may accept:
/// header faults, truncations, a trailing byte, an oversized payload, a body that claims a
/// huge length, random garbage and random bodies behind `T`'s header.
fn broken<T: Payload>(
    good: &[u8],
    e: &Expect,
    oversized: bool,
    rng: &mut StdRng,
) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<(String, Vec<u8>)> = vec![
        ("empty".into(), vec![]),
        ("shorter than a header".into(), MAGIC.to_vec()),
        ("bad magic".into(), [b"XY".as_slice(), &good[2..]].concat()),
        ("unknown version".into(), {
            let mut b = good.to_vec();
            b[2] = VERSION.wrapping_add(98);
            b
        }),
        ("unknown kind".into(), {
            let mut b = good.to_vec();
            b[3] = 200;
            b
        }),
        ("header only".into(), good[..HEADER_LEN].to_vec()),
        (
            "truncated by one byte".into(),
            good[..good.len() - 1].to_vec(),
        ),
        (
            "truncated to half".into(),
            good[..(good.len() / 2).max(HEADER_LEN + 1)].to_vec(),
        ),
        ("a trailing byte".into(), [good, &[0u8][..]].concat()),
        (
            "a body that claims 2^60 elements".into(),
            with_header(T::KIND, &[1, 0xfd, 0, 0, 0, 0, 0, 0, 0, 0x10]),
        ),
    ];
    if oversized {
        let mut big = with_header(T::KIND, &[]);
        big.resize(MAX_PAYLOAD + 1, 0);
        v.push(("oversized (MAX_PAYLOAD + 1 bytes)".into(), big));
    }
    for i in 0..3 {
        let len = rng.random_range(1..300);
        v.push((
            format!("random garbage #{i}"),
            (0..len).map(|_| rng.random()).collect(),
        ));
        let body: Vec<u8> = (0..rng.random_range(0..200))
            .map(|_| rng.random())
            .collect();
        v.push((
            format!("random body behind a valid header #{i}"),
            with_header(T::KIND, &body),
        ));
    }
    v.retain(|(what, b)| {
        // A random body can, very rarely, be a valid payload: then it is no test case.
        let rejected = decode::<T>(b, e).is_err();
        assert!(
            rejected || what.starts_with("random"),
            "the broken payload ({what}) decodes"
        );
        rejected
    });
    v
}

/// Adds shots of `bytes` on `key`, after checking that they fail `T`'s decoder.
fn aim<T: Payload>(
    shots: &mut Vec<Shot>,
    key: &str,
    who: Who,
    e: &Expect,
    items: Vec<(String, Vec<u8>)>,
) {
    for (what, bytes) in items {
        if matches!(who, Who::Env | Who::Agent(_) | Who::Agents) {
            assert!(
                decode::<T>(&bytes, e).is_err(),
                "the forged payload ({what}) on {key} decodes"
            );
        }
        shots.push(Shot {
            key: key.to_owned(),
            bytes,
            who,
            what,
        });
    }
}

fn item(what: &str, bytes: Vec<u8>) -> (String, Vec<u8>) {
    (what.to_owned(), bytes)
}

/// Every bad payload of one burst on every key of run `keys`.
fn hostile_shots(
    keys: &Keys,
    info: &RunInfo,
    real_step: u64,
    oversized: bool,
    rng: &mut StdRng,
) -> Vec<Shot> {
    let ex = expects(info);
    let b = COPIES;
    let d = info.spaces[0].obs_dim as usize;
    let run = keys.run();
    let mut s = Vec::new();

    // Valid payloads of every kind, the base of the forgeries.
    let obs = Obs {
        step: 3,
        phase: Phase::Train,
        obs: vec![0; b * d],
        rewards: vec![0.0; b],
        dones: vec![false; b],
        successes: vec![false; b],
        truncated: vec![false; b],
        final_obs: Vec::new(),
        dense: Vec::new(),
        final_dense: Vec::new(),
        missed: false,
    };
    let act = Act {
        step: 3,
        actions: vec![0; b],
    };
    let msg = Msg {
        step: 3,
        indices: vec![0; b],
    };
    let latent = Latent {
        step: 3,
        dim: HIDDEN as u16,
        values: vec![0.0; b * HIDDEN],
    };
    let centroids = Centroids {
        k: K as u16,
        dim: HIDDEN as u16,
        centres: vec![0.0; K * HIDDEN],
    };
    let episodes = EpisodeStats {
        step: 3,
        phase: Phase::Train,
        episodes: vec![Episode {
            copy: 0,
            returns: vec![0.5, 0.5],
            success: true,
            steps: 3,
        }],
    };
    let status = Status {
        agent: 0,
        state: AgentState::Acting,
        step: 3,
    };
    let control = Control::Shutdown {
        reason: "forged".into(),
    };
    let train = TrainStats {
        agent: 0,
        update: 1,
        global_step: 512,
        values: vec![],
    };
    // The bases are valid: the forgeries below differ from them in one field.
    decode::<Obs>(&encode(&obs), &ex.agent).expect("base obs");
    decode::<Act>(&encode(&act), &ex.env).expect("base act");
    decode::<Msg>(&encode(&msg), &ex.agent).expect("base msg");
    decode::<Latent>(&encode(&latent), &ex.agent).expect("base latent");
    decode::<Centroids>(&encode(&centroids), &ex.agent).expect("base centroids");
    decode::<EpisodeStats>(&encode(&episodes), &ex.episodes).expect("base episodes");

    // act/k → env server.
    for k in 0..2 {
        let key = keys.act(k);
        aim::<Act>(
            &mut s,
            &key,
            Who::Env,
            &ex.env,
            broken::<Act>(&encode(&act), &ex.env, oversized && k == 0, rng),
        );
        let f = |actions: Vec<u8>, step| encode(&Act { step, actions });
        aim::<Act>(
            &mut s,
            &key,
            Who::Env,
            &ex.env,
            vec![
                item("batch one short", f(vec![0; b - 1], real_step)),
                item("batch one long", f(vec![0; b + 1], real_step)),
                item(
                    "batch beyond MAX_COPIES",
                    f(vec![0; MAX_COPIES + 1], real_step),
                ),
                item(
                    "action out of range",
                    f(
                        [vec![0; b - 1], vec![info.spaces[0].actions as u8]].concat(),
                        real_step,
                    ),
                ),
                item("action 255", f(vec![255; b], real_step)),
                item("step out of range", f(vec![0; b], u64::MAX)),
                item("a message on the act topic", encode(&msg)),
                item("a status on the act topic", encode(&status)),
            ],
        );
        // Valid actions for steps the server is not at: late, never applied.
        aim::<Act>(
            &mut s,
            &key,
            Who::EnvLate,
            &ex.env,
            vec![
                item("a step ahead", f(vec![1; b], real_step + 1000)),
                item("step 0, long done", f(vec![1; b], 0)),
            ],
        );
    }
    // Keys that name no agent of the run, with valid payloads.
    for suffix in ["2", "7", "x", "00", "-1"] {
        let key = format!("cc/{run}/act/{suffix}");
        s.push(Shot {
            key,
            bytes: encode(&act),
            who: Who::Env,
            what: format!("valid action on act/{suffix}"),
        });
    }

    // status/k → env server.
    for k in 0..2 {
        let key = keys.status(k);
        aim::<Status>(
            &mut s,
            &key,
            Who::Env,
            &ex.env,
            broken::<Status>(&encode(&status), &ex.env, false, rng),
        );
        let other = 1 - k as u16;
        s.push(Shot {
            key: key.clone(),
            bytes: encode(&Status {
                agent: other,
                state: AgentState::Leaving,
                step: real_step,
            }),
            who: Who::Env,
            what: format!("agent {other}'s status on agent {k}'s key"),
        });
        aim::<Status>(
            &mut s,
            &key,
            Who::Env,
            &ex.env,
            vec![
                item(
                    "agent id out of range",
                    encode(&Status {
                        agent: 2,
                        state: AgentState::Leaving,
                        step: real_step,
                    }),
                ),
                item(
                    "agent id 65535",
                    encode(&Status {
                        agent: u16::MAX,
                        state: AgentState::Updating,
                        step: real_step,
                    }),
                ),
                item(
                    "step out of range",
                    encode(&Status {
                        agent: k as u16,
                        state: AgentState::Leaving,
                        step: u64::MAX,
                    }),
                ),
                item("state 7", with_header(Kind::Status, &[k as u8, 7, 3])),
                item("an action on the status topic", encode(&act)),
            ],
        );
    }
    s.push(Shot {
        key: format!("cc/{run}/status/5"),
        bytes: encode(&Status {
            agent: 0,
            state: AgentState::Leaving,
            step: real_step,
        }),
        who: Who::Env,
        what: "valid status on status/5".into(),
    });

    // obs/k → agent k.
    for k in 0..2 {
        let key = keys.obs(k);
        let e = &ex.agent;
        aim::<Obs>(
            &mut s,
            &key,
            Who::Agent(k),
            e,
            broken::<Obs>(&encode(&obs), e, oversized, rng),
        );
        let with = |f: &dyn Fn(&mut Obs)| {
            let mut o = obs.clone();
            o.step = real_step;
            f(&mut o);
            encode(&o)
        };
        aim::<Obs>(
            &mut s,
            &key,
            Who::Agent(k),
            e,
            vec![
                item(
                    "obs one cell short",
                    with(&|o| {
                        o.obs.pop();
                    }),
                ),
                item("obs of the wrong view", with(&|o| o.obs.extend([0; 25]))),
                item(
                    "rewards one short",
                    with(&|o| {
                        o.rewards.pop();
                    }),
                ),
                item("dones one long", with(&|o| o.dones.push(true))),
                item(
                    "successes one short",
                    with(&|o| {
                        o.successes.pop();
                    }),
                ),
                // The agents count their success rate from these flags.
                item(
                    "a success where no episode ended",
                    with(&|o| {
                        o.dones[2] = false;
                        o.successes[2] = true;
                    }),
                ),
                item("a NaN reward", with(&|o| o.rewards[3] = f32::NAN)),
                item(
                    "an infinite reward",
                    with(&|o| o.rewards[0] = f32::NEG_INFINITY),
                ),
                item("step out of range", with(&|o| o.step = u64::MAX)),
                item("an action on the obs topic", encode(&act)),
            ],
        );
    }
    // obs of agents the run does not have: no subscriber.
    for suffix in ["2", "x"] {
        s.push(Shot {
            key: format!("cc/{run}/obs/{suffix}"),
            bytes: encode(&obs),
            who: Who::Nobody,
            what: format!("valid obs on obs/{suffix}"),
        });
    }

    // msg/k, latent/k, centroids/k → every agent (each subscribes to all of them).
    let e = &ex.agent;
    for k in 0..2 {
        let key = keys.msg(k);
        aim::<Msg>(
            &mut s,
            &key,
            Who::Agents,
            e,
            broken::<Msg>(&encode(&msg), e, oversized && k == 0, rng),
        );
        let f = |indices: Vec<u8>, step| encode(&Msg { step, indices });
        aim::<Msg>(
            &mut s,
            &key,
            Who::Agents,
            e,
            vec![
                item(
                    "index = K",
                    f([vec![0; b - 1], vec![K as u8]].concat(), real_step),
                ),
                item("index 200", f(vec![200; b], real_step)),
                item("index 254", f(vec![SILENCE - 1; b], real_step)),
                item("batch one short", f(vec![0; b - 1], real_step)),
                item("batch one long", f(vec![0; b + 1], real_step)),
                item(
                    "batch beyond MAX_COPIES",
                    f(vec![0; MAX_COPIES + 1], real_step),
                ),
                item("step out of range", f(vec![0; b], u64::MAX)),
                item("a latent on the msg topic", encode(&latent)),
            ],
        );
        let key = keys.latent(k);
        aim::<Latent>(
            &mut s,
            &key,
            Who::Agents,
            e,
            broken::<Latent>(&encode(&latent), e, false, rng),
        );
        let f = |dim: usize, values: Vec<f32>, step| {
            encode(&Latent {
                step,
                dim: dim as u16,
                values,
            })
        };
        aim::<Latent>(
            &mut s,
            &key,
            Who::Agents,
            e,
            vec![
                item(
                    "wrong dim",
                    f(HIDDEN - 1, vec![0.0; b * (HIDDEN - 1)], real_step),
                ),
                item(
                    "values one short",
                    f(HIDDEN, vec![0.0; b * HIDDEN - 1], real_step),
                ),
                item("a NaN", f(HIDDEN, vec![f32::NAN; b * HIDDEN], real_step)),
                item(
                    "step out of range",
                    f(HIDDEN, vec![0.0; b * HIDDEN], u64::MAX),
                ),
                item("a message on the latent topic", encode(&msg)),
            ],
        );
        let key = keys.centroids(k);
        aim::<Centroids>(
            &mut s,
            &key,
            Who::Agents,
            e,
            broken::<Centroids>(&encode(&centroids), e, false, rng),
        );
        let f = |k: usize, dim: usize, centres: Vec<f32>| {
            encode(&Centroids {
                k: k as u16,
                dim: dim as u16,
                centres,
            })
        };
        aim::<Centroids>(
            &mut s,
            &key,
            Who::Agents,
            e,
            vec![
                item("k ≠ K", f(K - 1, HIDDEN, vec![0.0; (K - 1) * HIDDEN])),
                item("wrong dim", f(K, HIDDEN + 1, vec![0.0; K * (HIDDEN + 1)])),
                item("centres one short", f(K, HIDDEN, vec![0.0; K * HIDDEN - 1])),
                item(
                    "an infinite centre",
                    f(K, HIDDEN, vec![f32::INFINITY; K * HIDDEN]),
                ),
            ],
        );
    }
    for suffix in ["2", "9", "x"] {
        for (topic, bytes) in [
            ("msg", encode(&msg)),
            ("latent", encode(&latent)),
            ("centroids", encode(&centroids)),
        ] {
            s.push(Shot {
                key: format!("cc/{run}/{topic}/{suffix}"),
                bytes,
                who: Who::Agents,
                what: format!("valid {topic} on {topic}/{suffix}"),
            });
        }
    }

    // stats/episodes: the launcher's (the agents read the outcomes from their
    // observations); no process of the run subscribes.
    let key = keys.episodes();
    let e = &ex.episodes;
    aim::<EpisodeStats>(
        &mut s,
        &key,
        Who::Nobody,
        e,
        broken::<EpisodeStats>(&encode(&episodes), e, oversized, rng),
    );
    let with = |f: &dyn Fn(&mut Episode)| {
        let mut st = episodes.clone();
        f(&mut st.episodes[0]);
        encode(&st)
    };
    aim::<EpisodeStats>(
        &mut s,
        &key,
        Who::Nobody,
        e,
        vec![
            item("copy = B", with(&|ep| ep.copy = COPIES as u32)),
            item("returns of 3 agents", with(&|ep| ep.returns.push(0.0))),
            item("a NaN return", with(&|ep| ep.returns[1] = f32::NAN)),
            item(
                "step out of range",
                encode(&EpisodeStats {
                    step: u64::MAX,
                    ..episodes.clone()
                }),
            ),
            item("a status on the episodes topic", encode(&status)),
        ],
    );

    // control → every agent: broken ones only (a valid Shutdown is the FINDING test).
    let key = keys.control();
    let e = &Expect::default();
    aim::<Control>(
        &mut s,
        &key,
        Who::Agents,
        e,
        broken::<Control>(&encode(&control), e, oversized, rng),
    );
    aim::<Control>(
        &mut s,
        &key,
        Who::Agents,
        e,
        vec![
            item(
                "a reason beyond 1024 bytes",
                encode(&Control::Shutdown {
                    reason: "x".repeat(2000),
                }),
            ),
            item("variant 1", with_header(Kind::Control, &[1, 0])),
            item(
                "a reason that is not UTF-8",
                with_header(Kind::Control, &[0, 2, 0xff, 0xfe]),
            ),
            item("a status on the control topic", encode(&status)),
        ],
    );

    // The launcher's keys, the info key, and another run's keys: no process of this run
    // listens; they must change nothing.
    let mut nobody = |key: String, bytes: Vec<u8>, what: &str| {
        s.push(Shot {
            key,
            bytes,
            who: Who::Nobody,
            what: what.into(),
        })
    };
    for k in 0..3 {
        nobody(keys.train_stats(k), vec![0xff; 64], "garbage train stats");
        nobody(
            keys.train_stats(k),
            encode(&TrainStats {
                agent: 9,
                ..train.clone()
            }),
            "train stats of agent 9",
        );
    }
    nobody(keys.env_counters(), vec![b'C'; 3], "garbage env counters");
    nobody(keys.info(), encode(&act), "an action on the info key");
    nobody(keys.info(), vec![0; 17], "garbage on the info key");
    for other in [format!("{run}x"), format!("{run}-2"), "default".to_string()] {
        let o = Keys::new(&other).expect("valid run id");
        nobody(o.act(0), encode(&act), "another run's action");
        nobody(o.msg(1), encode(&msg), "another run's message");
        nobody(o.obs(0), encode(&obs), "another run's observation");
        nobody(
            o.control(),
            encode(&Control::Shutdown {
                reason: "another run is over".into(),
            }),
            "another run's shutdown",
        );
        nobody(
            o.status(0),
            encode(&Status {
                agent: 0,
                state: AgentState::Leaving,
                step: real_step,
            }),
            "another run's status",
        );
    }
    s
}

/// Publishes every shot (one publisher per key), returns how long it took.
fn fire(bus: &Bus, shots: &[Shot]) -> Duration {
    let start = Instant::now();
    let mut pubs: BTreeMap<&str, bus::zenoh::pubsub::Publisher<'static>> = BTreeMap::new();
    for s in shots {
        if !pubs.contains_key(s.key.as_str()) {
            let p = bus::publisher(bus.session(), s.key.clone()).expect("a publisher");
            pubs.insert(&s.key, p);
        }
        bus::put(&pubs[s.key.as_str()], &s.bytes);
    }
    start.elapsed()
}

/// The exact number of faults each receiver must count for `shots`.
#[derive(Debug, Default, PartialEq)]
struct Tally {
    env_malformed: u64,
    env_late: u64,
    agent: [u64; 2],
    nobody: u64,
}

fn tally(shots: &[Shot]) -> Tally {
    let mut t = Tally::default();
    for s in shots {
        match s.who {
            Who::Env => t.env_malformed += 1,
            Who::EnvLate => t.env_late += 1,
            Who::Agent(k) => t.agent[k] += 1,
            Who::Agents => {
                t.agent[0] += 1;
                t.agent[1] += 1;
            }
            Who::Nobody => t.nobody += 1,
        }
    }
    t
}

/// The highest update and the latest step the test session heard from each agent.
fn progress(train: &Recorder, expect: &Expect) -> [u64; 2] {
    let mut up = [0u64; 2];
    for it in train.snapshot() {
        if let Ok(s) = decode::<TrainStats>(&it.bytes, expect) {
            let k = s.agent as usize;
            up[k] = up[k].max(s.update);
        }
    }
    up
}

fn wait_for_update(run: &Run, train: &Recorder, update: u64) {
    let e = Expect {
        agents: Some(2),
        ..Default::default()
    };
    assert!(
        wait_until(RUN_TIMEOUT, || progress(train, &e)
            .iter()
            .all(|&u| u >= update)),
        "run {} did not reach update {update} (heard {:?})\n{}",
        run.tag,
        progress(train, &e),
        run.env.child.log_tail(20)
    );
}

/// The agent's count of bad payloads: `counters.json` (written at exit) when there is one,
/// else the last `net/malformed` of metrics.csv.
fn agent_malformed(dir: &std::path::Path) -> u64 {
    let c = dir.join("counters.json");
    if c.is_file() {
        return json_u64(&read_json(&c), "/malformed_received");
    }
    let m = MetricsCsv::read(&dir.join("metrics.csv")).unwrap_or_else(|e| panic!("{e}"));
    m.last("net/malformed").unwrap_or(0.0) as u64
}

/// Columns of metrics.csv that measure time, not learning.
const TIMING: [&str; 4] = [
    "time/update_ms",
    "charts/SPS",
    "time/wall_s",
    "net/malformed",
];

#[test]
fn hostile_traffic_on_every_key_is_counted_dropped_and_changes_nothing() {
    let _serial = heavy_lock();
    let scratch = Scratch::new("hostile");
    // 40960 env steps, 80 updates: the bursts go in at updates 2, 10 and 18, and the run
    // must still be short of its end when the last one is in. With 40 updates, a fast
    // hour of this machine once had the agents at update 38 by then.
    const TRAIN: u64 = 80 * ROLLOUT;
    const EVAL: u64 = 100;
    // Run A gets the hostile traffic; run B, with the same seeds, on the same bus, is the
    // clean reference. The hub is the outside session: every process of both runs is
    // linked to it.
    let (hub, hub_ep) = Bus::listen();
    let everyone_msgs = hub.record("cc/*/msg/*");
    let mut a = start_run(&scratch, "a", &hub, &hub_ep, TRAIN, EVAL);
    let train_a = hub.record(&a.keys.all("stats/train"));
    let msgs_a = hub.record(&a.keys.all("msg"));
    let mut b = start_run(&scratch, "b", &hub, &hub_ep, TRAIN, EVAL);
    let info = query_run_info(&hub, &a.keys);

    // Forged presence: liveliness tokens that name no agent of the run.
    let _tokens: Vec<_> = ["2", "7", "x", "00"]
        .iter()
        .map(|s| {
            bus::alive(
                hub.session(),
                format!("cc/{}/alive/agent/{s}", a.keys.run()),
            )
            .expect("a token")
        })
        .collect();
    let _env_token = bus::alive(
        hub.session(),
        Keys::new(&format!("{}x", a.keys.run()))
            .unwrap()
            .alive(Role::Env),
    )
    .expect("a token");

    // The hub must be linked to both agents (peers do not relay): it has heard both on the
    // discrete topic.
    wait_for_update(&a, &train_a, 2);
    let heard: Vec<usize> = {
        let items = msgs_a.snapshot();
        (0..2)
            .filter(|&k| items.iter().any(|it| it.key == a.keys.msg(k)))
            .collect()
    };
    assert_eq!(
        heard,
        [0, 1],
        "the hostile session is not linked to both agents"
    );

    let seed: u64 = rand::rng().random();
    eprintln!("[e2e] hostile: payload seed {seed}");
    let mut rng = StdRng::seed_from_u64(seed);
    let mut sent = Tally::default();
    let mut shots_total = 0usize;
    let mut fired = Vec::new();
    for (burst, at_update) in [2u64, 10, 18].into_iter().enumerate() {
        wait_for_update(&a, &train_a, at_update);
        let real_step = at_update * 32;
        let shots = hostile_shots(&a.keys, &info, real_step, burst == 0, &mut rng);
        let t = tally(&shots);
        sent.env_malformed += t.env_malformed;
        sent.env_late += t.env_late;
        sent.agent[0] += t.agent[0];
        sent.agent[1] += t.agent[1];
        sent.nobody += t.nobody;
        shots_total += shots.len();
        // What was sent, for the files a failed test keeps.
        let listing: String = shots
            .iter()
            .map(|s| {
                format!(
                    "{}\t{:?}\t{} bytes\t{}\n",
                    s.key,
                    s.who,
                    s.bytes.len(),
                    s.what
                )
            })
            .collect();
        std::fs::write(scratch.join(format!("shots-{burst}.tsv")), listing).expect("shots listing");
        let took = fire(&hub, &shots);
        fired.push(took);
        if burst == 0 {
            let mut by_what: BTreeMap<&str, usize> = BTreeMap::new();
            let own = format!("cc/{}/", a.keys.run());
            for s in &shots {
                let topic = s
                    .key
                    .strip_prefix(&own)
                    .and_then(|rest| rest.split('/').next())
                    .unwrap_or("other runs");
                *by_what.entry(topic).or_default() += 1;
            }
            eprintln!("[e2e] hostile: burst 0 per topic: {by_what:?}");
        }
    }
    let last_update_at_end = progress(
        &train_a,
        &Expect {
            agents: Some(2),
            ..Default::default()
        },
    );
    eprintln!(
        "[e2e] hostile: {shots_total} payloads in 3 bursts ({fired:?}); expected counts {sent:?}; agents at updates {last_update_at_end:?}"
    );
    assert!(
        last_update_at_end.iter().all(|&u| u + 5 < TRAIN / ROLLOUT),
        "the injection ended too late (updates {last_update_at_end:?}) for the counts to be exact"
    );

    a.finish();
    b.finish();

    // Both runs complete their budget and their evaluation.
    let (ra, rb) = (a.report(&scratch), b.report(&scratch));
    for (r, name) in [(&ra, "hostile"), (&rb, "clean")] {
        assert_eq!(json_u64(r, "/train_env_steps"), TRAIN, "{name}: {r:#}");
        assert_eq!(json_u64(r, "/eval/episodes"), EVAL, "{name}: {r:#}");
        assert_eq!(r["interrupted"], false, "{name}: {r:#}");
        assert_eq!(
            json_u64s(r, "/counters/missed_actions"),
            [0, 0],
            "{name}: {r:#}"
        );
    }
    // Counted exactly, once each; the clean run saw none of it.
    assert_eq!(
        json_u64(&ra, "/counters/malformed"),
        sent.env_malformed,
        "env server: malformed count vs bad payloads sent on act/* and status/*"
    );
    assert_eq!(
        json_u64(&ra, "/counters/late_actions"),
        sent.env_late,
        "env server: late actions vs valid actions sent for other steps"
    );
    assert_eq!(json_u64(&rb, "/counters/malformed"), 0, "clean run: {rb:#}");
    assert_eq!(
        json_u64(&rb, "/counters/late_actions"),
        0,
        "clean run: {rb:#}"
    );
    for k in 0..2 {
        assert_eq!(
            agent_malformed(&a.agent_dir(&scratch, k)),
            sent.agent[k],
            "agent {k}: malformed count vs bad payloads sent to it"
        );
        assert_eq!(
            agent_malformed(&b.agent_dir(&scratch, k)),
            0,
            "clean agent {k}"
        );
    }
    // The results are the clean run's, bit for bit.
    for ptr in [
        "/steps",
        "/train",
        "/train_last",
        "/eval",
        "/counters/episodes",
    ] {
        assert_eq!(
            ra.pointer(ptr),
            rb.pointer(ptr),
            "{ptr} differs between the hostile and the clean run"
        );
    }
    let episodes = |r: &Run| {
        std::fs::read_to_string(r.env_dir(&scratch).join("episodes.csv")).expect("episodes.csv")
    };
    assert!(
        episodes(&a) == episodes(&b),
        "episodes.csv differs between the hostile and the clean run"
    );
    for k in 0..2 {
        let ma = MetricsCsv::read(&a.agent_dir(&scratch, k).join("metrics.csv"))
            .unwrap_or_else(|e| panic!("{e}"));
        let mb = MetricsCsv::read(&b.agent_dir(&scratch, k).join("metrics.csv"))
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(ma.header, mb.header);
        assert_eq!(ma.rows.len() as u64, TRAIN / ROLLOUT, "agent {k}: updates");
        for name in &ma.header {
            if TIMING.contains(&name.as_str()) {
                continue;
            }
            let (ca, cb) = (ma.column(name), mb.column(name));
            assert!(
                ca.iter().zip(&cb).all(|(x, y)| x == y
                    || x.is_some_and(f64::is_nan) && y.is_some_and(f64::is_nan)),
                "agent {k}: metrics column {name} differs between the hostile and the clean run\n{ca:?}\n{cb:?}"
            );
        }
    }
    // Logged, at a bounded rate (BadPayloadLog: a line per 2 s at most, plus the first).
    let procs: Vec<&Child> = std::iter::once(&a.env.child).chain(&a.agents).collect();
    for p in procs {
        let log = p.stderr();
        let lines = count_lines(&log, "dropped a bad payload") as u64;
        assert!(lines >= 1, "{}: no bad payload was logged", p.name());
        let bound = 3 * 3 + 2;
        assert!(
            lines <= bound,
            "{}: {lines} log lines about bad payloads (bound {bound}): not rate-limited",
            p.name()
        );
        assert_eq!(count_lines(&log, "panicked"), 0, "{}", p.log_tail(20));
    }
    for p in std::iter::once(&b.env.child).chain(&b.agents) {
        assert_eq!(
            count_lines(&p.stderr(), "dropped a bad payload"),
            0,
            "{} (the clean run) logged bad payloads: it saw the other run's traffic\n{}",
            p.name(),
            p.log_tail(20)
        );
    }
    // One bus: the hostile session heard both runs' agents.
    let runs: std::collections::BTreeSet<String> = everyone_msgs
        .snapshot()
        .iter()
        .filter_map(|it| it.key.split('/').nth(1).map(String::from))
        .collect();
    assert!(
        runs.contains(a.keys.run()) && runs.contains(b.keys.run()),
        "the two runs were not on one bus: messages heard from {runs:?}"
    );
}

/// Collects what went wrong, to report every violation of a test at once.
#[derive(Default)]
struct Failures(Vec<String>);

impl Failures {
    fn check(&mut self, ok: bool, what: String) {
        if !ok {
            self.0.push(what);
        }
    }
    fn assert_none(self, test: &str) {
        assert!(
            self.0.is_empty(),
            "{test}: {} violation(s):\n  - {}",
            self.0.len(),
            self.0.join("\n  - ")
        );
    }
}

/// **FINDING (fixed).** Well-formed payloads whose step is far beyond the run (2^40) are
/// "wrong step" forgeries (a payload's step must lie within the run). Agents once decoded them with no
/// step bound and stepped a forged observation; the env server honoured a forged `Leaving`
/// whatever its step. Every decoder now refuses steps at or beyond `protocol::MAX_STEP`
/// (2^32) unless the receiver sets a tighter bound, so each forgery here is counted as
/// malformed and none reaches a learner or the lock-step.
#[test]
fn finding_forged_steps_beyond_the_run_are_counted_and_never_reach_a_learner() {
    let _serial = heavy_lock();
    let scratch = Scratch::new("hostile-steps");
    const TRAIN: u64 = 32 * ROLLOUT;
    let (hub, hub_ep) = Bus::listen();
    // Listening before the run starts: a fast run must not finish its first updates
    // before the hub's subscription has reached the agents.
    let train = hub.record("cc/*/stats/train/*");
    let obs0 = hub.record("cc/*/obs/0");
    let acts = hub.record("cc/*/act/*");
    let msgs = hub.record("cc/*/msg/*");
    let mut r = start_run(&scratch, "s", &hub, &hub_ep, TRAIN, 0);
    wait_for_update(&r, &train, 2);
    let info = query_run_info(&hub, &r.keys);
    let ex = expects(&info);
    let real: Obs = obs0
        .snapshot()
        .iter()
        .rev()
        .find_map(|it| decode::<Obs>(&it.bytes, &ex.agent).ok())
        .expect("the hub heard agent 0's observations");
    let mut shots = Vec::new();
    let mut shot = |key: String, bytes: Vec<u8>, who: Who, what: &str| {
        shots.push(Shot {
            key,
            bytes,
            who,
            what: what.into(),
        })
    };
    for i in 0..3 {
        let step = FAR + i;
        shot(
            r.keys.obs(0),
            encode(&Obs {
                step,
                ..real.clone()
            }),
            Who::Agent(0),
            "a copy of a real observation with step 2^40",
        );
        shot(
            r.keys.msg(0),
            encode(&Msg {
                step,
                indices: vec![1; COPIES],
            }),
            Who::Agents,
            "a message of step 2^40",
        );
        shot(
            r.keys.latent(1),
            encode(&Latent {
                step,
                dim: HIDDEN as u16,
                values: vec![0.5; COPIES * HIDDEN],
            }),
            Who::Agents,
            "a latent of step 2^40",
        );
        shot(
            r.keys.episodes(),
            encode(&EpisodeStats {
                step,
                phase: Phase::Train,
                episodes: vec![Episode {
                    copy: 0,
                    returns: vec![1.0, 1.0],
                    success: true,
                    steps: 1,
                }],
            }),
            Who::Nobody,
            "episode stats of step 2^40",
        );
        shot(
            r.keys.status(0),
            encode(&Status {
                agent: 0,
                state: AgentState::Leaving,
                step,
            }),
            Who::Env,
            "agent 0 leaving at step 2^40",
        );
        shot(
            r.keys.act(1),
            encode(&Act {
                step,
                actions: vec![1; COPIES],
            }),
            Who::Env,
            "an action for step 2^40",
        );
    }
    // Each is well-formed: only a step bound (protocol::MAX_STEP) can reject it.
    let unbounded = |e: &Expect| Expect {
        max_step: Some(u64::MAX >> 1),
        ..e.clone()
    };
    let (agent_ex, env_ex, ep_ex) = (
        unbounded(&ex.agent),
        unbounded(&ex.env),
        unbounded(&ex.episodes),
    );
    for s in &shots {
        let ok = match s.key.rsplit('/').nth(1) {
            Some("obs") => decode::<Obs>(&s.bytes, &agent_ex).is_ok(),
            Some("msg") => decode::<Msg>(&s.bytes, &agent_ex).is_ok(),
            Some("latent") => decode::<Latent>(&s.bytes, &agent_ex).is_ok(),
            Some("status") => decode::<Status>(&s.bytes, &env_ex).is_ok(),
            Some("act") => decode::<Act>(&s.bytes, &env_ex).is_ok(),
            _ => decode::<EpisodeStats>(&s.bytes, &ep_ex).is_ok(),
        };
        assert!(
            s.bytes.len() > 4 && decode::<Obs>(&s.bytes, &ex.agent).is_err(),
            "the default step bound refuses {}",
            s.what
        );
        assert!(ok, "{} is not well-formed", s.what);
    }
    let sent = tally(&shots);
    fire(&hub, &shots);
    r.finish();

    let report = r.report(&scratch);
    let mut f = Failures::default();
    let malformed = json_u64(&report, "/counters/malformed");
    f.check(
        malformed == sent.env_malformed,
        format!(
            "env server: {malformed} malformed counted, {} forged statuses and actions of step 2^40 sent",
            sent.env_malformed
        ),
    );
    let late = json_u64(&report, "/counters/late_actions");
    f.check(
        late == sent.env_late,
        format!(
            "env server: {late} late actions, {} actions of step 2^40 sent (and no real one may be late)",
            sent.env_late
        ),
    );
    let absent = json_u64s(&report, "/counters/absent_steps");
    f.check(
        absent == [0, 0],
        format!(
            "env server: absent steps {absent:?} for agents that never left (a forged Leaving was honoured)"
        ),
    );
    for k in 0..2 {
        let got = agent_malformed(&r.agent_dir(&scratch, k));
        f.check(
            got == sent.agent[k],
            format!(
                "agent {k}: {got} malformed counted, {} forged payloads of step 2^40 sent to it",
                sent.agent[k]
            ),
        );
    }
    let step_of = |b: &[u8]| {
        decode::<Act>(b, &Expect::default())
            .map(|a| a.step)
            .or_else(|_| decode::<Msg>(b, &Expect::default()).map(|m| m.step))
            .ok()
    };
    let answered: Vec<String> = acts
        .snapshot()
        .iter()
        .chain(msgs.snapshot().iter())
        // The hub hears its own forgeries too: only the agents' answers count.
        .filter(|it| !shots.iter().any(|s| s.key == it.key && s.bytes == it.bytes))
        .filter(|it| step_of(&it.bytes).is_some_and(|s| s >= FAR))
        .map(|it| it.key.clone())
        .collect();
    f.check(
        answered.is_empty(),
        format!(
            "a learner stepped a forged observation: the agents answered step 2^40 on {answered:?}"
        ),
    );
    f.assert_none("forged steps beyond the run");
}

/// **FINDING (fixed).** A well-formed `Control::Shutdown` from any peer of the bus once
/// ended every agent of the run (zenoh tells a subscriber nothing about the sender), and
/// the env server then finished the budget with absent agents while every process exited
/// 0. Agents now obey a Shutdown only once the env server's liveliness token is gone (it
/// exits right after its own Shutdown) and ignore, and count, one heard while it is still
/// there after a grace period.
#[test]
fn finding_a_forged_shutdown_does_not_end_the_run() {
    let _serial = heavy_lock();
    let scratch = Scratch::new("hostile-shutdown");
    // Long enough that the run goes on well past the agents' 5 s grace after the forgery.
    const TRAIN: u64 = 64 * ROLLOUT;
    let (hub, hub_ep) = Bus::listen();
    let train = hub.record("cc/*/stats/train/*");
    let mut r = start_run(&scratch, "x", &hub, &hub_ep, TRAIN, 0);
    wait_for_update(&r, &train, 2);
    let reason = "forged by an outside session";
    let control = bus::publisher(hub.session(), r.keys.control()).expect("a publisher");
    bus::put(
        &control,
        &encode(&Control::Shutdown {
            reason: reason.into(),
        }),
    );
    r.finish();

    let report = r.report(&scratch);
    let mut f = Failures::default();
    for (k, a) in r.agents.iter().enumerate() {
        f.check(
            !a.stderr().contains(reason),
            format!("agent {k} obeyed the forged shutdown (its log names the forged reason)"),
        );
        let m = MetricsCsv::read(&r.agent_dir(&scratch, k).join("metrics.csv"))
            .unwrap_or_else(|e| panic!("{e}"));
        let updates = m.last("update").unwrap_or(0.0) as u64;
        f.check(
            updates == TRAIN / ROLLOUT,
            format!(
                "agent {k} did {updates} of the run's {} updates",
                TRAIN / ROLLOUT
            ),
        );
    }
    let absent = json_u64s(&report, "/counters/absent_steps");
    f.check(
        absent == [0, 0],
        format!("env server: absent steps {absent:?}: the agents left the run early"),
    );
    f.assert_none("forged shutdown");
}
