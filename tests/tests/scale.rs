//! Teams beyond four: a Level-based Foraging team of 16 players, every one its own agent
//! process on the bus, steps through training and evaluation.

use std::time::Duration;

use e2e::*;

#[test]
fn sixteen_agent_processes_step_an_lbf_team() {
    let _heavy = heavy_lock();
    let scratch = Scratch::new("lbf16");
    let run = scratch.join("run");
    let run_s = run.display().to_string();
    let launcher = binary("launcher", "CC_LAUNCHER_BIN");
    let mut cmd = command(&launcher);
    cmd.args([
        "up",
        "--env",
        "lbf",
        "--agents",
        "16",
        "--steps",
        "800",
        "--copies",
        "4",
        "--eval-episodes",
        "8",
        "--quiet",
        "--run-dir",
        &run_s,
    ]);
    Child::spawn(cmd, scratch.path(), "up-lbf16").expect_success(Duration::from_secs(600));
    let s = read_json(&run.join("summary.json"));
    assert_eq!(s["agents"], 16);
    assert_eq!(json_u64(&s, "/env_steps"), 800);
    assert_eq!(json_u64(&s, "/eval/episodes"), 8);
    let agents = s["bandwidth"]["agents"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    assert_eq!(agents.len(), 16, "16 agents wrote their counters");
    for a in &agents {
        // 800 env steps of 4 copies: 200 lock-steps (and the one that ends training).
        let steps = a["steps"].as_u64().unwrap_or(0);
        assert!(
            (200..=201).contains(&steps),
            "every agent acted in every lock-step: {a}"
        );
        assert_eq!(a["msg_payloads_per_step"], 1.0, "{a}");
        // Each process's own costs are recorded for the scaling figures.
        let cpu = a["cpu_us_per_lock_step"].as_f64().unwrap_or(0.0);
        let rss = a["peak_rss_mb"].as_f64().unwrap_or(0.0);
        assert!(cpu > 0.0 && rss > 10.0, "agent CPU and memory: {a}");
    }
    let env = &s["env_server"];
    assert!(json_u64(&s, "/env_server/lock_steps") >= 200, "{env}");
    for key in ["cpu_seconds", "cpu_us_per_lock_step", "peak_rss_mb"] {
        assert!(
            env[key].as_f64().unwrap_or(0.0) > 0.0,
            "env server {key}: {env}"
        );
    }
    // Sixteen processes: sixteen logs, each with its own pid in its build line.
    for k in 0..16 {
        let log = std::fs::read_to_string(run.join(format!("logs/agent-{k}.log")))
            .unwrap_or_else(|e| panic!("agent-{k}.log: {e}"));
        assert!(log.contains("binary=\"agent\""), "agent {k}: {log}");
    }
    let cfg = read_json(&run.join("config.json"));
    let env = &cfg["env"];
    assert_eq!(env["agents"], 16, "{env}");
    let stats = read_json(&run.join("env-stats.json"));
    assert!(json_u64(&stats, "/eval/episodes") >= 8, "{stats}");
}
