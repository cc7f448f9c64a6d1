//! `launcher experiment` and `launcher compact`: grids of runs and their compact records.

use super::*;

#[derive(clap::Args)]
pub(super) struct ExperimentArgs {
    /// Environments, comma-separated, with the team size after ':' where it varies:
    /// e.g. closedrooms,bottleneck:3.
    #[arg(
        long,
        value_delimiter = ',',
        required_unless_present = "preset",
        conflicts_with = "preset"
    )]
    env: Vec<String>,
    /// The paper's whole grid: its six configurations × its six methods, 10 seeds in
    /// every cell (the paper's repeats), with the frozen defaults;
    /// also writes paper.md (ours beside the paper's Tables 1 and 2).
    #[arg(long, value_enum)]
    preset: Option<Preset>,
    /// With --preset: only these of its environments, comma-separated (e.g. closedrooms,lbf).
    #[arg(long, value_delimiter = ',', requires = "preset")]
    only: Vec<String>,
    /// Communication modes, comma-separated (none, latent, cluster, cluster-spherical,
    /// centroid, random); rows follow the paper's order [default: none,latent,cluster; all
    /// six with --preset paper].
    #[arg(long, value_enum, value_delimiter = ',')]
    comm: Vec<CommMode>,
    /// Seeds of every cell: N for 0..N, or A..B for A up to B excluded (e.g. tuning seeds
    /// 100..102) [default: 3; the paper's counts with --preset paper].
    #[arg(long)]
    seeds: Option<SeedPlan>,
    /// Output folder (runs/, results.md, results.csv, results.json, curves-*.svg).
    #[arg(long)]
    out: PathBuf,
    /// Runs at a time [default: one per two cores, at least 1].
    #[arg(long)]
    jobs: Option<usize>,
    /// Training budget in env steps for every cell [default: per env, as `up`]; k and M
    /// suffixes, e.g. 3M.
    #[arg(long, value_parser = bus::parse_steps)]
    steps: Option<u64>,
    /// Parallel env copies for every cell [default: per env, as `up`].
    #[arg(long)]
    copies: Option<usize>,
    /// Evaluation episodes per cell.
    #[arg(long, default_value_t = 1000)]
    eval_episodes: u64,
    #[command(flatten)]
    extra: ExtraArgs,
    #[command(flatten)]
    faults: FaultArgs,
    /// Extra argument for every cell's `launcher up`, e.g. --up-arg=--lbf-size=5 or
    /// --up-arg=--max-agents=3 (repeatable; checked by `up`, which every cell runs).
    #[arg(long = "up-arg", allow_hyphen_values = true)]
    up_arg: Vec<String>,
    /// Folder of the env-server and agent binaries [default: the launcher's own folder].
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
    /// Run nothing: write results.md/.csv/.json and the curves from the cells finished so far.
    #[arg(long)]
    report_only: bool,
    /// Aggregate runs built from different git commits into one cell of the tables
    /// (refused otherwise); results.md then lists each cell's commits.
    #[arg(long)]
    allow_mixed: bool,
    /// Channel axis: codebook sizes K, comma-separated (e.g. 2,4,8,16,64). Each cluster,
    /// cluster-spherical and centroid cell becomes one per K, named `<comm>-k<K>-m<M>`;
    /// with either channel axis the frontier (success against bits per agent per env
    /// step) is written too [default: the agents' K per env].
    #[arg(long = "k", value_delimiter = ',', conflicts_with = "preset")]
    ks: Vec<usize>,
    /// Channel axis: indices per message M, comma-separated (e.g. 1,2,4), for the cluster
    /// and cluster-spherical cells (CentroidComm sends one centroid) [default: 1].
    #[arg(long = "msg-indices", value_delimiter = ',', conflicts_with = "preset")]
    msg_indices: Vec<usize>,
}

/// `--k` and `--msg-indices` values within the channel's limits, and not also given to the
/// agents directly (the axis sets them per cell).
fn check_channel_axes(a: &ExperimentArgs) -> Result<()> {
    if let Some(&k) = a.ks.iter().find(|&&k| !(2..=protocol::MAX_K).contains(&k)) {
        bail!("--k {k}: a codebook has 2 to {} centres", protocol::MAX_K);
    }
    let max = protocol::MAX_MSG_INDICES;
    if let Some(&m) = a.msg_indices.iter().find(|&&m| !(1..=max).contains(&m)) {
        bail!("--msg-indices {m}: a message has 1 to {max} indices");
    }
    for (axis, flag) in [
        (&a.ks.is_empty(), "--k"),
        (&a.msg_indices.is_empty(), "--msg-indices"),
    ] {
        let given = a
            .extra
            .agent_args
            .iter()
            .any(|x| x == flag || x.starts_with(&format!("{flag}=")));
        if !axis && given {
            bail!("{flag} is a grid axis here; drop --agent-arg={flag} (each cell sets its own)");
        }
    }
    Ok(())
}

