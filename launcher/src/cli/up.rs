//! `launcher up`: train a team, evaluate it, write the run folder.

use super::*;

#[derive(clap::Args)]
pub(super) struct UpArgs {
    #[command(flatten)]
    env: EnvArgs,
    /// Communication mode.
    #[arg(long, value_enum, default_value = "cluster")]
    comm: CommMode,
    /// Training budget in env steps = lock-steps × copies [default: per env: closedrooms
    /// 50k, bottleneck 2/3/4 agents 400k/1.5M/1.5M, redbluedoors 3M, lbf 3M]; k and M
    /// suffixes, e.g. 3M.
    #[arg(long, value_parser = bus::parse_steps)]
    steps: Option<u64>,
    /// Parallel env copies B (stepped together, one payload per agent per step)
    /// [default: 16 for closedrooms and bottleneck with 2 agents, 64 otherwise].
    #[arg(long)]
    copies: Option<usize>,
    /// Seed of the environments and of the agents.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Run folder [default: runs/<env>-<agents>a-<comm>-s<seed>-<time>]. A folder that
    /// already holds a run is refused (see --overwrite), and so is one another launcher
    /// writes.
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Where --run-dir already holds a run, move that run aside to
    /// <run-dir>.old-<time> and start a new one in its place.
    #[arg(long)]
    overwrite: bool,
    /// Continue the stopped, crashed or killed run in RUN_DIR to its budget, with the
    /// configuration in its config.json: each agent from its newest readable checkpoint,
    /// the env-step counter from the newest of them; metrics.csv, episodes.csv and the
    /// TensorBoard curves go on, and summary.json lists the resumption. Only --bin-dir and
    /// --quiet apply with it.
    #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["run_dir", "overwrite"])]
    pub(super) resume: Option<PathBuf>,
    /// Evaluation episodes after training.
    #[arg(long, default_value_t = 1000)]
    eval_episodes: u64,
    /// Where the env server listens [default: tcp/127.0.0.1:<free port>]; recorded in
    /// config.json so outside zenoh tools can attach to the run.
    #[arg(long)]
    listen: Option<String>,
    /// Folder of the env-server and agent binaries [default: the launcher's own folder].
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// Where the agents run their PPO updates: cpu, or cuda / cuda:N (a CUDA libtorch,
    /// `CLUSTERCOMM_TORCH=cuda ./run.sh …`, on a machine with a GPU). Acting stays on the
    /// CPU.
    #[arg(long, default_value = "cpu", value_parser = parse_device)]
    device: String,
    /// An open team of at most MAX agents (lbf only): the run starts with agents
    /// 0..--agents, the world (grid side, food) is sized for MAX, and agents join and leave
    /// while it trains (--join, --leave); a body enters or leaves each env copy at that
    /// copy's next episode start.
    #[arg(long, value_name = "MAX")]
    max_agents: Option<usize>,
    /// A joining agent starts from agent AGENT's newest checkpoint (its weights, Adam
    /// moments and codebook, with counters and randomness of its own) [default: it starts
    /// fresh, as an independent learner would].
    #[arg(long, value_name = "AGENT", requires = "max_agents")]
    init_from: Option<usize>,
    #[command(flatten)]
    extra: ExtraArgs,
    #[command(flatten)]
    faults: FaultArgs,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

/// Flags passed on to the children of a run.
#[derive(clap::Args, Clone, Default)]
pub(super) struct ExtraArgs {
    /// Extra argument for every agent, e.g. --agent-arg=--learning-rate=1e-3 (repeatable).
    #[arg(long = "agent-arg", allow_hyphen_values = true)]
    pub(super) agent_args: Vec<String>,
    /// Extra argument for the env server, e.g. --env-arg=--step-deadline-ms=1000 (repeatable).
    #[arg(long = "env-arg", allow_hyphen_values = true)]
    pub(super) env_args: Vec<String>,
}

/// Fault injection flags (times in training env steps, `k`/`M` suffixes).
#[derive(clap::Args, Clone, Default)]
pub(super) struct FaultArgs {
    /// SIGKILL agent AGENT at env step T, e.g. --kill 1@20k (it stays away; repeatable).
    /// `env@T` kills the env server: the launcher starts a new one at once that takes
    /// the run over, as after a crash (the agents carry on; the episodes in flight are cut
    /// and counted; no env step passes while it is down).
    #[arg(long, value_name = "AGENT@T")]
    kill: Vec<String>,
    /// At env step T, kill agent AGENT if it runs and start it again from its newest
    /// checkpoint, e.g. --restart 1@30k (repeatable). `env@T` replaces the env server by
    /// a new process that takes the run over.
    #[arg(long, value_name = "AGENT@T")]
    restart: Vec<String>,
    /// Freeze agent AGENT (SIGSTOP) from env step FROM to TO, then let it go on (SIGCONT),
    /// e.g. --pause 0@20k..25k (repeatable).
    #[arg(long, value_name = "AGENT@FROM..TO")]
    pause: Vec<String>,
    /// Hold agent AGENT's outgoing messages and actions back by MS milliseconds, for the
    /// whole run or from FROM to TO, e.g. --delay 1=50@10k..20k.
    #[arg(long, value_name = "AGENT=MS[@FROM..TO]")]
    delay: Vec<String>,
    /// Lose a share P of agent AGENT's messages, e.g. --drop 0=0.5@10k..20k.
    #[arg(long, value_name = "AGENT=P[@FROM..TO]")]
    drop: Vec<String>,
    /// Open teams (--max-agents): start agent AGENT's process at env step T, e.g.
    /// --join 2@100k; it joins the team at each copy's next episode start (repeatable).
    #[arg(long, value_name = "AGENT@T")]
    join: Vec<String>,
    /// Open teams: agent AGENT leaves at env step T (SIGTERM: it saves its checkpoint and
    /// exits; its body leaves each copy at that copy's next episode start), e.g.
    /// --leave 0@200k (repeatable).
    #[arg(long, value_name = "AGENT@T")]
    leave: Vec<String>,
}

impl FaultArgs {
    pub(super) fn plan(&self, agents: usize) -> Result<FaultPlan> {
        let mut v = Vec::new();
        for (flag, list) in [
            ("kill", &self.kill),
            ("restart", &self.restart),
            ("pause", &self.pause),
            ("join", &self.join),
            ("leave", &self.leave),
        ] {
            for x in list {
                v.push(Fault::parse_at(flag, x)?);
            }
        }
        for (flag, list) in [("delay", &self.delay), ("drop", &self.drop)] {
            for x in list {
                v.push(Fault::parse_rate(flag, x)?);
            }
        }
        FaultPlan::new(v, agents)
    }

