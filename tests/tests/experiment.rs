//! The launcher end to end, as a user runs it: `launcher experiment` of two tiny cells
//! (real env-server and agent processes per cell), `launcher eval` of a CentroidComm run
//! with indices and with vectors, and `launcher up` with every kind of injected fault.

use std::path::{Path, PathBuf};
use std::time::Duration;

use e2e::*;

fn launcher_bin() -> PathBuf {
    binary("launcher", "CC_LAUNCHER_BIN")
}

/// Runs the launcher to completion (at most `timeout`) and returns its output.
fn launcher(args: &[&str], dir: &Path, name: &str, timeout: Duration) -> CliOutput {
    let mut cmd = command(&launcher_bin());
    cmd.args(args).env("RUST_BACKTRACE", "0");
    let mut child = Child::spawn(cmd, dir, name);
    let Some(status) = child.wait_timeout(timeout) else {
        panic!(
            "`launcher {}` did not finish within {timeout:?}\n{}",
            args.join(" "),
            child.log_tail(30)
        );
    };
    CliOutput {
        status,
        stdout: child.stdout(),
        stderr: child.stderr(),
    }
}

/// The `width` and `height` of an SVG figure's root element, after checking that it draws
/// something (paths or lines beyond the frame).
fn svg_size(path: &Path) -> (f64, f64) {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let root = text
        .find("<svg")
        .map(|i| &text[i..])
        .unwrap_or_else(|| panic!("{} is not an SVG", path.display()));
    let attr = |name: &str| -> f64 {
        let key = format!(" {name}=\"");
        let start = root
            .find(&key)
            .unwrap_or_else(|| panic!("{}: no {name} on <svg>", path.display()))
            + key.len();
        let end = start + root[start..].find('"').expect("a closing quote");
        root[start..end]
            .trim_end_matches("px")
            .parse()
            .unwrap_or_else(|e| panic!("{}: {name}: {e}", path.display()))
    };
    let marks = text.matches("<path").count() + text.matches("<polyline").count();
    assert!(
        marks > 2,
        "{} draws nothing ({marks} paths)",
        path.display()
    );
    (attr("width"), attr("height"))
}