#[derive(clap::Args)]
pub(super) struct CompactArgs {
    /// An experiment's output folder (its runs/ are read).
    from: PathBuf,
    /// Where the records go (runs/<env>/<comm>/seed-<s>/ as in FROM; replaced if present).
    to: PathBuf,
}

pub(super) fn compact(a: &CompactArgs) -> Result<()> {
    let c = crate::records::compact(&a.from, &a.to)?;
    for (dir, why) in &c.skipped {
        eprintln!("left out {}: {why}", dir.display());
    }
    println!(
        "{} run records ({:.1} KB) in {}",
        c.runs,
        c.bytes as f64 / 1024.0,
        a.to.join("runs").display()
    );
    Ok(())
}

/// A named experiment grid.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub(super) enum Preset {
    /// The paper's Tables 1 and 2.
    Paper,
}

pub(super) fn experiment(a: ExperimentArgs, cancel: &Arc<AtomicBool>) -> Result<()> {
    let paper = matches!(a.preset, Some(Preset::Paper));
    if !paper && !a.only.is_empty() {
        bail!("--only picks environments of a --preset; without one, name them with --env");
    }
    let env_names: Vec<String> = if paper {
        let mut only = Vec::new();
        for o in &a.only {
            let label = EnvSpec::parse(o)
                .with_context(|| format!("--only {o:?}"))?
                .label();
            if !PAPER_ENVS.contains(&label.as_str()) {
                bail!(
                    "--only {o:?}: not one of the paper's configurations ({})",
                    PAPER_ENVS.join(", ")
                );
            }
            only.push(label);
        }
        PAPER_ENVS
            .iter()
            .filter(|e| only.is_empty() || only.iter().any(|o| o == *e))
            .map(|e| e.to_string())
            .collect()
    } else {
        a.env.clone()
    };
    let envs = env_names
        .iter()
        .map(|e| EnvSpec::parse(e))
        .collect::<Result<Vec<_>>>()?;
    let comms: Vec<CommMode> = match (a.comm.is_empty(), paper) {
        (false, _) => a.comm.clone(),
        (true, true) => CommMode::ALL.to_vec(),
        (true, false) => vec![CommMode::None, CommMode::Latent, CommMode::Cluster],
    };
    let seeds = match (&a.seeds, paper) {
        (Some(s), _) => s.clone(),
        (None, true) => SeedPlan::Paper,
        (None, false) => SeedPlan::Range(0..3),
    };
    // Fault flags are checked against every env's team size before anything runs (joins
    // and leaves name agents beyond it: `up` checks those against its --max-agents).
    for e in &envs {
        let team = if a.faults.changes_team() {
            protocol::MAX_AGENTS
        } else {
            e.agents
        };
        a.faults.plan(team)?;
    }
    check_channel_axes(&a)?;
    let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
    let mut up_args = Vec::new();
    for x in &a.extra.agent_args {
        up_args.push(format!("--agent-arg={x}"));
    }
    for x in &a.extra.env_args {
        up_args.push(format!("--env-arg={x}"));
    }
    up_args.extend(a.faults.to_args());
    up_args.extend(a.up_arg.iter().cloned());
    let cfg = experiment::ExperimentConfig {
        envs,
        comms,
        seeds,
        paper,
        out: a.out.clone(),
        jobs: a.jobs.unwrap_or((cores / 2).max(1)),
        steps: a.steps,
        copies: a.copies,
        eval_episodes: a.eval_episodes,
        up_args,
        launcher: std::env::current_exe().context("locating the launcher binary")?,
        bin_dir: a.bin_dir.clone(),
        quiet: a.quiet,
        report_only: a.report_only,
        allow_mixed: a.allow_mixed,
        ks: a.ks.clone(),
        msg_indices: a.msg_indices.clone(),
    };
    if !cfg.report_only {
        // Every cell's budget against its rollout, before any cell runs.
        let mut seen = std::collections::BTreeSet::new();
        for cell in experiment::cells(&cfg)
            .iter()
            .filter(|c| seen.insert((c.env.label(), c.comm)))
        {
            check_training_budget(
                &cell.env.name,
                cell.comm,
                cell.steps,
                cell.copies,
                &a.extra.agent_args,
            )
            .map_err(|e| anyhow::anyhow!("{} × {}: {e}", cell.env.label(), cell.comm))?;
        }
    }
    let r = experiment::run(&cfg, cancel)?;
    if r.interrupted {
        eprintln!(
            "interrupted; finished cells are kept in {} and skipped next time",
            a.out.display()
        );
        std::process::exit(130);
    }
    if let Ok(md) = std::fs::read_to_string(a.out.join("results.md")) {
        println!("{md}");
    }
    for f in &r.files {
        eprintln!("wrote {}", f.display());
    }
    if !r.failed.is_empty() {
        for (cell, why) in &r.failed {
            eprintln!("FAILED {cell}: {why}");
        }
        bail!(
            "{} of {} cells failed; rerun the same command to retry them (finished cells are skipped)",
            r.failed.len(),
            r.records.len() + r.failed.len()
        );
    }
    Ok(())
}
