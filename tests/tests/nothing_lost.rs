//! Nothing lost: an agent SIGKILLed at random moments of a real run —
//! while it starts, acts, updates, and in the middle of checkpoint writes — always leaves a
//! loadable checkpoint and a `metrics.csv` of whole rows, and restarted with `--resume` it
//! picks up from the checkpoint a reader finds.
//!
//! Agent 0 checkpoints after every update (`--checkpoint-every 1`) of 8-step rollouts, so
//! that checkpoint writes are frequent; it is killed 25 times (150 with
//! `CLUSTERCOMM_SLOW_TESTS=1`), each time in one of three ways: after a random delay from its
//! start, as soon as a checkpoint's temporary folder appears, or a few milliseconds after a
//! new metrics row (a checkpoint write follows every row).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use e2e::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

const COPIES: usize = 16;

/// A checkpoint folder that reads back: `state.json` parses, the safetensors file's header
/// parses and its tensors fill the file exactly, and the folder is named after the update
/// the state records.
fn check_checkpoint(folder: &Path) -> Result<u64, String> {
    let name = folder
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| format!("{}: no folder name", folder.display()))?;
    let state =
        std::fs::read(folder.join("state.json")).map_err(|e| format!("{name}/state.json: {e}"))?;
    let state: serde_json::Value =
        serde_json::from_slice(&state).map_err(|e| format!("{name}/state.json: {e}"))?;
    let update = state
        .pointer("/learner/update")
        .and_then(|v| v.as_u64())
        .ok_or_else(|| format!("{name}/state.json has no learner.update"))?;
    for key in ["/spec/agents", "/config", "/learner/global_step"] {
        state
            .pointer(key)
            .ok_or_else(|| format!("{name}/state.json has no {key}"))?;
    }
    if name != format!("ckpt-{update:08}") {
        return Err(format!("{name} holds the state of update {update}"));
    }
    let bytes = std::fs::read(folder.join("tensors.safetensors"))
        .map_err(|e| format!("{name}/tensors.safetensors: {e}"))?;
    let bad = |why: String| format!("{name}/tensors.safetensors ({} bytes): {why}", bytes.len());
    let n = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")) as usize)
        .ok_or_else(|| bad("shorter than its header length".into()))?;
    let header = bytes
        .get(8..8 + n)
        .ok_or_else(|| bad(format!("header of {n} bytes cut short")))?;
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(header).map_err(|e| bad(format!("header: {e}")))?;
    let data = bytes.len() - 8 - n;
    let mut end = 0;
    let mut tensors = 0;
    for (tname, t) in &header {
        if tname == "__metadata__" {
            continue;
        }
        let offsets: Vec<u64> = t["data_offsets"]
            .as_array()
            .map(|a| a.iter().filter_map(|x| x.as_u64()).collect())
            .unwrap_or_default();
        let elems: u64 = t["shape"]
            .as_array()
            .map(|a| a.iter().filter_map(|x| x.as_u64()).product())
            .ok_or_else(|| bad(format!("{tname}: no shape")))?;
        let size = match t["dtype"].as_str() {
            Some("F32" | "I32" | "U32") => 4,
            Some("F64" | "I64" | "U64") => 8,
            Some("F16" | "BF16" | "I16") => 2,
            Some("U8" | "I8" | "BOOL") => 1,
            other => return Err(bad(format!("{tname}: dtype {other:?}"))),
        };
        let [s, e] = offsets[..] else {
            return Err(bad(format!(
                "{tname}: data_offsets {:?}",
                t["data_offsets"]
            )));
        };
        if e < s || e - s != elems * size || e as usize > data {
            return Err(bad(format!(
                "{tname}: data_offsets {s}..{e} for {elems} × {size} bytes in {data} bytes of data"
            )));
        }
        end = end.max(e as usize);
        tensors += 1;
    }
    if tensors == 0 || end != data {
        return Err(bad(format!(
            "{tensors} tensors ending at {end}, {data} bytes of data"
        )));
    }
    Ok(update)
}

