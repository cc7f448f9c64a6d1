//! `launcher eval`: evaluate the trained agents of a run folder.

use std::path::Path;

use super::*;
use crate::summary::Summary;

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
    #[command(flatten)]
    checkpoint: CheckpointArgs,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

/// Which checkpoints an evaluation reads.
#[derive(clap::Args, Clone, Copy, Default)]
pub(super) struct CheckpointArgs {
    /// Where an agent's newest checkpoint cannot be read, evaluate its newest readable one
    /// (printed, and named in summary.json) instead of refusing.
    #[arg(long)]
    pub(super) allow_older_checkpoint: bool,
}

pub(super) fn eval(a: EvalArgs, cancel: &Arc<AtomicBool>) -> Result<()> {
    let run = EvalRun {
        episodes: a.episodes,
        agent_args: a.agent_args,
        env_args: Vec::new(),
        seed: None,
        bin_dir: a.bin_dir,
        quiet: a.quiet || a.json,
        prefix: "eval",
        copies: None,
        allow_older: a.checkpoint.allow_older_checkpoint,
    };
    let (_, s) = run.run(&a.run_dir, cancel)?;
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

/// An evaluation of a trained run: its agents from their checkpoints (read-only), in a
/// new folder `<run>/<prefix>-<time>` for the env server's files.
pub(super) struct EvalRun {
    pub(super) episodes: u64,
    /// Extra arguments for every agent, after the run's own.
    pub(super) agent_args: Vec<String>,
    /// Extra arguments for the env server, after the run's own.
    pub(super) env_args: Vec<String>,
    /// The environments' seed (the run's own when `None`).
    pub(super) seed: Option<u64>,
    pub(super) bin_dir: Option<PathBuf>,
    pub(super) quiet: bool,
    pub(super) prefix: &'static str,
    /// Env copies B [default: the run's].
    pub(super) copies: Option<usize>,
    /// Evaluate an agent's newest readable checkpoint where its newest cannot be read.
    pub(super) allow_older: bool,
}

impl EvalRun {
    /// The folder the evaluation will write (made here).
    pub(super) fn folder(&self, run_dir: &Path) -> Result<PathBuf> {
        let dir = run_dir.join(format!("{}-{}", self.prefix, chrono_like_now()));
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        Ok(dir)
    }

    /// Prepares an evaluation that records: reads the trained run, makes the folder, and
    /// sets the env server's `env_flag` to `<folder>/<env_file>` and the agents'
    /// `--record-messages` to the folder. Returns the trained run and the folder.
    pub(super) fn recording(
        &mut self,
        run_dir: &Path,
        env_flag: &str,
        env_file: &str,
    ) -> Result<(RunConfig, PathBuf)> {
        let trained = self.trained(run_dir)?;
        let dir = self.folder(run_dir)?;
        self.env_args = vec![format!("{env_flag}={}", dir.join(env_file).display())];
        self.agent_args = vec![format!("--record-messages={}", dir.display())];
        Ok((trained, dir))
    }

    /// Runs it into a new folder; returns the folder and its summary.
    pub(super) fn run(
        &self,
        run_dir: &Path,
        cancel: &Arc<AtomicBool>,
    ) -> Result<(PathBuf, Summary)> {
        let trained = self.trained(run_dir)?;
        let eval_dir = self.folder(run_dir)?;
        let s = self.run_in(&trained, &eval_dir, cancel)?;
        Ok((eval_dir, s))
    }

    /// The trained run's configuration, once it is known that it can be evaluated (so
    /// that nothing is created for a run that cannot).
    pub(super) fn trained(&self, run_dir: &Path) -> Result<RunConfig> {
        let path = run_dir.join("config.json");
        let mut trained = RunConfig::read(run_dir).with_context(|| {
            format!(
                "reading {}: is {} a run folder of `launcher up`?",
                path.display(),
                run_dir.display()
            )
        })?;
        if self.episodes == 0 {
            bail!("--episodes must be at least 1");
        }
        if let Some(o) = &trained.open_team {
            let joiners = trained.faults.joiners();
            let never: Vec<usize> = (o.start..trained.agents)
                .filter(|k| !joiners.contains(k))
                .collect();
            if !never.is_empty() {
                bail!(
                    "agents {never:?} of this open team never joined it: `launcher eval` \
                     evaluates the whole team it had room for ({} agents), each from its own \
                     checkpoint",
                    trained.agents
                );
            }
        }
        check_checkpoints(&trained)?;
        // The agents write their evaluation counters into the run's agent folders: no
        // other launcher may write the run meanwhile.
        crate::folder::hold_until_exit(crate::folder::lock(
            &trained.run_dir,
            match self.prefix {
                "analysis" => "launcher analyze",
                "replay" => "launcher replay",
                _ => "launcher eval",
            },
        )?);
        // Which checkpoint each agent evaluates, named to it: the newest, whole.
        trained.checkpoints = (0..trained.agents)
            .map(|k| crate::checkpoints::pick(&trained.run_dir, k, self.allow_older))
            .collect::<Result<_>>()?;
        for c in &trained.checkpoints {
            for s in &c.skipped {
                eprintln!(
                    "{}: agent {}: passing over {} ({}); evaluating {} (update {})",
                    self.prefix, c.agent, s.path, s.error, c.path, c.update
                );
            }
        }
        Ok(trained)
    }

    /// Runs it with the env server's files in `eval_dir`; `trained` from
    /// [`EvalRun::trained`].
    pub(super) fn run_in(
        &self,
        trained: &RunConfig,
        eval_dir: &Path,
        cancel: &Arc<AtomicBool>,
    ) -> Result<Summary> {
        // Agents read their checkpoints from the trained run's agent folders.
        let mut cfg = trained.clone();
        cfg.run_id = run_id(eval_dir);
        cfg.steps = 0;
        cfg.eval_episodes = self.episodes;
        cfg.resume = true;
        if let Some(seed) = self.seed {
            cfg.seed = seed;
        }
        if let Some(copies) = self.copies {
            cfg.copies = copies;
        }
        // Evaluation never updates: its agents need no GPU, whatever the training used (a
        // user's own --agent-arg=--device=… after this one still wins).
        cfg.agent_args.push("--device=cpu".into());
        cfg.agent_args.extend(self.agent_args.iter().cloned());
        cfg.env_args.extend(self.env_args.iter().cloned());
        // Faults belong to the training run, not to its evaluation; the build is this one.
        // An open team is evaluated as the whole team it had room for, every agent from
        // its newest checkpoint (joins and leaves are training events).
        cfg.faults = Default::default();
        cfg.open_team = None;
        cfg.build = bus::build_info::current();
        let mut ports = endpoints(cfg.agents + 1)?;
        cfg.listen = ports.remove(0);
        cfg.agent_listen = ports;
        cfg.bin_dir = match &self.bin_dir {
            Some(d) => d.clone(),
            None => run::default_bin_dir()?,
        };
        // The env server writes its files into the eval folder; agents keep their own folders.
        cfg.env_out = Some(eval_dir.to_path_buf());
        cfg.write(eval_dir)?;
        let start = Instant::now();
        let outcome = run_with_progress(&cfg, cancel, self.quiet)?;
        if outcome == Outcome::Interrupted {
            std::process::exit(130);
        }
        let mut report_cfg = cfg.clone();
        report_cfg.run_dir = eval_dir.to_path_buf();
        let mut s = summary::write(&report_cfg, start.elapsed().as_secs_f64())?;
        // The agents wrote their evaluation counters into their own (trained) folders.
        let lock_steps = s.env_server.as_ref().map_or(0, |e| e.lock_steps);
        if let Some(bw) = summary::bandwidth(&cfg, lock_steps) {
            s.bandwidth = Some(bw);
            s.channel = summary::channel(&cfg);
            summary::write_json(&eval_dir.join("summary.json"), &s)?;
        }
        Ok(s)
    }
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
