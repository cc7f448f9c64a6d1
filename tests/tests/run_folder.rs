//! The run folder and the launcher's own death, as a user meets them: the children of a
//! `launcher up` die with it; a copied or moved run folder is evaluated from its own
//! files; a folder has one writer, and a trained run is not overwritten by accident; a
//! user error is one message, and what a killed writer left is cleaned up; an evaluation
//! names the checkpoints it read and refuses a damaged newest one.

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

/// Trains a tiny ClosedRooms run into `run_dir` and waits for it.
fn train(scratch: &Scratch, run_dir: &Path, name: &str) {
    let mut up = start_up(scratch, run_dir, "1024", name);
    up.expect_success(RUN_TIMEOUT);
}

/// `cp -a from to`.
fn copy_tree(from: &Path, to: &Path) {
    let status = std::process::Command::new("cp")
        .arg("-a")
        .arg(from)
        .arg(to)
        .status()
        .expect("cp");
    assert!(
        status.success(),
        "cp -a {} {}",
        from.display(),
        to.display()
    );
}

/// The folders in `dir` whose name starts with `prefix`.
fn subdirs(dir: &Path, prefix: &str) -> Vec<PathBuf> {
    std::fs::read_dir(dir)
        .map(|rd| {
            rd.flatten()
                .map(|e| e.path())
                .filter(|p| {
                    p.is_dir()
                        && p.file_name()
                            .and_then(|n| n.to_str())
                            .is_some_and(|n| n.starts_with(prefix))
                })
                .collect()
        })
        .unwrap_or_default()
}

/// Overwrites every checkpoint file of every agent of the run in `run_dir` with garbage.
fn damage_checkpoints(run_dir: &Path) {
    let mut n = 0;
    for agent in subdirs(run_dir, "agent-") {
        for ckpt in subdirs(&agent.join("checkpoints"), "ckpt-") {
            for f in ["tensors.safetensors", "state.json"] {
                std::fs::write(ckpt.join(f), b"garbage").expect("damaging a checkpoint");
                n += 1;
            }
        }
    }
    assert!(
        n >= 4,
        "expected two agents' checkpoints in {}",
        run_dir.display()
    );
}

#[test]
fn a_copied_or_moved_run_is_evaluated_from_its_own_files() {
    let _heavy = heavy_lock();
    let scratch = Scratch::new("run-copy");
    let original = scratch.join("original");
    train(&scratch, &original, "up");
    let config = std::fs::read_to_string(original.join("config.json")).expect("config.json");
    assert!(
        !config.contains(&scratch.path().display().to_string()),
        "config.json names an absolute path inside the scratch folder:\n{config}"
    );
    let copy = scratch.join("copy");
    copy_tree(&original, &copy);
    // The original's checkpoints are garbage: an evaluation of the copy that read them
    // would fail.
    damage_checkpoints(&original);
    let copy_s = copy.display().to_string();
    let args = ["eval", &copy_s, "--episodes", "20", "--json"];
    let r = launcher(&args, scratch.path(), "eval-copy", RUN_TIMEOUT);
    assert!(r.status.success(), "eval of the copy failed\n{}", r.stderr);
    assert_eq!(
        subdirs(&copy, "eval-").len(),
        1,
        "the copy holds its evaluation"
    );
    assert!(
        subdirs(&original, "eval-").is_empty(),
        "the original was written to"
    );
    // Moved, under another name: its checkpoints are found where it now is.
    let moved = scratch.join("elsewhere/moved");
    std::fs::create_dir_all(moved.parent().expect("a parent")).expect("a folder");
    std::fs::rename(&copy, &moved).expect("moving the copy");
    let moved_s = moved.display().to_string();
    let args = ["eval", &moved_s, "--episodes", "20", "--json"];
    let r = launcher(&args, scratch.path(), "eval-moved", RUN_TIMEOUT);
    assert!(
        r.status.success(),
        "eval of the moved run failed\n{}",
        r.stderr
    );
    assert_eq!(subdirs(&moved, "eval-").len(), 2);
    // And the damaged original is not evaluated from anything else either.
    let orig_s = original.display().to_string();
    let r = launcher(
        &["eval", &orig_s, "--episodes", "20"],
        scratch.path(),
        "eval-damaged",
        RUN_TIMEOUT,
    );
    assert!(
        !r.status.success(),
        "the damaged original evaluated\n{}",
        r.stderr
    );
}