/// What a reader of the checkpoint folder finds, following the documented rule
/// (agent/src/checkpoint.rs): `LATEST` first, then the complete `ckpt-*` folders, newest
/// first.
struct Found {
    /// The update of the checkpoint a reader loads (`None`: there is none yet).
    update: Option<u64>,
    /// Why `LATEST` named a folder that does not read back (a reader then falls back to an
    /// older checkpoint).
    latest_broken: Option<String>,
    /// Names of the temporary files and folders of writers that were killed.
    temporaries: Vec<String>,
}

fn find_checkpoint(dir: &Path) -> Result<Found, String> {
    let mut candidates = Vec::new();
    let latest = std::fs::read_to_string(dir.join("LATEST")).ok();
    if let Some(name) = &latest {
        candidates.push(dir.join(name.trim()));
    }
    let mut folders: Vec<PathBuf> = Vec::new();
    let mut temporaries = Vec::new();
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let n = e.file_name().to_string_lossy().into_owned();
        if n.starts_with("ckpt-") {
            folders.push(e.path());
        } else if n.starts_with('.') {
            temporaries.push(n);
        }
    }
    folders.sort();
    let complete =
        |p: &PathBuf| p.join("tensors.safetensors").is_file() && p.join("state.json").is_file();
    candidates.extend(folders.iter().rev().filter(|p| complete(p)).cloned());
    let mut latest_broken = None;
    let mut errors = Vec::new();
    for (i, c) in candidates.iter().enumerate() {
        match check_checkpoint(c) {
            Ok(update) => {
                return Ok(Found {
                    update: Some(update),
                    latest_broken,
                    temporaries,
                })
            }
            Err(e) => {
                if i == 0 && latest.is_some() {
                    latest_broken = Some(e.clone());
                }
                errors.push(e);
            }
        }
    }
    if errors.is_empty() {
        Ok(Found {
            update: None,
            latest_broken,
            temporaries,
        })
    } else {
        Err(format!(
            "no readable checkpoint in {}: {errors:?}",
            dir.display()
        ))
    }
}

/// The update an agent's log says it resumed from: `Some(Some(u))` for "resumed … update=u",
/// `Some(None)` for a fresh start, `None` when it has not got that far.
fn resumed_from(log: &str) -> Option<Option<u64>> {
    for line in log.lines() {
        if line.contains("no checkpoint to resume from") {
            return Some(None);
        }
        if line.contains(" resumed") {
            let u = line
                .split_whitespace()
                .find_map(|w| w.strip_prefix("update="))
                .and_then(|v| v.parse().ok());
            return Some(u);
        }
    }
    None
}

/// metrics.csv rows so far (0 when there is no file yet).
fn metric_rows(path: &Path) -> usize {
    std::fs::read_to_string(path)
        .map(|t| t.lines().count().saturating_sub(1))
        .unwrap_or(0)
}

#[derive(Clone, Copy, Debug)]
enum Moment {
    /// A random delay after the start.
    Random(Duration),
    /// As soon as a checkpoint's temporary folder appears, after `skip` checkpoints of this
    /// incarnation completed.
    InCheckpointWrite { skip: usize },
    /// A few microseconds after the `skip + 1`-th new metrics row (a checkpoint write
    /// follows every row).
    AfterRow { skip: usize, delay: Duration },
}

/// Whether a checkpoint write of process `pid` is under way (its temporary folder exists).
fn writing(ckpts: &Path, pid: u32) -> bool {
    let pid = format!("-{pid}");
    std::fs::read_dir(ckpts)
        .into_iter()
        .flatten()
        .flatten()
        .any(|e| {
            let n = e.file_name().to_string_lossy().into_owned();
            n.starts_with(".ckpt-") && n.ends_with(&pid)
        })
}