#[test]
fn an_experiment_of_two_tiny_runs_writes_every_file_and_resumes() {
    let _heavy = heavy_lock();
    let scratch = Scratch::new("experiment");
    let out = scratch.join("exp");
    let out_s = out.display().to_string();
    let args = [
        "experiment",
        "--env",
        "closedrooms",
        "--comm",
        "cluster,none",
        "--seeds",
        "1",
        // A k suffix, as users write budgets (checked below: 6000 env steps).
        "--steps",
        "6k",
        "--eval-episodes",
        "50",
        "--out",
        &out_s,
        "--quiet",
    ];
    let r = launcher(&args, scratch.path(), "exp-1", Duration::from_secs(240));
    assert!(r.status.success(), "experiment failed\n{}", r.stderr);
    for f in [
        "results.md",
        "results.csv",
        "results.json",
        "curves-closedrooms.svg",
        "metrics-closedrooms.svg",
        "runs/closedrooms/none/seed-0/summary.json",
        "runs/closedrooms/cluster/seed-0/summary.json",
        "runs/closedrooms/cluster/seed-0/agent-1/metrics.csv",
    ] {
        assert!(out.join(f).is_file(), "{f} is missing\n{}", r.stderr);
    }
    let (w, h) = svg_size(&out.join("curves-closedrooms.svg"));
    assert!(w >= 800.0 && h >= 500.0, "curves SVG is {w}×{h}");
    svg_size(&out.join("metrics-closedrooms.svg"));
    assert!(
        !out.join("curves-closedrooms.png").exists(),
        "one vector format only: no PNG beside the SVG"
    );
    let svg = std::fs::read_to_string(out.join("curves-closedrooms.svg")).unwrap();
    assert!(
        svg.contains("ClusterComm") && svg.contains("NoComm"),
        "legend missing"
    );

    // The table: NoComm before ClusterComm (the paper's order), one seed each.
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    let none = md.find("| NoComm").expect("NoComm row");
    let cluster = md.find("| ClusterComm").expect("ClusterComm row");
    assert!(none < cluster, "{md}");
    assert!(r.stdout.contains("| ClusterComm"), "results.md is printed");

    // Every run's numbers, the same in JSON and in each run's summary.json.
    let json = read_json(&out.join("results.json"));
    let runs = json["runs"].as_array().expect("runs array");
    assert_eq!(runs.len(), 2, "{json}");
    for run in runs {
        let dir = PathBuf::from(run["run_dir"].as_str().unwrap());
        let s = read_json(&dir.join("summary.json"));
        assert_eq!(run["eval"]["success_rate"], s["eval"]["success_rate"]);
        assert_eq!(json_u64(&s, "/eval/episodes"), 50);
        assert_eq!(json_u64(&s, "/env_steps"), 6000);
    }
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");
    // Each cell had its own run id on the bus.
    let id = |c: &str| {
        read_json(&out.join(format!("runs/closedrooms/{c}/seed-0/config.json")))["run_id"]
            .as_str()
            .unwrap()
            .to_owned()
    };
    assert_ne!(id("none"), id("cluster"));

    // Again: both cells are finished and skipped; the reports are written again.
    let before = std::fs::metadata(out.join("runs/closedrooms/none/seed-0/summary.json"))
        .unwrap()
        .modified()
        .unwrap();
    std::fs::remove_file(out.join("results.md")).unwrap();
    let r2 = launcher(&args, scratch.path(), "exp-2", Duration::from_secs(60));
    assert!(r2.status.success(), "{}", r2.stderr);
    assert!(
        r2.stderr.contains("2 finished before, 0 to run"),
        "{}",
        r2.stderr
    );
    assert!(out.join("results.md").is_file());
    let after = std::fs::metadata(out.join("runs/closedrooms/none/seed-0/summary.json"))
        .unwrap()
        .modified()
        .unwrap();
    assert_eq!(before, after, "a finished cell was run again");

    // A different budget for the same folder is refused, not silently mixed.
    let mut other = args.to_vec();
    other[8] = "7000";
    let r3 = launcher(&other, scratch.path(), "exp-3", Duration::from_secs(60));
    assert!(!r3.status.success());
    assert!(r3.stderr.contains("6000 env steps"), "{}", r3.stderr);

    // Every file of the experiment names the build `launcher --version` reports.
    let version = launcher(&["--version"], scratch.path(), "version", CLI_TIMEOUT);
    assert!(version.status.success(), "{}", version.stderr);
    let short = version
        .stdout
        .split_once("(commit ")
        .and_then(|(_, rest)| rest.split([',', ')']).next())
        .unwrap_or_else(|| panic!("no commit in {:?}", version.stdout))
        .to_owned();
    let dirty = version.stdout.contains(", dirty)");
    let json = read_json(&out.join("results.json"));
    let commit = json["commits"][0].as_str().expect("a commit").to_owned();
    assert!(commit.starts_with(&short), "{commit} vs {}", version.stdout);
    assert_eq!(json["commits"].as_array().map(Vec::len), Some(1), "{json}");
    for run in json["runs"].as_array().unwrap() {
        let dir = PathBuf::from(run["run_dir"].as_str().unwrap());
        let config = read_json(&dir.join("config.json"));
        let summary = read_json(&dir.join("summary.json"));
        assert_eq!(config["build"]["commit"], commit.as_str(), "{config}");
        if commit != "unknown" {
            assert_eq!(config["build"]["dirty"], dirty, "{config}");
        }
        assert_eq!(summary["build"], config["build"], "{summary}");
        assert_eq!(run["build"], config["build"], "{run}");
        // Each process recorded its own build: all the same one here.
        let b = &summary["binaries"];
        assert_eq!(b["env_server"], config["build"], "{summary}");
        assert_eq!(b["launcher"], config["build"], "{summary}");
        let agents = b["agents"].as_array().expect("agents' builds");
        assert!(
            !agents.is_empty() && agents.iter().all(|a| *a == config["build"]),
            "{summary}"
        );
    }
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(md.contains(&format!("| {short}")), "{md}");
    let header = csv.lines().next().unwrap();
    assert!(
        header.ends_with(",commit,dirty,missed_actions,absent_steps,silences_received,faults"),
        "{header}"
    );

    // A second NoComm seed recorded by another build: one cell of two commits, refused
    // unless --allow-mixed.
    let seed1 = out.join("runs/closedrooms/none/seed-1");
    std::fs::create_dir_all(&seed1).unwrap();
    let none = out.join("runs/closedrooms/none/seed-0");
    std::fs::copy(none.join("config.json"), seed1.join("config.json")).unwrap();
    let mut s = read_json(&none.join("summary.json"));
    s["seed"] = 1.into();
    s["build"] = serde_json::json!({"commit": "0".repeat(40), "dirty": false});
    std::fs::write(seed1.join("summary.json"), s.to_string()).unwrap();
    let mut report = args.to_vec();
    report[6] = "2";
    report.push("--report-only");
    let r4 = launcher(&report, scratch.path(), "exp-4", Duration::from_secs(60));
    assert!(!r4.status.success(), "{}", r4.stdout);
    for needle in [
        "closedrooms / NoComm",
        "000000000000 (seed 1)",
        "--allow-mixed",
    ] {
        assert!(
            r4.stderr.contains(needle),
            "{needle:?} not in {}",
            r4.stderr
        );
    }
    report.push("--allow-mixed");
    let r5 = launcher(&report, scratch.path(), "exp-5", Duration::from_secs(60));
    assert!(r5.status.success(), "{}", r5.stderr);
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(md.contains("| mixed: "), "{md}");
    assert!(md.contains("000000000000 (seed 1)"), "{md}");
}

