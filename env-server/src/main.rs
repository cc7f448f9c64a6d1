//! `env-server`: serve, roll out, render and benchmark the ClusterComm environments.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use env_server::cli::EnvArgs;
use env_server::server::{ServeConfig, Server};
use env_server::vec_env::VecEnv;
use env_server::zenoh_bus::ZenohServerBus;
use protocol::{Expect, Keys, ObsKind, RunInfo, Space, MAX_COPIES};

#[derive(Parser)]
#[command(
    name = "env-server",
    version = bus::build_info::version(env!("CARGO_PKG_VERSION")),
    about = "The ClusterComm environment server"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Serve an environment to agent processes over zenoh, in lock-step.
    Serve(Box<ServeArgs>),
    /// Roll out a policy locally (no zenoh) and print the mean reward, success and steps.
    Rollout {
        #[command(flatten)]
        env: EnvArgs,
        /// Policy to roll out (only `random`: trained policies run as agent processes).
        #[arg(long, default_value = "random")]
        policy: String,
        /// Episodes to run.
        #[arg(long, default_value_t = 1000)]
        episodes: usize,
        /// Seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Print the grid and each agent's view as text, stepping with random actions.
    Render {
        #[command(flatten)]
        env: EnvArgs,
        /// Seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Random steps to take (the state after each is printed).
        #[arg(long, default_value_t = 0)]
        steps: usize,
        /// Also draw the last state into this PNG, as `launcher replay` draws its frames.
        #[arg(long, value_name = "PATH")]
        png: Option<PathBuf>,
    },
    /// Measure env steps per second with random actions and every observation encoded.
    Bench {
        #[command(flatten)]
        env: EnvArgs,
        /// Parallel copies stepped together.
        #[arg(long, default_value_t = 1)]
        copies: usize,
        /// Seconds to run.
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        /// Seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
}

#[derive(clap::Args)]
struct ServeArgs {
    #[command(flatten)]
    env: EnvArgs,
    /// Run id: every key of the run is under cc/<run>/.
    #[arg(long, default_value = "default")]
    run: String,
    /// Parallel env copies B (batched into one payload per agent per step).
    #[arg(long, default_value_t = 16)]
    copies: usize,
    /// Seed of the environments.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Training budget in env steps (lock-steps × copies); 0 skips training.
    #[arg(long, default_value_t = 100_000)]
    train_steps: u64,
    /// Resume a run at this training lock-step (what its earlier env server did, e.g.
    /// an agent checkpoint's env steps / copies): count on from here to --train-steps,
    /// keep episodes.csv's training rows before it and append [default: 0, a new run,
    /// a new episodes.csv]. `launcher up --resume` sets it.
    #[arg(long, default_value_t = 0, value_name = "LOCK_STEPS")]
    start_step: u64,
    /// Take over a run whose agents are still running, after its env server died (the
    /// launcher restarts a dead env server this way): keep all of episodes.csv, go on from
    /// the step after the newest one the agents announce (at least --start-step), and
    /// start a new episode in every copy.
    #[arg(long)]
    take_over: bool,
    /// Evaluation episodes after training; 0 skips evaluation.
    #[arg(long, default_value_t = 0)]
    eval_episodes: u64,
    /// End the evaluation after this many seconds even when episodes remain (acting-only
    /// benchmarks; env-stats.json gets `eval_seconds` and `eval_lock_steps`).
    #[arg(long, value_name = "SECONDS")]
    eval_seconds: Option<f64>,
    /// Milliseconds an acting agent has to answer an observation before its action
    /// becomes the no-op.
    #[arg(long, default_value_t = 500)]
    step_deadline_ms: u64,
    /// Seconds an agent that announced a PPO update may take.
    #[arg(long, default_value_t = 300)]
    update_timeout_s: u64,
    /// Seconds to wait for all agents at the start (default: forever).
    #[arg(long)]
    join_timeout_s: Option<u64>,
    /// Folder for episodes.csv and env-stats.json.
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Write copy 0's state (grid, each agent's view, rewards) at every evaluation
    /// lock-step to this JSON-lines file, for `launcher replay`.
    #[arg(long, value_name = "PATH")]
    record_frames: Option<PathBuf>,
    /// Write every copy's ground truth per agent (ClosedRooms: the goal corner;
    /// RedBlueDoors: whether the red door is open; Bottleneck: the agent's cell, distance
    /// to the gap and row; LBF: direction and distance of the nearest food) at every
    /// evaluation lock-step to this CSV file, for `launcher analyze`.
    #[arg(long, value_name = "PATH")]
    record_truth: Option<PathBuf>,
    /// The run's communication mode (the agents' --comm), served in the run information:
    /// an agent with another one refuses to join. Unchecked when absent (`launcher up`
    /// always sets it).
    #[arg(long, value_enum, value_name = "MODE")]
    comm: Option<protocol::CommMode>,
    /// The run's codebook size K (the agents' --k), served in the run information: an
    /// agent with a codebook of another size refuses to join. Unchecked when absent.
    #[arg(long)]
    k: Option<u16>,
    /// An open team of at most this many agents (lbf only): the world has room for ids
    /// 0..MAX, the run starts once agents 0..--agents are present, and from then on agents
    /// join and leave with their liveliness (a body enters or leaves each env copy at that
    /// copy's next episode start). The world (grid side and food) is sized for MAX.
    #[arg(long, value_name = "MAX")]
    max_agents: Option<usize>,
    #[command(flatten)]
    zenoh: bus::ZenohArgs,
}

