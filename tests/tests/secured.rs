//! The secured setup of `deploy/secure/` on loopback: `make-configs.sh` makes users, the
//! access control list and (for TLS) a throw-away CA and the env server's certificate; the
//! env server is a zenoh router that admits only authenticated clients, and each agent a
//! client with its own user.
//!
//! * Over TLS, only clients that trust the CA and bring a valid user and password get a
//!   session (the run info answers them); plain TCP, no CA, no user, a wrong password or
//!   an unknown user get none.
//! * A short ClosedRooms run over TCP with the same users and access rules completes while
//!   clients without a user, with a wrong password or an unknown user are refused, peers
//!   that keep trying publish forged payloads that reach nobody, and a session with agent
//!   0's credentials can publish on agent 0's keys (its garbage there is counted by the env
//!   server, so the counter works) but nothing it sends on agent 1's keys, the
//!   observations or the control topic arrives anywhere. (The run is not over TLS: zenoh
//!   1.10.2's TLS link is unsound under two-way traffic, eclipse-zenoh/zenoh#2557; links
//!   drop every few seconds and processes can abort. See deploy/README.md.)
//!
//! Needs the openssl command; without it the test says so on stderr and passes
//! (`CC_E2E_REQUIRE_OPENSSL=1` makes that a failure).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use bus::zenoh::qos::CongestionControl;
use bus::zenoh::Wait;
use e2e::*;
use protocol::{decode, Act, Expect, Keys, Role};

const COPIES: usize = 16;
const TRAIN_STEPS: u64 = 8_192;
const EVAL_EPISODES: u64 = 50;
/// Garbage payloads the agent-0 session puts on agent 0's own act key.
const OWN_GARBAGE: u64 = 7;
const GARBAGE: &[u8] = b"forged: not a ClusterComm payload";

fn openssl_available() -> bool {
    let ok = Command::new("openssl")
        .arg("version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        assert!(
            std::env::var_os("CC_E2E_REQUIRE_OPENSSL").is_none_or(|v| v != "1"),
            "CC_E2E_REQUIRE_OPENSSL=1 but there is no openssl command"
        );
        eprintln!(
            "[e2e] SKIPPED secured-bus test: no openssl command to make the test's certificates"
        );
    }
    ok
}

/// Runs deploy/secure/make-configs.sh for two agents on `<transport>/127.0.0.1:<port>`
/// into `dir`.
fn make_configs(dir: &Path, transport: &str, port: u16) {
    let out = Command::new(deploy_dir().join("secure/make-configs.sh"))
        .args(["--agents", "2", "--transport", transport])
        .args(["--host", "127.0.0.1", "--host", "localhost"])
        .args(["--listen-ip", "127.0.0.1", "--port", &port.to_string()])
        .arg("--out")
        .arg(dir)
        .stdin(Stdio::null())
        .output()
        .expect("running make-configs.sh");
    assert!(
        out.status.success(),
        "make-configs.sh failed ({}): {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
}

fn with_config(path: &Path) -> bus::ZenohArgs {
    bus::ZenohArgs {
        config: Some(path.to_path_buf()),
        ..Default::default()
    }
}

/// Writes a client (or peer) configuration that tries `endpoint` with `tls` settings and
/// `auth` (JSON5 fragments, may be empty) and returns its path.
fn outsider(dir: &Path, name: &str, mode: &str, endpoint: &str, tls: &str, auth: &str) -> PathBuf {
    let p = dir.join(format!("{name}.json5"));
    let text = format!(
        r#"{{ mode: "{mode}", connect: {{ endpoints: ["{endpoint}"] }}, listen: {{ endpoints: [] }},
  scouting: {{ multicast: {{ enabled: false }} }},
  transport: {{ link: {{ tls: {{ {tls} }} }}, auth: {{ {auth} }} }} }}"#
    );
    std::fs::write(&p, text).expect("writing an outsider config");
    p
}

/// The secured env server, started from `env-server.json5` (retried on another port
/// when the chosen one was taken), with the observer's session connected to it.
struct Secured {
    dir: PathBuf,
    port: u16,
    env: Child,
    observer: Bus,
}

