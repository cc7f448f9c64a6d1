//! `launcher replay`: the trained agents play a few episodes, drawn frame by frame.

use super::eval::EvalRun;
use super::*;
use crate::replay::{self, SentIndices};
use env_server::picture::Legend;

#[derive(clap::Args)]
pub(super) struct ReplayArgs {
    /// A run folder written by `launcher up`.
    run_dir: PathBuf,
    /// Episodes to play (one environment copy, so every episode is drawn).
    #[arg(long, default_value_t = 3)]
    episodes: u64,
    /// Seed of the environment [default: the run's].
    #[arg(long)]
    seed: Option<u64>,
    /// The animated GIF [default: replay.gif in the replay's folder, RUN_DIR/replay-<time>].
    #[arg(long)]
    out: Option<PathBuf>,
    /// Folder of the env-server and agent binaries [default: the launcher's own folder].
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    #[command(flatten)]
    checkpoint: super::eval::CheckpointArgs,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

pub(super) fn replay(a: ReplayArgs, cancel: &Arc<AtomicBool>) -> Result<()> {
    let mut run = EvalRun {
        episodes: a.episodes,
        agent_args: Vec::new(),
        env_args: Vec::new(),
        seed: a.seed,
        bin_dir: a.bin_dir,
        quiet: a.quiet,
        prefix: "replay",
        // One copy: copy 0, the one recorded, plays every episode.
        copies: Some(1),
        allow_older: a.checkpoint.allow_older_checkpoint,
    };
    let (trained, dir) = run.recording(&a.run_dir, "--record-frames", "frames.jsonl")?;
    let frames_file = dir.join("frames.jsonl");
    let s = run.run_in(&trained, &dir, cancel)?;
    let frames = replay::read_frames(&frames_file)?;
    let sent = SentIndices::read(&dir, trained.agents)?;
    let env = trained.env.to_config()?.spec().name;
    let k = crate::settings::codebook_size(env.as_str(), &trained.agent_args)?.value;
    let title = format!(
        "{env} · {} agents · {}",
        trained.agents,
        trained.comm.paper_name()
    );
    // CentroidComm sends indices at evaluation too (its centres went out first).
    let indices = trained.comm.discrete() || trained.comm == CommMode::Centroid;
    let legend = Legend {
        title: &title,
        k: indices.then_some(k as usize),
    };
    let gif = a.out.unwrap_or_else(|| dir.join("replay.gif"));
    let pngs = dir.join("frames");
    let n = replay::draw(&frames, &sent, &legend, &gif, Some(&pngs))?;
    let bytes = std::fs::metadata(&gif).map(|m| m.len()).unwrap_or(0);
    let e = s.eval.unwrap_or_default();
    println!(
        "{n} frames of {} episodes (success {:.2}, {:.1} steps on average): {} ({} KB), PNG frames in {}",
        e.episodes,
        e.success_rate,
        e.mean_steps,
        gif.display(),
        bytes.div_ceil(1024),
        pngs.display(),
    );
    Ok(())
}