#[test]
fn experiment_rejects_bad_grids_before_running() {
    let scratch = Scratch::new("experiment-bad");
    let out = scratch.join("exp").display().to_string();
    for (args, needle) in [
        (vec!["--env", "closedrooms:3"], "closedrooms"),
        (vec!["--env", "mars"], "mars"),
        (
            vec!["--env", "closedrooms", "--comm", "telepathy"],
            "telepathy",
        ),
        (vec!["--env", "bottleneck:2", "--kill", "5@1k"], "agent 5"),
        // One ClosedRooms rollout: 32 lock-steps × 16 copies.
        (
            vec![
                "--env",
                "closedrooms",
                "--comm",
                "random,cluster",
                "--steps",
                "500",
            ],
            "512 env steps",
        ),
    ] {
        let mut a = vec!["experiment", "--out", &out, "--quiet"];
        a.extend(args);
        let r = launcher(&a, scratch.path(), "bad", CLI_TIMEOUT);
        assert!(!r.status.success(), "{a:?} was accepted");
        assert!(r.stderr.contains(needle), "{a:?}: {}", r.stderr);
    }
    assert!(!scratch.join("exp/runs").exists());
}

/// A training budget that ends before the first PPO update is refused before anything
/// starts, with the rollout's numbers; `--comm random`, which learns nothing, has no
/// minimum.
#[test]
fn up_refuses_a_budget_shorter_than_one_rollout() {
    let scratch = Scratch::new("short-budget");
    let run = scratch.join("run");
    let run_s = run.display().to_string();
    let up = |extra: &[&str], name: &str| {
        let mut a = vec![
            "up",
            "--env",
            "closedrooms",
            "--eval-episodes",
            "20",
            "--run-dir",
            &run_s,
            "--quiet",
        ];
        a.extend(extra);
        launcher(&a, scratch.path(), name, Duration::from_secs(60))
    };
    let r = up(&["--steps", "500"], "short");
    assert!(!r.status.success(), "a 500-step budget was accepted");
    for part in ["--steps 500", "32 lock-steps", "16 copies", "512 env steps"] {
        assert!(r.stderr.contains(part), "{part:?} missing:\n{}", r.stderr);
    }
    assert!(!run.exists(), "the run folder was created");
    // The agents' own rollout length counts: 8 × 64 copies = 512 again.
    let r = up(
        &[
            "--steps",
            "500",
            "--copies",
            "64",
            "--agent-arg=--num-steps=8",
        ],
        "short-num-steps",
    );
    assert!(!r.status.success(), "a 500-step budget was accepted");
    assert!(
        r.stderr
            .contains("8 lock-steps (--agent-arg=--num-steps) × 64 copies"),
        "{}",
        r.stderr
    );
    assert!(!run.exists(), "the run folder was created");
    // Random agents learn nothing: any budget is theirs to take.
    let r = up(&["--steps", "160", "--comm", "random"], "random");
    assert!(r.status.success(), "a random run was refused\n{}", r.stderr);
    assert_eq!(
        json_u64(&read_json(&run.join("summary.json")), "/env_steps"),
        160
    );
}

