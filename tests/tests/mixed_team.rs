//! A mixed team: one Rust agent and one Python agent (`python/clustercomm/agent.py`, a
//! random policy that sends index 0) train and evaluate on ClosedRooms with ClusterComm,
//! each its own process, talking only over zenoh. And PettingZoo's own API test on the
//! Python `ParallelEnv` that plays every seat of a real env server
//! (`python/tests/test_parallel_env.py`).
//!
//! Needs the Python of a venv with `eclipse-zenoh` in `CLUSTERCOMM_PYCLIENT_PYTHON`, which
//! `./run.sh test` installs and sets (`scripts/env.sh`, `ensure_pyclient`); without it the
//! test says so on stderr and passes (`CC_E2E_REQUIRE_PYCLIENT=1`, as in CI, makes that a
//! failure).

use std::path::Path;

use e2e::*;

#[test]
fn a_rust_agent_and_a_python_agent_play_closedrooms_to_the_end() {
    let Some(python) = pyclient_python("mixed-team test") else {
        return;
    };
    let _heavy = heavy_lock();
    let scratch = Scratch::new("mixed-team");
    let run = run_id("mixed");
    let run_dir = scratch.join("env");
    let run_dir_s = run_dir.display().to_string();
    let mut env = start_env_server(
        scratch.path(),
        "env",
        &run,
        &[
            "--env",
            "closedrooms",
            "--copies",
            "8",
            "--train-steps",
            "8192",
            "--eval-episodes",
            "40",
            "--comm",
            "cluster",
            "--k",
            "8",
            "--run-dir",
            &run_dir_s,
        ],
    );
    let mut rust = {
        let mut cmd = command(&agent_bin());
        cmd.args(["--run", &run, "--id", "0", "--comm", "cluster", "--k", "8"])
            .arg("--run-dir")
            .arg(scratch.join("agent-0"))
            .args(["--connect", &env.endpoint]);
        Child::spawn(cmd, scratch.path(), "agent-0")
    };
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut py = {
        let mut cmd = command(Path::new(&python));
        cmd.env("PYTHONPATH", root.join("python"))
            .args(["-m", "clustercomm.agent", "--run", &run, "--id", "1"])
            .args(["--connect", &env.endpoint, "--seed", "3"]);
        Child::spawn(cmd, scratch.path(), "agent-1-python")
    };
    env.child.expect_success(RUN_TIMEOUT);
    rust.expect_success(START_TIMEOUT);
    py.expect_success(START_TIMEOUT);

    let stats = read_json(&run_dir.join("env-stats.json"));
    let steps = stats["steps"].as_u64().expect("lock-steps");
    assert_eq!(stats["eval"]["episodes"], 40, "{stats}");
    assert_eq!(stats["interrupted"], false);
    let missed = json_u64s(&stats, "/counters/missed_actions");
    // Lock-step deadlines are generous: on a loaded machine a few may still pass.
    assert!(
        missed[1] * 20 <= steps,
        "the Python agent missed {missed:?} of {steps}"
    );
    let out: serde_json::Value =
        serde_json::from_str(py.stdout().trim()).expect("the Python agent prints its steps");
    let acted = out["steps"].as_u64().expect("steps");
    // Every observation of the run, give or take the closing one after the last step.
    assert!(
        acted.abs_diff(steps) <= 1 + missed[1],
        "{out} of {steps} lock-steps"
    );
    assert!(out["eval_steps"].as_u64().unwrap_or(0) > 0, "{out}");
    // The Rust agent heard the Python agent's indices: few silences.
    let c = read_json(&scratch.join("agent-0").join("counters.json"));
    let heard = c["train"]["silences_received"].as_u64().expect("silences");
    let rust_steps = c["train"]["steps"].as_u64().expect("steps");
    assert!(
        heard * 20 <= rust_steps,
        "{heard} silences in {rust_steps} steps"
    );
    assert!(
        scratch.join("agent-0").join("metrics.csv").is_file(),
        "the Rust agent trained"
    );
}

#[test]
fn pettingzoo_s_api_test_passes_on_the_env_server_over_the_bus() {
    let Some(python) = pyclient_python("mixed-team test") else {
        return;
    };
    let _heavy = heavy_lock();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let out = std::process::Command::new(&python)
        .arg(root.join("python/tests/test_parallel_env.py"))
        .env("CLUSTERCOMM_ENV_SERVER", env_server_bin())
        .output()
        .expect("run python/tests/test_parallel_env.py");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "python/tests/test_parallel_env.py failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for env in ["closedrooms", "lbf"] {
        assert!(
            stdout.contains(&format!(
                "{env}: parallel_api_test passed, seeded replay equal"
            )),
            "{stdout}"
        );
    }
}
