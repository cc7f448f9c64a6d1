//! `summary.json` and the evaluation table printed at the end of a run.

use std::path::Path;

use anyhow::{Context, Result};
use runfiles::counters::AgentCounters;
use runfiles::report::{EpisodeSummary, Membership, ServeReport};
use serde::{Deserialize, Serialize};

use crate::run::RunConfig;

/// `summary.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Summary {
    /// Environment name.
    pub env: String,
    /// Agents N.
    pub agents: usize,
    /// Communication mode.
    pub comm: protocol::CommMode,
    /// Seed.
    pub seed: u64,
    /// Training env steps done (lock-steps × copies).
    pub env_steps: u64,
    /// Wall time of the whole run (start to last process gone), seconds.
    pub wall_seconds: f64,
    /// Training env steps per second over the training phase, updates included.
    pub env_steps_per_sec: f64,
    /// Evaluation results.
    #[serde(default)]
    pub eval: Option<EpisodeSummary>,
    /// The last 10% of training episodes.
    #[serde(default)]
    pub train_last: EpisodeSummary,
    /// Missed actions per agent.
    #[serde(default)]
    pub missed_actions: Vec<u64>,
    /// Lock-steps each agent was absent for (no liveliness token), per agent; empty in
    /// run folders written before it was recorded.
    #[serde(default)]
    pub absent_steps: Vec<u64>,
    /// Bad payloads dropped by the env server.
    #[serde(default)]
    pub malformed: u64,
    /// Lock-step latency (obs published → all actions in) while everyone acted, µs.
    #[serde(default)]
    pub lockstep_us_p50: f64,
    /// 99th percentile of the same.
    #[serde(default)]
    pub lockstep_us_p99: f64,
    /// What was sent on each topic, per agent (from each agent's `counters.json`).
    #[serde(default)]
    pub bandwidth: Option<Bandwidth>,
    /// The channel's shape and the content bits of an evaluation message (agent 0's;
    /// absent in run folders written before it was recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub channel: Option<Channel>,
    /// Injected faults and what they cost (only when faults were given).
    #[serde(default)]
    pub faults: Option<FaultsSummary>,
    /// The build that ran it: the one commit of the env server and agents that learned
    /// and acted ([`Binaries::common`]), [`MIXED`] where they differ, the launcher's
    /// (`config.json`) where they did not record theirs; `unknown` in run folders written
    /// before builds were recorded.
    #[serde(default)]
    pub build: bus::BuildInfo,
    /// The build of each process, from `env-stats.json` and each agent's `counters.json`.
    #[serde(default)]
    pub binaries: Option<Binaries>,
    /// What the env server process cost (absent in run folders written before it was
    /// recorded); the agents' costs are in `bandwidth`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub env_server: Option<ProcessCost>,
    /// Open teams (`--max-agents`): the members at the start and every join and leave the
    /// env server saw, with the stalled lock-steps of each; the success before, during
    /// and after each is in `faults.cost`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub membership: Option<Membership>,
    /// An evaluation's: the checkpoint each agent was evaluated from (its folder, update,
    /// env step and file hashes, and any newer one passed over with
    /// `--allow-older-checkpoint`); empty after training.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub checkpoints: Vec<crate::checkpoints::CheckpointUsed>,
    /// Each `launcher up --resume` of the run, oldest first: the env step it went on
    /// from and each agent's checkpoint (`resumptions.json`); empty for a run that ran
    /// in one go. The counters, `episodes.csv` and the training figures cover the whole
    /// run; `wall_seconds` and the processes' costs the last launch.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub resumptions: Vec<crate::resume::Resumption>,
}

/// One process's CPU time and memory over a run.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct ProcessCost {
    /// Lock-steps of the run (training and evaluation).
    pub lock_steps: u64,
    /// CPU time (user + system, every thread), seconds.
    pub cpu_seconds: f64,
    /// The same per lock-step, µs.
    pub cpu_us_per_lock_step: f64,
    /// Peak resident memory (VmHWM), MiB.
    pub peak_rss_mb: f64,
}

/// CPU µs per lock-step of `cpu_seconds` over `lock_steps` (`None` without lock-steps).
fn per_lock_step(cpu_seconds: f64, lock_steps: u64) -> Option<f64> {
    (lock_steps > 0).then(|| cpu_seconds * 1e6 / lock_steps as f64)
}