fn start(scratch: &Scratch, run: &str, transport: &str) -> Secured {
    let keys = Keys::new(run).expect("valid run id");
    let mut last = String::new();
    for attempt in 0..3 {
        let port = free_port();
        let dir = scratch.join(format!("secure-{transport}-{attempt}"));
        make_configs(&dir, transport, port);
        let mut c = command(&env_server_bin());
        c.args(["serve", "--run", run, "--env", "closedrooms"])
            .args(["--copies", &COPIES.to_string()])
            .args(["--train-steps", &TRAIN_STEPS.to_string()])
            .args(["--eval-episodes", &EVAL_EPISODES.to_string()])
            .args(["--join-timeout-s", "60"])
            .arg("--zenoh-config")
            .arg(dir.join("env-server.json5"))
            .arg("--run-dir")
            .arg(scratch.join("env-run"));
        let mut env = Child::spawn(
            c,
            scratch.path(),
            &format!("env-server-{transport}-{attempt}"),
        );
        let end = Instant::now() + START_TIMEOUT;
        let mut observer: Option<Bus> = None;
        loop {
            if let Some(status) = env.try_status() {
                last = env.log_tail(30);
                if env.stderr().contains("in use") {
                    break;
                }
                panic!("the secured env server exited at start with {status}\n{last}");
            }
            if observer.is_none() {
                // A client's open fails while nobody listens yet.
                observer = Bus::open(&with_config(&dir.join("observer.json5"))).ok();
            }
            if let Some(obs) = observer.take() {
                if obs.is_alive(&keys.alive(Role::Env)) {
                    return Secured {
                        dir,
                        port,
                        env,
                        observer: obs,
                    };
                }
                observer = Some(obs);
            }
            assert!(
                Instant::now() < end,
                "the observer never saw the secured env server within {START_TIMEOUT:?}\n{}",
                env.log_tail(30)
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    panic!("the secured env server found no free port in 3 attempts\n{last}");
}

fn put(bus: &Bus, key: &str, bytes: &[u8]) {
    bus.session()
        .put(key, bytes.to_vec())
        .congestion_control(CongestionControl::Block)
        .wait()
        .unwrap_or_else(|e| panic!("put on {key}: {e}"));
}

/// The last value of `column` in an agent's metrics.csv.
fn last_metric(path: &Path, column: &str) -> f64 {
    let mut r = csv::Reader::from_path(path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    let c = r
        .headers()
        .expect("a header")
        .iter()
        .position(|h| h == column)
        .unwrap_or_else(|| panic!("{}: no column {column}", path.display()));
    let last = r
        .records()
        .filter_map(Result::ok)
        .last()
        .unwrap_or_else(|| panic!("{}: no rows", path.display()));
    last.get(c)
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("{}: {column} = {:?}", path.display(), last.get(c)))
}

/// `user`'s password from the dictionary in `dir`.
fn password(dir: &Path, user: &str) -> String {
    std::fs::read_to_string(dir.join("passwords.txt"))
        .expect("passwords.txt")
        .lines()
        .find_map(|l| l.strip_prefix(&format!("{user}:")).map(str::to_owned))
        .unwrap_or_else(|| panic!("{user} has no password"))
}

/// Asserts that a client with each of these (name, endpoint, tls, auth) settings cannot
/// open a session.
fn assert_refused(scratch: &Scratch, cases: &[(&str, String, String, String)]) {
    for (name, ep, tls, auth) in cases {
        let cfg = outsider(scratch.path(), name, "client", ep, tls, auth);
        match Bus::open(&with_config(&cfg)) {
            Ok(_) => panic!("the {name} client opened a session with the secured env server"),
            Err(e) => eprintln!("[e2e] {name} client refused: {e}"),
        }
    }
}

fn usrpwd(user: &str, password: &str) -> String {
    format!(r#"usrpwd: {{ user: "{user}", password: "{password}" }}"#)
}

#[test]
fn the_tls_listener_admits_only_authenticated_clients_that_trust_its_ca() {
    let _serial = heavy_lock();
    if !openssl_available() {
        return;
    }
    let scratch = Scratch::new("secured-tls");
    let run = run_id("secured-tls");
    let keys = Keys::new(&run).unwrap();
    let s = start(&scratch, &run, "tls");
    // The observer got in over TLS with its user: the run info answers it.
    let info = query_run_info(&s.observer, &keys);
    assert_eq!(info.env, "closedrooms");
    assert_eq!(info.agents, 2);
    // So does agent 1's configuration as made for the agent's host.
    let agent1 = Bus::open(&with_config(&s.dir.join("agent-1.json5")))
        .expect("agent-1.json5 opens a session over TLS");
    assert_eq!(query_run_info(&agent1, &keys).train_steps, TRAIN_STEPS);
    drop(agent1);

    let tls_ep = format!("tls/127.0.0.1:{}", s.port);
    let ca = format!(
        "root_ca_certificate: {:?}",
        s.dir.join("ca.pem").to_str().expect("UTF-8 path")
    );
    let right = usrpwd("agent-1", &password(&s.dir, "agent-1"));
    let wrong = usrpwd("agent-1", &format!("{}x", password(&s.dir, "agent-1")));
    assert_refused(
        &scratch,
        &[
            (
                "plain-tcp",
                format!("tcp/127.0.0.1:{}", s.port),
                String::new(),
                right.clone(),
            ),
            ("no-ca", tls_ep.clone(), String::new(), right),
            ("no-user", tls_ep.clone(), ca.clone(), String::new()),
            ("wrong-password", tls_ep.clone(), ca.clone(), wrong),
            ("unknown-user", tls_ep, ca, usrpwd("mallory", "guess")),
        ],
    );
    assert!(
        s.observer.is_alive(&keys.alive(Role::Env)),
        "the observer lost the env server"
    );
}

#[test]
fn a_session_without_the_credentials_cannot_inject_into_a_run() {
    let _serial = heavy_lock();
    if !openssl_available() {
        return;
    }
    let scratch = Scratch::new("secured");
    let run = run_id("secured");
    let keys = Keys::new(&run).unwrap();
    let mut s = start(&scratch, &run, "tcp");
    let ep = format!("tcp/127.0.0.1:{}", s.port);
    let acts = s.observer.record(&keys.all("act"));
    let msgs = s.observer.record(&keys.all("msg"));
    let episodes = s.observer.record(&keys.episodes());

    // Without the right credentials a client cannot open a session at all.
    let wrong = usrpwd("agent-1", &format!("{}x", password(&s.dir, "agent-1")));
    assert_refused(
        &scratch,
        &[
            ("no-user", ep.clone(), String::new(), String::new()),
            ("wrong-password", ep.clone(), String::new(), wrong.clone()),
            (
                "unknown-user",
                ep.clone(),
                String::new(),
                usrpwd("mallory", "guess"),
            ),
        ],
    );

    // Outsiders that keep trying (a peer opens anyway and retries) and publish forged
    // payloads on every agent's keys for the whole run.
    let stop = Arc::new(AtomicBool::new(false));
    let forged = Arc::new(AtomicU64::new(0));
    let spammers: Vec<_> = [("spam-no-user", String::new()), ("spam-wrong", wrong)]
        .into_iter()
        .map(|(name, auth)| {
            let cfg = outsider(scratch.path(), name, "peer", &ep, "", &auth);
            let bus = Bus::open(&with_config(&cfg)).expect("a peer session opens while refused");
            let (stop, forged, keys) = (stop.clone(), forged.clone(), keys.clone());
            std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    for k in 0..2 {
                        for key in [keys.act(k), keys.msg(k), keys.status(k)] {
                            if bus.session().put(key, GARBAGE.to_vec()).wait().is_ok() {
                                forged.fetch_add(1, Ordering::Relaxed);
                            }
                        }
                    }
                    std::thread::sleep(Duration::from_millis(20));
                }
            })
        })
        .collect();

    let mut agents: Vec<Child> = (0..2)
        .map(|k| {
            let mut c = command(&agent_bin());
            c.args(["--run", &run, "--id", &k.to_string()])
                .arg("--zenoh-config")
                .arg(s.dir.join(format!("agent-{k}.json5")))
                .arg("--run-dir")
                .arg(scratch.join(format!("agent-{k}")));
            Child::spawn(c, scratch.path(), &format!("agent-{k}"))
        })
        .collect();

    // Once both agents act, agent 0's credentials try agent 1's keys and the env server's,
    // and put a known number of bad payloads on agent 0's own act key.
    let acting = wait_until(RUN_TIMEOUT, || {
        let seen = acts.snapshot();
        (0..2).all(|k| seen.iter().filter(|r| r.key == keys.act(k)).count() >= 20)
            || s.env.try_status().is_some()
    });
    assert!(
        acting && s.env.try_status().is_none(),
        "the observer did not see both agents act\n{}",
        s.env.log_tail(20)
    );
    let insider = Bus::open(&with_config(&s.dir.join("agent-0.json5")))
        .expect("agent 0's credentials open a session");
    // The episode stats are the launcher's: an agent's user may not subscribe to them.
    let episodes_to_agent = insider.record(&keys.episodes());
    let episodes_before = episodes.len();
    let denied = [
        keys.act(1),
        keys.msg(1),
        keys.latent(1),
        keys.status(1),
        keys.train_stats(1),
        keys.obs(0),
        keys.obs(1),
        keys.control(),
    ];
    for _ in 0..OWN_GARBAGE {
        put(&insider, &keys.act(0), GARBAGE);
    }
    for _ in 0..20 {
        for key in &denied {
            put(&insider, key, GARBAGE);
        }
    }

    s.env.expect_success(RUN_TIMEOUT);
    for a in &mut agents {
        a.expect_success(START_TIMEOUT);
    }
    stop.store(true, Ordering::Relaxed);
    for t in spammers {
        t.join().expect("a spammer thread");
    }
    eprintln!(
        "[e2e] outsiders put {} forged payloads during the run",
        forged.load(Ordering::Relaxed)
    );

    let report = read_json(&scratch.join("env-run/env-stats.json"));
    eprintln!("[e2e] env counters: {}", report["counters"]);
    assert_eq!(report["interrupted"], false, "{report:#}");
    assert_eq!(json_u64(&report, "/train_env_steps"), TRAIN_STEPS);
    assert_eq!(json_u64(&report, "/eval/episodes"), EVAL_EPISODES);
    // Exactly the payloads agent 0's user may send reached the env server as bad ones:
    // none of the outsiders', none on agent 1's keys or statuses.
    assert_eq!(
        json_u64(&report, "/counters/malformed"),
        OWN_GARBAGE,
        "bad payloads counted by the env server (only agent 0's {OWN_GARBAGE} on its own key may arrive)"
    );
    assert_eq!(
        json_u64s(&report, "/counters/absent_steps"),
        vec![0, 0],
        "an agent was counted absent"
    );
    let steps = json_u64(&report, "/steps");
    for k in 0..2 {
        let m = scratch.join(format!("agent-{k}/metrics.csv"));
        assert_eq!(
            last_metric(&m, "net/malformed"),
            0.0,
            "agent {k} received bad payloads"
        );
        let silences = last_metric(&m, "comm/silences_received");
        assert!(
            silences * 50.0 <= steps as f64,
            "agent {k} heard {silences} silences in {steps} steps: the agents do not hear each other through the router"
        );
    }
    // What the observer (a subscriber on the router) saw: agent 1's act key carries only
    // agent 1's real payloads, agent 0's the real ones plus the allowed garbage.
    let expect = Expect {
        copies: Some(COPIES),
        actions: Some(5),
        ..Default::default()
    };
    let seen = acts.snapshot();
    let bad_own = seen
        .iter()
        .filter(|r| r.key == keys.act(0) && r.bytes == GARBAGE)
        .count() as u64;
    assert_eq!(
        bad_own, OWN_GARBAGE,
        "the observer saw {bad_own} bad payloads on act/0"
    );
    for r in seen.iter().filter(|r| r.key == keys.act(1)) {
        decode::<Act>(&r.bytes, &expect)
            .unwrap_or_else(|e| panic!("a payload on {} that agent 1 did not send: {e}", r.key));
    }
    assert!(
        msgs.snapshot().iter().all(|r| r.bytes != GARBAGE),
        "a forged payload on the msg topic reached the observer"
    );
    assert!(
        episodes.len() > episodes_before,
        "the observer saw no episode stats after agent 0's user subscribed: the check below would prove nothing"
    );
    assert!(
        episodes_to_agent.is_empty(),
        "agent 0's credentials received {} episode-stats payloads",
        episodes_to_agent.len()
    );
    drop(insider);
}

/// `deploy/secure/make-configs.sh --router zenohd`: a router of its own in between, the
/// env server a client with its own user and rules. The router here is a router-mode
/// session of the test opened from the made `zenohd.json5`, i.e. what `zenohd -c
/// zenohd.json5` runs (zenohd is that session plus plugins this deployment does not use).
#[test]
fn through_a_separate_router_the_env_server_and_agents_keep_to_their_keys() {
    let _serial = heavy_lock();
    if !openssl_available() {
        return;
    }
    let scratch = Scratch::new("secured-zenohd");
    let run = run_id("secured-zenohd");
    let keys = Keys::new(&run).unwrap();
    let (dir, _router) = (0..3)
        .find_map(|attempt| {
            let port = free_port();
            let dir = scratch.join(format!("secure-zenohd-{attempt}"));
            let out = Command::new(deploy_dir().join("secure/make-configs.sh"))
                .args(["--agents", "2", "--transport", "tcp", "--router", "zenohd"])
                .args(["--host", "127.0.0.1", "--listen-ip", "127.0.0.1"])
                .args(["--port", &port.to_string()])
                .arg("--out")
                .arg(&dir)
                .stdin(Stdio::null())
                .output()
                .expect("running make-configs.sh");
            assert!(out.status.success(), "make-configs.sh: {out:?}");
            Bus::open(&with_config(&dir.join("zenohd.json5")))
                .ok()
                .map(|r| (dir, r))
        })
        .expect("the router session could not listen on a free port in 3 attempts");

    let mut c = command(&env_server_bin());
    c.args(["serve", "--run", &run, "--env", "closedrooms"])
        .args(["--copies", &COPIES.to_string(), "--train-steps", "4096"])
        .args(["--eval-episodes", "20", "--join-timeout-s", "60"])
        .arg("--zenoh-config")
        .arg(dir.join("env-server.json5"))
        .arg("--run-dir")
        .arg(scratch.join("env-run"));
    let mut env = Child::spawn(c, scratch.path(), "env-server");
    let observer =
        Bus::open(&with_config(&dir.join("observer.json5"))).expect("the observer's session");
    assert!(
        wait_until(START_TIMEOUT, || observer.is_alive(&keys.alive(Role::Env))
            || env.try_status().is_some()),
        "the env server did not come up behind the router\n{}",
        env.log_tail(30)
    );
    let acts = observer.record(&keys.all("act"));
    let mut agents: Vec<Child> = (0..2)
        .map(|k| {
            let mut c = command(&agent_bin());
            c.args(["--run", &run, "--id", &k.to_string()])
                .arg("--zenoh-config")
                .arg(dir.join(format!("agent-{k}.json5")))
                .arg("--run-dir")
                .arg(scratch.join(format!("agent-{k}")));
            Child::spawn(c, scratch.path(), &format!("agent-{k}"))
        })
        .collect();
    assert!(
        wait_until(RUN_TIMEOUT, || acts.len() >= 40
            || env.try_status().is_some())
            && env.try_status().is_none(),
        "the agents did not act\n{}",
        env.log_tail(30)
    );
    // Agent 0's user, and the env server's, outside their own keys.
    let agent0 = Bus::open(&with_config(&dir.join("agent-0.json5"))).expect("agent 0's user");
    let envuser = Bus::open(&with_config(&dir.join("env-server.json5"))).expect("env's user");
    for _ in 0..OWN_GARBAGE {
        put(&agent0, &keys.act(0), GARBAGE);
    }
    for _ in 0..10 {
        for key in [keys.act(1), keys.status(1), keys.obs(1), keys.control()] {
            put(&agent0, &key, GARBAGE);
        }
        // The env server's user may publish observations, never an agent's actions.
        for key in [keys.act(0), keys.act(1), keys.msg(1)] {
            put(&envuser, &key, GARBAGE);
        }
    }
    env.expect_success(RUN_TIMEOUT);
    for a in &mut agents {
        a.expect_success(START_TIMEOUT);
    }
    let report = read_json(&scratch.join("env-run/env-stats.json"));
    eprintln!("[e2e] env counters: {}", report["counters"]);
    assert_eq!(json_u64(&report, "/eval/episodes"), 20);
    assert_eq!(
        json_u64(&report, "/counters/malformed"),
        OWN_GARBAGE,
        "bad payloads counted by the env server (only agent 0's {OWN_GARBAGE} on its own key may arrive)"
    );
    for k in 0..2 {
        let m = scratch.join(format!("agent-{k}/metrics.csv"));
        assert_eq!(last_metric(&m, "net/malformed"), 0.0, "agent {k}");
    }
    drop((agent0, envuser, observer));
}
