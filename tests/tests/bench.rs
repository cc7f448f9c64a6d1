//! `launcher bench --quick --json` end to end: the real launcher pings a real echo process,
//! runs the real env-server and agent binaries acting and training, and prints one JSON
//! object in which every figure is present, finite and positive.

use std::path::PathBuf;
use std::time::Duration;

use e2e::*;
use serde_json::Value;

/// How long the quick bench may take (about 30 s on 2 busy cores, release build).
const BENCH_TIMEOUT: Duration = Duration::from_secs(150);

fn launcher_bin() -> PathBuf {
    binary("launcher", "CC_LAUNCHER_BIN")
}

/// The folder holding env-server and agent (the bench's `--bin-dir`).
fn bin_dir() -> PathBuf {
    let env = env_server_bin();
    let dir = env
        .parent()
        .expect("the env-server binary lives in a folder")
        .to_path_buf();
    assert!(
        dir.join("agent").is_file(),
        "the agent binary is not beside {}: build both with `cargo build --workspace --bins`",
        env.display()
    );
    dir
}

/// The number at JSON pointer `ptr`, which must be finite and positive.
fn positive(v: &Value, ptr: &str) -> f64 {
    let x = v
        .pointer(ptr)
        .and_then(Value::as_f64)
        .unwrap_or_else(|| panic!("no number at {ptr} in {v:#}"));
    assert!(
        x.is_finite() && x > 0.0,
        "{ptr} = {x}, expected finite and > 0"
    );
    x
}

fn array<'a>(v: &'a Value, ptr: &str) -> &'a Vec<Value> {
    v.pointer(ptr)
        .and_then(Value::as_array)
        .unwrap_or_else(|| panic!("no array at {ptr} in {v:#}"))
}

