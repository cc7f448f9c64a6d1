//! The PettingZoo host (`python -m clustercomm.host`) in the env server's place, started
//! by `launcher up --env pettingzoo:MODULE:FACTORY`: Rust agents learn a Python
//! environment that needs a message (the README's example, `python/examples/whisper.py`),
//! an environment that raises mid-run stops the run with its traceback in the log and the
//! agents' checkpoints kept, and the host's own checks (`python/tests/test_host.py`).
//!
//! Needs `CLUSTERCOMM_PYCLIENT_PYTHON` (a venv with eclipse-zenoh and PettingZoo, which
//! `./run.sh test` installs and sets); without it each test says so and passes.

use std::path::Path;
use std::process::Command;

use e2e::*;

/// `launcher up` of a PettingZoo env in `scratch`, the examples and the test fixtures on
/// the host's path.
fn launch(python: &str, scratch: &Scratch, name: &str, args: &[&str]) -> Child {
    let root = repo_root();
    let path = std::env::join_paths([root.join("python/examples"), root.join("python/tests")])
        .expect("paths join");
    let mut cmd = command(&binary("launcher", "CC_LAUNCHER_BIN"));
    cmd.arg("up")
        .args(args)
        .arg("--run-dir")
        .arg(scratch.join(name))
        .env("CLUSTERCOMM_HOST_PYTHON", python)
        .env("PYTHONPATH", path)
        .env("RUST_BACKTRACE", "0");
    Child::spawn(cmd, scratch.path(), name)
}

fn eval_success(run: &Path) -> f64 {
    let s = read_json(&run.join("summary.json"));
    s["eval"]["success_rate"]
        .as_f64()
        .unwrap_or_else(|| panic!("no eval success rate in {s}"))
}

#[test]
fn rust_agents_learn_to_whisper_through_the_python_host_and_only_with_messages() {
    let Some(python) = pyclient_python("PettingZoo host test") else {
        return;
    };
    let _heavy = heavy_lock();
    let scratch = Scratch::new("pz-whisper");
    let mut success = Vec::new();
    for comm in ["cluster", "none"] {
        let mut l = launch(
            &python,
            &scratch,
            comm,
            &[
                "--env",
                "pettingzoo:whisper:Whisper",
                "--success-key",
                "success",
                "--comm",
                comm,
                "--steps",
                "100000",
                "--copies",
                "16",
                "--eval-episodes",
                "300",
                "--quiet",
            ],
        );
        l.expect_success(RUN_TIMEOUT);
        success.push(eval_success(&scratch.join(comm)));
    }
    // The listener answers one step after the speaker saw the secret: only the
    // speaker's cluster index can carry it (NoComm guesses: 0.5).
    assert!(success[0] >= 0.95, "ClusterComm {success:?}");
    assert!(success[1] <= 0.6, "NoComm {success:?}");

    // The run folder is an env-server run's: episodes, the report, TensorBoard scalars,
    // and each agent's space as the host announced it (a speaker and a listener differ).
    let run = scratch.join("cluster");
    let csv = std::fs::read_to_string(run.join("episodes.csv")).expect("episodes.csv");
    assert!(
        csv.starts_with("step,phase,copy,success,steps,mean_return,return_0,return_1\n"),
        "{}",
        &csv[..80.min(csv.len())]
    );
    assert_eq!(csv.lines().filter(|l| l.contains(",eval,")).count(), 300);
    let stats = read_json(&run.join("env-stats.json"));
    assert_eq!(stats["train_env_steps"], 100_000, "{stats}");
    assert_eq!(stats["counters"]["malformed"], 0, "{stats}");
    assert!(std::fs::read_dir(&run)
        .expect("run folder")
        .flatten()
        .any(|e| e
            .file_name()
            .to_string_lossy()
            .starts_with("events.out.tfevents")));
    let spaces: Vec<(u64, u64)> = (0..2)
        .map(|k| {
            let c = read_json(&run.join(format!("agent-{k}/agent-config.json")));
            (
                c["info"]["obs_dim"].as_u64().expect("obs_dim"),
                c["info"]["actions"].as_u64().expect("actions"),
            )
        })
        .collect();
    assert_eq!(spaces, [(2, 1), (1, 2)]);

    // `launcher eval` of the trained team starts the host again, evaluation only.
    let root = repo_root();
    let mut cmd = command(&binary("launcher", "CC_LAUNCHER_BIN"));
    cmd.arg("eval")
        .arg(&run)
        .args(["--episodes", "100", "--json"])
        .env("CLUSTERCOMM_HOST_PYTHON", &python)
        .env("PYTHONPATH", root.join("python/examples"));
    let mut eval = Child::spawn(cmd, scratch.path(), "eval");
    eval.expect_success(RUN_TIMEOUT);
    let e: serde_json::Value = serde_json::from_str(eval.stdout().lines().last().unwrap_or(""))
        .unwrap_or_else(|err| panic!("eval --json: {err}: {}", eval.stdout()));
    assert!(e["success_rate"].as_f64().unwrap_or(0.0) >= 0.95, "{e}");
}

