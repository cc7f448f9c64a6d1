//! A chaos soak (opt-in: `CLUSTERCOMM_SOAK=1`, about `CLUSTERCOMM_SOAK_MINUTES` minutes,
//! 30 by default): 4-agent Bottleneck runs on loopback, one after another until the time
//! is up, each under a random schedule (seeded by `CLUSTERCOMM_SOAK_SEED`, 1 by default)
//! of agent kills and restarts, pauses, delays, drops, env-server kills and restarts, and
//! two SIGKILLs of the launcher itself, each followed by `launcher up --resume`.
//!
//! At the end of each run: the run reached its budget and evaluated; no process of it
//! outlived a killed launcher; every checkpoint is readable; `metrics.csv` and
//! `episodes.csv` rows are whole and their counters go on (updates 1, 2, …; env steps
//! never back); every injected fault is in `summary.json`; the evaluation solves the
//! task. What it survived is printed. Without `CLUSTERCOMM_SOAK` it is reported ignored.

use std::path::Path;
use std::time::{Duration, Instant};

use e2e::*;
use libtest_mimic::{Arguments, Failed, Trial};

/// A small deterministic generator (SplitMix64): the schedule is the seed's.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n.max(1)
    }
}

const AGENTS: u64 = 4;
const BUDGET: u64 = 1_500_000;
const EVAL: u64 = 200;

/// The fault flags of one run: slots over 5–85 % of the budget, one fault each, windows
/// that never overlap; each agent has at most one delay and one drop.
fn schedule(rng: &mut Rng) -> (Vec<String>, Vec<&'static str>) {
    let slots = 10;
    let (from, span) = (BUDGET / 20, BUDGET * 8 / 10);
    let width = span / slots;
    let mut flags = Vec::new();
    let mut kinds = Vec::new();
    let (mut delayed, mut dropped) = ([false; AGENTS as usize], [false; AGENTS as usize]);
    for i in 0..slots {
        let t = from + i * width;
        let end = t + width / 2;
        let k = rng.below(AGENTS) as usize;
        let kind = match rng.below(6) {
            0 => {
                flags.push(format!("--kill={k}@{t}"));
                flags.push(format!("--restart={k}@{end}"));
                "agent kill and restart"
            }
            1 => {
                flags.push(format!("--pause={k}@{t}..{end}"));
                "pause"
            }
            2 if !delayed[k] => {
                delayed[k] = true;
                flags.push(format!("--delay={k}=5@{t}..{end}"));
                "delay"
            }
            3 if !dropped[k] => {
                dropped[k] = true;
                flags.push(format!("--drop={k}=0.5@{t}..{end}"));
                "drop"
            }
            4 => {
                flags.push(format!("--kill=env@{t}"));
                "env-server kill"
            }
            _ => {
                flags.push(format!("--restart=env@{t}"));
                "env-server restart"
            }
        };
        kinds.push(kind);
    }
    (flags, kinds)
}

/// The env steps agent 0 has acted (its newest metrics row).
fn acted(run: &Path) -> u64 {
    MetricsCsv::read(&run.join("agent-0/metrics.csv"))
        .ok()
        .and_then(|m| m.last("global_step"))
        .map_or(0, |x| x as u64)
}

/// A checkpoint folder is readable: `state.json` is JSON and `tensors.safetensors` has
/// a JSON header whose tensors lie inside the file.
fn check_checkpoint(dir: &Path) -> Result<(), String> {
    let state = std::fs::read_to_string(dir.join("state.json"))
        .map_err(|e| format!("{}: {e}", dir.display()))?;
    serde_json::from_str::<serde_json::Value>(&state)
        .map_err(|e| format!("{}/state.json: {e}", dir.display()))?;
    let t = std::fs::read(dir.join("tensors.safetensors"))
        .map_err(|e| format!("{}: {e}", dir.display()))?;
    let n = u64::from_le_bytes(t.get(..8).ok_or("short safetensors")?.try_into().unwrap());
    let body = 8 + n as usize;
    let header: serde_json::Value =
        serde_json::from_slice(t.get(8..body).ok_or("header past end")?)
            .map_err(|e| format!("{}: header: {e}", dir.display()))?;
    for (name, v) in header.as_object().into_iter().flatten() {
        if let Some(off) = v.get("data_offsets").and_then(|o| o.as_array()) {
            let end = off.get(1).and_then(|x| x.as_u64()).unwrap_or(u64::MAX);
            if body as u64 + end > t.len() as u64 {
                return Err(format!(
                    "{}: tensor {name} ends past the file",
                    dir.display()
                ));
            }
        }
    }
    Ok(())
}