    /// Whether agents join or leave (`--join`, `--leave`).
    pub(super) fn changes_team(&self) -> bool {
        !(self.join.is_empty() && self.leave.is_empty())
    }

    /// The same flags for a child `launcher up`.
    pub(super) fn to_args(&self) -> Vec<String> {
        let mut out = Vec::new();
        for (flag, list) in [
            ("kill", &self.kill),
            ("restart", &self.restart),
            ("pause", &self.pause),
            ("delay", &self.delay),
            ("drop", &self.drop),
            ("join", &self.join),
            ("leave", &self.leave),
        ] {
            for x in list {
                out.push(format!("--{flag}={x}"));
            }
        }
        out
    }
}

/// `n` distinct loopback endpoints on free ports.
pub(crate) fn endpoints(n: usize) -> Result<Vec<String>> {
    Ok(bus::free_ports(n)
        .context("finding free ports")?
        .into_iter()
        .map(|p| format!("tcp/127.0.0.1:{p}"))
        .collect())
}

pub(super) fn run_id(dir: &std::path::Path) -> String {
    let base: String = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '-'
            }
        })
        .take(40)
        .collect();
    // A leading '-' would make the children read the id as a flag.
    let base = match base.trim_start_matches('-') {
        "" => "run",
        b => b,
    };
    format!("{base}-{:08x}", rand::random::<u32>())
}

/// The environment and team of a new run.
struct Team {
    /// `closedrooms`, …, or `pettingzoo:MODULE:FACTORY`.
    name: String,
    /// Agents N (an open team's capacity).
    agents: usize,
}

