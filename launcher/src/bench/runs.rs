//! The acting-only and training runs: real `env-server` and `agent` processes.

use std::time::{Duration, Instant, SystemTime};

use anyhow::{bail, Context, Result};
use env_server::cli::EnvArgs;
use protocol::Keys;
use runfiles::counters::AgentCounters;
use runfiles::metrics::MetricsTable;
use runfiles::report::ServeReport;

use super::procfs::{kb_to_mb, ChildKind, Sampler};
use super::stats::percentiles;
use super::team::{TeamFigure, TEAM_ENV};
use super::{ActingFigure, Ctx, RunCpu, RunRss, TrainingFigure, ENV};
use crate::progress::Progress;
use crate::run::{self, Outcome, RunConfig};
use crate::summary;

fn run_config(ctx: &Ctx, name: &str, agents: usize, copies: usize) -> Result<RunConfig> {
    run_config_of(ctx, name, ENV, ctx.comm, agents, copies)
}

/// The run `name` on `env` with `agents` agents in mode `comm` and `copies` copies, in
/// `ctx`'s folder, with `ctx`'s binaries and zenoh configuration.
fn run_config_of(
    ctx: &Ctx,
    name: &str,
    env: &str,
    comm: protocol::CommMode,
    agents: usize,
    copies: usize,
) -> Result<RunConfig> {
    let run_dir = ctx.dir.join(name);
    let zenoh_arg = ctx
        .zenoh_config
        .as_ref()
        .map(|c| format!("--zenoh-config={}", c.display()));
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let mut ports = crate::cli::endpoints(agents + 1)?;
    Ok(RunConfig {
        run_id: format!("bench-{name}-{:08x}", rand::random::<u32>()),
        env: EnvArgs::named(env, Some(agents)),
        agents,
        comm,
        steps: 0,
        copies,
        seed: 0,
        eval_episodes: 0,
        listen: ports.remove(0),
        agent_listen: ports,
        run_dir,
        agent_args: zenoh_arg.clone().into_iter().collect(),
        env_args: zenoh_arg.into_iter().collect(),
        resume: false,
        bin_dir: ctx.bin_dir.clone(),
        env_out: None,
        faults: Default::default(),
        build: bus::build_info::current(),
        open_team: None,
        checkpoints: Vec::new(),
    })
}

/// What one launched run left behind.
struct Launched {
    /// The env server's `env-stats.json`.
    report: ServeReport,
    /// Each agent's peak resident memory, MB, by id.
    agent_rss: Vec<f64>,
    /// CPU seconds (user + system) of the env server and of each agent within the
    /// measured phase: the window of wall time that ended when the env server wrote its
    /// report and lasted as long as the phase (0 where the samples do not cover it).
    cpu: RunCpu,
}

/// Runs `cfg` as `launcher up` would (a quiet progress watcher on the bus included) while
/// sampling the memory and CPU time of the children; their CPU time is measured over the
/// last `phase(report)` seconds before the env server wrote its report.
fn launch(ctx: &Ctx, cfg: &RunConfig, phase: fn(&ServeReport) -> f64) -> Result<Launched> {
    cfg.write(&cfg.run_dir)?;
    let keys = Keys::new(&cfg.run_id)?;
    let session = bus::open(&bus::ZenohArgs {
        connect: vec![cfg.listen.clone()],
        ..Default::default()
    })
    .ok();
    let sampler = Sampler::start(1 + cfg.agents);
    let mut progress = Progress::new(session.as_ref(), &keys, cfg.steps, cfg.eval_episodes, true);
    let outcome = run::launch(cfg, ctx.cancel, &mut progress);
    drop(progress);
    let procs = sampler.stop();
    if let Some(s) = session {
        bus::close(s, Duration::from_secs(1));
    }
    if outcome? == Outcome::Interrupted {
        bail!("interrupted");
    }
    let path = cfg.run_dir.join("env-stats.json");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let report: ServeReport =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    // The report is written the moment the measured phase ends.
    let secs = phase(&report);
    let window = std::fs::metadata(&path)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|end| {
            let len = Duration::try_from_secs_f64(secs).ok()?;
            Some((end.checked_sub(len)?, end))
        });
    let mut agent_rss = vec![0.0; cfg.agents];
    let mut cpu = RunCpu {
        env_server: 0.0,
        agents: vec![0.0; cfg.agents],
    };
    for p in procs.values() {
        let used = window.and_then(|(a, b)| Some(cpu_at(&p.cpu, b)? - cpu_at(&p.cpu, a)?));
        match p.kind {
            Some(ChildKind::Agent(k)) if k < cfg.agents => {
                agent_rss[k] = kb_to_mb(p.kb).max(agent_rss[k]);
                cpu.agents[k] = used.unwrap_or(0.0);
            }
            Some(_) => cpu.env_server = used.unwrap_or(0.0),
            None => {}
        }
    }
    Ok(Launched {
        report,
        agent_rss,
        cpu,
    })
}