/// The number of lines of a file (0 when it cannot be read).
fn lines(path: &Path) -> usize {
    std::fs::read_to_string(path).map_or(0, |s| s.lines().count())
}

#[test]
fn a_folder_has_one_writer_and_a_trained_run_is_not_overwritten() {
    let _heavy = heavy_lock();
    let scratch = Scratch::new("one-writer");
    let run = scratch.join("run");
    let run_s = run.display().to_string();
    // A configuration error is found before the folder is made.
    let args = [
        "up",
        "--env",
        "closedrooms",
        "--agent-arg=--k=1",
        "--run-dir",
        &run_s,
    ];
    let r = launcher(&args, scratch.path(), "bad-k", CLI_TIMEOUT);
    assert!(!r.status.success(), "--k 1 was accepted");
    assert!(r.stderr.contains("--k"), "{}", r.stderr);
    assert!(!run.exists(), "a refused run left its folder behind");
    // A second launcher on a folder that one is writing is refused, whatever its flags.
    let mut first = start_up(&scratch, &run, "1024", "first");
    assert!(
        wait_until(START_TIMEOUT, || run.join("config.json").exists()),
        "the first launcher wrote no config.json\n{}",
        first.log_tail(30)
    );
    let up_args = |extra: &'static str| {
        let mut v = vec!["up", "--env", "closedrooms", "--steps", "1024", "--quiet"];
        v.extend(["--eval-episodes", "20", "--run-dir", &run_s]);
        if !extra.is_empty() {
            v.push(extra);
        }
        v
    };
    for extra in ["", "--overwrite"] {
        let r = launcher(&up_args(extra), scratch.path(), "second", CLI_TIMEOUT);
        assert!(!r.status.success(), "a second launcher {extra} was let in");
        assert!(r.stderr.contains("is in use"), "{}", r.stderr);
        assert!(
            r.stderr.contains(&format!("pid {}", first.pid())),
            "{}",
            r.stderr
        );
    }
    first.expect_success(RUN_TIMEOUT);
    let episodes = lines(&run.join("episodes.csv"));
    let metrics = lines(&run.join("agent-0/metrics.csv"));
    assert!(episodes > 1 && metrics > 1, "the first run wrote rows");
    // A trained run is refused, and left as it was.
    let r = launcher(&up_args(""), scratch.path(), "again", CLI_TIMEOUT);
    assert!(!r.status.success(), "a trained run's folder was reused");
    assert!(
        r.stderr.contains("already holds a run") && r.stderr.contains("--overwrite"),
        "{}",
        r.stderr
    );
    assert_eq!(lines(&run.join("episodes.csv")), episodes);
    assert_eq!(lines(&run.join("agent-0/metrics.csv")), metrics);
    // --overwrite moves it aside first, whole.
    let r = launcher(
        &up_args("--overwrite"),
        scratch.path(),
        "overwrite",
        RUN_TIMEOUT,
    );
    assert!(r.status.success(), "--overwrite failed\n{}", r.stderr);
    let aside = subdirs(scratch.path(), "run.old-");
    assert_eq!(aside.len(), 1, "{aside:?}");
    assert_eq!(lines(&aside[0].join("episodes.csv")), episodes);
    assert_eq!(lines(&aside[0].join("agent-0/metrics.csv")), metrics);
    assert!(
        r.stderr.contains(&aside[0].display().to_string()),
        "{}",
        r.stderr
    );
    // The new run's metrics start again at update 1.
    let m = MetricsCsv::read(&run.join("agent-0/metrics.csv")).expect("metrics.csv");
    assert_eq!(m.column("update").first().copied().flatten(), Some(1.0));
    assert_eq!(lines(&run.join("agent-0/metrics.csv")), metrics);
}