impl Team {
    /// The team of `env` and the size it starts with; an open team's world is built for
    /// its capacity. A PettingZoo environment is asked for its agents.
    fn of(env: &env_server::cli::EnvArgs, max_agents: Option<usize>) -> Result<(Self, usize)> {
        if env.pettingzoo().is_some() {
            if max_agents.is_some() || env.agents.is_some() {
                bail!(
                    "--agents and --max-agents: a PettingZoo environment's team is its \
                     possible_agents (set its size through --env-kwargs)"
                );
            }
            let d = crate::pettingzoo::describe(env)?;
            let n = d.agents.len();
            return Ok((
                Self {
                    name: d.env,
                    agents: n,
                },
                n,
            ));
        }
        let (cfg, start) = env.team(max_agents)?;
        let spec = cfg.spec();
        Ok((
            Self {
                name: spec.name.as_str().to_owned(),
                agents: spec.agents,
            },
            start,
        ))
    }

    /// The name in a run folder's name: `pettingzoo:pkg.mod:make` as `pkg.mod`.
    fn folder_name(&self) -> String {
        match self.name.strip_prefix(env_server::cli::PETTINGZOO) {
            Some(t) => t
                .split(':')
                .next()
                .unwrap_or("pettingzoo")
                .chars()
                .map(|c| {
                    if c.is_ascii_alphanumeric() || c == '.' {
                        c
                    } else {
                        '-'
                    }
                })
                .collect(),
            None => self.name.clone(),
        }
    }
}

pub(super) fn up(a: UpArgs, cancel: &Arc<AtomicBool>) -> Result<()> {
    if let Some(dir) = a.resume.clone() {
        return resume(a, &dir, cancel);
    }
    let (spec, start) = Team::of(&a.env, a.max_agents)?;
    if a.max_agents.is_none() && a.faults.changes_team() {
        bail!("--join and --leave change an open team; give --max-agents (the team's capacity, lbf only)");
    }
    let faults = a.faults.plan(spec.agents)?;
    faults.check_team(start, a.max_agents)?;
    if a.env.pettingzoo().is_some() && faults.actions().iter().any(|x| x.agent.is_none()) {
        bail!(
            "--kill env/--restart env: a PettingZoo host keeps its environments' state in its \
             own process, so no new host can take a run over; fault the agents instead"
        );
    }
    if let Some(k) = a.init_from {
        if k >= start {
            bail!("--init-from {k}: name an agent of the starting team (0..{start}), whose checkpoints exist when others join");
        }
    }
    let open_team = a.max_agents.map(|_| run::OpenTeam {
        start,
        init_from: a.init_from,
    });
    let copies = a
        .copies
        .unwrap_or_else(|| default_copies(spec.name.as_str(), spec.agents));
    if copies == 0 || copies > protocol::MAX_COPIES {
        bail!(
            "--copies must be between 1 and {}, got {copies}",
            protocol::MAX_COPIES
        );
    }
    let steps = a
        .steps
        .unwrap_or_else(|| default_steps(spec.name.as_str(), spec.agents));
    if steps == 0 && a.eval_episodes == 0 {
        bail!("nothing to do: --steps and --eval-episodes are both 0");
    }
    let agent_args: Vec<String> = device_arg(&a.device)
        .into_iter()
        .chain(a.extra.agent_args.iter().cloned())
        .collect();
    check_training_budget(spec.name.as_str(), a.comm, steps, copies, &agent_args)?;
    let run_dir = a.run_dir.clone().unwrap_or_else(|| {
        let t = chrono_like_now();
        PathBuf::from("runs").join(format!(
            "{}-{}a-{}-s{}-{t}",
            spec.folder_name(),
            spec.agents,
            a.comm,
            a.seed
        ))
    });
    let mut env = a.env.clone();
    env.agents = Some(spec.agents);
    // The env server's (unless given) and every agent's, drawn together so that none repeats.
    let mut ports = endpoints(spec.agents + 1)?;
    let env_port = ports.remove(0);
    let cfg = RunConfig {
        run_id: run_id(&run_dir),
        env,
        agents: spec.agents,
        comm: a.comm,
        steps,
        copies,
        seed: a.seed,
        eval_episodes: a.eval_episodes,
        listen: a.listen.clone().unwrap_or(env_port),
        agent_listen: ports,
        run_dir: run_dir.clone(),
        agent_args,
        env_args: a.extra.env_args.clone(),
        resume: false,
        bin_dir: match &a.bin_dir {
            Some(d) => d.clone(),
            None => run::default_bin_dir()?,
        },
        env_out: None,
        faults,
        build: bus::build_info::current(),
        open_team,
        checkpoints: Vec::new(),
    };
    // A configuration error is found before the folder is made; then the folder is
    // this launcher's alone until it exits.
    cfg.check()?;
    let _lock = crate::folder::claim(&run_dir, a.overwrite)?;
    cfg.write(&run_dir)?;
    let team = match &cfg.open_team {
        Some(o) => format!("{} of at most {}", o.start, cfg.agents),
        None => cfg.agents.to_string(),
    };
    eprintln!(
        "training {team} agents on {} with comm {} for {} env steps ({} copies); run folder {}",
        spec.name.as_str(),
        cfg.comm,
        steps,
        cfg.copies,
        run_dir.display()
    );
    train(&cfg, cancel, a.quiet)
}

