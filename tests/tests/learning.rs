//! The real system learns: separate agent processes on the bus, trained and evaluated by
//! `launcher up` as a user runs it, must reach the success the paper's setting allows.
//!
//! The default suite trains ClosedRooms (tens of seconds): ClusterComm must solve it and
//! NoComm, which cannot know the goal, must not. `CLUSTERCOMM_LEARNING_TESTS=1` adds the
//! longer runs: Bottleneck with 4 agents, and Level-based Foraging, which must beat the
//! random policy clearly.

use std::path::PathBuf;
use std::time::Duration;

use e2e::*;

fn launcher_bin() -> PathBuf {
    binary("launcher", "CC_LAUNCHER_BIN")
}

/// Trains and evaluates one team with `launcher up` and returns its summary.json.
fn train(
    scratch: &Scratch,
    env: &[&str],
    comm: &str,
    extra: &[&str],
    timeout: Duration,
) -> serde_json::Value {
    // Named as a user would ("--env-…" also works: the launcher strips leading dashes).
    let dir = scratch.join(format!("{}-{comm}", env.join("-").trim_start_matches('-')));
    let dir_s = dir.display().to_string();
    let mut args = vec!["up"];
    args.extend_from_slice(env);
    args.extend_from_slice(&["--comm", comm, "--quiet", "--run-dir", &dir_s]);
    args.extend_from_slice(extra);
    let mut cmd = command(&launcher_bin());
    cmd.args(&args).env("RUST_BACKTRACE", "0");
    let mut child = Child::spawn(cmd, scratch.path(), &format!("up-{comm}"));
    match child.wait_timeout(timeout) {
        Some(s) if s.success() => {}
        Some(s) => panic!(
            "`launcher {}` failed ({s}):\n{}",
            args.join(" "),
            child.log_tail(40)
        ),
        None => panic!(
            "`launcher {}` did not finish within {timeout:?}:\n{}",
            args.join(" "),
            child.log_tail(40)
        ),
    }
    read_json(&dir.join("summary.json"))
}

fn success(summary: &serde_json::Value) -> f64 {
    summary
        .pointer("/eval/success_rate")
        .and_then(|v| v.as_f64())
        .unwrap_or_else(|| panic!("summary.json without eval.success_rate: {summary}"))
}

fn mean_reward(summary: &serde_json::Value) -> f64 {
    summary
        .pointer("/eval/mean_reward")
        .and_then(|v| v.as_f64())
        .unwrap_or_else(|| panic!("summary.json without eval.mean_reward: {summary}"))
}

fn slow_suite() -> bool {
    std::env::var_os("CLUSTERCOMM_LEARNING_TESTS").is_some_and(|v| v != "0")
}

/// ClosedRooms: the listener sees nothing of the goal, so only a channel that carries
/// the speaker's view solves it. ClusterComm reaches ≥ 0.95 eval success with the default
/// budget; NoComm stays near chance (the paper: 0.47), at most 0.6.
#[test]
fn closedrooms_is_solved_with_clustercomm_and_not_without_a_channel() {
    let _heavy = heavy_lock();
    let scratch = Scratch::new("learning-closedrooms");
    let env = ["--env", "closedrooms"];
    let eval = ["--eval-episodes", "500", "--seed", "1"];
    let cluster = train(&scratch, &env, "cluster", &eval, Duration::from_secs(600));
    let none = train(&scratch, &env, "none", &eval, Duration::from_secs(600));
    let (c, n) = (success(&cluster), success(&none));
    assert!(
        c >= 0.95,
        "ClusterComm evaluated at {c:.3} success on ClosedRooms (want ≥ 0.95)"
    );
    assert!(
        n <= 0.6,
        "NoComm evaluated at {n:.3} success on ClosedRooms (want ≤ 0.6)"
    );
}

/// Bottleneck with 4 agents (opt-in: a few minutes): ClusterComm solves it.
#[test]
fn bottleneck_with_four_agents_is_solved_with_clustercomm() {
    if !slow_suite() {
        eprintln!("SKIPPED: set CLUSTERCOMM_LEARNING_TESTS=1 to run the longer learning suite");
        return;
    }
    let _heavy = heavy_lock();
    let scratch = Scratch::new("learning-bottleneck");
    let s = train(
        &scratch,
        &["--env", "bottleneck", "--agents", "4"],
        "cluster",
        &["--eval-episodes", "500", "--seed", "1"],
        Duration::from_secs(1800),
    );
    let c = success(&s);
    assert!(
        c >= 0.9,
        "ClusterComm evaluated at {c:.3} success on Bottleneck-4 (want ≥ 0.9)"
    );
}

/// Level-based Foraging (opt-in: several minutes): NoComm must beat the random policy
/// clearly. Random scores −0.99 reward and 0.00 success over 1000 episodes.
#[test]
fn lbf_beats_the_random_policy_clearly() {
    if !slow_suite() {
        eprintln!("SKIPPED: set CLUSTERCOMM_LEARNING_TESTS=1 to run the longer learning suite");
        return;
    }
    let _heavy = heavy_lock();
    let scratch = Scratch::new("learning-lbf");
    let s = train(
        &scratch,
        &["--env", "lbf"],
        "none",
        &["--eval-episodes", "300", "--seed", "1"],
        Duration::from_secs(3600),
    );
    let (r, c) = (mean_reward(&s), success(&s));
    assert!(
        c >= 0.3 && r > -0.8,
        "NoComm on LBF evaluated at reward {r:.3}, success {c:.3} (random: −0.99, 0.00)"
    );
}
