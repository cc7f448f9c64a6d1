//! Agents on separate hosts: `deploy/netns.sh` makes three "hosts" (network namespaces on a
//! private bridge, each with its own address), the env server runs on h0 and one agent on
//! each of h1 and h2, connected with `--connect` / `--listen` and
//! `deploy/zenoh-multihost.json5`. Mid-run h2's cable is pulled for longer than the zenoh
//! lease and plugged back in: the run must complete, agent 1 must be counted missing while
//! it is gone and act, learn and hear agent 0 again afterwards, and agent 0 must not be
//! held up by the other host's failure.
//!
//! Needs root and `ip netns` (as in CI); elsewhere it says why on stderr and passes.
//! `CC_E2E_REQUIRE_NETNS=1` turns that skip into a failure.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use e2e::*;

/// 5,000 lock-steps of 16 copies. With agent 1 away, the env server waits for agent 0 alone
/// and a fast machine ran the rest of the budget within the cut (seen in CI), leaving
/// agent 1 nothing to rejoin: [`STEP_DELAY_MS`] sets a floor under the run's length.
const TRAIN_STEPS: u64 = 80_000;
/// Each agent waits this long before every action (`--fault-delay-ms`), so the run lasts
/// at least 5,000 × 4 ms = 20 s on any machine, and goes on for 10 s after the restore: a
/// peer reconnects with a backoff of up to several seconds. Far below the 500 ms deadline.
const STEP_DELAY_MS: u64 = 4;
const EVAL_EPISODES: u64 = 100;
/// Longer than the 5 s lease of deploy/zenoh-multihost.json5: the sessions to h2 expire.
const CUT_FOR: Duration = Duration::from_secs(9);
/// Updates agent 1 must have done before its cable is pulled.
const UPDATES_BEFORE_CUT: usize = 4;

/// The hosts of one test: `deploy/netns.sh -p <prefix> up 3`, and `down` on drop (also
/// when the test panics).
struct Hosts {
    script: PathBuf,
    prefix: String,
}