/// The launcher tells the env server the agents' communication mode and K, an
/// --agent-arg=--k included (else the agents, with K = 4, would refuse the run's 8).
#[test]
fn up_serves_the_agents_comm_mode_and_k() {
    let scratch = Scratch::new("run-k");
    let run = scratch.join("run");
    let run_s = run.display().to_string();
    let r = launcher(
        &[
            "up",
            "--env",
            "closedrooms",
            "--steps",
            "512",
            "--eval-episodes",
            "20",
            "--agent-arg=--k=4",
            "--run-dir",
            &run_s,
            "--quiet",
        ],
        scratch.path(),
        "k4",
        Duration::from_secs(90),
    );
    assert!(r.status.success(), "a run with K = 4 failed\n{}", r.stderr);
    let log = std::fs::read_to_string(run.join("logs/env-server.log")).unwrap();
    assert!(
        log.contains("comm=Some(\"cluster\") k=Some(4)"),
        "the env server was not told the run's mode and K:\n{log}"
    );
}

/// `launcher eval` of a run whose agents have no checkpoint (here: trained for 0 steps)
/// refuses before it starts anything, and names the agents and the folders.
#[test]
fn eval_refuses_a_run_without_checkpoints() {
    let scratch = Scratch::new("eval-untrained");
    let run = scratch.join("run");
    let run_s = run.display().to_string();
    let r = launcher(
        &[
            "up",
            "--env",
            "closedrooms",
            "--steps",
            "0",
            "--eval-episodes",
            "20",
            "--run-dir",
            &run_s,
            "--quiet",
        ],
        scratch.path(),
        "untrained",
        Duration::from_secs(60),
    );
    assert!(
        r.status.success(),
        "an untrained evaluation failed\n{}",
        r.stderr
    );
    let r = launcher(
        &["eval", &run_s, "--episodes", "20"],
        scratch.path(),
        "eval",
        CLI_TIMEOUT,
    );
    assert!(
        !r.status.success(),
        "an untrained run was evaluated\n{}",
        r.stdout
    );
    for part in [
        "agent 0, agent 1 have no checkpoint",
        &run.join("agent-1")
            .join("checkpoints")
            .display()
            .to_string(),
        "launcher up",
    ] {
        assert!(r.stderr.contains(part), "{part:?} missing\n{}", r.stderr);
    }
    let evals = std::fs::read_dir(&run)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with("eval-"))
        .count();
    assert_eq!(evals, 0, "an evaluation folder was created");
}