#[test]
fn an_environment_that_raises_stops_the_run_with_its_traceback_and_keeps_checkpoints() {
    let Some(python) = pyclient_python("PettingZoo host test") else {
        return;
    };
    let _heavy = heavy_lock();
    let scratch = Scratch::new("pz-raises");
    let mut l = launch(
        &python,
        &scratch,
        "run",
        &[
            "--env",
            "pettingzoo:bad_envs:raises",
            "--env-kwargs",
            "{\"at\": 2500}",
            "--comm",
            "cluster",
            "--steps",
            "100000",
            "--copies",
            "4",
            "--agent-arg=--num-steps=32",
            "--quiet",
        ],
    );
    let status = l.wait_timeout(RUN_TIMEOUT).expect("the launcher ends");
    assert!(!status.success(), "the run must fail");
    let err = l.stderr();
    assert!(
        err.contains("fixture failure at step 2500"),
        "the launcher shows the env's error: {err}"
    );
    let log = std::fs::read_to_string(scratch.join("run/logs/env-server.log")).expect("host log");
    assert!(
        log.contains("Traceback") && log.contains("RuntimeError: fixture failure"),
        "{log}"
    );
    for k in 0..2 {
        let ckpts = scratch.join(format!("run/agent-{k}/checkpoints"));
        let n = std::fs::read_dir(&ckpts)
            .map(|d| d.count())
            .unwrap_or_default();
        assert!(n > 0, "agent {k} kept no checkpoint in {}", ckpts.display());
    }
}

#[test]
fn the_host_refuses_what_the_learners_cannot_take_with_a_clear_error() {
    let Some(python) = pyclient_python("PettingZoo host test") else {
        return;
    };
    let root = repo_root();
    let out = Command::new(&python)
        .args(["-m", "unittest", "-v", "tests.test_host"])
        .current_dir(root.join("python"))
        .output()
        .expect("run python");
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "python/tests/test_host.py:\n{log}");
    assert!(
        log.contains("test_continuous_actions_are_refused") && log.trim_end().ends_with("OK"),
        "{log}"
    );
    // And through the launcher, before anything starts.
    let scratch = Scratch::new("pz-refused");
    let mut l = launch(
        &python,
        &scratch,
        "run",
        &["--env", "pettingzoo:bad_envs:Continuous", "--quiet"],
    );
    let status = l.wait_timeout(CLI_TIMEOUT).expect("the launcher ends");
    assert!(!status.success());
    assert!(l.stderr().contains("not Discrete"), "{}", l.stderr());
    assert!(
        !scratch.join("run").exists(),
        "a refused run leaves no folder"
    );
}

#[test]
fn the_readme_example_is_the_file_this_suite_runs() {
    let root = repo_root();
    let readme = std::fs::read_to_string(root.join("README.md")).expect("README.md");
    let file = std::fs::read_to_string(root.join("python/examples/whisper.py")).expect("example");
    let block = readme
        .split("## Your own environment")
        .nth(1)
        .and_then(|section| section.split("```python\n").nth(1))
        .and_then(|b| b.split("```").next())
        .expect("README.md's \"Your own environment\" has a python block");
    assert_eq!(
        block, file,
        "README's example differs from python/examples/whisper.py"
    );
    assert!(
        file.lines().count() <= 30,
        "the example is at most 30 lines"
    );
}