/// What one run survived and what was checked.
#[derive(Default)]
struct Tally {
    faults: std::collections::BTreeMap<&'static str, u64>,
    launcher_kills: u64,
    absent_steps: u64,
    missed_actions: u64,
    checkpoints: u64,
    rows: u64,
}

fn one_run(scratch: &Scratch, round: u64, rng: &mut Rng, tally: &mut Tally) -> Result<(), Failed> {
    let run = scratch.join(format!("run-{round}"));
    let run_s = run.display().to_string();
    let (flags, kinds) = schedule(rng);
    for k in &kinds {
        *tally.faults.entry(k).or_default() += 1;
    }
    let mut args: Vec<String> = [
        "up",
        "--env",
        "bottleneck",
        "--agents",
        "4",
        "--comm",
        "cluster",
        "--quiet",
        "--agent-arg=--checkpoint-every=3",
    ]
    .map(String::from)
    .to_vec();
    args.extend([
        format!("--seed={}", 100 + round),
        format!("--steps={BUDGET}"),
        format!("--eval-episodes={EVAL}"),
        format!("--run-dir={run_s}"),
    ]);
    args.extend(flags.iter().cloned());
    eprintln!("[soak] run {round}: {}", flags.join(" "));
    let mut up = start_launcher(&args, scratch.path(), &format!("up-{round}"));
    // The launcher is SIGKILLed twice, at a random point of each third of the budget's
    // first two thirds, and the run resumed.
    for third in 0..2u64 {
        let at = BUDGET * third / 3 + rng.below(BUDGET / 3);
        let deadline = Instant::now() + Duration::from_secs(1200);
        while acted(&run) < at && up.try_status().is_none() {
            if Instant::now() > deadline {
                return Err(format!(
                    "run {round}: stuck before {at} env steps\n{}",
                    up.log_tail(30)
                )
                .into());
            }
            std::thread::sleep(Duration::from_millis(200));
        }
        if up.try_status().is_some() {
            break;
        }
        up.signal(libc::SIGKILL);
        up.wait_timeout(Duration::from_secs(5));
        tally.launcher_kills += 1;
        std::thread::sleep(Duration::from_secs(5));
        let left = processes_with(&[&run_s]);
        if !left.is_empty() {
            return Err(format!("run {round}: processes outlived the launcher: {left:?}").into());
        }
        eprintln!(
            "[soak] run {round}: launcher killed at {} env steps; resuming",
            acted(&run)
        );
        up = start_launcher(
            &["up", "--resume", &run_s, "--quiet"],
            scratch.path(),
            &format!("resume-{round}-{third}"),
        );
    }
    match up.wait_timeout(Duration::from_secs(2400)) {
        Some(s) if s.success() => {}
        s => {
            return Err(format!(
                "run {round}: the launcher ended with {s:?}\n{}",
                up.log_tail(40)
            )
            .into())
        }
    }
    let s = read_json(&run.join("summary.json"));
    let fail = |what: String| -> Result<(), Failed> { Err(format!("run {round}: {what}").into()) };
    if json_u64(&s, "/env_steps") < BUDGET || json_u64(&s, "/eval/episodes") != EVAL {
        return fail(format!("the budget or the evaluation was not reached: {s}"));
    }
    // Every injected fault is in summary.json, with what was done for it.
    let f = &s["faults"];
    let plan = f["plan"].as_array().map_or(0, Vec::len);
    let want_plan = flags.len();
    if plan != want_plan {
        return fail(format!("{plan} faults in the plan, {want_plan} given: {f}"));
    }
    let events = f["events"].as_array().map_or(0, Vec::len);
    let env_events = f["env_events"].as_array().map_or(0, Vec::len);
    let agent_acts = flags
        .iter()
        .filter(|x| !x.contains("env@") && (x.starts_with("--kill") || x.starts_with("--restart")))
        .count()
        + 2 * flags.iter().filter(|x| x.starts_with("--pause")).count();
    let env_acts = flags.iter().filter(|x| x.contains("env@")).count();
    // A resumption starts the agents again: an action due in the steps it redoes is done
    // once more, never less.
    if events < agent_acts || env_events < env_acts {
        return fail(format!(
            "{events} agent events for {agent_acts} actions, {env_events} env-server events for {env_acts}: {f}"
        ));
    }
    tally.absent_steps += json_u64s(f, "/absent_steps").iter().sum::<u64>();
    tally.missed_actions += json_u64s(f, "/missed_actions").iter().sum::<u64>();
    // Checkpoints, metrics and episodes.
    for k in 0..AGENTS {
        let dir = run.join(format!("agent-{k}"));
        for e in std::fs::read_dir(dir.join("checkpoints"))
            .into_iter()
            .flatten()
            .flatten()
        {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with("ckpt-") && !name.contains(".tmp") {
                check_checkpoint(&e.path())
                    .map_err(|e| Failed::from(format!("run {round}: {e}")))?;
                tally.checkpoints += 1;
            }
        }
        let m = MetricsCsv::read(&dir.join("metrics.csv"))
            .map_err(|e| Failed::from(format!("run {round}: {e}")))?;
        let updates: Vec<u64> = m
            .column("update")
            .into_iter()
            .flatten()
            .map(|u| u as u64)
            .collect();
        if updates.iter().zip(1..).any(|(&u, i)| u != i) {
            return fail(format!(
                "agent {k}'s updates do not go 1, 2, …: {updates:?}"
            ));
        }
        let steps: Vec<f64> = m.column("global_step").into_iter().flatten().collect();
        if steps.windows(2).any(|w| w[0] >= w[1]) {
            return fail(format!("agent {k}'s env steps go back"));
        }
        tally.rows += m.rows.len() as u64;
    }
    let episodes = std::fs::read_to_string(run.join("episodes.csv")).unwrap_or_default();
    if !episodes.ends_with('\n') {
        return fail("episodes.csv ends in a torn row".into());
    }
    let width = episodes.lines().next().map_or(0, |h| h.split(',').count());
    let mut last = 0u64;
    for (i, line) in episodes.lines().enumerate().skip(1) {
        let cells: Vec<&str> = line.split(',').collect();
        if cells.len() != width {
            return fail(format!("episodes.csv line {}: not whole: {line:?}", i + 1));
        }
        if cells[1] == "train" {
            let step: u64 = cells[0]
                .parse()
                .map_err(|_| format!("episodes.csv line {}: {line:?}", i + 1))?;
            if step < last {
                return fail(format!("episodes.csv goes back at line {}", i + 1));
            }
            last = step;
        }
        tally.rows += 1;
    }
    // The task is solved (the records: 1.00 on every seed without faults).
    let success = s
        .pointer("/eval/success_rate")
        .and_then(|v| v.as_f64())
        .unwrap_or(0.0);
    eprintln!("[soak] run {round}: evaluated at {success:.3} success");
    if success < 0.9 {
        // Which agent was missing or lost, if one was: its evaluation counters and log.
        let mut who = String::new();
        for k in 0..AGENTS {
            let c = std::fs::read_to_string(run.join(format!("agent-{k}/counters.json")))
                .ok()
                .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
                .map(|c| c["eval"].to_string())
                .unwrap_or_default();
            let log = std::fs::read_to_string(run.join(format!("logs/agent-{k}.log")))
                .unwrap_or_default();
            let tail: Vec<&str> = log.lines().rev().take(4).collect();
            who.push_str(&format!("\nagent {k}: eval {c}\n  {}", tail.join("\n  ")));
        }
        return fail(format!(
            "evaluated at {success:.3} success (want ≥ 0.9); eval {}; absent steps {:?}, \
             missed actions {:?}{who}",
            s["eval"],
            json_u64s(f, "/absent_steps"),
            json_u64s(f, "/missed_actions"),
        ));
    }
    Ok(())
}