#[test]
fn an_agent_killed_at_random_moments_leaves_a_loadable_checkpoint_and_whole_rows() {
    let _serial = heavy_lock();
    let slow = std::env::var_os("CLUSTERCOMM_SLOW_TESTS").is_some_and(|v| v == "1");
    let kills = if slow { 150 } else { 25 };
    let scratch = Scratch::new("nothinglost");
    let run = run_id("nothinglost");
    // A budget the run never reaches: the test ends it.
    let args = [
        "--env",
        "closedrooms",
        "--copies",
        &COPIES.to_string(),
        "--train-steps",
        "100000000",
        "--eval-episodes",
        "0",
        "--run-dir",
        &scratch.join("env").display().to_string(),
    ]
    .map(String::from);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let env = start_env_server(scratch.path(), "env-server", &run, &args);
    let dir0 = scratch.join("agent-0");
    let ckpts = dir0.join("checkpoints");
    let metrics = dir0.join("metrics.csv");
    let agent = |k: usize, extra: &[&str], name: &str| {
        let mut cmd = command(&agent_bin());
        cmd.args(["--run", &run, "--id", &k.to_string(), "--comm", "cluster"])
            .arg("--run-dir")
            .arg(scratch.join(format!("agent-{k}")))
            .args(["--connect", &env.endpoint])
            .args(extra);
        Child::spawn(cmd, scratch.path(), name)
    };
    let _agent1 = agent(1, &[], "agent-1");
    let victim_flags = ["--resume", "--checkpoint-every", "1", "--num-steps", "8"];

    let seed: u64 = rand::rng().random();
    eprintln!("[e2e] nothing lost: {kills} kills, seed {seed}");
    let mut rng = StdRng::seed_from_u64(seed);
    let started = Instant::now();
    let mut expected_resume: Option<u64> = None;
    let mut last_update: Option<u64> = None;
    let (mut mid_write, mut verified, mut fallbacks) = (0, 0, Vec::new());
    let mut moments = Vec::new();
    for i in 0..kills {
        let mut a0 = agent(0, &victim_flags, &format!("agent-0-{i:03}"));
        let moment = match rng.random_range(0..3) {
            0 => Moment::Random(Duration::from_millis(rng.random_range(0..4000))),
            1 => Moment::InCheckpointWrite {
                skip: rng.random_range(0..3),
            },
            _ => Moment::AfterRow {
                skip: rng.random_range(0..3),
                delay: Duration::from_micros(rng.random_range(0..4000)),
            },
        };
        moments.push(moment);
        let give_up = Instant::now() + Duration::from_secs(20);
        let running = |a: &mut Child| Instant::now() < give_up && a.try_status().is_none();
        match moment {
            Moment::Random(d) => std::thread::sleep(d),
            Moment::InCheckpointWrite { skip } => {
                let latest = || std::fs::read_to_string(ckpts.join("LATEST")).ok();
                let (mut seen, mut done) = (latest(), 0);
                while running(&mut a0) && !(done >= skip && writing(&ckpts, a0.pid())) {
                    let now = latest();
                    if now != seen {
                        seen = now;
                        done += 1;
                    }
                    std::thread::sleep(Duration::from_micros(200));
                }
            }
            Moment::AfterRow { skip, delay } => {
                let rows = metric_rows(&metrics) + skip;
                while running(&mut a0) && metric_rows(&metrics) <= rows {
                    std::thread::sleep(Duration::from_micros(200));
                }
                let until = Instant::now() + delay;
                while Instant::now() < until {
                    std::hint::spin_loop();
                }
            }
        }
        assert!(
            a0.try_status().is_none(),
            "kill {i}: agent 0 exited by itself before the kill ({moment:?})\n{}",
            a0.log_tail(30)
        );
        let pid = a0.pid();
        a0.kill();
        let log = a0.stderr();

        // It resumed from what a reader found after the previous kill.
        if let Some(from) = resumed_from(&log) {
            assert_eq!(
                from,
                expected_resume,
                "kill {i}: resumed from {from:?}, the checkpoint folder held {expected_resume:?}\n{}",
                a0.log_tail(20)
            );
            verified += 1;
        }
        assert!(
            !log.contains("unreadable checkpoint"),
            "kill {i}: the agent met an unreadable checkpoint\n{}",
            a0.log_tail(20)
        );
        // What the kill left: a loadable checkpoint (once there was one) and whole rows.
        let found =
            find_checkpoint(&ckpts).unwrap_or_else(|e| panic!("kill {i} ({moment:?}): {e}"));
        if let Some(why) = &found.latest_broken {
            fallbacks.push(format!("kill {i} ({moment:?}): {why}"));
        }
        if found
            .temporaries
            .iter()
            .any(|t| t.ends_with(&format!("-{pid}")))
        {
            mid_write += 1;
        }
        assert!(
            found.update >= last_update,
            "kill {i} ({moment:?}): the newest loadable checkpoint went back from {last_update:?} to {:?}",
            found.update
        );
        last_update = found.update;
        expected_resume = found.update;
        if metrics.exists() {
            let m =
                MetricsCsv::read(&metrics).unwrap_or_else(|e| panic!("kill {i} ({moment:?}): {e}"));
            assert!(
                m.col("update").is_some(),
                "kill {i}: metrics.csv header {:?}",
                m.header
            );
        }
        let strays: Vec<String> = std::fs::read_dir(&dir0)
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with("metrics.") && n != "metrics.csv")
            .collect();
        assert!(
            strays.is_empty(),
            "kill {i}: metrics went to another file: {strays:?}"
        );
    }

    // A last incarnation resumes, trains on and leaves cleanly at SIGTERM.
    let mut a0 = agent(0, &victim_flags, "agent-0-last");
    let rows = metric_rows(&metrics);
    assert!(
        wait_until(RUN_TIMEOUT, || metric_rows(&metrics) >= rows + 2),
        "the last incarnation did not train\n{}",
        a0.log_tail(20)
    );
    assert_eq!(resumed_from(&a0.stderr()), Some(expected_resume));
    a0.signal(libc::SIGTERM);
    a0.expect_success(START_TIMEOUT);
    let m = MetricsCsv::read(&metrics).unwrap_or_else(|e| panic!("{e}"));
    let found = find_checkpoint(&ckpts).unwrap_or_else(|e| panic!("{e}"));
    let last_row = m.last("update").map(|u| u as u64);
    assert_eq!(
        found.update, last_row,
        "after a clean exit the checkpoint is of the last update"
    );
    assert!(found.latest_broken.is_none());
    // Whole rows, but an update done again after a resume is a row again.
    let updates: Vec<u64> = m
        .column("update")
        .iter()
        .map(|u| u.unwrap_or(-1.0) as u64)
        .collect();
    let mut seen = std::collections::BTreeSet::new();
    let repeated = updates.iter().filter(|u| !seen.insert(**u)).count();
    let by_kind = |f: fn(&Moment) -> bool| moments.iter().filter(|m| f(m)).count();
    eprintln!(
        "[e2e] nothing lost: {kills} kills in {:.1} s ({} random, {} in a checkpoint write, {} after a row); \
         {mid_write} were in a checkpoint write (left its temporary files); {verified} restarts checked against the folder; \
         LATEST unreadable {} times; last checkpoint update {:?}; {} metrics rows, {repeated} of them repeat an update",
        started.elapsed().as_secs_f64(),
        by_kind(|m| matches!(m, Moment::Random(_))),
        by_kind(|m| matches!(m, Moment::InCheckpointWrite { .. })),
        by_kind(|m| matches!(m, Moment::AfterRow { .. })),
        fallbacks.len(),
        found.update,
        m.rows.len(),
    );
    for f in &fallbacks {
        eprintln!("[e2e] nothing lost: fell back: {f}");
    }
    assert!(
        last_update.is_some(),
        "no checkpoint was ever written: the kills came too early to test anything"
    );
    assert!(
        mid_write >= 1,
        "no kill landed in a checkpoint write: the test did not test what it says"
    );
    drop(env);
}