/// CPU seconds at time `t`, interpolated linearly between the samples around it; `None`
/// when `t` is outside the samples.
fn cpu_at(samples: &[(SystemTime, f64)], t: SystemTime) -> Option<f64> {
    let i = samples.iter().position(|(at, _)| *at >= t)?;
    let (t1, c1) = samples[i];
    if i == 0 {
        return (t1 == t).then_some(c1);
    }
    let (t0, c0) = samples[i - 1];
    let span = t1.duration_since(t0).ok()?.as_secs_f64();
    let part = t.duration_since(t0).ok()?.as_secs_f64();
    Some(if span > 0.0 {
        c0 + (c1 - c0) * part / span
    } else {
        c1
    })
}

pub(super) fn acting_run(
    ctx: &Ctx,
    agents: usize,
    copies: usize,
    seconds: f64,
) -> Result<ActingFigure> {
    let mut cfg = run_config(ctx, &format!("acting-{agents}a-{copies}c"), agents, copies)?;
    // Fresh agents in the evaluation phase: they act (and speak) but never learn; the
    // episode count is out of reach, the time limit ends the phase.
    cfg.eval_episodes = 1_000_000_000;
    cfg.env_args
        .extend(["--eval-seconds".into(), seconds.to_string()]);
    let l = launch(ctx, &cfg, |r| r.eval_seconds)?;
    let r = &l.report;
    if r.eval_lock_steps == 0 || r.eval_seconds <= 0.0 || r.lockstep.samples == 0 {
        bail!(
            "the acting run {} timed nothing (lock-steps {}, {} s)",
            cfg.run_dir.display(),
            r.eval_lock_steps,
            r.eval_seconds
        );
    }
    Ok(ActingFigure {
        agents,
        copies,
        lock_steps: r.eval_lock_steps,
        seconds: r.eval_seconds,
        lockstep_us_p50: r.lockstep.p50_us,
        lockstep_us_p99: r.lockstep.p99_us,
        acting_env_steps_per_sec: (r.eval_lock_steps * copies as u64) as f64 / r.eval_seconds,
        missed_actions: r.counters.missed_actions.iter().sum(),
        cpu_us_per_lock_step: RunCpu {
            env_server: l.cpu.env_server * 1e6 / r.eval_lock_steps as f64,
            agents: l
                .cpu
                .agents
                .iter()
                .map(|c| c * 1e6 / r.eval_lock_steps as f64)
                .collect(),
        },
        cpu_multiple_of_echo: RunCpu::default(),
        peak_rss_mb: RunRss {
            env_server: kb_to_mb(r.peak_rss_kb),
            agents: l.agent_rss.clone(),
        },
    })
}

pub(super) fn training_run(
    ctx: &Ctx,
    agents: usize,
    copies: usize,
    steps: u64,
) -> Result<TrainingFigure> {
    let mut cfg = run_config(ctx, &format!("train-{agents}a-{copies}c"), agents, copies)?;
    cfg.steps = steps;
    let start = Instant::now();
    let Launched {
        report: r,
        agent_rss,
        cpu,
    } = launch(ctx, &cfg, |r| r.train_seconds)?;
    let per_step = |c: f64| c * 1e6 / r.train_env_steps.max(1) as f64;
    // The same figure `launcher up` reports, from the same file.
    let s = summary::write(&cfg, start.elapsed().as_secs_f64())?;
    let mut all = Vec::new();
    let mut per_agent = Vec::new();
    let mut updates = Vec::new();
    let mut share = 0.0;
    for k in 0..agents {
        let path = cfg.run_dir.join(format!("agent-{k}")).join("metrics.csv");
        let table =
            MetricsTable::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let mut ms = table
            .finite("time/update_ms")
            .with_context(|| format!("{} has no time/update_ms column", path.display()))?;
        if ms.is_empty() {
            bail!("{} has no update rows", path.display());
        }
        share += ms.iter().sum::<f64>() / 1e3 / r.train_seconds.max(1e-9);
        all.extend_from_slice(&ms);
        updates.push(ms.len() as u64);
        per_agent.push(percentiles(&mut ms).p50);
    }
    Ok(TrainingFigure {
        agents,
        copies,
        env_steps: s.env_steps,
        seconds: r.train_seconds,
        training_env_steps_per_sec: s.env_steps_per_sec,
        ppo_update_ms: percentiles(&mut all).p50,
        ppo_update_ms_per_agent: per_agent,
        updates_per_agent: updates,
        update_share: share / agents.max(1) as f64,
        lockstep_us_p50: r.lockstep.p50_us,
        lockstep_us_p99: r.lockstep.p99_us,
        missed_actions: r.counters.missed_actions.iter().sum(),
        cpu_us_per_env_step: RunCpu {
            env_server: per_step(cpu.env_server),
            agents: cpu.agents.iter().map(|&c| per_step(c)).collect(),
        },
        peak_rss_mb: RunRss {
            env_server: kb_to_mb(r.peak_rss_kb),
            agents: agent_rss,
        },
    })
}