impl Summary {
    /// Reads `run_dir/summary.json`, the one reader of that file: fields added since a
    /// run folder was written take their defaults, so older folders and the compact
    /// records read too.
    pub fn read(run_dir: &Path) -> Result<Summary> {
        crate::run::read_json(
            &run_dir.join("summary.json"),
            "the launcher writes it when a run ends; rerun this cell",
            "not a launcher summary; delete the cell folder to rerun it",
        )
    }
}

/// The commit recorded for a run whose processes were built from different commits.
pub const MIXED: &str = "mixed";

/// The builds of a run's processes.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Binaries {
    /// The launcher (the same as `config.json`'s `build`).
    pub launcher: bus::BuildInfo,
    /// The env server (`unknown` where it did not record it).
    pub env_server: bus::BuildInfo,
    /// Each agent, in id order (`unknown` where it did not record it).
    pub agents: Vec<bus::BuildInfo>,
    /// How each agent computed its floats, in id order: its pinned settings, MKL's
    /// branch and version, libtorch's version and the CPU (`None` where it did not
    /// record them).
    #[serde(default)]
    pub numerics: Vec<Option<protocol::build::Numerics>>,
}

impl Binaries {
    /// The build of the env server and the agents when all of them recorded the same one;
    /// a build with the commit [`MIXED`] when their commits differ; `None` when none of
    /// them recorded one.
    pub fn common(&self) -> Option<bus::BuildInfo> {
        let known: Vec<&bus::BuildInfo> = std::iter::once(&self.env_server)
            .chain(&self.agents)
            .filter(|b| b.commit != bus::build_info::UNKNOWN)
            .collect();
        let first = known.first()?;
        if known.iter().all(|b| b.commit == first.commit) {
            let dirty = if known.iter().any(|b| b.dirty == Some(true)) {
                Some(true)
            } else {
                first.dirty
            };
            Some(bus::BuildInfo {
                commit: first.commit.clone(),
                dirty,
            })
        } else {
            Some(bus::BuildInfo {
                commit: MIXED.to_owned(),
                dirty: None,
            })
        }
    }
}

/// Bytes and payloads per agent per lock-step and per env step, by topic (payload bytes,
/// our 4-byte header included; zenoh's own framing is not in these numbers).
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct Bandwidth {
    /// Phase the numbers are from (`train` or `eval`).
    pub phase: String,
    /// Copies B (env steps per lock-step).
    pub copies: usize,
    /// Per agent.
    pub agents: Vec<AgentBandwidth>,
}

/// The channel of a run: what one message is made of, and what it carries.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Channel {
    /// Codebook size K (the agents' `--k`, also where the mode has no codebook).
    pub k: usize,
    /// Indices per discrete message M.
    pub msg_indices: usize,
    /// Bits of content per agent per env step at evaluation: M·⌈log2 K⌉ for ClusterComm,
    /// 1024 for LatentComm's 32 floats, 0 for NoComm (framing not counted; the measured
    /// wire bits are in `bandwidth`).
    pub bits_per_env_step: f64,
}

/// One agent's traffic in one phase.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct AgentBandwidth {
    /// Agent id.
    pub agent: usize,
    /// Lock-steps acted.
    pub steps: u64,
    /// Discrete topic: payloads and bytes per lock-step, bits per env step.
    pub msg_payloads_per_step: f64,
    /// Bytes per lock-step on the discrete topic.
    pub msg_bytes_per_step: f64,
    /// Bits per env copy per step on the discrete topic (⌈log2 K⌉ bits of content + framing).
    pub msg_bits_per_env_step: f64,
    /// Latent topic: payloads per lock-step.
    pub latent_payloads_per_step: f64,
    /// Bytes per lock-step on the latent topic.
    pub latent_bytes_per_step: f64,
    /// Bits per env copy per step on the latent topic.
    pub latent_bits_per_env_step: f64,
    /// Centroid exchanges (CentroidComm evaluation) and their bytes.
    pub centroid_payloads: u64,
    /// Bytes of the centroid exchanges.
    pub centroid_bytes: u64,
    /// Action bytes per lock-step.
    pub act_bytes_per_step: f64,
    /// Messages lost on purpose.
    pub dropped: u64,
    /// Steps held back on purpose.
    pub delayed: u64,
    /// Other agents' messages heard as silence.
    pub silences_received: u64,
    /// Peak resident memory of the agent process, MiB.
    pub peak_rss_mb: Option<f64>,
    /// CPU time of the agent process (user + system, every thread) up to its last
    /// `counters.json`, seconds.
    pub cpu_seconds: Option<f64>,
    /// The same per lock-step of the run (training and evaluation).
    pub cpu_us_per_lock_step: Option<f64>,
}