/// CentroidComm evaluates by exchanging the centres once and sending indices; the
/// receivers look the vectors up, so the behaviour is exactly that of sending vectors.
#[test]
fn centroid_evaluation_with_indices_behaves_exactly_as_with_vectors() {
    let _heavy = heavy_lock();
    let scratch = Scratch::new("centroid-eval");
    let run = scratch.join("run");
    let run_s = run.display().to_string();
    let r = launcher(
        &[
            "up",
            "--env",
            "closedrooms",
            "--comm",
            "centroid",
            "--steps",
            "8000",
            "--eval-episodes",
            "0",
            "--run-dir",
            &run_s,
            "--quiet",
        ],
        scratch.path(),
        "train",
        Duration::from_secs(180),
    );
    assert!(r.status.success(), "training failed\n{}", r.stderr);
    let eval = |mode: &str| -> (serde_json::Value, serde_json::Value) {
        let r = launcher(
            &[
                "eval",
                &run_s,
                "--episodes",
                "300",
                "--json",
                &format!("--agent-arg=--centroid-eval={mode}"),
                // A message late on a loaded machine would be heard as silence and change
                // an action: only what is sent may decide here, not when it arrives.
                "--agent-arg=--msg-deadline-ms=5000",
            ],
            scratch.path(),
            &format!("eval-{mode}"),
            Duration::from_secs(180),
        );
        assert!(r.status.success(), "eval {mode} failed\n{}", r.stderr);
        let v: serde_json::Value = serde_json::from_str(r.stdout.trim())
            .unwrap_or_else(|e| panic!("eval --json printed {:?}: {e}", r.stdout));
        let c = read_json(&run.join("agent-0/counters-eval.json"));
        (v, c)
    };
    let (by_index, ci) = eval("indices");
    let (by_vector, cv) = eval("vectors");
    assert_eq!(json_u64(&by_index, "/episodes"), 300);
    assert_eq!(
        by_index, by_vector,
        "evaluation differs between indices and vectors"
    );
    // With indices: the centres once (per peer join at most), then only the discrete topic.
    assert!(ci["sent_indices_at_eval"].as_bool().unwrap(), "{ci}");
    let cent = json_u64(&ci, "/eval/centroid_payloads");
    assert!((1..=3).contains(&cent), "{ci}");
    assert_eq!(json_u64(&ci, "/eval/latent_payloads"), 0, "{ci}");
    assert!(json_u64(&ci, "/eval/msg_payloads") > 0, "{ci}");
    assert_eq!(json_u64(&ci, "/eval/silences_received"), 0, "{ci}");
    // With vectors: the latent topic, as in training.
    assert_eq!(json_u64(&cv, "/eval/msg_payloads"), 0, "{cv}");
    assert!(json_u64(&cv, "/eval/latent_payloads") > 0, "{cv}");
    // The discrete channel costs a small fraction of the vectors.
    let per = |c: &serde_json::Value, k: &str| {
        json_u64(c, &format!("/eval/{k}_bytes")) as f64
            / json_u64(c, &format!("/eval/{k}_payloads")).max(1) as f64
    };
    assert!(per(&ci, "msg") * 20.0 < per(&cv, "latent"), "{ci} {cv}");
}