#[test]
fn quick_bench_reports_every_figure() {
    let _heavy = heavy_lock();
    let scratch = Scratch::new("bench");
    let mut cmd = command(&launcher_bin());
    cmd.args(["bench", "--quick", "--json", "--dir"])
        .arg(scratch.join("runs"))
        .arg("--bin-dir")
        .arg(bin_dir())
        .env("RUST_BACKTRACE", "0");
    let mut child = Child::spawn(cmd, scratch.path(), "bench");
    child.expect_success(BENCH_TIMEOUT);
    let out = child.stdout();
    let v: Value = serde_json::from_str(&out)
        .unwrap_or_else(|e| panic!("stdout is not one JSON object ({e}):\n{out}"));
    // Progress went to stderr, one line per stage.
    let err = child.stderr();
    assert!(
        err.contains("bench [1/6]") && err.contains("bench [6/6]"),
        "{err}"
    );

    assert!(json_u64(&v, "/machine/nproc") >= 1);
    // The launcher gives itself and its children the one-thread receive path unless the
    // user chose a layout.
    if std::env::var_os("ZENOH_RUNTIME").is_none() {
        assert_eq!(
            v["machine"]["zenoh_runtime"],
            Value::String(bus::LOCKSTEP_RUNTIME.into()),
            "{:#}",
            v["machine"]
        );
    }
    assert_eq!(v["quick"], Value::Bool(true));
    // One run: the top-level figures are its own, with an empty range, and it is listed.
    assert_eq!(json_u64(&v, "/repeat"), 1);
    let runs = array(&v, "/runs");
    assert_eq!(runs.len(), 1, "{v:#}");
    for key in ["zenoh_rtt_us_p50", "acting", "training", "peak_rss_mb"] {
        assert_eq!(runs[0][key], v[key], "{key}");
        assert_eq!(v["spread"]["min"][key], v[key], "{key}");
        assert_eq!(v["spread"]["max"][key], v[key], "{key}");
    }
    assert_eq!(array(&runs[0], "/targets").len(), 3, "{v:#}");
    assert!(
        v["baseline"].is_null(),
        "no --baseline: {:#}",
        v["baseline"]
    );
    let rtt50 = positive(&v, "/zenoh_rtt_us_p50");
    let rtt99 = positive(&v, "/zenoh_rtt_us_p99");
    assert!(rtt99 >= rtt50, "p99 {rtt99} < p50 {rtt50}");
    assert_eq!(json_u64(&v, "/zenoh_rtt/samples"), 5000);
    assert!(json_u64(&v, "/zenoh_rtt/ping_bytes") > json_u64(&v, "/zenoh_rtt/pong_bytes"));
    assert_eq!(json_u64(&v, "/zenoh_rtt/echoes"), 1);
    // The fan-out round trip: one ping to each of 2 echoes, until both replied.
    let fan50 = positive(&v, "/zenoh_fanout_us_p50");
    let fan99 = positive(&v, "/zenoh_fanout_us_p99");
    assert!(fan99 >= fan50, "fan-out p99 {fan99} < p50 {fan50}");
    assert_eq!(json_u64(&v, "/zenoh_fanout/echoes"), 2);
    assert_eq!(json_u64(&v, "/zenoh_fanout/samples"), 5000);
    // CPU time per round trip of both ends (getrusage in each process, timed rounds only).
    positive(&v, "/zenoh_rtt_cpu_us_per_round_trip/pinger");
    let echo_cpu = positive(&v, "/zenoh_rtt_cpu_us_per_round_trip/echoes/0");
    assert_eq!(
        array(&v, "/zenoh_rtt_cpu_us_per_round_trip/echoes").len(),
        1,
        "{v:#}"
    );
    positive(&v, "/zenoh_fanout_cpu_us_per_round_trip/pinger");
    for k in 0..2 {
        positive(
            &v,
            &format!("/zenoh_fanout_cpu_us_per_round_trip/echoes/{k}"),
        );
    }

    let acting = array(&v, "/acting");
    let grid: Vec<(u64, u64)> = acting
        .iter()
        .map(|f| (json_u64(f, "/agents"), json_u64(f, "/copies")))
        .collect();
    assert_eq!(grid, vec![(2, 16), (2, 64)]);
    for f in acting {
        let p50 = positive(f, "/lockstep_us_p50");
        let p99 = positive(f, "/lockstep_us_p99");
        assert!(p99 >= p50, "{f:#}");
        let sps = positive(f, "/acting_env_steps_per_sec");
        // The rate is the lock-steps × copies timed over the seconds timed.
        let steps = json_u64(f, "/lock_steps") * json_u64(f, "/copies");
        let secs = positive(f, "/seconds");
        assert!((steps as f64 / secs - sps).abs() <= 1e-6 * sps, "{f:#}");
        assert!(
            (1.0..10.0).contains(&secs),
            "acting phase of {secs} s: {f:#}"
        );
        positive(f, "/peak_rss_mb/env_server");
        // Each process's CPU per lock-step, also counted in echo round trips.
        let env_cpu = positive(f, "/cpu_us_per_lock_step/env_server");
        let env_x = positive(f, "/cpu_multiple_of_echo/env_server");
        assert!((env_x - env_cpu / echo_cpu).abs() <= 1e-9 * env_x, "{f:#}");
        for k in 0..2 {
            let cpu = positive(f, &format!("/cpu_us_per_lock_step/agents/{k}"));
            let x = positive(f, &format!("/cpu_multiple_of_echo/agents/{k}"));
            assert!((x - cpu / echo_cpu).abs() <= 1e-9 * x, "{f:#}");
        }
        let rss = array(f, "/peak_rss_mb/agents");
        assert_eq!(rss.len(), 2, "{f:#}");
        for k in 0..2 {
            positive(f, &format!("/peak_rss_mb/agents/{k}"));
        }
    }

    // 2 agents at 64 copies, then two rollouts of the README's job (4 agents, 64 copies).
    let training = array(&v, "/training");
    let grid: Vec<(u64, u64)> = training
        .iter()
        .map(|f| (json_u64(f, "/agents"), json_u64(f, "/copies")))
        .collect();
    assert_eq!(grid, vec![(2, 64), (4, 64)]);
    assert!(json_u64(&training[0], "/env_steps") >= 20_000, "{v:#}");
    assert!(json_u64(&training[1], "/env_steps") >= 2 * 64 * 64, "{v:#}");
    for t in training {
        let n = json_u64(t, "/agents");
        positive(t, "/training_env_steps_per_sec");
        positive(t, "/ppo_update_ms");
        for k in 0..n {
            positive(t, &format!("/ppo_update_ms_per_agent/{k}"));
            positive(t, &format!("/peak_rss_mb/agents/{k}"));
            positive(t, &format!("/cpu_us_per_env_step/agents/{k}"));
            assert!(
                json_u64(t, &format!("/updates_per_agent/{k}")) >= 1,
                "{t:#}"
            );
        }
        positive(t, "/cpu_us_per_env_step/env_server");
        let share = positive(t, "/update_share");
        assert!(share < 1.0, "{t:#}");
    }

    for p in ["launcher", "env_server", "agent"] {
        positive(&v, &format!("/peak_rss_mb/{p}"));
    }
    // --quick leaves the big-team rows (8 and 16 LBF players) out: they take minutes.
    assert!(array(&v, "/team").is_empty(), "{:#}", v["team"]);
    let targets = array(&v, "/targets");
    assert_eq!(targets.len(), 3, "{v:#}");
    for t in targets {
        positive(t, "/measured");
        positive(t, "/goal");
        assert!(t["pass"].is_boolean(), "{t:#}");
        assert_eq!(
            json_u64(t, "/runs_passing"),
            u64::from(t["pass"] == true),
            "{t:#}"
        );
    }
    positive(&v, "/wall_seconds");
    // Given --dir, the run folders and the report stay there.
    let kept = read_json(&scratch.join("runs").join("bench.json"));
    assert_eq!(kept["zenoh_rtt_us_p50"], v["zenoh_rtt_us_p50"]);
    assert!(scratch.join("runs/train-2a-64c/summary.json").is_file());
}

