//! The discrete channel, studied: a trained ClosedRooms speaker's messages carry about one
//! bit on the goal corner and a Random team's carry none (`launcher analyze`), and a
//! team with two indices per message trains, sends them on the wire and records them.

use std::path::{Path, PathBuf};
use std::time::Duration;

use e2e::*;

/// Trains (or, with 0 steps, only evaluates) a ClosedRooms team of `comm` into `run`.
fn up(scratch: &Scratch, run: &Path, comm: &str, extra: &[&str]) {
    let launcher = binary("launcher", "CC_LAUNCHER_BIN");
    let run_s = run.display().to_string();
    let mut args = vec![
        "up",
        "--env",
        "closedrooms",
        "--agents",
        "2",
        "--comm",
        comm,
        "--seed",
        "0",
        "--eval-episodes",
        "50",
        "--quiet",
        "--run-dir",
        &run_s,
    ];
    args.extend_from_slice(extra);
    let mut cmd = command(&launcher);
    cmd.args(&args);
    Child::spawn(cmd, scratch.path(), &format!("up-{comm}"))
        .expect_success(Duration::from_secs(600));
}

/// Runs `launcher analyze` on `run`; returns the analysis folder.
fn analyze(scratch: &Scratch, run: &Path) -> PathBuf {
    let launcher = binary("launcher", "CC_LAUNCHER_BIN");
    let run_s = run.display().to_string();
    let out = run_cli(
        &launcher,
        &["analyze", &run_s, "--episodes", "300", "--quiet"],
        scratch.path(),
        "analyze",
    );
    assert!(
        out.status.success(),
        "launcher analyze failed:\n{}",
        out.stderr
    );
    only_subdir(run, "analysis-")
}

#[test]
fn a_trained_speaker_says_about_one_bit_on_the_goal_and_random_says_nothing() {
    let _heavy = heavy_lock();
    let scratch = Scratch::new("channel-mi");
    let run = scratch.join("cluster");
    up(&scratch, &run, "cluster", &[]);
    let summary = read_json(&run.join("summary.json"));
    let success = summary["eval"]["success_rate"].as_f64().unwrap_or(0.0);
    assert!(success >= 0.95, "seed 0 learns ClosedRooms: {success}");
    let dir = analyze(&scratch, &run);
    let a = read_json(&dir.join("analysis.json"));
    assert_eq!(a["variables"], serde_json::json!(["goal_corner"]));
    let mi = |agent: usize| a["agents"][agent]["mi"][0].clone();
    let speaker = mi(0);
    let bits = speaker["miller_madow"].as_f64().unwrap_or(0.0);
    let h = speaker["h_variable"].as_f64().unwrap_or(0.0);
    assert!(
        bits >= 0.8 && bits <= h + 0.01,
        "the speaker's MI about the goal: {speaker}"
    );
    assert!(
        speaker["null_p95"].as_f64().unwrap_or(1.0) < 0.05,
        "{speaker}"
    );
    assert!(
        speaker["n"].as_u64().unwrap_or(0) >= 900,
        "300 episodes of 3 steps: {speaker}"
    );
    let listener = mi(1)["miller_madow"].as_f64().unwrap_or(1.0);
    assert!(
        listener < bits,
        "the listener cannot see the goal: {listener} vs {bits}"
    );
    let md = std::fs::read_to_string(dir.join("analysis.md")).expect("analysis.md");
    assert!(md.contains("### Agent 0, goal_corner"), "{md}");
    // Every message the speaker used names one corner (share 1.00 in one column).
    let table = md
        .split("### Agent 0, goal_corner")
        .nth(1)
        .and_then(|t| t.split("###").next())
        .unwrap_or_default();
    let rows: Vec<&str> = table
        .lines()
        .filter(|l| l.starts_with("| ") && !l.starts_with("| Message"))
        .collect();
    assert!(!rows.is_empty(), "{table}");
    let pure = rows.iter().filter(|r| r.contains("| 1.00 |")).count();
    assert!(
        pure * 10 >= rows.len() * 8,
        "most messages name one corner:\n{table}"
    );
    for f in ["mi.svg", "usage.svg", "truth.csv", "messages-agent-0.csv"] {
        assert!(dir.join(f).is_file(), "{f} written");
    }

    let random = scratch.join("random");
    up(&scratch, &random, "random", &["--steps", "2k"]);
    let dir = analyze(&scratch, &random);
    let a = read_json(&dir.join("analysis.json"));
    assert_eq!(a["agents"], serde_json::json!([]), "Random sends nothing");
    let md = std::fs::read_to_string(dir.join("analysis.md")).expect("analysis.md");
    assert!(
        md.contains("Random sends no messages: every mutual information is 0 bits"),
        "{md}"
    );
    assert!(!dir.join("mi.svg").exists());
}

#[test]
fn two_indices_per_message_train_and_are_recorded_as_two_columns() {
    let _heavy = heavy_lock();
    let scratch = Scratch::new("channel-m2");
    let run = scratch.join("run");
    up(
        &scratch,
        &run,
        "cluster",
        &["--agent-arg=--k=4", "--agent-arg=--msg-indices=2"],
    );
    let summary = read_json(&run.join("summary.json"));
    assert_eq!(
        summary["channel"],
        serde_json::json!({"k": 4, "msg_indices": 2, "bits_per_env_step": 4.0})
    );
    let success = summary["eval"]["success_rate"].as_f64().unwrap_or(0.0);
    assert!(success >= 0.9, "K = 4, M = 2 learns ClosedRooms: {success}");
    // 4 bits of content per copy travel at 2 bits per index on the wire.
    let bw = &summary["bandwidth"]["agents"][0];
    let wire = bw["msg_bits_per_env_step"].as_f64().unwrap_or(0.0);
    assert!((4.0..12.0).contains(&wire), "{bw}");
    let dir = analyze(&scratch, &run);
    let m = std::fs::read_to_string(dir.join("messages-agent-0.csv")).expect("messages");
    assert_eq!(m.lines().next(), Some("step,copy,sender,index_0,index_1"));
    let a = read_json(&dir.join("analysis.json"));
    assert_eq!(a["msg_indices"], 2);
    assert_eq!(a["agents"][0]["possible"], 16.0);
    let bits = a["agents"][0]["mi"][0]["miller_madow"]
        .as_f64()
        .unwrap_or(0.0);
    assert!(
        bits >= 0.8,
        "two-index messages still name the goal: {bits}"
    );
}