/// A training run of a big team (`team::TEAM_ENV`, `agents` players, mode `comm`, the
/// set message encoder where it talks, as docs/SCALING.md runs them) for `steps` env
/// steps: its rate, lock-step latency, each process's CPU per lock-step and the messages'
/// deliveries per lock-step, counted from the agents' `counters.json`.
pub(super) fn team_run(
    ctx: &Ctx,
    agents: usize,
    comm: protocol::CommMode,
    copies: usize,
    steps: u64,
) -> Result<TeamFigure> {
    let name = format!("team-{agents}a-{}", comm.as_str());
    let mut cfg = run_config_of(ctx, &name, TEAM_ENV, comm, agents, copies)?;
    cfg.steps = steps;
    if comm.communicates() {
        cfg.agent_args.push("--msg-encoder=set".into());
    }
    let start = Instant::now();
    let Launched {
        report: r,
        agent_rss,
        cpu,
    } = launch(ctx, &cfg, |r| r.train_seconds)?;
    let s = summary::write(&cfg, start.elapsed().as_secs_f64())?;
    let lock_steps = r.train_env_steps / copies.max(1) as u64;
    if lock_steps == 0 || r.train_seconds <= 0.0 {
        bail!(
            "the team run {} trained no lock-step",
            cfg.run_dir.display()
        );
    }
    let mut sent = 0u64;
    let mut silences = 0u64;
    for k in 0..agents {
        let dir = cfg.run_dir.join(format!("agent-{k}"));
        let c = AgentCounters::read(&dir, false)
            .with_context(|| format!("reading {}/counters.json", dir.display()))?;
        sent += c.train.msg_payloads;
        silences += c.train.silences_received;
    }
    let per = |c: f64| c * 1e6 / lock_steps as f64;
    Ok(TeamFigure {
        agents,
        copies,
        comm: comm.as_str().into(),
        env_steps: s.env_steps,
        lock_steps,
        seconds: r.train_seconds,
        training_env_steps_per_sec: s.env_steps_per_sec,
        lockstep_us_p50: r.lockstep.p50_us,
        lockstep_us_p99: r.lockstep.p99_us,
        missed_actions: r.counters.missed_actions.iter().sum(),
        deliveries_per_lock_step: (sent * agents.saturating_sub(1) as u64) as f64
            / lock_steps as f64,
        silences_per_lock_step: silences as f64 / lock_steps as f64,
        cpu_us_per_lock_step: RunCpu {
            env_server: per(cpu.env_server),
            agents: cpu.agents.iter().map(|&c| per(c)).collect(),
        },
        cpu_us_per_delivery: None,
        peak_rss_mb: RunRss {
            env_server: kb_to_mb(r.peak_rss_kb),
            agents: agent_rss,
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_time_is_interpolated_between_samples() {
        let t0 = SystemTime::UNIX_EPOCH + Duration::from_secs(100);
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        let samples = [(at(0), 1.0), (at(100), 1.5), (at(200), 1.5)];
        assert_eq!(cpu_at(&samples, at(0)), Some(1.0));
        assert_eq!(cpu_at(&samples, at(50)), Some(1.25));
        assert_eq!(cpu_at(&samples, at(150)), Some(1.5));
        assert_eq!(cpu_at(&samples, at(300)), None, "after the last sample");
        assert_eq!(cpu_at(&samples, at(0) - Duration::from_millis(1)), None);
    }
}