#[test]
fn bench_refuses_an_empty_measurement_and_a_used_folder() {
    let scratch = Scratch::new("bench-flags");
    let out = run_cli(
        &launcher_bin(),
        &["bench", "--pings", "0"],
        scratch.path(),
        "bench",
    );
    assert!(!out.status.success());
    assert!(
        out.stderr.contains("--pings must be at least 1"),
        "{}",
        out.stderr
    );
    let out = run_cli(
        &launcher_bin(),
        &["bench", "--repeat", "0"],
        scratch.path(),
        "bench-repeat",
    );
    assert!(!out.status.success());
    assert!(
        out.stderr.contains("--repeat must be at least 1"),
        "{}",
        out.stderr
    );
    // A training phase too short for one PPO update, refused before anything starts.
    let out = run_cli(
        &launcher_bin(),
        &["bench", "--quick", "--train-steps", "2k"],
        scratch.path(),
        "bench-short",
    );
    assert!(!out.status.success());
    assert!(
        out.stderr.contains("ends before the first PPO update")
            && out.stderr.contains("at least 4096"),
        "{}",
        out.stderr
    );
    // A baseline folder without the three binaries, refused before anything starts.
    let partial = scratch.join("partial");
    std::fs::create_dir_all(&partial).expect("a folder");
    std::fs::copy(launcher_bin(), partial.join("launcher")).expect("a copy of the launcher");
    let out = run_cli(
        &launcher_bin(),
        &[
            "bench",
            "--quick",
            "--baseline",
            &partial.display().to_string(),
        ],
        scratch.path(),
        "bench-baseline",
    );
    assert!(!out.status.success());
    assert!(
        out.stderr.contains("no executable env-server, agent in it"),
        "{}",
        out.stderr
    );
    // A folder with files in it (an earlier bench's metrics.csv would be appended to).
    let used = scratch.join("used");
    std::fs::create_dir_all(used.join("train-2a-64c")).expect("a folder");
    let used = used.display().to_string();
    let out = run_cli(
        &launcher_bin(),
        &["bench", "--quick", "--dir", &used],
        scratch.path(),
        "bench-used",
    );
    assert!(!out.status.success());
    assert!(out.stderr.contains("is not empty"), "{}", out.stderr);
}