fn soak() -> Result<(), Failed> {
    let _heavy = heavy_lock();
    let minutes: u64 = std::env::var("CLUSTERCOMM_SOAK_MINUTES")
        .ok()
        .and_then(|m| m.parse().ok())
        .unwrap_or(30);
    let seed: u64 = std::env::var("CLUSTERCOMM_SOAK_SEED")
        .ok()
        .and_then(|m| m.parse().ok())
        .unwrap_or(1);
    let mut rng = Rng(seed);
    let scratch = Scratch::new("soak");
    let end = Instant::now() + Duration::from_secs(minutes * 60);
    let mut tally = Tally::default();
    let mut round = 0;
    // At least one run, and another while time is left.
    while round == 0 || Instant::now() < end {
        // A failure panics, so that the scratch folder (the runs, their logs) is kept.
        if let Err(e) = one_run(&scratch, round, &mut rng, &mut tally) {
            panic!("{}", e.message().unwrap_or("the soak failed"));
        }
        round += 1;
    }
    eprintln!(
        "[soak] {round} runs survived: faults {:?}, launcher kills {}, absent agent lock-steps {}, \
         missed actions {}; {} checkpoints read, {} rows checked",
        tally.faults,
        tally.launcher_kills,
        tally.absent_steps,
        tally.missed_actions,
        tally.checkpoints,
        tally.rows
    );
    Ok(())
}

fn main() {
    let args = Arguments::from_args();
    let off = std::env::var_os("CLUSTERCOMM_SOAK").is_none_or(|v| v == "0");
    let trials =
        vec![Trial::test("a_chaos_soak_survives_every_fault_kind", soak).with_ignored_flag(off)];
    libtest_mimic::run(&args, trials).exit();
}