/// Every fault kind in one short run: the run completes, the faults are counted in
/// summary.json, and the killed agent comes back from its checkpoint.
///
/// While agent 1 is dead the env server steps agent 0 alone, over a thousand lock
/// steps a second, and the restarted process takes most of a second to start: it
/// rejoins thousands of env steps after its restart step. So it is restarted early,
/// and the faults that need both agents (the pause, the delay and the drop that agent
/// 1 hears as silence) come late in the run, on agent 0, which is never killed.
#[test]
fn a_run_survives_kill_restart_pause_delay_and_drop() {
    let _heavy = heavy_lock();
    let scratch = Scratch::new("faults");
    let run = scratch.join("run");
    let run_s = run.display().to_string();
    let r = launcher(
        &[
            "up",
            "--env",
            "closedrooms",
            "--comm",
            "cluster",
            "--steps",
            "64000",
            "--eval-episodes",
            "100",
            "--run-dir",
            &run_s,
            "--agent-arg=--checkpoint-every=2",
            "--kill",
            "1@6k",
            "--restart",
            "1@10k",
            "--pause",
            "0@40k..41k",
            "--delay",
            "0=3@44k..48k",
            "--drop",
            "0=0.5@48k..52k",
            "--quiet",
        ],
        scratch.path(),
        "up",
        Duration::from_secs(300),
    );
    assert!(r.status.success(), "the run failed\n{}", r.stderr);
    let s = read_json(&run.join("summary.json"));
    assert!(json_u64(&s, "/env_steps") >= 64_000, "{s}");
    assert_eq!(json_u64(&s, "/eval/episodes"), 100);
    let f = &s["faults"];
    assert_eq!(json_u64s(f, "/kills"), [0, 1], "{f}");
    assert_eq!(json_u64s(f, "/restarts"), [0, 1], "{f}");
    assert_eq!(json_u64s(f, "/pauses"), [1, 0], "{f}");
    let events: Vec<String> = f["events"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| format!("{}:{}", e[1], e[2].as_str().unwrap()))
        .collect();
    assert_eq!(
        events,
        ["1:kill", "1:restart", "0:stop", "0:continue"],
        "{f}"
    );
    // While agent 1 was dead the env server stepped without it.
    assert!(json_u64s(f, "/absent_steps")[1] > 0, "{f}");
    // Drops and delays happened inside the agents, counted there.
    let dropped = json_u64s(f, "/dropped_messages");
    assert!(dropped[0] > 0 && dropped[1] == 0, "{f}");
    let delayed = json_u64s(f, "/delayed_steps");
    assert!(delayed[0] > 0 && delayed[1] == 0, "{f}");
    // The listener heard silence while the speaker was away or dropped its messages.
    assert!(json_u64s(f, "/silences_received")[1] > 0, "{f}");
    // One cost entry per fault, with episodes before and after.
    let cost = f["cost"].as_array().unwrap();
    assert_eq!(cost.len(), 5, "{f}");
    for c in cost {
        assert!(c["before"][0].as_u64().unwrap() > 0, "{c}");
    }
    // The restarted agent resumed from its checkpoint and trained on.
    let log = std::fs::read_to_string(run.join("logs/agent-1.log")).unwrap();
    assert!(log.contains("resumed"), "agent 1 did not resume:\n{log}");
    // How many env steps it missed while dead and starting depends on the machine's
    // load; what matters is that it went on updating after the checkpoint it resumed.
    let resumed: u64 = log
        .lines()
        .find(|l| l.contains("resumed"))
        .and_then(|l| l.split("update=").nth(1))
        .and_then(|x| x.split_whitespace().next())
        .and_then(|x| x.parse().ok())
        .unwrap_or_else(|| panic!("no update in agent 1's resume line:\n{log}"));
    let metrics = std::fs::read_to_string(run.join("agent-1/metrics.csv")).unwrap();
    let last: u64 = metrics
        .lines()
        .last()
        .and_then(|l| l.split(',').nth(1))
        .and_then(|x| x.parse().ok())
        .unwrap();
    assert!(
        last >= resumed + 10,
        "agent 1 resumed at update {resumed} and stopped learning at update {last}"
    );
}

