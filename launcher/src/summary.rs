//! `summary.json` and the evaluation table printed at the end of a run.

use std::path::Path;

use anyhow::{Context, Result};
use env_server::server::{EpisodeSummary, ServeReport};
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
    pub comm: String,
    /// Seed.
    pub seed: u64,
    /// Training env steps done (lock-steps × copies).
    pub env_steps: u64,
    /// Wall time of the whole run (start to last process gone), seconds.
    pub wall_seconds: f64,
    /// Training env steps per second over the training phase, updates included.
    pub env_steps_per_sec: f64,
    /// Evaluation results.
    pub eval: Option<EpisodeSummary>,
    /// The last 10% of training episodes.
    pub train_last: EpisodeSummary,
    /// Missed actions per agent.
    pub missed_actions: Vec<u64>,
    /// Bad payloads dropped by the env server.
    pub malformed: u64,
    /// Lock-step latency (obs published → all actions in) while everyone acted, µs.
    pub lockstep_us_p50: f64,
    /// 99th percentile of the same.
    pub lockstep_us_p99: f64,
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
        comm: cfg.comm.clone(),
        seed: cfg.seed,
        env_steps: r.train_env_steps,
        wall_seconds,
        env_steps_per_sec: if r.train_seconds > 0.0 {
            r.train_env_steps as f64 / r.train_seconds
        } else {
            0.0
        },
        eval: r.eval.clone(),
        train_last: r.train_last.clone(),
        missed_actions: r.counters.missed_actions.clone(),
        malformed: r.counters.malformed,
        lockstep_us_p50: r.lockstep.p50_us,
        lockstep_us_p99: r.lockstep.p99_us,
    };
    write_json(&cfg.run_dir.join("summary.json"), &s)?;
    Ok(s)
}

/// Writes pretty JSON atomically.
pub fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<()> {
    env_server::server::write_json_atomic(path, v)
        .with_context(|| format!("writing {}", path.display()))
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
            comm: "cluster".into(),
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
            malformed: 0,
            lockstep_us_p50: 0.0,
            lockstep_us_p99: 0.0,
        };
        assert_eq!(
            table(&s),
            "| env | agents | comm | episodes | mean reward | success rate | mean steps |\n\
             |---|---|---|---|---|---|---|\n\
             | closedrooms | 2 | cluster | 1000 | 0.823 | 0.990 | 3.05 |\n"
        );
    }
}
