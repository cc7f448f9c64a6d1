//! `launcher analyze`: the trained agents play evaluation episodes (separate processes,
//! read-only checkpoints) while every message and the state it answered are recorded;
//! then what each message means: usage, entropy, and the mutual information with each
//! ground-truth variable of the environment.

use super::eval::EvalRun;
use super::*;
use crate::report;

#[derive(clap::Args)]
pub(super) struct AnalyzeArgs {
    /// A run folder written by `launcher up` (or a cell of `launcher experiment`).
    run_dir: PathBuf,
    /// Evaluation episodes to play (more samples, tighter estimates).
    #[arg(long, default_value_t = 500)]
    episodes: u64,
    /// Seed of the environments [default: the run's].
    #[arg(long)]
    seed: Option<u64>,
    /// Folder of the env-server and agent binaries [default: the launcher's own folder].
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    #[command(flatten)]
    checkpoint: super::eval::CheckpointArgs,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

pub(super) fn analyze(a: AnalyzeArgs, cancel: &Arc<AtomicBool>) -> Result<()> {
    let mut run = EvalRun {
        episodes: a.episodes,
        agent_args: Vec::new(),
        env_args: Vec::new(),
        seed: a.seed,
        bin_dir: a.bin_dir,
        quiet: a.quiet,
        prefix: "analysis",
        copies: None,
        allow_older: a.checkpoint.allow_older_checkpoint,
    };
    let (trained, dir) = run.recording(&a.run_dir, "--record-truth", "truth.csv")?;
    let s = run.run_in(&trained, &dir, cancel)?;
    let samples = report::read_samples(&dir, trained.agents)?;
    let env = trained.env.to_config()?.spec();
    let label = report::env_label(env.name.as_str(), trained.agents);
    // K and M as the agents recorded them (the evaluation's, else the training's).
    let channel = s
        .channel
        .clone()
        .or_else(|| {
            crate::summary::Summary::read(&a.run_dir)
                .ok()
                .and_then(|t| t.channel)
        })
        .unwrap_or_default();
    let analysis = report::analyse(
        &samples,
        &label,
        trained.comm,
        trained.agents,
        (channel.k, channel.msg_indices.max(1)),
    );
    let files = report::write_analysis(&dir, &analysis, &samples)?;
    let e = s.eval.unwrap_or_default();
    println!(
        "{} episodes (success {:.3}); messages and states in {}",
        e.episodes,
        e.success_rate,
        dir.display()
    );
    for g in &analysis.agents {
        let mi: Vec<String> = analysis
            .variables
            .iter()
            .zip(&g.mi)
            .map(|(v, m)| {
                format!(
                    "{v} {:.3} bits (null p95 {:.3})",
                    m.miller_madow, m.null_p95
                )
            })
            .collect();
        println!(
            "agent {}: {} messages, {} distinct, entropy {:.2} bits; MI {}",
            g.agent,
            g.samples,
            g.used,
            g.entropy,
            mi.join(", ")
        );
    }
    if analysis.agents.is_empty() {
        println!("{}", report::no_messages(&analysis.comm));
    }
    for f in files {
        eprintln!("wrote {}", f.display());
    }
    Ok(())
}
