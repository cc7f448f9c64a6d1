//! `launcher up --resume`: a run whose launcher was killed mid-training goes on from its
//! agents' checkpoints to its budget, and its files go on with it: the metrics' update
//! column, `episodes.csv`, the env-step counter and `summary.json`'s list of
//! resumptions.

use std::path::Path;
use std::time::Duration;

use e2e::*;

/// Copies of ClosedRooms and its rollout (32 lock-steps): an update every 512 env steps.
const COPIES: u64 = 16;
const UPDATE_ENV_STEPS: u64 = 32 * COPIES;

fn launcher(args: &[&str], dir: &Path, name: &str) -> Child {
    start_launcher(args, dir, name)
}

/// The training rows of `episodes.csv` (header left out) whose lock-step is below `below`.
fn train_rows_below(text: &str, below: u64) -> Vec<&str> {
    text.lines()
        .skip(1)
        .filter(|l| l.split(',').nth(1) == Some("train"))
        .filter(|l| {
            l.split(',')
                .next()
                .and_then(|s| s.parse::<u64>().ok())
                .is_some_and(|s| s < below)
        })
        .collect()
}

#[test]
fn a_sigkilled_run_resumes_and_its_counters_go_on() {
    let _heavy = heavy_lock();
    let scratch = Scratch::new("resume");
    let run_dir = scratch.join("run");
    let run = run_dir.display().to_string();
    let budget = 40 * UPDATE_ENV_STEPS;
    let budget_arg = budget.to_string();
    let mut up = launcher(
        &[
            "up",
            "--env",
            "closedrooms",
            "--steps",
            &budget_arg,
            "--eval-episodes",
            "20",
            "--agent-arg=--checkpoint-every=2",
            "--run-dir",
            &run,
            "--quiet",
        ],
        scratch.path(),
        "up",
    );
    // Killed once each agent has a checkpoint (4 updates, every 2nd one saved) and
    // before the budget is spent.
    let rows = |k: usize| {
        MetricsCsv::read(&run_dir.join(format!("agent-{k}/metrics.csv")))
            .map_or(0, |m| m.column("update").len())
    };
    assert!(
        wait_until(RUN_TIMEOUT, || (rows(0) >= 5 && rows(1) >= 5)
            || up.try_status().is_some()),
        "no 5 updates within {RUN_TIMEOUT:?}\n{}",
        up.log_tail(30)
    );
    assert!(
        up.try_status().is_none(),
        "the run ended before it could be killed\n{}",
        up.log_tail(30)
    );
    up.signal(libc::SIGKILL);
    assert!(
        up.wait_timeout(Duration::from_secs(5)).is_some(),
        "launcher survived SIGKILL"
    );
    // Its children die with it (parent-death signal); give them the moment.
    std::thread::sleep(Duration::from_secs(2));
    assert!(!run_dir.join("summary.json").exists());
    let episodes_before = std::fs::read_to_string(run_dir.join("episodes.csv")).unwrap();
    let killed_at_rows = rows(0);

    // A fresh `up` on it is refused; --resume goes on.
    let mut again = launcher(
        &["up", "--env", "closedrooms", "--run-dir", &run, "--quiet"],
        scratch.path(),
        "up-again",
    );
    let status = again.wait_timeout(CLI_TIMEOUT).expect("refused at once");
    assert!(!status.success(), "a killed run's folder was taken over");
    assert!(again.stderr().contains("--resume") || again.stderr().contains("--overwrite"));

    let mut resumed = launcher(
        &["up", "--resume", &run, "--quiet"],
        scratch.path(),
        "resume",
    );
    resumed.expect_success(RUN_TIMEOUT);
    let err = resumed.stderr();
    assert!(err.contains("resuming the run"), "{err}");

    let s = read_json(&run_dir.join("summary.json"));
    assert_eq!(json_u64(&s, "/env_steps"), budget, "the budget is reached");
    let r = s["resumptions"]
        .as_array()
        .expect("summary.json lists the resumptions");
    assert_eq!(r.len(), 1, "{s}");
    let at = json_u64(&r[0], "/env_steps");
    assert!(
        at >= 2 * UPDATE_ENV_STEPS && at < budget,
        "resumed at {at} env steps"
    );
    // The agents' newest checkpoint: the env steps its agent had acted (an update and
    // the first step of the next rollout).
    let newest = (0..2)
        .map(|k| json_u64(&r[0], &format!("/checkpoints/{k}/env_step")))
        .max();
    assert_eq!(newest, Some(at));
    assert_eq!(r[0]["checkpoints"].as_array().map(Vec::len), Some(2), "{s}");
    for k in 0..2 {
        // One row per update, 1, 2, … to the budget's last (a resumption may cost the
        // last one: the lock-step its checkpoint was taken at is not done again): the rows
        // after the checkpoint resumed from were dropped and done again.
        let m = MetricsCsv::read(&run_dir.join(format!("agent-{k}/metrics.csv"))).unwrap();
        let updates: Vec<u64> = m
            .column("update")
            .into_iter()
            .map(|u| u.expect("a whole row") as u64)
            .collect();
        let want: Vec<u64> = (1..=updates.len() as u64).collect();
        assert_eq!(updates, want, "agent {k}'s update column");
        assert!(
            updates.len() >= killed_at_rows && updates.len() >= 38,
            "agent {k} did {} updates of 40",
            updates.len()
        );
        let steps: Vec<f64> = m.column("global_step").into_iter().flatten().collect();
        assert!(
            steps.windows(2).all(|w| w[0] < w[1]),
            "agent {k}'s env steps go back: {steps:?}"
        );
        let last = *steps.last().unwrap() as u64;
        assert!(
            last + UPDATE_ENV_STEPS >= budget,
            "agent {k} ends at {last} env steps"
        );
    }
    // episodes.csv: the rows before the resumption are kept, and it goes on after it.
    let episodes_after = std::fs::read_to_string(run_dir.join("episodes.csv")).unwrap();
    let lock = at / COPIES;
    let kept = train_rows_below(&episodes_before, lock);
    assert!(!kept.is_empty());
    assert_eq!(
        train_rows_below(&episodes_after, lock),
        kept,
        "the rows before the resumption are not kept as they were"
    );
    let later = train_rows_below(&episodes_after, u64::MAX).len() - kept.len();
    assert!(later > 0, "no training episode after the resumption");
    let last_step: u64 = episodes_after
        .lines()
        .filter(|l| l.contains(",train,"))
        .filter_map(|l| l.split(',').next()?.parse().ok())
        .max()
        .unwrap();
    assert!(
        last_step + 16 >= budget / COPIES,
        "training episodes end at lock-step {last_step}"
    );
    // The training figures cover the episodes of both launches.
    let stats = read_json(&run_dir.join("env-stats.json"));
    assert_eq!(
        json_u64(&stats, "/train/episodes"),
        train_rows_below(&episodes_after, u64::MAX).len() as u64
    );
    // A finished run is not resumed again.
    let mut done = launcher(
        &["up", "--resume", &run, "--quiet"],
        scratch.path(),
        "resume-2",
    );
    let status = done.wait_timeout(CLI_TIMEOUT).expect("refused at once");
    assert!(!status.success());
    assert!(done.stderr().contains("has finished"), "{}", done.stderr());
}