/// `summary.json` "faults".
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct FaultsSummary {
    /// The faults asked for.
    pub plan: Vec<crate::faults::Fault>,
    /// What the launcher did (env step, agent, action).
    pub events: Vec<(u64, usize, String)>,
    /// Kills per agent (restarts included).
    pub kills: Vec<u64>,
    /// Restarts per agent.
    pub restarts: Vec<u64>,
    /// Pauses per agent.
    pub pauses: Vec<u64>,
    /// Actions that missed the env server's deadline, per agent.
    pub missed_actions: Vec<u64>,
    /// Lock-steps each agent was absent for (no liveliness token).
    pub absent_steps: Vec<u64>,
    /// Messages heard as silence, per agent (training and evaluation).
    pub silences_received: Vec<u64>,
    /// Messages lost on purpose, per agent.
    pub dropped_messages: Vec<u64>,
    /// Steps held back on purpose, per agent.
    pub delayed_steps: Vec<u64>,
    /// Env servers started in place of one that died or was killed (each took the run
    /// over, the agents carrying on).
    #[serde(skip_serializing_if = "is_zero")]
    pub env_restarts: u64,
    /// Of those, env servers that died on their own.
    #[serde(skip_serializing_if = "is_zero")]
    pub env_crashes: u64,
    /// `(env step, what)` of every kill, death and restart of the env server.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub env_events: Vec<(u64, String)>,
    /// Training episodes the env server had in flight when it went down: cut, never
    /// finished, in no row of `episodes.csv`.
    #[serde(skip_serializing_if = "is_zero")]
    pub cut_episodes: u64,
    /// Training success before, during and after each fault.
    pub cost: Vec<crate::faults::FaultCost>,
}

fn is_zero(x: &u64) -> bool {
    *x == 0
}

/// The builds the env server and each agent recorded (unknown where one did not).
fn binaries(cfg: &RunConfig, r: &ServeReport) -> Binaries {
    let eval_only = cfg.steps == 0;
    let counters: Vec<Option<AgentCounters>> = (0..cfg.agents)
        .map(|k| AgentCounters::read(&cfg.run_dir.join(format!("agent-{k}")), eval_only))
        .collect();
    Binaries {
        launcher: cfg.build.clone(),
        env_server: r.build.clone(),
        agents: counters
            .iter()
            .map(|c| c.as_ref().map(|c| c.build.clone()).unwrap_or_default())
            .collect(),
        numerics: counters
            .into_iter()
            .map(|c| c.and_then(|c| c.numerics))
            .collect(),
    }
}

/// The channel of a run from agent 0's counters (`None` where it wrote none).
pub fn channel(cfg: &RunConfig) -> Option<Channel> {
    let c = AgentCounters::read(&cfg.run_dir.join("agent-0"), cfg.steps == 0)?;
    Some(Channel {
        k: c.k,
        msg_indices: c.msg_indices,
        bits_per_env_step: c.eval_message_bits(),
    })
}

/// Bandwidth of a run of `lock_steps` from its agents' counters (`None` if an agent wrote
/// none).
pub fn bandwidth(cfg: &RunConfig, lock_steps: u64) -> Option<Bandwidth> {
    let eval_only = cfg.steps == 0;
    let mut agents = Vec::new();
    for k in 0..cfg.agents {
        let c = AgentCounters::read(&cfg.run_dir.join(format!("agent-{k}")), eval_only)?;
        let p = if eval_only { &c.eval } else { &c.train };
        let per = |x: u64| {
            if p.steps == 0 {
                0.0
            } else {
                x as f64 / p.steps as f64
            }
        };
        let bits = |x: u64| per(x) * 8.0 / cfg.copies.max(1) as f64;
        agents.push(AgentBandwidth {
            agent: k,
            steps: p.steps,
            msg_payloads_per_step: per(p.msg_payloads),
            msg_bytes_per_step: per(p.msg_bytes),
            msg_bits_per_env_step: bits(p.msg_bytes),
            latent_payloads_per_step: per(p.latent_payloads),
            latent_bytes_per_step: per(p.latent_bytes),
            latent_bits_per_env_step: bits(p.latent_bytes),
            centroid_payloads: c.train.centroid_payloads + c.eval.centroid_payloads,
            centroid_bytes: c.train.centroid_bytes + c.eval.centroid_bytes,
            act_bytes_per_step: per(p.act_bytes),
            dropped: c.train.dropped + c.eval.dropped,
            delayed: c.train.delayed + c.eval.delayed,
            silences_received: c.train.silences_received + c.eval.silences_received,
            peak_rss_mb: c.peak_rss_mb,
            cpu_seconds: c.cpu_seconds,
            cpu_us_per_lock_step: c.cpu_seconds.and_then(|s| per_lock_step(s, lock_steps)),
        });
    }
    Some(Bandwidth {
        phase: if eval_only { "eval" } else { "train" }.into(),
        copies: cfg.copies,
        agents,
    })
}