fn main() -> Result<()> {
    bus::init_tracing("info,zenoh=warn");
    match Cli::parse().command {
        Command::Serve(a) => serve(*a),
        Command::Rollout {
            env,
            policy,
            episodes,
            seed,
            json,
        } => {
            if policy != "random" {
                bail!("unknown policy {policy:?}: only `random` rolls out here (trained policies run with `launcher eval`)");
            }
            if episodes == 0 {
                bail!("--episodes must be at least 1");
            }
            let r = env_server::rollout::random_rollout(&env.to_config()?, episodes, seed)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "{} ({} agents), {} episodes, random policy: mean reward {:.3}, success {:.3}, mean steps {:.2}",
                    r.env, r.agents, r.episodes, r.mean_reward, r.success_rate, r.mean_steps
                );
            }
            Ok(())
        }
        Command::Render {
            env,
            seed,
            steps,
            png,
        } => render(&env, seed, steps, png.as_deref()),
        Command::Bench {
            env,
            copies,
            seconds,
            seed,
            json,
        } => {
            check_copies(copies)?;
            if seconds.is_nan() || seconds <= 0.0 {
                bail!("--seconds must be positive");
            }
            let r = env_server::rollout::bench(&env.to_config()?, copies, seconds, seed)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "{}: {:.0} env steps/s with {} copies",
                    r.env, r.env_steps_per_sec, r.copies
                );
            }
            Ok(())
        }
    }
}

fn check_copies(copies: usize) -> Result<()> {
    if copies == 0 || copies > MAX_COPIES {
        bail!("--copies must be between 1 and {MAX_COPIES}, got {copies}");
    }
    Ok(())
}

fn render(env: &EnvArgs, seed: u64, steps: usize, png: Option<&std::path::Path>) -> Result<()> {
    use rand::{Rng, SeedableRng};
    let cfg = env.to_config()?;
    let mut v = VecEnv::new(&cfg, 1, seed)?;
    let spec = v.spec().clone();
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed ^ 0x5eed);
    v.reset_all();
    let show = |v: &VecEnv, t: usize| {
        println!("step {t}:\n{}", v.render(0));
        for k in 0..spec.agents {
            println!("agent {k} sees:\n{}", v.render_view(0, k));
        }
    };
    show(&v, 0);
    for t in 1..=steps {
        let actions: Vec<u8> = (0..spec.agents)
            .map(|_| rng.random_range(0..spec.actions) as u8)
            .collect();
        let names: Vec<&str> = actions
            .iter()
            .map(|&a| {
                spec.action_names
                    .get(a as usize)
                    .map_or("?", |s| s.as_ref())
            })
            .collect();
        v.step(&actions);
        println!(
            "actions: {names:?}; rewards: {:?}; done: {}",
            v.rewards(),
            v.dones()[0]
        );
        show(&v, t);
    }
    if let Some(path) = png {
        let rewards = v.rewards().to_vec();
        let frame = env_server::server::Frame::capture(&v, steps as u64, rewards, false, false);
        let title = format!("{} · {} agents · seed {seed}", spec.name, spec.agents);
        let legend = env_server::picture::Legend {
            title: &title,
            k: None,
        };
        let size = env_server::picture::frame_size(std::slice::from_ref(&frame));
        env_server::picture::png(&frame, (1, false), &|_, _| None, &legend, size, path)?;
        println!("drew step {steps} into {}", path.display());
    }
    Ok(())
}

