//! The real binaries together: `env-server serve` and two `agent` processes on ClosedRooms,
//! talking only over zenoh; a test session listens on the agents' topics.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use e2e::*;
use protocol::{decode, encode, Act, Expect, Keys, Latent, Msg, TrainStats, SILENCE};

const COPIES: usize = 16;
const K: usize = 8;
const HIDDEN: usize = 32;

fn serve(
    scratch: &Scratch,
    name: &str,
    run: &str,
    train_steps: u64,
    eval_episodes: u64,
) -> EnvServer {
    serve_with(scratch, name, run, train_steps, eval_episodes, &[])
}

/// [`serve`] with extra env-server flags.
fn serve_with(
    scratch: &Scratch,
    name: &str,
    run: &str,
    train_steps: u64,
    eval_episodes: u64,
    extra: &[&str],
) -> EnvServer {
    let run_dir = scratch.join(format!("{name}-run"));
    let mut args = vec![
        "--env".to_string(),
        "closedrooms".into(),
        "--copies".into(),
        COPIES.to_string(),
        "--train-steps".into(),
        train_steps.to_string(),
        "--eval-episodes".into(),
        eval_episodes.to_string(),
        "--run-dir".into(),
        run_dir.display().to_string(),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    start_env_server(scratch.path(), name, run, &args)
}

fn agent_dir(scratch: &Scratch, k: usize) -> PathBuf {
    scratch.join(format!("agent-{k}"))
}

/// Starts agents 0 and 1 of `run` with `--comm <comm>` and their run folders in the
/// scratch folder.
fn agents(
    scratch: &Scratch,
    env: &EnvServer,
    run: &str,
    comm: &str,
    extra: &[&str],
    tag: &str,
) -> Vec<Child> {
    (0..2)
        .map(|k| {
            let mut cmd = command(&agent_bin());
            cmd.args(["--run", run, "--id", &k.to_string(), "--comm", comm])
                .arg("--run-dir")
                .arg(agent_dir(scratch, k))
                .args(["--connect", &env.endpoint])
                .args(extra);
            Child::spawn(cmd, scratch.path(), &format!("agent-{k}{tag}"))
        })
        .collect()
}

/// Waits for the server and then every agent to exit with 0.
fn finish(env: &mut EnvServer, agents: &mut [Child]) {
    env.child.expect_success(RUN_TIMEOUT);
    for a in agents {
        a.expect_success(START_TIMEOUT);
    }
}

/// Samples per agent id (panics on a key that names no agent of the run).
fn by_agent(keys: &Keys, items: &[Received]) -> BTreeMap<usize, Vec<Received>> {
    let mut m: BTreeMap<usize, Vec<Received>> = BTreeMap::new();
    for it in items {
        let k = keys
            .agent_of(&it.key, 2)
            .unwrap_or_else(|| panic!("a payload on {}, which names no agent of the run", it.key));
        m.entry(k).or_default().push(it.clone());
    }
    m
}

/// metrics.csv of one agent: header and rows, every row whole.
struct Metrics {
    header: Vec<String>,
    rows: Vec<Vec<String>>,
}

impl Metrics {
    fn read(path: &Path) -> Self {
        let mut r = csv::ReaderBuilder::new()
            .flexible(true)
            .from_path(path)
            .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
        let header: Vec<String> = r
            .headers()
            .expect("a header")
            .iter()
            .map(String::from)
            .collect();
        let rows: Vec<Vec<String>> = r
            .records()
            .map(|rec| {
                rec.expect("a CSV record")
                    .iter()
                    .map(String::from)
                    .collect()
            })
            .collect();
        for (i, row) in rows.iter().enumerate() {
            assert_eq!(
                row.len(),
                header.len(),
                "{} row {}: {} fields, the header has {}",
                path.display(),
                i + 1,
                row.len(),
                header.len()
            );
        }
        Self { header, rows }
    }

    fn col(&self, name: &str) -> usize {
        self.header
            .iter()
            .position(|h| h == name)
            .unwrap_or_else(|| panic!("metrics.csv has no column {name}: {:?}", self.header))
    }

    /// The values of column `name` (empty cells, i.e. NaN, as None).
    fn values(&self, name: &str) -> Vec<Option<f64>> {
        let c = self.col(name);
        self.rows
            .iter()
            .map(|r| {
                (!r[c].is_empty()).then(|| {
                    r[c].parse::<f64>()
                        .unwrap_or_else(|e| panic!("{name} = {:?} is no number: {e}", r[c]))
                })
            })
            .collect()
    }

    fn ints(&self, name: &str) -> Vec<u64> {
        self.values(name)
            .into_iter()
            .map(|v| v.unwrap_or_else(|| panic!("{name} has an empty cell")) as u64)
            .collect()
    }
}

/// Checks an agent's metrics.csv and returns it.
fn check_metrics(dir: &Path) -> Metrics {
    let m = Metrics::read(&dir.join("metrics.csv"));
    for col in [
        "global_step",
        "update",
        "losses/value_loss",
        "losses/policy_loss",
        "losses/entropy",
        "losses/approx_kl",
        "losses/clipfrac",
        "losses/explained_variance",
        "charts/SPS",
        "comm/index_churn",
    ] {
        m.col(col);
    }
    assert!(!m.rows.is_empty(), "{}: no data row", dir.display());
    let steps = m.ints("global_step");
    assert!(
        steps.windows(2).all(|w| w[0] < w[1]) && steps[0] > 0,
        "global_step: {steps:?}"
    );
    let updates = m.ints("update");
    assert!(
        updates.windows(2).all(|w| w[1] == w[0] + 1),
        "update: {updates:?}"
    );
    for name in ["losses/value_loss", "charts/SPS"] {
        for v in m.values(name) {
            assert!(v.is_some_and(f64::is_finite), "{name}: {v:?}");
        }
    }
    assert!(m.values("charts/SPS").iter().all(|v| v.unwrap() > 0.0));
    m
}

/// `checkpoints/LATEST` names a complete checkpoint; returns its state.json.
fn latest_checkpoint(dir: &Path) -> serde_json::Value {
    let ckpts = dir.join("checkpoints");
    let latest = std::fs::read_to_string(ckpts.join("LATEST"))
        .unwrap_or_else(|e| panic!("{}: no checkpoints/LATEST: {e}", dir.display()));
    let folder = ckpts.join(latest.trim());
    for f in ["tensors.safetensors", "state.json"] {
        let p = folder.join(f);
        let len = std::fs::metadata(&p).map(|m| m.len()).unwrap_or(0);
        assert!(len > 0, "{} is missing or empty", p.display());
    }
    read_json(&folder.join("state.json"))
}

#[test]
fn cluster_agents_train_write_metrics_and_checkpoints_and_resume() {
    let _serial = heavy_lock();
    let scratch = Scratch::new("cluster");
    let run = run_id("cluster");
    let keys = Keys::new(&run).unwrap();
    let mut env = serve(&scratch, "env-server", &run, 4096, 100);
    let msgs = env.bus.record(&keys.all("msg"));
    let latents = env.bus.record(&keys.all("latent"));
    let train = env.bus.record(&keys.all("stats/train"));
    let mut procs = agents(&scratch, &env, &run, "cluster", &[], "");
    finish(&mut env, &mut procs);

    let report = read_json(&scratch.join("env-server-run/env-stats.json"));
    let steps = json_u64(&report, "/steps");
    assert_eq!(json_u64(&report, "/train_env_steps"), 4096, "{report:#}");
    assert!(json_u64(&report, "/train/episodes") > 0, "{report:#}");
    assert!(
        report["eval"].is_object(),
        "env-stats.json has no eval object: {report:#}"
    );
    assert_eq!(json_u64(&report, "/eval/episodes"), 100, "{report:#}");
    assert_eq!(report["interrupted"], false);

    // The discrete topic: step and indices only, every index < K or silence.
    let expect = Expect {
        copies: Some(COPIES),
        k: Some(K),
        ..Default::default()
    };
    let per_agent = by_agent(&keys, &msgs.snapshot());
    let mut heard = BTreeSet::new();
    for k in 0..2 {
        let items = per_agent.get(&k).map_or(&[][..], Vec::as_slice);
        eprintln!(
            "[e2e] agent {k}: {} msg payloads heard in {steps} steps",
            items.len()
        );
        assert!(
            items.len() as u64 >= steps * 9 / 10,
            "the test heard {} messages from agent {k} in a run of {steps} steps",
            items.len()
        );
        let mut last = None;
        for it in items {
            let m = decode::<Msg>(&it.bytes, &expect)
                .unwrap_or_else(|e| panic!("a payload on {} does not decode: {e}", it.key));
            // Byte for byte the canonical encoding of step and indices: nothing else rides
            // on the discrete topic, and the indices are packed at ⌈log2 K⌉ bits or fewer.
            let bare = encode(&Msg {
                step: m.step,
                indices: m.indices.clone(),
            });
            assert_eq!(
                it.bytes, bare,
                "a msg payload carries more than step and indices"
            );
            assert!(
                bare.len() <= 4 + 3 + 1 + 2 + 2 + (COPIES * 3).div_ceil(8),
                "{} bytes for {COPIES} indices of K = {K}",
                bare.len()
            );
            // Bus step numbers run one past the env steps: the observation that closes
            // the last training rollout has a number of its own.
            assert!(
                m.step <= steps,
                "msg of step {} in a run of {steps} steps",
                m.step
            );
            assert!(
                last.is_none_or(|l| l < m.step),
                "agent {k}'s messages out of order"
            );
            last = Some(m.step);
            heard.extend(m.indices.iter().copied().filter(|&i| i != SILENCE));
        }
    }
    eprintln!("[e2e] cluster indices heard: {heard:?}");
    assert!(
        heard.len() >= 2,
        "the agents only ever sent the cluster indices {heard:?}"
    );
    assert!(
        latents.is_empty(),
        "{} payloads on the latent topic in cluster mode",
        latents.len()
    );

    let mut first = Vec::new();
    for k in 0..2 {
        let dir = agent_dir(&scratch, k);
        let m = check_metrics(&dir);
        assert!(
            m.values("comm/index_churn").iter().any(Option::is_some),
            "agent {k}: comm/index_churn never measured"
        );
        let state = latest_checkpoint(&dir);
        let update = json_u64(&state, "/learner/update");
        assert_eq!(
            update,
            *m.ints("update").last().unwrap(),
            "agent {k}: the last checkpoint is not of the last update"
        );
        first.push((update, m.rows.len(), *m.ints("global_step").last().unwrap()));
    }
    // Training statistics reach the bus too.
    for (k, items) in by_agent(&keys, &train.snapshot()) {
        for it in items {
            let s = decode::<TrainStats>(
                &it.bytes,
                &Expect {
                    agents: Some(2),
                    ..Default::default()
                },
            )
            .expect("TrainStats decode");
            assert_eq!(s.agent as usize, k);
            assert!(s.values.iter().any(|(n, _)| n == "losses/value_loss"));
        }
    }
    assert!(
        !train.is_empty(),
        "no TrainStats on {}",
        keys.all("stats/train")
    );
    drop(procs);
    drop(env);

    // Resume on the same agent folders in a new run.
    let run2 = run_id("resume");
    let mut env2 = serve(&scratch, "env-server-resume", &run2, 1024, 0);
    let mut procs2 = agents(&scratch, &env2, &run2, "cluster", &["--resume"], "-resume");
    finish(&mut env2, &mut procs2);
    for (k, p) in procs2.iter().enumerate() {
        assert!(
            p.stderr().contains("resumed"),
            "agent {k} did not log \"resumed\"\n{}",
            p.log_tail(20)
        );
        let dir = agent_dir(&scratch, k);
        let (update0, rows0, step0) = first[k];
        let update1 = json_u64(&latest_checkpoint(&dir), "/learner/update");
        assert!(
            update1 > update0,
            "agent {k}: update {update0} before, {update1} after resuming"
        );
        let m = check_metrics(&dir);
        assert!(
            m.rows.len() > rows0,
            "agent {k}: no metrics row after resuming"
        );
        let updates = m.ints("update");
        assert_eq!(
            updates[rows0],
            update0 + 1,
            "agent {k}: the update counter restarted"
        );
        assert!(
            m.ints("global_step")[rows0] > step0,
            "agent {k}: global_step restarted"
        );
        assert_eq!(update1, *updates.last().unwrap());
    }
}

/// `--resume` in a run that only evaluates: an agent with no checkpoint refuses instead of
/// evaluating freshly initialised weights, and says where it looked and what to do.
#[test]
fn an_evaluation_without_a_checkpoint_is_refused() {
    let scratch = Scratch::new("eval-no-ckpt");
    let run = run_id("eval-no-ckpt");
    let env = serve(&scratch, "env-server", &run, 0, 20);
    let mut procs = agents(&scratch, &env, &run, "cluster", &["--resume"], "");
    for (k, p) in procs.iter_mut().enumerate() {
        let status = p
            .wait_timeout(START_TIMEOUT)
            .unwrap_or_else(|| panic!("agent {k} evaluated without a checkpoint"));
        assert!(!status.success(), "agent {k} exited with {status}");
        let err = p.stderr();
        let dir = agent_dir(&scratch, k).join("checkpoints");
        for part in [
            "nothing to evaluate",
            &dir.display().to_string(),
            "train it first",
        ] {
            assert!(err.contains(part), "agent {k}: {part:?} missing\n{err}");
        }
    }
}

/// The env server names the run's communication mode and K; an agent whose own differ
/// refuses to join, and says which values differ and where they came from.
#[test]
fn an_agent_with_another_comm_mode_or_k_refuses_to_join() {
    let scratch = Scratch::new("mismatch");
    let run = run_id("mismatch");
    let keys = Keys::new(&run).unwrap();
    let env = serve_with(
        &scratch,
        "env-server",
        &run,
        4096,
        0,
        &["--comm", "cluster", "--k", "8"],
    );
    let info = query_run_info(&env.bus, &keys);
    assert_eq!(
        (info.comm, info.k),
        (Some(protocol::CommMode::Cluster), Some(8)),
        "{info:?}"
    );
    let refused = |flags: &[&str], name: &str| -> String {
        let mut cmd = command(&agent_bin());
        cmd.args(["--run", &run, "--id", "0"])
            .arg("--run-dir")
            .arg(agent_dir(&scratch, 0))
            .args(["--connect", &env.endpoint])
            .args(flags);
        let mut p = Child::spawn(cmd, scratch.path(), name);
        let status = p
            .wait_timeout(START_TIMEOUT)
            .unwrap_or_else(|| panic!("{name}: an agent with {flags:?} joined the run"));
        assert!(!status.success(), "{name} exited with {status}");
        p.stderr()
    };
    let err = refused(&["--comm", "latent"], "agent-latent");
    assert!(
        err.contains("its communication mode is latent (its --comm), the run's is cluster"),
        "{err}"
    );
    assert!(err.contains("start this one with --comm cluster"), "{err}");
    let err = refused(&["--k", "4"], "agent-k4");
    assert!(
        err.contains("its codebook size K is 4 (its --k), the run's is 8"),
        "{err}"
    );
    assert!(!err.contains("communication mode"), "{err}");
}

#[test]
fn no_comm_publishes_nothing_on_the_message_topics() {
    let _serial = heavy_lock();
    let scratch = Scratch::new("nocomm");
    let run = run_id("nocomm");
    let keys = Keys::new(&run).unwrap();
    let mut env = serve(&scratch, "env-server", &run, 2048, 0);
    let msgs = env.bus.record(&keys.all("msg"));
    let latents = env.bus.record(&keys.all("latent"));
    let acts = env.bus.record(&keys.all("act"));
    let mut procs = agents(&scratch, &env, &run, "none", &[], "");
    finish(&mut env, &mut procs);
    assert_heard_actions(&keys, &acts);
    assert!(
        msgs.is_empty(),
        "{} payloads on the msg topic with --comm none",
        msgs.len()
    );
    assert!(
        latents.is_empty(),
        "{} payloads on the latent topic with --comm none",
        latents.len()
    );
    for k in 0..2 {
        let m = check_metrics(&agent_dir(&scratch, k));
        assert_eq!(
            m.ints("comm/msgs_sent").last(),
            Some(&0),
            "agent {k} counts sent messages"
        );
    }
}

#[test]
fn latent_comm_uses_the_latent_topic_only() {
    let _serial = heavy_lock();
    let scratch = Scratch::new("latent");
    let run = run_id("latent");
    let keys = Keys::new(&run).unwrap();
    let mut env = serve(&scratch, "env-server", &run, 2048, 0);
    let msgs = env.bus.record(&keys.all("msg"));
    let latents = env.bus.record(&keys.all("latent"));
    let acts = env.bus.record(&keys.all("act"));
    let mut procs = agents(&scratch, &env, &run, "latent", &[], "");
    finish(&mut env, &mut procs);
    assert_heard_actions(&keys, &acts);
    assert!(
        msgs.is_empty(),
        "{} payloads on the msg topic with --comm latent",
        msgs.len()
    );
    let steps = json_u64(
        &read_json(&scratch.join("env-server-run/env-stats.json")),
        "/steps",
    );
    let expect = Expect {
        copies: Some(COPIES),
        latent_dim: Some(HIDDEN),
        ..Default::default()
    };
    let per_agent = by_agent(&keys, &latents.snapshot());
    for k in 0..2 {
        let items = per_agent.get(&k).map_or(&[][..], Vec::as_slice);
        eprintln!(
            "[e2e] agent {k}: {} latent payloads heard in {steps} steps",
            items.len()
        );
        assert!(
            items.len() as u64 >= steps * 9 / 10,
            "the test heard {} latent payloads from agent {k} in {steps} steps",
            items.len()
        );
        for it in items {
            let l = decode::<Latent>(&it.bytes, &expect)
                .unwrap_or_else(|e| panic!("a payload on {} does not decode: {e}", it.key));
            assert_eq!(l.dim as usize, HIDDEN);
            assert_eq!(l.values.len(), COPIES * HIDDEN);
            let bare = encode(&Latent {
                step: l.step,
                dim: HIDDEN as u16,
                values: vec![0.0; COPIES * HIDDEN],
            });
            assert_eq!(
                it.bytes.len(),
                bare.len(),
                "a latent payload carries extra fields"
            );
        }
    }
}

/// The test session hears the agents directly (zenoh peers do not relay for each other),
/// so an empty message topic means the agents sent nothing, not that the test is deaf.
fn assert_heard_actions(keys: &Keys, acts: &Recorder) {
    let expect = Expect {
        copies: Some(COPIES),
        actions: Some(5),
        ..Default::default()
    };
    let per_agent = by_agent(keys, &acts.snapshot());
    for k in 0..2 {
        let items = per_agent.get(&k).map_or(&[][..], Vec::as_slice);
        eprintln!("[e2e] agent {k}: {} act payloads heard", items.len());
        assert!(
            !items.is_empty(),
            "the test heard no action of agent {k}: is it linked to the agents?"
        );
        for it in items {
            decode::<Act>(&it.bytes, &expect).unwrap_or_else(|e| panic!("{}: {e}", it.key));
        }
    }
}

#[test]
fn agent_command_line() {
    let _serial = heavy_lock();
    let scratch = Scratch::new("agentcli");
    let bin = agent_bin();
    let help = run_cli(&bin, &["--help"], scratch.path(), "help");
    assert!(help.status.success(), "{help:?}");
    for flag in [
        "--run",
        "--id",
        "--comm",
        "--resume",
        "--run-dir",
        "--connect",
        "--listen",
    ] {
        assert!(
            help.stdout.contains(flag),
            "`agent --help` lacks {flag}:\n{}",
            help.stdout
        );
    }
    let bad = run_cli(
        &bin,
        &["--id", "0", "--comm", "bogus"],
        scratch.path(),
        "bad-comm",
    );
    assert!(!bad.status.success());
    assert!(
        bad.stderr.contains("cluster"),
        "the error should list the modes:\n{}",
        bad.stderr
    );

    // Nobody serves the run: a clear error after the join timeout, not a hang.
    let nobody = loopback(free_port());
    let dir = scratch.join("lonely");
    let out = run_cli(
        &bin,
        &[
            "--run",
            &run_id("lonely"),
            "--id",
            "0",
            "--join-timeout-s",
            "1",
            "--connect",
            &nobody,
            "--run-dir",
            dir.to_str().unwrap(),
        ],
        scratch.path(),
        "no-server",
    );
    assert!(!out.status.success(), "{out:?}");
    assert!(
        out.stderr.contains("no env server answered"),
        "{}",
        out.stderr
    );

    // An id the run does not have.
    let run = run_id("badid");
    let env = serve(&scratch, "env-server", &run, 1024, 0);
    let dir = scratch.join("agent-5");
    let out = run_cli(
        &bin,
        &[
            "--run",
            &run,
            "--id",
            "5",
            "--connect",
            &env.endpoint,
            "--run-dir",
            dir.to_str().unwrap(),
        ],
        scratch.path(),
        "bad-id",
    );
    assert!(!out.status.success(), "{out:?}");
    assert!(
        out.stderr.contains("--id 5") && out.stderr.contains("2 agents"),
        "{}",
        out.stderr
    );
}

/// Regression: the observation after the last training step used to be missing, so the
/// last rollout of every budget was never learned from (one rollout: zero updates).
#[test]
fn every_full_rollout_of_the_budget_is_learned_from() {
    let _serial = heavy_lock();
    let scratch = Scratch::new("lastrollout");
    let run = run_id("lastrollout");
    // ClosedRooms rollouts are 32 steps × 16 copies = 512 env steps: exactly 3 rollouts,
    // with and without an evaluation afterwards.
    for (tag, eval) in [("", 0u64), ("-eval", 20)] {
        let run = format!("{run}{tag}");
        let mut env = serve(&scratch, &format!("env-server{tag}"), &run, 3 * 512, eval);
        let mut procs = agents(
            &scratch,
            &env,
            &run,
            "cluster",
            &["--checkpoint-every", "1"],
            tag,
        );
        finish(&mut env, &mut procs);
        for k in 0..2 {
            let dir = agent_dir(&scratch, k);
            let m = check_metrics(&dir);
            assert_eq!(m.ints("update").last(), Some(&3), "agent {k}{tag}: updates");
            let st = latest_checkpoint(&dir);
            assert_eq!(
                json_u64(&st, "/learner/update"),
                3,
                "agent {k}{tag}: checkpoint"
            );
            std::fs::remove_dir_all(&dir).unwrap();
        }
    }
}

/// An env server that vanishes for good (killed, or its host lost) does not keep its agents
/// waiting forever: after `--env-gone-timeout-s` they save a checkpoint and leave with 0.
#[test]
fn agents_leave_with_a_checkpoint_when_the_env_server_stays_gone() {
    let _serial = heavy_lock();
    let scratch = Scratch::new("env-gone");
    let run = run_id("env-gone");
    let mut env = serve(&scratch, "env-server", &run, 50_000_000, 0);
    let mut procs = agents(
        &scratch,
        &env,
        &run,
        "cluster",
        &["--env-gone-timeout-s", "2", "--checkpoint-every", "1000"],
        "",
    );
    let learned = wait_until(RUN_TIMEOUT, || {
        (0..2).all(|k| {
            MetricsCsv::read(&agent_dir(&scratch, k).join("metrics.csv"))
                .is_ok_and(|m| !m.rows.is_empty())
        })
    });
    assert!(
        learned,
        "the agents did not update\n{}",
        env.child.log_tail(20)
    );
    env.child.kill();
    let killed = std::time::Instant::now();
    for (k, p) in procs.iter_mut().enumerate() {
        p.expect_success(START_TIMEOUT);
        let err = p.stderr();
        assert!(
            err.contains("out of sight for 2 s"),
            "agent {k} did not say why it left\n{err}"
        );
        // The final checkpoint: written on leaving (--checkpoint-every is far away).
        let dir = agent_dir(&scratch, k);
        let update = json_u64(&latest_checkpoint(&dir), "/learner/update");
        let rows = MetricsCsv::read(&dir.join("metrics.csv")).map_or(0, |m| m.rows.len());
        assert!(
            update >= 1 && update as usize == rows,
            "agent {k}: checkpoint at update {update}, {rows} metrics rows"
        );
    }
    // Within the timeout plus the lease and some slack, not the default 600 s.
    assert!(
        killed.elapsed() < std::time::Duration::from_secs(60),
        "the agents took {:?} to leave",
        killed.elapsed()
    );
}