fn faults_summary(
    cfg: &RunConfig,
    r: &ServeReport,
    bw: Option<&Bandwidth>,
) -> Option<FaultsSummary> {
    let log: crate::run::FaultLog = std::fs::read_to_string(cfg.run_dir.join("faults.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default();
    if cfg.faults.is_empty() && log.env_restarts == 0 {
        return None;
    }
    let episodes = crate::faults::training_episodes(&cfg.run_dir.join("episodes.csv"), cfg.copies)
        .unwrap_or_default();
    let pick = |f: fn(&AgentBandwidth) -> u64| -> Vec<u64> {
        (0..cfg.agents)
            .map(|k| bw.and_then(|b| b.agents.get(k)).map_or(0, f))
            .collect()
    };
    Some(FaultsSummary {
        plan: cfg.faults.faults.clone(),
        events: log.events,
        kills: log.kills,
        restarts: log.restarts,
        pauses: log.pauses,
        missed_actions: r.counters.missed_actions.clone(),
        absent_steps: r.counters.absent_steps.clone(),
        silences_received: pick(|a| a.silences_received),
        dropped_messages: pick(|a| a.dropped),
        delayed_steps: pick(|a| a.delayed),
        env_restarts: log.env_restarts,
        env_crashes: log.env_crashes,
        // A take-over in training cuts the episode in flight in every copy.
        cut_episodes: log
            .env_events
            .iter()
            .filter(|(t, what)| what == "restart" && *t < cfg.steps)
            .count() as u64
            * cfg.copies as u64,
        env_events: log.env_events,
        cost: crate::faults::costs(
            &cfg.faults,
            &episodes,
            r.train_env_steps,
            transition_env_steps(cfg),
            r.membership.as_ref().map_or(&[], |m| &m.changes[..]),
        ),
    })
}

/// An episode's length in env steps (the step limit × copies): how long a join or a leave
/// takes to reach every copy.
fn transition_env_steps(cfg: &RunConfig) -> u64 {
    let max_steps = cfg
        .env
        .to_config()
        .map_or(0, |e| e.effective_max_steps() as u64);
    max_steps * cfg.copies as u64
}

/// Builds `summary.json` from the env server's report and writes it.
pub fn write(cfg: &RunConfig, wall_seconds: f64) -> Result<Summary> {
    let path = cfg.run_dir.join("env-stats.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("reading {} (did the env server finish?)", path.display()))?;
    let r: ServeReport =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let s = Summary {
        env: cfg.env.env.clone(),
        agents: cfg.agents,
        comm: cfg.comm,
        seed: cfg.seed,
        env_steps: r.train_env_steps,
        wall_seconds,
        // The last env server's own steps over its own training time: one that took the
        // run over, or resumed it, started counting where the one before it stopped.
        env_steps_per_sec: if r.train_seconds > 0.0 {
            let first = r.took_over_at.or(cfg.resume_at()).unwrap_or(0) * cfg.copies as u64;
            r.train_env_steps.saturating_sub(first) as f64 / r.train_seconds
        } else {
            0.0
        },
        eval: r.eval.clone(),
        train_last: r.train_last.clone(),
        missed_actions: r.counters.missed_actions.clone(),
        absent_steps: r.counters.absent_steps.clone(),
        malformed: r.counters.malformed,
        lockstep_us_p50: r.lockstep.p50_us,
        lockstep_us_p99: r.lockstep.p99_us,
        bandwidth: None,
        channel: channel(cfg),
        faults: None,
        build: cfg.build.clone(),
        binaries: None,
        env_server: (r.cpu_seconds > 0.0).then(|| ProcessCost {
            lock_steps: r.steps,
            cpu_seconds: r.cpu_seconds,
            cpu_us_per_lock_step: per_lock_step(r.cpu_seconds, r.steps).unwrap_or(0.0),
            peak_rss_mb: r.peak_rss_kb as f64 / 1024.0,
        }),
        membership: r.membership.clone(),
        checkpoints: cfg.checkpoints.clone(),
        resumptions: crate::resume::read_all(&cfg.run_dir)?,
    };
    let mut s = s;
    let binaries = binaries(cfg, &r);
    if let Some(b) = binaries.common() {
        if b.commit == MIXED {
            tracing::warn!(
                ?binaries,
                "the env server and the agents were built from different commits"
            );
        } else if b.commit != cfg.build.commit {
            tracing::info!(
                launcher = %cfg.build.commit,
                binaries = %b.commit,
                "the env server and agents were built from another commit than the launcher"
            );
        }
        s.build = b;
    }
    s.binaries = Some(binaries);
    s.bandwidth = bandwidth(cfg, r.steps);
    s.faults = faults_summary(cfg, &r, s.bandwidth.as_ref());
    write_json(&cfg.run_dir.join("summary.json"), &s)?;
    Ok(s)
}

/// Writes pretty JSON atomically.
pub fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<()> {
    runfiles::write_json_atomic(path, v).with_context(|| format!("writing {}", path.display()))
}

/// The evaluation as a small Markdown table (the paper's columns).
pub fn table(s: &Summary) -> String {
    let mut out = String::new();
    out.push_str("| env | agents | comm | episodes | mean reward | success rate | mean steps |\n");
    out.push_str("|---|---|---|---|---|---|---|\n");
    match &s.eval {
        Some(e) => out.push_str(&format!(
            "| {} | {} | {} | {} | {:.3} | {:.3} | {:.2} |\n",
            s.env, s.agents, s.comm, e.episodes, e.mean_reward, e.success_rate, e.mean_steps
        )),
        None => out.push_str(&format!(
            "| {} | {} | {} | 0 | – | – | – |\n",
            s.env, s.agents, s.comm
        )),
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_has_the_papers_columns() {
        let s = Summary {
            env: "closedrooms".into(),
            agents: 2,
            comm: protocol::CommMode::Cluster,
            seed: 0,
            env_steps: 100,
            wall_seconds: 1.0,
            env_steps_per_sec: 100.0,
            eval: Some(EpisodeSummary {
                episodes: 1000,
                mean_reward: 0.8234,
                success_rate: 0.99,
                mean_steps: 3.051,
            }),
            train_last: EpisodeSummary::default(),
            missed_actions: vec![0, 0],
            absent_steps: vec![0, 0],
            malformed: 0,
            lockstep_us_p50: 0.0,
            lockstep_us_p99: 0.0,
            bandwidth: None,
            channel: None,
            faults: None,
            build: Default::default(),
            binaries: None,
            env_server: None,
            membership: None,
            checkpoints: Vec::new(),
            resumptions: Vec::new(),
        };
        assert_eq!(
            table(&s),
            "| env | agents | comm | episodes | mean reward | success rate | mean steps |\n\
             |---|---|---|---|---|---|---|\n\
             | closedrooms | 2 | cluster | 1000 | 0.823 | 0.990 | 3.05 |\n"
        );
    }

    #[test]
    fn the_run_is_credited_to_its_processes_one_commit_or_mixed() {
        let b = |c: &str, dirty: Option<bool>| bus::BuildInfo {
            commit: c.repeat(40),
            dirty,
        };
        let mut x = Binaries {
            launcher: b("l", Some(false)),
            env_server: b("a", Some(false)),
            agents: vec![b("a", Some(false)), b("a", Some(true))],
            ..Default::default()
        };
        // One commit: that one, dirty if any process was; the launcher's does not count.
        assert_eq!(x.common(), Some(b("a", Some(true))));
        x.agents[1] = b("c", Some(false));
        assert_eq!(x.common().map(|c| c.commit), Some(MIXED.to_owned()));
        // An agent that recorded nothing is left out; nothing recorded at all is None.
        x.agents[1] = bus::BuildInfo::default();
        assert_eq!(x.common(), Some(b("a", Some(false))));
        let none = Binaries {
            launcher: b("l", None),
            agents: vec![Default::default()],
            ..Default::default()
        };
        assert_eq!(none.common(), None);
    }
}
