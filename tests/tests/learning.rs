//! The real system learns: separate agent processes on the bus, trained and evaluated by
//! `launcher up` as a user runs it, must reach the success the paper's setting allows.
//!
//! The default suite trains ClosedRooms on three fixed seeds (seconds each; with pinned
//! numerics every machine gets the same result): ClusterComm must solve each and NoComm,
//! which cannot know the goal, must not. `CLUSTERCOMM_LEARNING_TESTS=1` adds the longer
//! runs, with thresholds near the recorded results: Bottleneck with 4 agents, where
//! ClusterComm must succeed in fewer steps than NoComm, and Level-based Foraging, which
//! NoComm solves. Without it those are reported as ignored, not as passed (this file has
//! its own test harness, `libtest-mimic`, so that the choice is made when it runs).

use std::path::PathBuf;
use std::time::Duration;

use e2e::*;
use libtest_mimic::{Arguments, Failed, Trial};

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

/// `Ok` where `cond` holds, else the failure with `msg`.
fn check(cond: bool, msg: String) -> Result<(), Failed> {
    if cond {
        Ok(())
    } else {
        Err(msg.into())
    }
}

/// The seeds of the default suite (not seeds the reported tables use, nor tuning seeds).
const CLOSEDROOMS_SEEDS: [&str; 3] = ["200", "201", "202"];

/// ClosedRooms: the listener sees nothing of the goal, so only a channel that carries
/// the speaker's view solves it. On each seed ClusterComm reaches ≥ 0.95 eval success with
/// the default budget; NoComm stays near chance (the paper: 0.47), at most 0.6.
fn closedrooms(seed: &str) -> Result<(), Failed> {
    let _heavy = heavy_lock();
    let scratch = Scratch::new(&format!("learning-closedrooms-{seed}"));
    let env = ["--env", "closedrooms"];
    let eval = ["--eval-episodes", "500", "--seed", seed];
    let cluster = train(&scratch, &env, "cluster", &eval, Duration::from_secs(600));
    let none = train(&scratch, &env, "none", &eval, Duration::from_secs(600));
    let (c, n) = (success(&cluster), success(&none));
    check(
        c >= 0.95,
        format!(
            "seed {seed}: ClusterComm evaluated at {c:.3} success on ClosedRooms (want ≥ 0.95)"
        ),
    )?;
    check(
        n <= 0.6,
        format!("seed {seed}: NoComm evaluated at {n:.3} success on ClosedRooms (want ≤ 0.6)"),
    )
}

fn mean_steps(summary: &serde_json::Value) -> f64 {
    summary
        .pointer("/eval/mean_steps")
        .and_then(|v| v.as_f64())
        .unwrap_or_else(|| panic!("summary.json without eval.mean_steps: {summary}"))
}

/// Bottleneck with 4 agents (opt-in: several minutes): ClusterComm succeeds (the records:
/// 1.00 on every seed in 11.7 steps) in fewer steps than NoComm (0.96, 20.4 steps).
fn bottleneck_four() -> Result<(), Failed> {
    let _heavy = heavy_lock();
    let scratch = Scratch::new("learning-bottleneck");
    let env = ["--env", "bottleneck", "--agents", "4"];
    let eval = ["--eval-episodes", "500", "--seed", "1"];
    let c = train(&scratch, &env, "cluster", &eval, Duration::from_secs(1800));
    let n = train(&scratch, &env, "none", &eval, Duration::from_secs(1800));
    let (cs, ct, nt) = (success(&c), mean_steps(&c), mean_steps(&n));
    check(
        cs >= 0.98,
        format!("ClusterComm evaluated at {cs:.3} success on Bottleneck-4 (want ≥ 0.98)"),
    )?;
    check(
        ct < nt,
        format!("ClusterComm took {ct:.2} steps on Bottleneck-4, NoComm {nt:.2}: want fewer"),
    )
}

/// Level-based Foraging (opt-in: several minutes): NoComm solves it (the records: 1.00;
/// random scores −0.99 reward and 0.00 success).
fn lbf_nocomm() -> Result<(), Failed> {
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
    check(
        c >= 0.9,
        format!("NoComm on LBF evaluated at reward {r:.3}, success {c:.3} (want ≥ 0.9 success)"),
    )
}

fn main() {
    let args = Arguments::from_args();
    let mut trials: Vec<Trial> = CLOSEDROOMS_SEEDS
        .iter()
        .map(|&seed| {
            Trial::test(
                format!(
                    "closedrooms_is_solved_with_clustercomm_and_not_without_a_channel_seed_{seed}"
                ),
                move || closedrooms(seed),
            )
        })
        .collect();
    let slow = !slow_suite();
    trials.push(
        Trial::test(
            "bottleneck_with_four_agents_clustercomm_solves_it_faster_than_nocomm",
            bottleneck_four,
        )
        .with_ignored_flag(slow),
    );
    trials.push(Trial::test("lbf_nocomm_solves_it", lbf_nocomm).with_ignored_flag(slow));
    libtest_mimic::run(&args, trials).exit();
}
