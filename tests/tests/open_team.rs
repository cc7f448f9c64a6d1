//! Open teams: an agent process joins a running Level-based Foraging team and another
//! leaves it, while the rest keep stepping and learning; the run completes with both
//! changes in `summary.json`. Environments that cannot take it refuse it.

use std::time::Duration;

use e2e::*;

#[test]
fn an_agent_joins_a_running_team_and_another_leaves() {
    let _heavy = heavy_lock();
    let scratch = Scratch::new("open-team");
    let run = scratch.join("run");
    let run_s = run.display().to_string();
    let launcher = binary("launcher", "CC_LAUNCHER_BIN");
    let mut cmd = command(&launcher);
    // 40k env steps of 8 copies: 5,000 lock-steps, episodes of 128; agent 2 joins at 8k,
    // starting from agent 0's newest checkpoint, and agent 1 leaves at 28k. The run takes
    // a few seconds, and a joining process can take one to start under a loaded suite
    // (libtorch loads): 20k env steps between the two keep their order.
    cmd.args([
        "up",
        "--env",
        "lbf",
        "--agents",
        "2",
        "--max-agents",
        "3",
        "--join",
        "2@8k",
        "--leave",
        "1@28k",
        "--init-from",
        "0",
        "--steps",
        "40k",
        "--copies",
        "8",
        "--eval-episodes",
        "16",
        "--agent-arg=--num-steps=64",
        "--agent-arg=--checkpoint-every=1",
        "--quiet",
        "--run-dir",
        &run_s,
    ]);
    Child::spawn(cmd, scratch.path(), "up-open-team").expect_success(Duration::from_secs(600));
    let s = read_json(&run.join("summary.json"));
    assert_eq!(json_u64(&s, "/env_steps"), 40_000);
    assert_eq!(json_u64(&s, "/eval/episodes"), 16);
    let m = &s["membership"];
    assert_eq!(m["capacity"], 3, "{m}");
    assert_eq!(m["start"], serde_json::json!([0, 1]), "{m}");
    let changes = m["changes"].as_array().cloned().unwrap_or_default();
    let seen: Vec<(u64, bool, u64)> = changes
        .iter()
        .map(|c| {
            (
                c["agent"].as_u64().unwrap_or(99),
                c["joined"].as_bool().unwrap_or(false),
                c["env_steps"].as_u64().unwrap_or(0),
            )
        })
        .collect();
    assert_eq!(seen.len(), 2, "one join and one leave: {m}");
    assert_eq!((seen[0].0, seen[0].1), (2, true), "{m}");
    assert_eq!((seen[1].0, seen[1].1), (1, false), "{m}");
    assert!(
        seen[0].2 >= 8_000 && seen[1].2 >= 28_000 && seen[1].2 < 40_000,
        "{m}"
    );
    for c in &changes {
        // The transition lasts an episode (128 lock-steps) and is measured.
        assert_eq!(c["transition_lock_steps"], 128, "{c}");
        assert!(
            c["slowest_lock_step_ms"].as_f64().unwrap_or(0.0) > 0.0,
            "{c}"
        );
    }
    // Success before, during and after each change, over training episodes.
    let cost = s["faults"]["cost"].as_array().cloned().unwrap_or_default();
    assert_eq!(cost.len(), 2, "{}", s["faults"]);
    for c in &cost {
        for w in ["before", "during", "after"] {
            assert!(c[w][0].as_u64().unwrap_or(0) > 0, "episodes {w}: {c}");
        }
    }
    assert!(cost[0]["fault"]
        .as_str()
        .unwrap_or("")
        .starts_with("join agent 2 at 8000 (seen at "));
    // Agent 2 was absent until it joined, agent 1 after it left; agent 0 throughout.
    let absent = json_u64s(&s, "/absent_steps");
    assert_eq!(absent[0], 0, "{absent:?}");
    assert!(absent[1] > 0 && absent[2] > 0, "{absent:?}");
    // Each agent acted for the part of the run it was in.
    let steps: Vec<u64> = s["bandwidth"]["agents"]
        .as_array()
        .cloned()
        .unwrap_or_default()
        .iter()
        .map(|a| a["steps"].as_u64().unwrap_or(0))
        .collect();
    assert_eq!(steps.len(), 3, "every agent wrote its counters");
    assert!(
        steps[0] > steps[1] && steps[0] > steps[2] && steps[2] > 0,
        "{steps:?}"
    );
    // The newcomer learned with the team and started from agent 0's checkpoint.
    let log = std::fs::read_to_string(run.join("logs/agent-2.log")).unwrap_or_default();
    assert!(
        log.contains("started from a teammate's checkpoint"),
        "agent 2 did not start from agent 0: {log}"
    );
    let metrics = std::fs::read_to_string(run.join("agent-2/metrics.csv")).unwrap_or_default();
    assert!(metrics.lines().count() > 2, "agent 2 updated: {metrics}");
    let leaver = std::fs::read_to_string(run.join("logs/agent-1.log")).unwrap_or_default();
    assert!(leaver.contains("left"), "agent 1 left cleanly: {leaver}");
    // The trained team is evaluated whole: all three agents from their checkpoints.
    let out = run_cli(
        &launcher,
        &["eval", &run_s, "--episodes", "8", "--json", "--quiet"],
        scratch.path(),
        "eval-open-team",
    );
    assert!(out.status.success(), "{}", out.stderr);
    let eval_dir = only_subdir(&run, "eval");
    let es = read_json(&eval_dir.join("summary.json"));
    assert_eq!(json_u64(&es, "/eval/episodes"), 8, "{es}");
    assert!(
        es.get("membership").is_none(),
        "a fixed team at evaluation: {es}"
    );
}

#[test]
fn open_teams_are_refused_where_they_cannot_work() {
    let scratch = Scratch::new("open-team-refused");
    let launcher = binary("launcher", "CC_LAUNCHER_BIN");
    for (args, why) in [
        (
            &["--env", "bottleneck", "--agents", "2", "--max-agents", "3"][..],
            "bottleneck cannot take agents joining or leaving",
        ),
        (
            &["--env", "closedrooms", "--agents", "2", "--max-agents", "2"][..],
            "closedrooms cannot take agents joining or leaving",
        ),
        (
            &["--env", "lbf", "--agents", "2", "--join", "2@1k"][..],
            "give --max-agents",
        ),
        (
            &["--env", "lbf", "--agents", "3", "--max-agents", "2"][..],
            "--max-agents 2 is below --agents 3",
        ),
        (
            &[
                "--env",
                "lbf",
                "--agents",
                "2",
                "--max-agents",
                "3",
                "--leave",
                "2@1k",
            ][..],
            "agent 2 is not in the team",
        ),
        (
            &[
                "--env",
                "lbf",
                "--agents",
                "2",
                "--max-agents",
                "3",
                "--restart",
                "2@500",
                "--join",
                "2@1k",
            ][..],
            "agent 2 is not in the team then",
        ),
    ] {
        let run = scratch.join(format!("r{}", args.len()));
        let run_s = run.display().to_string();
        let mut all = vec!["up", "--steps", "1k", "--quiet", "--run-dir", &run_s];
        all.extend_from_slice(args);
        let out = run_cli(&launcher, &all, scratch.path(), "up-refused");
        assert!(!out.status.success(), "{args:?} was accepted");
        assert!(out.stderr.contains(why), "{args:?}: {}", out.stderr);
        assert!(
            !run.join("config.json").exists(),
            "{args:?}: refused before anything started"
        );
    }
}