#[test]
fn a_user_error_is_one_message_whatever_rust_backtrace_says() {
    let scratch = Scratch::new("user-error");
    let run_s = scratch.join("run").display().to_string();
    let args = [
        "up",
        "--env",
        "closedrooms",
        "--agent-arg=--k=1",
        "--run-dir",
        &run_s,
    ];
    let run = |env: &[(&str, &str)], extra: &[&str], name: &str| {
        let mut cmd = command(&launcher_bin());
        cmd.args(args).args(extra).env_remove("CLUSTERCOMM_DEBUG");
        for (k, v) in env {
            cmd.env(k, v);
        }
        let mut child = Child::spawn(cmd, scratch.path(), name);
        let status = child.wait_timeout(CLI_TIMEOUT).expect("the launcher ends");
        assert!(!status.success(), "--k 1 was accepted");
        child.stderr()
    };
    for backtrace in ["1", "full"] {
        let err = run(&[("RUST_BACKTRACE", backtrace)], &[], "plain");
        assert_eq!(
            err.trim(),
            "error: --agent-arg=--k must be between 2 and 255, got 1",
            "RUST_BACKTRACE={backtrace}"
        );
    }
    // Asked for, the details are there.
    for (env, extra) in [
        (
            &[("RUST_BACKTRACE", "0"), ("CLUSTERCOMM_DEBUG", "1")][..],
            &[][..],
        ),
        (&[("RUST_BACKTRACE", "0")][..], &["--verbose"][..]),
    ] {
        let err = run(env, extra, "debug");
        assert!(err.contains("Stack backtrace"), "{env:?} {extra:?}: {err}");
    }
}

#[test]
fn temporary_checkpoint_folders_of_a_killed_writer_go_at_the_next_start() {
    let _heavy = heavy_lock();
    let scratch = Scratch::new("tmp-clean");
    let run = scratch.join("run");
    train(&scratch, &run, "up");
    // What an agent killed in the middle of a checkpoint (or a full disk) leaves.
    let tmp = run.join("agent-0/checkpoints/.ckpt-00000099.tmp-4242");
    std::fs::create_dir_all(&tmp).expect("a temporary folder");
    std::fs::write(tmp.join("tensors.safetensors"), b"half").expect("a half file");
    let latest_tmp = run.join("agent-1/checkpoints/.LATEST.tmp-4242");
    std::fs::write(&latest_tmp, b"ckpt-").expect("a temporary file");
    let run_s = run.display().to_string();
    let args = ["eval", &run_s, "--episodes", "20", "--json"];
    let r = launcher(&args, scratch.path(), "eval", RUN_TIMEOUT);
    assert!(r.status.success(), "eval failed\n{}", r.stderr);
    assert!(!tmp.exists(), "{} is still there", tmp.display());
    assert!(
        !latest_tmp.exists(),
        "{} is still there",
        latest_tmp.display()
    );
}

/// `sha256sum path`.
fn sha256(path: &Path) -> String {
    let out = std::process::Command::new("sha256sum")
        .arg(path)
        .output()
        .expect("sha256sum");
    String::from_utf8_lossy(&out.stdout)
        .split_whitespace()
        .next()
        .expect("a hash")
        .to_owned()
}