/// The env server is not a single point of failure: killed, and later replaced, it is
/// taken over each time by a new process while the agents carry on (no agent restarts,
/// their updates go on counting), the episodes in flight are cut and counted, and the
/// run reaches its budget and evaluates.
#[test]
fn a_new_env_server_takes_the_run_over_and_the_agents_carry_on() {
    let _heavy = heavy_lock();
    let scratch = Scratch::new("env-faults");
    let run = scratch.join("run");
    let run_s = run.display().to_string();
    let r = launcher(
        &[
            "up",
            "--env",
            "closedrooms",
            "--comm",
            "cluster",
            "--steps",
            "48000",
            "--eval-episodes",
            "50",
            "--run-dir",
            &run_s,
            "--kill",
            "env@16k",
            "--restart",
            "env@32k",
            "--quiet",
        ],
        scratch.path(),
        "up",
        Duration::from_secs(300),
    );
    assert!(r.status.success(), "the run failed\n{}", r.stderr);
    let s = read_json(&run.join("summary.json"));
    assert!(json_u64(&s, "/env_steps") >= 48_000, "{s}");
    assert_eq!(json_u64(&s, "/eval/episodes"), 50);
    let f = &s["faults"];
    assert_eq!(json_u64(f, "/env_restarts"), 2, "{f}");
    assert!(
        f.get("env_crashes").is_none(),
        "nothing crashed on its own: {f}"
    );
    let what: Vec<&str> = f["env_events"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e[1].as_str().unwrap())
        .collect();
    assert_eq!(what, ["kill", "restart", "restart"], "{f}");
    assert_eq!(json_u64(f, "/cut_episodes"), 2 * 16, "{f}");
    assert_eq!(json_u64s(f, "/kills"), [0, 0], "{f}");
    // Each new env server went on after the steps the agents announced.
    let env_log = std::fs::read_to_string(run.join("logs/env-server.log")).unwrap();
    assert_eq!(
        env_log.matches("taking over the run").count(),
        2,
        "{env_log}"
    );
    let stats = read_json(&run.join("env-stats.json"));
    let took_over = json_u64(&stats, "/took_over_at");
    assert!(took_over * 16 >= 32_000, "{stats}");
    for k in 0..2 {
        let log = std::fs::read_to_string(run.join(format!("logs/agent-{k}.log"))).unwrap();
        assert_eq!(
            log.matches("the env server is back").count(),
            2,
            "agent {k}:\n{log}"
        );
        assert!(!log.contains("resumed"), "agent {k} was restarted:\n{log}");
        // One process trained throughout: its updates count 1, 2, ... without a gap.
        let metrics = std::fs::read_to_string(run.join(format!("agent-{k}/metrics.csv"))).unwrap();
        let updates: Vec<u64> = metrics
            .lines()
            .skip(1)
            .filter_map(|l| l.split(',').nth(1)?.parse().ok())
            .collect();
        assert!(updates.len() >= 40, "agent {k}: {updates:?}");
        assert!(
            updates.iter().zip(1..).all(|(&u, i)| u == i),
            "agent {k}: {updates:?}"
        );
    }
    // episodes.csv: whole rows, training steps never going back.
    let episodes = std::fs::read_to_string(run.join("episodes.csv")).unwrap();
    let steps: Vec<u64> = episodes
        .lines()
        .skip(1)
        .filter(|l| l.contains(",train,"))
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    assert!(steps.windows(2).all(|w| w[0] <= w[1]), "steps go back");
    assert!(steps.last().copied().unwrap_or(0) * 16 > 40_000);
}

/// An env server that dies on its own (here SIGKILLed from outside the launcher, as the
/// kernel's OOM killer would) is replaced the same way, and counted as a crash.
#[test]
fn an_env_server_killed_from_outside_is_replaced_and_counted_as_a_crash() {
    let _heavy = heavy_lock();
    let scratch = Scratch::new("env-crash");
    let run = scratch.join("run");
    let run_s = run.display().to_string();
    let args = [
        "up",
        "--env",
        "closedrooms",
        "--steps",
        "64000",
        "--eval-episodes",
        "20",
        "--run-dir",
        &run_s,
        "--quiet",
    ];
    let mut up = start_launcher(&args, scratch.path(), "up");
    let stepped =
        || MetricsCsv::read(&run.join("agent-0/metrics.csv")).is_ok_and(|m| m.rows.len() >= 3);
    assert!(
        wait_until(RUN_TIMEOUT, || stepped() || up.try_status().is_some()),
        "no updates\n{}",
        up.log_tail(30)
    );
    let pid = *processes_with(&["env-server", "serve", &run_s])
        .first()
        .expect("the env server's process") as i32;
    // SAFETY: kill(2) on a pid just read from /proc; at worst it has exited.
    unsafe {
        libc::kill(pid, libc::SIGKILL);
    }
    up.expect_success(RUN_TIMEOUT);
    let s = read_json(&run.join("summary.json"));
    assert!(json_u64(&s, "/env_steps") >= 64_000, "{s}");
    assert_eq!(json_u64(&s, "/eval/episodes"), 20);
    let f = &s["faults"];
    assert_eq!(json_u64(f, "/env_restarts"), 1, "{f}");
    assert_eq!(json_u64(f, "/env_crashes"), 1, "{f}");
    let what: Vec<&str> = f["env_events"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e[1].as_str().unwrap())
        .collect();
    assert_eq!(what, ["died", "restart"], "{f}");
    assert!(up.stderr().contains("env-server died"), "{}", up.stderr());
}