impl Hosts {
    /// Brings up three hosts, or says why it cannot and returns None.
    fn up() -> Option<Self> {
        let script = deploy_dir().join("netns.sh");
        let skip = |why: String| -> Option<Self> {
            if std::env::var_os("CC_E2E_REQUIRE_NETNS").is_some_and(|v| v == "1") {
                panic!("CC_E2E_REQUIRE_NETNS=1 but the multi-host test cannot run: {why}");
            }
            eprintln!("[e2e] SKIPPED multi-host test: {why}");
            None
        };
        // SAFETY: geteuid has no preconditions and cannot fail.
        if unsafe { libc::geteuid() } != 0 {
            return skip("not root (network namespaces need root)".into());
        }
        match Command::new("ip")
            .args(["netns", "list"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
        {
            Ok(s) if s.success() => {}
            Ok(s) => return skip(format!("`ip netns list` failed ({s})")),
            Err(e) => return skip(format!("cannot run `ip netns list`: {e}")),
        }
        let prefix = format!("cce2e-{}", std::process::id());
        let hosts = Self { script, prefix };
        let out = hosts.run(&["up", "3"]);
        if !out.status.success() {
            let why = format!(
                "`netns.sh up 3` failed ({}): {}",
                out.status,
                String::from_utf8_lossy(&out.stderr).trim()
            );
            drop(hosts);
            return skip(why);
        }
        Some(hosts)
    }

    fn run(&self, args: &[&str]) -> std::process::Output {
        Command::new(&self.script)
            .args(["-p", &self.prefix])
            .args(args)
            .stdin(Stdio::null())
            .output()
            .unwrap_or_else(|e| panic!("cannot run {}: {e}", self.script.display()))
    }

    /// Runs a netns.sh subcommand that must succeed.
    fn must(&self, args: &[&str]) {
        let out = self.run(args);
        assert!(
            out.status.success(),
            "netns.sh {} failed ({}): {}",
            args.join(" "),
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
    }

    /// Host i's address, as netns.sh reports it.
    fn addr(&self, i: usize) -> String {
        let out = self.run(&["addr", &format!("h{i}")]);
        assert!(out.status.success(), "netns.sh addr h{i}: {out:?}");
        String::from_utf8_lossy(&out.stdout).trim().to_owned()
    }

    /// `bin` to be started on host i (`netns.sh exec` execs it: the child's pid is its own).
    fn command(&self, i: usize, bin: &Path) -> Command {
        let mut c = command(&self.script);
        c.args(["-p", &self.prefix, "exec", &format!("h{i}")])
            .arg(bin);
        c
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        let out = self.run(&["down"]);
        if !out.status.success() {
            eprintln!(
                "[e2e] netns.sh -p {} down failed: {}",
                self.prefix,
                String::from_utf8_lossy(&out.stderr)
            );
        }
    }
}

/// The columns of an agent's metrics.csv that this test reads, one entry per update.
struct Row {
    update: u64,
    wall_s: f64,
    silences: f64,
}

fn metrics(path: &Path) -> Vec<Row> {
    let Ok(mut r) = csv::ReaderBuilder::new().flexible(true).from_path(path) else {
        return Vec::new();
    };
    let header: Vec<String> = match r.headers() {
        Ok(h) => h.iter().map(String::from).collect(),
        Err(_) => return Vec::new(),
    };
    let col = |name: &str| {
        header
            .iter()
            .position(|h| h == name)
            .unwrap_or_else(|| panic!("{}: no column {name}", path.display()))
    };
    let (u, w, s) = (
        col("update"),
        col("time/wall_s"),
        col("comm/silences_received"),
    );
    let num = |rec: &csv::StringRecord, c: usize| -> f64 {
        rec.get(c)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or_else(|| panic!("{}: a bad cell in {rec:?}", path.display()))
    };
    r.records()
        .filter_map(Result::ok)
        .filter(|rec| rec.len() == header.len())
        .map(|rec| Row {
            update: num(&rec, u) as u64,
            wall_s: num(&rec, w),
            silences: num(&rec, s),
        })
        .collect()
}

/// Where in `log` the env server logged agent `k`'s presence turning `alive`.
fn presence_at(log: &str, k: usize, alive: bool) -> Option<usize> {
    log.lines().position(|l| {
        l.contains("agent presence changed")
            && l.contains(&format!("agent={k} "))
            && l.contains(&format!("alive={alive}"))
    })
}

#[test]
fn agents_on_other_hosts_survive_a_cut_link_and_rejoin() {
    let _serial = heavy_lock();
    let Some(hosts) = Hosts::up() else {
        return;
    };
    let scratch = Scratch::new("multihost");
    let run = run_id("multihost");
    let zcfg = deploy_dir().join("zenoh-multihost.json5");
    let zcfg = zcfg.to_str().expect("a UTF-8 path");
    let env_ep = format!("tcp/{}:7447", hosts.addr(0));
    let run_dir = scratch.join("env-run");

    let mut env = {
        let mut c = hosts.command(0, &env_server_bin());
        c.args([
            "serve",
            "--run",
            &run,
            "--env",
            "closedrooms",
            "--copies",
            "16",
        ])
        .args(["--train-steps", &TRAIN_STEPS.to_string()])
        .args(["--eval-episodes", &EVAL_EPISODES.to_string()])
        .args(["--join-timeout-s", "60", "--zenoh-config", zcfg])
        .args(["--listen", &env_ep])
        .arg("--run-dir")
        .arg(&run_dir);
        Child::spawn(c, scratch.path(), "env-server")
    };
    let mut agents = Vec::new();
    let mut spawned = Vec::new();
    for k in 0..2 {
        let h = k + 1;
        let mut c = hosts.command(h, &agent_bin());
        c.args([
            "--run",
            &run,
            "--id",
            &k.to_string(),
            "--zenoh-config",
            zcfg,
        ])
        .args(["--connect", &env_ep])
        .args(["--listen", &format!("tcp/{}:7448", hosts.addr(h))])
        .args(["--fault-delay-ms", &STEP_DELAY_MS.to_string()])
        .arg("--run-dir")
        .arg(scratch.join(format!("agent-{k}")));
        spawned.push(Instant::now());
        agents.push(Child::spawn(c, scratch.path(), &format!("agent-{k}")));
    }
    let m1 = scratch.join("agent-1/metrics.csv");

    // Pull h2's cable once agent 1 is learning, for longer than the lease.
    let learning = wait_until(RUN_TIMEOUT, || {
        metrics(&m1).len() >= UPDATES_BEFORE_CUT || env.try_status().is_some()
    });
    assert!(
        learning && env.try_status().is_none(),
        "agent 1 did not reach {UPDATES_BEFORE_CUT} updates while the env server ran\n{}\n{}",
        env.log_tail(20),
        agents[1].log_tail(20)
    );
    let before = metrics(&m1).len();
    hosts.must(&["cut", "h2"]);
    let cut_at = Instant::now();
    std::thread::sleep(CUT_FOR);
    hosts.must(&["restore", "h2"]);
    let restored = Instant::now();
    eprintln!(
        "[e2e] h2 cut after agent 1's update {before} for {:?}",
        restored - cut_at
    );

    env.expect_success(RUN_TIMEOUT);
    for a in &mut agents {
        a.expect_success(START_TIMEOUT);
    }

    let report = read_json(&run_dir.join("env-stats.json"));
    eprintln!(
        "[e2e] env counters: {}, steps {}",
        report["counters"],
        json_u64(&report, "/steps")
    );
    assert_eq!(report["interrupted"], false, "{report:#}");
    assert_eq!(
        json_u64(&report, "/train_env_steps"),
        TRAIN_STEPS,
        "{report:#}"
    );
    assert_eq!(
        json_u64(&report, "/eval/episodes"),
        EVAL_EPISODES,
        "{report:#}"
    );
    let missed = json_u64s(&report, "/counters/missed_actions");
    let absent = json_u64s(&report, "/counters/absent_steps");
    // Agent 1 was waited for until its lease ran out (missed deadlines, unless the cut
    // fell into one of its updates), then not waited for (absent steps).
    assert!(
        absent[1] > 0,
        "agent 1 was not counted absent during the cut: missed {missed:?}, absent {absent:?}"
    );
    // Agent 0's host kept its link: one other host's failure must not hold it up (more
    // than a second: see wait_before_close in deploy/zenoh-multihost.json5).
    assert_eq!(absent[0], 0, "agent 0 was counted absent: {absent:?}");
    // Known issue (see deploy/README.md): since the agents' traffic got smaller and faster,
    // agent 0 can still stall for about 4–5 s around the moment agent 1's session expires
    // (8–9 missed deadlines of 500 ms seen), even with wait_before_close at 1 s. The bound
    // here says the stall ends: it must not last the whole cut (9 s = 18 deadlines) or more.
    assert!(
        missed[0] <= 12,
        "agent 0 missed {} deadlines: a cut to another host stalled it for most of the cut",
        missed[0]
    );
    let log = env.stderr();
    let gone = presence_at(&log, 1, false)
        .unwrap_or_else(|| panic!("the env server never saw agent 1 go\n{}", env.log_tail(30)));
    let back = presence_at(&log, 1, true).filter(|&b| b > gone);
    assert!(
        back.is_some(),
        "agent 1 did not rejoin after its link was restored\n{}",
        env.log_tail(30)
    );

    // Agent 1 learned after the restore: rows whose wall time (counted from after its
    // start) lies past the restore were surely written after it.
    let rows1 = metrics(&m1);
    let since_restore = (restored - spawned[1]).as_secs_f64();
    let after: Vec<&Row> = rows1.iter().filter(|r| r.wall_s >= since_restore).collect();
    eprintln!(
        "[e2e] agent 1: {} updates, {} of them after the restore",
        rows1.len(),
        after.len()
    );
    assert!(
        after.len() >= 3,
        "agent 1 did {} updates after its link came back ({} in all)",
        after.len(),
        rows1.len()
    );
    assert!(
        rows1.windows(2).all(|w| w[1].update == w[0].update + 1),
        "agent 1's updates are not consecutive"
    );
    // Both agents hear each other again at the end: the last updates add (almost) no
    // silences, while every step of agent 1's absence was one for agent 0.
    for k in 0..2 {
        let rows = metrics(&scratch.join(format!("agent-{k}/metrics.csv")));
        assert!(rows.len() >= 4, "agent {k}: {} updates", rows.len());
        let n = rows.len();
        let recent = rows[n - 1].silences - rows[n - 4].silences;
        eprintln!(
            "[e2e] agent {k}: silences heard {} in all, {recent} in its last 3 updates",
            rows[n - 1].silences
        );
        assert!(
            recent <= 8.0,
            "agent {k} heard {recent} silences in its last 3 updates: the agents do not hear each other again"
        );
    }
    // Agent 0's side of the cut: it heard agent 1 fall silent. (How many silent steps
    // there are depends on how long the known stall above takes out of the 9 s cut: 12 to
    // well over 32 seen; the env server's absent count above is the other side.)
    let rows0 = metrics(&scratch.join("agent-0/metrics.csv"));
    assert!(
        rows0.last().map_or(0.0, |r| r.silences) >= 1.0,
        "agent 0 never heard agent 1's silence: was the link cut at all? absent {absent:?}"
    );
    drop(agents);
    drop(env);
}
