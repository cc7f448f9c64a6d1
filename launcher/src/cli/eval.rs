//! `launcher eval`: evaluate the trained agents of a run folder.

use super::*;

#[derive(clap::Args)]
pub(super) struct EvalArgs {
    /// A run folder written by `launcher up`.
    run_dir: PathBuf,
    /// Evaluation episodes.
    #[arg(long, default_value_t = 1000)]
    episodes: u64,
    /// Print one JSON object {episodes, mean_reward, success_rate, mean_steps}.
    #[arg(long)]
    json: bool,
    /// Extra argument for every agent, after the run's own (repeatable), e.g.
    /// --agent-arg=--centroid-eval=vectors.
    #[arg(long = "agent-arg", allow_hyphen_values = true)]
    agent_args: Vec<String>,
    /// Folder of the env-server and agent binaries [default: the launcher's own folder].
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

pub(super) fn eval(a: EvalArgs, cancel: &Arc<AtomicBool>) -> Result<()> {
    let path = a.run_dir.join("config.json");
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "reading {}: is {} a run folder of `launcher up`?",
            path.display(),
            a.run_dir.display()
        )
    })?;
    let trained: RunConfig =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    check_checkpoints(&trained)?;
    let eval_dir = a.run_dir.join(format!("eval-{}", chrono_like_now()));
    std::fs::create_dir_all(&eval_dir)?;
    // Agents read their checkpoints from the trained run's agent folders.
    let mut cfg = trained.clone();
    cfg.run_id = run_id(&eval_dir);
    cfg.steps = 0;
    cfg.eval_episodes = a.episodes;
    cfg.resume = true;
    // Evaluation never updates: its agents need no GPU, whatever the training used (a
    // user's own --agent-arg=--device=… after this one still wins).
    cfg.agent_args.push("--device=cpu".into());
    cfg.agent_args.extend(a.agent_args.iter().cloned());
    // Faults belong to the training run, not to its evaluation; the build is this one.
    cfg.faults = Default::default();
    cfg.build = bus::build_info::current();
    cfg.listen = endpoint()?;
    cfg.agent_listen = (0..cfg.agents).map(|_| endpoint()).collect::<Result<_>>()?;
    if let Some(d) = a.bin_dir {
        cfg.bin_dir = d;
    } else {
        cfg.bin_dir = run::default_bin_dir()?;
    }
    // The env server writes its files into the eval folder; agents keep their own folders.
    cfg.env_out = Some(eval_dir.clone());
    summary::write_json(&eval_dir.join("config.json"), &cfg)?;
    let start = Instant::now();
    let outcome = run_with_progress(&cfg, cancel, a.quiet || a.json)?;
    if outcome == Outcome::Interrupted {
        std::process::exit(130);
    }
    let mut report_cfg = cfg.clone();
    report_cfg.run_dir = eval_dir.clone();
    let mut s = summary::write(&report_cfg, start.elapsed().as_secs_f64())?;
    // The agents wrote their evaluation counters into their own (trained) folders.
    if let Some(bw) = summary::bandwidth(&cfg) {
        s.bandwidth = Some(bw);
        summary::write_json(&eval_dir.join("summary.json"), &s)?;
    }
    let e = s
        .eval
        .clone()
        .context("the env server wrote no evaluation")?;
    if a.json {
        println!("{}", serde_json::to_string(&e)?);
    } else {
        println!("{}", summary::table(&s));
    }
    Ok(())
}

/// Refuses to evaluate a run in which an agent has no checkpoint: its process would
/// evaluate freshly initialised weights as if they were the trained ones.
pub(super) fn check_checkpoints(trained: &RunConfig) -> Result<()> {
    let agent_dir = |k: usize| trained.run_dir.join(format!("agent-{k}"));
    let missing: Vec<usize> = (0..trained.agents)
        .filter(|&k| {
            protocol::layout::checkpoints(&agent_dir(k).join(protocol::layout::CHECKPOINTS))
                .is_empty()
        })
        .collect();
    if missing.is_empty() {
        return Ok(());
    }
    let names: Vec<String> = missing.iter().map(|k| format!("agent {k}")).collect();
    let folders: Vec<String> = missing
        .iter()
        .map(|&k| {
            agent_dir(k)
                .join(protocol::layout::CHECKPOINTS)
                .display()
                .to_string()
        })
        .collect();
    bail!(
        "cannot evaluate {}: {} {} no checkpoint (nothing in {}), so {} would evaluate \
         untrained weights. Train the run first (`launcher up`; a run with --steps 0 trains \
         nothing); if it was cut before its first checkpoint, train it again",
        trained.run_dir.display(),
        names.join(", "),
        if missing.len() == 1 { "has" } else { "have" },
        folders.join(", "),
        if missing.len() == 1 { "it" } else { "they" },
    )
}
