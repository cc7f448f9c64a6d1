//! `launcher up --resume`: where a stopped, crashed or killed run goes on from, and the
//! record of each resumption (`resumptions.json`, listed in `summary.json`).
//!
//! Each agent goes on from its newest readable checkpoint (as `agent --resume` reads
//! them); the env server starts its lock-step counter at the newest of those
//! checkpoints' env steps (`env-server serve --start-step`), keeps `episodes.csv`'s
//! training rows before it and appends. An agent whose checkpoint is older than that
//! (or that has none) goes on from its own, as an agent restarted mid-run does: it
//! misses the steps between.

use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::checkpoints::CheckpointUsed;

/// The file of a run folder that lists its resumptions.
pub const RESUMPTIONS: &str = "resumptions.json";

/// One `launcher up --resume` of a run (`summary.json` "resumptions").
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct Resumption {
    /// When it started, seconds since the Unix epoch.
    pub unix_time: u64,
    /// The training env step it went on from (lock-steps × copies).
    pub env_steps: u64,
    /// The same in lock-steps (the env server's `--start-step`).
    pub lock_step: u64,
    /// Each agent's checkpoint it went on from (agents without one start fresh and are
    /// left out), with any newer one that could not be read.
    pub checkpoints: Vec<CheckpointUsed>,
    /// Agents that had no readable checkpoint and started fresh.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub fresh: Vec<usize>,
    /// The build of the launcher that resumed it.
    pub build: bus::BuildInfo,
}

/// Where the run in `run_dir` (`agents` agents, `copies` copies, a budget of
/// `train_lock_steps` lock-steps) goes on from: each agent's newest readable checkpoint
/// and the lock-step the env server starts at (the newest of them, at most the budget).
pub fn plan(run_dir: &Path, agents: usize, copies: usize, train_lock_steps: u64) -> Resumption {
    let mut r = Resumption {
        unix_time: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs()),
        build: bus::build_info::current(),
        ..Default::default()
    };
    for k in 0..agents {
        match crate::checkpoints::pick(run_dir, k, true) {
            Ok(used) => r.checkpoints.push(used),
            Err(e) => {
                tracing::info!(agent = k, error = %format!("{e:#}"), "no checkpoint to resume from; the agent starts fresh");
                r.fresh.push(k);
            }
        }
    }
    let copies = copies.max(1) as u64;
    r.lock_step = r
        .checkpoints
        .iter()
        .map(|c| c.env_step / copies)
        .max()
        .unwrap_or(0)
        .min(train_lock_steps);
    r.env_steps = r.lock_step * copies;
    r
}

/// The resumptions recorded in `run_dir`, oldest first (none without the file).
pub fn read_all(run_dir: &Path) -> Result<Vec<Resumption>> {
    let path = run_dir.join(RESUMPTIONS);
    match std::fs::read(&path) {
        Ok(bytes) => serde_json::from_slice(&bytes)
            .with_context(|| format!("parsing {}: not a list of resumptions", path.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Vec::new()),
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

/// Adds `r` to `run_dir`'s resumptions (written atomically).
pub fn record(run_dir: &Path, r: &Resumption) -> Result<()> {
    let mut all = read_all(run_dir)?;
    all.push(r.clone());
    crate::summary::write_json(&run_dir.join(RESUMPTIONS), &all)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A checkpoint folder the launcher reads as whole: the counters in `state.json` and
    /// a safetensors file with no tensors.
    fn checkpoint(run: &Path, agent: usize, update: u64, global_step: u64) {
        let dir = run.join(format!("agent-{agent}/checkpoints/ckpt-{update:08}"));
        std::fs::create_dir_all(&dir).unwrap();
        let state = serde_json::json!({"learner": {"update": update, "global_step": global_step}});
        std::fs::write(dir.join("state.json"), state.to_string()).unwrap();
        let header = b"{}";
        let mut t = (header.len() as u64).to_le_bytes().to_vec();
        t.extend_from_slice(header);
        std::fs::write(dir.join("tensors.safetensors"), t).unwrap();
    }

    #[test]
    fn a_resumed_run_starts_at_its_newest_checkpoint_and_records_each_resumption() {
        let root = tempfile::tempdir().unwrap();
        let run = root.path();
        // Agent 0 checkpointed at 20 updates of 8 lock-steps × 4 copies, agent 1 at 10,
        // agent 2 never.
        checkpoint(run, 0, 20, 640);
        checkpoint(run, 0, 10, 320);
        checkpoint(run, 1, 10, 320);
        let r = plan(run, 3, 4, 1000);
        assert_eq!((r.lock_step, r.env_steps), (160, 640));
        assert_eq!(r.checkpoints.len(), 2);
        assert_eq!(r.checkpoints[0].name(), "ckpt-00000020");
        assert_eq!(r.checkpoints[1].update, 10);
        assert_eq!(r.fresh, [2]);
        // Never beyond the budget (a run killed in its evaluation evaluates again).
        assert_eq!(plan(run, 3, 4, 100).lock_step, 100);
        // Nothing to go on from: the run starts again at 0.
        let empty = tempfile::tempdir().unwrap();
        assert_eq!(plan(empty.path(), 2, 4, 100).lock_step, 0);

        assert!(read_all(run).unwrap().is_empty());
        record(run, &r).unwrap();
        record(run, &plan(run, 3, 4, 1000)).unwrap();
        let all = read_all(run).unwrap();
        assert_eq!(all.len(), 2);
        assert_eq!(all[0], r);
        std::fs::write(run.join(RESUMPTIONS), "{").unwrap();
        let msg = format!("{:#}", read_all(run).unwrap_err());
        assert!(msg.contains(RESUMPTIONS), "{msg}");
    }
}