#[test]
fn an_evaluation_names_its_checkpoints_and_refuses_a_damaged_newest() {
    let _heavy = heavy_lock();
    let scratch = Scratch::new("eval-checkpoints");
    let run = scratch.join("run");
    // Three updates, a checkpoint after each: the two newest are kept.
    let mut cmd = command(&launcher_bin());
    cmd.args([
        "up",
        "--env",
        "closedrooms",
        "--steps",
        "1536",
        "--eval-episodes",
        "20",
    ])
    .args(["--agent-arg=--checkpoint-every=1", "--quiet", "--run-dir"])
    .arg(&run)
    .env("RUST_BACKTRACE", "0");
    Child::spawn(cmd, scratch.path(), "up").expect_success(RUN_TIMEOUT);
    let run_s = run.display().to_string();
    let r = launcher(
        &["eval", &run_s, "--episodes", "20"],
        scratch.path(),
        "eval",
        RUN_TIMEOUT,
    );
    assert!(r.status.success(), "eval failed\n{}", r.stderr);
    let evals = subdirs(&run, "eval-");
    assert_eq!(evals.len(), 1);
    let s = read_json(&evals[0].join("summary.json"));
    let used = s["checkpoints"]
        .as_array()
        .expect("summary.json names the checkpoints");
    assert_eq!(used.len(), 2, "{used:?}");
    for (k, c) in used.iter().enumerate() {
        let newest = "ckpt-00000003";
        let folder = run.join(format!("agent-{k}/checkpoints/{newest}"));
        assert_eq!(c["agent"], k as u64);
        assert_eq!(c["path"], format!("agent-{k}/checkpoints/{newest}"));
        assert_eq!(c["update"], 3);
        let state = read_json(&folder.join("state.json"));
        assert_eq!(c["env_step"], state["learner"]["global_step"]);
        assert!(json_u64(c, "/env_step") >= 1536, "{c}");
        assert_eq!(
            c["tensors_sha256"],
            sha256(&folder.join("tensors.safetensors"))
        );
        assert_eq!(c["state_sha256"], sha256(&folder.join("state.json")));
        assert!(c.get("skipped").is_none(), "{c}");
    }
    // agent 1's newest checkpoint cut in half: refused, naming the file, before anything
    // starts.
    let t = run.join("agent-1/checkpoints/ckpt-00000003/tensors.safetensors");
    let bytes = std::fs::read(&t).expect("tensors");
    std::fs::write(&t, &bytes[..bytes.len() / 2]).expect("cutting a checkpoint");
    let r = launcher(
        &["eval", &run_s, "--episodes", "20"],
        scratch.path(),
        "refused",
        RUN_TIMEOUT,
    );
    assert!(
        !r.status.success(),
        "a damaged newest checkpoint was evaluated"
    );
    assert!(r.stderr.contains(&t.display().to_string()), "{}", r.stderr);
    assert!(
        r.stderr.contains("--allow-older-checkpoint"),
        "{}",
        r.stderr
    );
    assert_eq!(
        subdirs(&run, "eval-").len(),
        1,
        "a refused evaluation made a folder"
    );
    // Allowed, the older one is evaluated, printed and recorded.
    let args = [
        "eval",
        &run_s,
        "--episodes",
        "20",
        "--allow-older-checkpoint",
    ];
    let r = launcher(&args, scratch.path(), "older", RUN_TIMEOUT);
    assert!(
        r.status.success(),
        "eval --allow-older-checkpoint failed\n{}",
        r.stderr
    );
    assert!(
        r.stderr
            .contains("passing over agent-1/checkpoints/ckpt-00000003"),
        "{}",
        r.stderr
    );
    let newer = subdirs(&run, "eval-")
        .into_iter()
        .find(|d| d != &evals[0])
        .expect("a second evaluation folder");
    let s = read_json(&newer.join("summary.json"));
    let c = &s["checkpoints"][1];
    assert_eq!(c["path"], "agent-1/checkpoints/ckpt-00000002");
    assert_eq!(c["update"], 2);
    assert_eq!(c["skipped"][0]["path"], "agent-1/checkpoints/ckpt-00000003");
    assert_eq!(s["checkpoints"][0]["update"], 3, "agent 0 keeps its newest");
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
    let before = processes_with(&[&run_id]);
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
    let after = processes_with(&[&run_id]);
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
