//! The run folder and the launcher's own death, as a user meets them: the children of a
//! `launcher up` die with it.

use std::path::{Path, PathBuf};
use std::time::Duration;

use e2e::*;

fn launcher_bin() -> PathBuf {
    binary("launcher", "CC_LAUNCHER_BIN")
}

/// A `launcher up` of a small ClosedRooms team into `run_dir`, started (not waited for).
fn start_up(scratch: &Scratch, run_dir: &Path, steps: &str, name: &str) -> Child {
    let mut cmd = command(&launcher_bin());
    cmd.args([
        "up",
        "--env",
        "closedrooms",
        "--steps",
        steps,
        "--eval-episodes",
        "20",
    ])
    .arg("--run-dir")
    .arg(run_dir)
    .arg("--quiet")
    .env("RUST_BACKTRACE", "0");
    Child::spawn(cmd, scratch.path(), name)
}

/// The pids of the processes whose command line holds `needle` (this test's own
/// processes aside).
fn processes_with(needle: &str) -> Vec<u32> {
    let me = std::process::id();
    std::fs::read_dir("/proc")
        .expect("/proc")
        .flatten()
        .filter_map(|e| e.file_name().to_str()?.parse::<u32>().ok())
        .filter(|&pid| pid != me)
        .filter(|pid| {
            std::fs::read(format!("/proc/{pid}/cmdline"))
                .map(|c| {
                    String::from_utf8_lossy(&c)
                        .replace('\0', " ")
                        .contains(needle)
                })
                .unwrap_or(false)
        })
        .collect()
}

#[test]
fn children_die_with_a_sigkilled_launcher() {
    let _heavy = heavy_lock();
    let scratch = Scratch::new("launcher-death");
    let run_dir = scratch.join("run");
    // A budget far beyond the test: the run is in full training when the launcher dies.
    let mut up = start_up(&scratch, &run_dir, "5M", "up");
    let metrics = run_dir.join("agent-1/metrics.csv");
    assert!(
        wait_until(RUN_TIMEOUT, || std::fs::metadata(&metrics)
            .is_ok_and(|m| m.len() > 0)
            || up.try_status().is_some()),
        "no training row within {RUN_TIMEOUT:?}\n{}",
        up.log_tail(30)
    );
    assert!(
        up.try_status().is_none(),
        "launcher exited\n{}",
        up.log_tail(30)
    );
    let run_id = read_json(&run_dir.join("config.json"))["run_id"]
        .as_str()
        .expect("config.json names the run id")
        .to_owned();
    let before = processes_with(&run_id);
    assert!(
        before.len() >= 3,
        "expected the env server and two agents of {run_id}, found pids {before:?}"
    );
    up.signal(libc::SIGKILL);
    assert!(
        up.wait_timeout(Duration::from_secs(5)).is_some(),
        "launcher survived SIGKILL"
    );
    std::thread::sleep(Duration::from_secs(5));
    let after = processes_with(&run_id);
    for pid in &after {
        // SAFETY: kill(2) on a leftover of this test's own run, so the next test starts clean.
        unsafe {
            libc::kill(*pid as libc::pid_t, libc::SIGKILL);
        }
    }
    assert!(
        after.is_empty(),
        "5 s after the launcher's SIGKILL, processes of {run_id} still run: {after:?}"
    );
}