fn serve(a: ServeArgs) -> Result<()> {
    bus::build_info::log_start("env-server");
    check_copies(a.copies)?;
    if let Some(k) = a.k {
        if !(2..=protocol::MAX_K).contains(&(k as usize)) {
            bail!("--k must be between 2 and {}, got {k}", protocol::MAX_K);
        }
    }
    let eval_time_limit = match a.eval_seconds {
        None => None,
        Some(s) => match Duration::try_from_secs_f64(s) {
            Ok(d) if !d.is_zero() => Some(d),
            _ => bail!("--eval-seconds must be a positive number of seconds, got {s}"),
        },
    };
    let (env, start) = a.env.team(a.max_agents)?;
    let open_team = a.max_agents.map(|_| start);
    let spec = env.spec();
    let keys = Keys::new(&a.run)?;
    let cfg = ServeConfig {
        env,
        copies: a.copies,
        seed: a.seed,
        train_steps: a.train_steps,
        start_step: a.start_step,
        take_over: a.take_over,
        eval_episodes: a.eval_episodes,
        step_deadline: Duration::from_millis(a.step_deadline_ms),
        update_timeout: Duration::from_secs(a.update_timeout_s),
        join_timeout: a.join_timeout_s.map(Duration::from_secs),
        run_dir: a.run_dir.clone(),
        counters_every: Duration::from_millis(250),
        eval_time_limit,
        record_frames: a.record_frames.clone(),
        record_truth: a.record_truth.clone(),
        build: bus::build_info::current(),
        open_team,
    };
    let cancel = Arc::new(AtomicBool::new(false));
    {
        let c = cancel.clone();
        bus::on_signals(move || c.store(true, Ordering::Relaxed))
            .context("installing signal handlers")?;
    }
    let session = bus::open(&a.zenoh).context("opening the zenoh session")?;
    let expect = Expect {
        agents: Some(spec.agents),
        copies: Some(a.copies),
        actions: Some(spec.actions),
        ..Default::default()
    };
    let info = RunInfo {
        env: spec.name.as_str().to_owned(),
        agents: spec.agents as u16,
        copies: a.copies as u32,
        obs_kind: ObsKind::Cells,
        spaces: vec![
            Space {
                obs_dim: spec.obs_dim as u32,
                actions: spec.actions as u16,
                noop_action: spec.noop_action,
            };
            spec.agents
        ],
        max_steps: spec.max_steps,
        train_steps: a.train_steps,
        comm: a.comm,
        k: a.k,
    };
    let zbus = Arc::new(ZenohServerBus::new(&session, &keys, spec.agents)?);
    let server = Arc::new(Server::new(&cfg, zbus.clone(), cancel)?);
    let listening = {
        let s = server.clone();
        zbus.listen(&session, &keys, &info, expect, move |ev| s.handle(ev))?
    };
    tracing::info!(run = %a.run, env = spec.name.as_str(), agents = spec.agents, copies = a.copies, comm = ?a.comm.map(protocol::CommMode::as_str), k = ?a.k, "serving");
    let report = server.run()?;
    tracing::info!(
        steps = report.steps,
        episodes = report.counters.episodes,
        missed = ?report.counters.missed_actions,
        malformed = report.counters.malformed,
        "finished"
    );
    // Give the shutdown message time to leave before the session closes.
    std::thread::sleep(Duration::from_millis(200));
    drop(listening);
    drop(server);
    drop(zbus);
    bus::close(session, Duration::from_secs(2));
    Ok(())
}