/// `launcher up --resume DIR`: the run in `dir` goes on to its budget.
fn resume(a: UpArgs, dir: &std::path::Path, cancel: &Arc<AtomicBool>) -> Result<()> {
    let defines_run = !a.env.env.is_empty()
        || a.steps.is_some()
        || a.copies.is_some()
        || a.listen.is_some()
        || a.max_agents.is_some()
        || a.init_from.is_some()
        || !a.extra.agent_args.is_empty()
        || !a.extra.env_args.is_empty()
        || !a.faults.to_args().is_empty();
    if defines_run {
        bail!(
            "--resume goes on with the run's own configuration (config.json in {}): drop the \
             flags that define a run (--env, --steps, --copies, faults, …); --bin-dir and \
             --quiet apply",
            dir.display()
        );
    }
    let _lock = crate::folder::claim_resume(dir)?;
    let mut cfg = RunConfig::read(dir)?;
    if cfg.open_team.is_some() {
        bail!("{}: an open team (--max-agents) cannot be resumed yet; train it again with --overwrite", dir.display());
    }
    if let Some(d) = &a.bin_dir {
        cfg.bin_dir = d.clone();
    } else if !cfg.bin_dir.join("agent").is_file() {
        cfg.bin_dir = run::default_bin_dir()?;
    }
    // Fresh ports: the run's old ones may be taken by now.
    let mut ports = endpoints(cfg.agents + 1)?;
    cfg.listen = ports.remove(0);
    cfg.agent_listen = ports;
    cfg.check()?;
    let lock_steps = cfg.steps.div_ceil(cfg.copies.max(1) as u64);
    let r = crate::resume::plan(dir, cfg.agents, cfg.copies, lock_steps);
    for c in &r.checkpoints {
        for s in &c.skipped {
            eprintln!(
                "agent {}: skipping unreadable checkpoint {}: {}",
                c.agent, s.path, s.error
            );
        }
    }
    cfg.resume = true;
    cfg.env_args
        .push(format!("{}={}", run::START_STEP, r.lock_step));
    crate::resume::record(dir, &r)?;
    eprintln!(
        "resuming the run in {} at {} of {} env steps (agents' checkpoints: {}{})",
        dir.display(),
        r.env_steps,
        cfg.steps,
        r.checkpoints
            .iter()
            .map(|c| format!("{} update {}", c.agent, c.update))
            .collect::<Vec<_>>()
            .join(", "),
        match r.fresh.as_slice() {
            [] => String::new(),
            f => format!("; starting fresh: {f:?}"),
        }
    );
    train(&cfg, cancel, a.quiet)
}

/// Runs `cfg` to its end and writes its summary (exit status 130 when interrupted).
fn train(cfg: &RunConfig, cancel: &Arc<AtomicBool>, quiet: bool) -> Result<()> {
    let run_dir = &cfg.run_dir;
    let start = Instant::now();
    let outcome = run_with_progress(cfg, cancel, quiet)?;
    let wall = start.elapsed().as_secs_f64();
    if outcome == Outcome::Interrupted {
        eprintln!(
            "interrupted; checkpoints and metrics so far are in {} (go on with `launcher up --resume {}`)",
            run_dir.display(),
            run_dir.display()
        );
        std::process::exit(130);
    }
    let s = summary::write(cfg, wall)?;
    println!("{}", summary::table(&s));
    println!(
        "{} env steps in {:.1} s ({:.0} env steps/s while training); summary: {}",
        s.env_steps,
        wall,
        s.env_steps_per_sec,
        run_dir.join("summary.json").display()
    );
    Ok(())
}
