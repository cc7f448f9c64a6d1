//! Starting, watching and stopping the processes of one run.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use env_server::cli::EnvArgs;
use serde::{Deserialize, Serialize};

use crate::faults::{ActionKind, FaultPlan};
use crate::progress::Progress;

/// Everything that defines a run; saved as `config.json` in the run folder.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunConfig {
    /// Run id on the bus (every key under `cc/<run_id>/`).
    pub run_id: String,
    /// The environment and its options.
    pub env: EnvArgs,
    /// Agents N.
    pub agents: usize,
    /// Communication mode (passed to every agent).
    pub comm: protocol::CommMode,
    /// Training budget in env steps (lock-steps × copies).
    pub steps: u64,
    /// Parallel env copies B.
    pub copies: usize,
    /// Seed.
    pub seed: u64,
    /// Evaluation episodes after training.
    pub eval_episodes: u64,
    /// Where the env server listens (outside zenoh tools can attach here).
    pub listen: String,
    /// Where each agent listens.
    pub agent_listen: Vec<String>,
    /// The run folder.
    pub run_dir: PathBuf,
    /// Extra arguments given to every agent (hyperparameters).
    pub agent_args: Vec<String>,
    /// Extra arguments given to the env server.
    pub env_args: Vec<String>,
    /// Resume the agents from their checkpoints.
    pub resume: bool,
    /// Folder holding the `env-server` and `agent` binaries.
    pub bin_dir: PathBuf,
    /// Where the env server writes episodes.csv and env-stats.json [default: run_dir]
    /// (an evaluation writes into its own subfolder).
    #[serde(default)]
    pub env_out: Option<PathBuf>,
    /// Faults to inject (robustness experiments).
    #[serde(default)]
    pub faults: FaultPlan,
    /// The build of the launcher that started the run (its git commit and whether the
    /// tree had uncommitted changes); `unknown` in run folders written before builds
    /// were recorded.
    #[serde(default)]
    pub build: bus::BuildInfo,
    /// An open team (`--max-agents`): `agents` is then its capacity, and the run starts
    /// with the first `start` of them. `None`: a fixed team of `agents`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub open_team: Option<OpenTeam>,
    /// The checkpoint each agent resumes from, by id (`--checkpoint`): an evaluation's,
    /// checked before it started. Empty: each agent's newest readable one.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub checkpoints: Vec<crate::checkpoints::CheckpointUsed>,
}

/// How an open team starts and grows.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct OpenTeam {
    /// Agents `0..start` run from the start; the others only from their `--join`.
    pub start: usize,
    /// A joining agent starts from this teammate's newest checkpoint (`None`: fresh).
    pub init_from: Option<usize>,
}

/// A whole `config.json` of a ClosedRooms run with 2 agents, for tests of its readers.
#[cfg(test)]
pub(crate) fn test_config_json(copies: usize, steps: u64, seed: u64) -> serde_json::Value {
    serde_json::json!({
        "run_id": "x", "env": EnvArgs::named("closedrooms", Some(2)), "agents": 2,
        "comm": "cluster", "steps": steps, "copies": copies, "seed": seed,
        "eval_episodes": 10, "listen": "tcp/127.0.0.1:1", "agent_listen": [],
        "run_dir": "/r", "agent_args": [], "env_args": [], "resume": false, "bin_dir": "/"
    })
}

/// The env server's flag that resumes a run at a lock-step (`launcher up --resume`).
pub const START_STEP: &str = "--start-step";

impl RunConfig {
    /// `launcher up --resume`: the training lock-step the env server goes on from (its
    /// [`START_STEP`], which the resumption adds to `env_args`; [`crate::resume::plan`]).
    /// The run's logs are then appended to and the fault plan's actions before it are not
    /// done again. `None`: a launch from the start, or an evaluation.
    pub fn resume_at(&self) -> Option<u64> {
        let prefix = format!("{START_STEP}=");
        self.env_args
            .iter()
            .rev()
            .find_map(|a| a.strip_prefix(&prefix)?.parse().ok())
    }

    /// Reads `run_dir/config.json`, the one reader of that file (fields added since a
    /// run folder was written take their defaults). Its paths are resolved against
    /// `run_dir`, where the folder is now: a copied or moved folder reads its own files,
    /// never those of the folder it was copied from. In folders written before paths
    /// were stored relative, the absolute `run_dir` is that of the first writer and is
    /// replaced the same way (an evaluation's folder lies inside its run's).
    pub fn read(run_dir: &Path) -> Result<RunConfig> {
        let mut cfg: RunConfig = read_json(
            &run_dir.join("config.json"),
            &format!(
                "every `launcher up` run folder has one; is {} a run folder?",
                run_dir.display()
            ),
            "expected the launcher's run configuration",
        )?;
        cfg.locate(run_dir);
        Ok(cfg)
    }

    /// Checks what can be checked before anything is made or started: the binaries, the
    /// environment and the agents' K (a run refused here leaves no folder behind).
    pub fn check(&self) -> Result<()> {
        check_bin(&self.bin_dir, "env-server")?;
        check_bin(&self.bin_dir, "agent")?;
        crate::settings::codebook_size(&self.env_name()?, &self.agent_args)?;
        Ok(())
    }

    /// The environment's name as the agents resolve their defaults by it: `closedrooms`,
    /// …, or `pettingzoo:MODULE:FACTORY`.
    pub fn env_name(&self) -> Result<String> {
        Ok(match self.env.pettingzoo() {
            Some(_) => self.env.env.clone(),
            None => self.env.to_config()?.spec().name.as_str().to_owned(),
        })
    }

    /// The paths of a configuration read from `folder`, resolved there.
    fn locate(&mut self, folder: &Path) {
        let legacy = self.run_dir.is_absolute();
        self.env_out = match &self.env_out {
            Some(e) if e.is_relative() => Some(crate::folder::resolve(e, folder)),
            Some(_) => Some(folder.to_path_buf()),
            None => None,
        };
        self.run_dir = match (legacy, &self.env_out) {
            (false, _) => crate::folder::resolve(&self.run_dir, folder),
            (true, None) => folder.to_path_buf(),
            (true, Some(_)) => crate::folder::resolve(Path::new(".."), folder),
        };
    }

    /// Writes `folder/config.json` atomically, every path under the folder's parent
    /// run folder stored relative to `folder` (`run_dir` is `.` in a run folder and `..`
    /// in an evaluation's), flag values naming a file in the folder included; `bin_dir`,
    /// the binaries that ran, stays as it is.
    pub fn write(&self, folder: &Path) -> Result<()> {
        let mut c = self.clone();
        c.run_dir = crate::folder::relative(&self.run_dir, folder);
        c.env_out = self
            .env_out
            .as_ref()
            .map(|e| crate::folder::relative(e, folder));
        for a in c.agent_args.iter_mut().chain(c.env_args.iter_mut()) {
            *a = crate::folder::relative_arg(a, folder);
        }
        crate::summary::write_json(&folder.join("config.json"), &c)
    }
}

/// Reads and parses the JSON file `path`; `missing` and `bad` say, in the error, what the
/// file should be when it cannot be read or parsed.
pub(crate) fn read_json<T: serde::de::DeserializeOwned>(
    path: &Path,
    missing: &str,
    bad: &str,
) -> Result<T> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading {} ({missing})", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {} ({bad})", path.display()))
}

/// What the launcher did to the agents while the run went on (`summary.json` "faults").
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct FaultLog {
    /// `(env step, agent, what)` for every kill, restart, stop and continue done.
    pub events: Vec<(u64, usize, String)>,
    /// Kills per agent (restarts included).
    pub kills: Vec<u64>,
    /// Restarts per agent.
    pub restarts: Vec<u64>,
    /// Pauses per agent.
    pub pauses: Vec<u64>,
    /// Env servers started in place of one that died or was killed; each took the run
    /// over (`env-server serve --take-over`).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub env_restarts: u64,
    /// Of those, the env servers that died on their own (not killed by the plan).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub env_crashes: u64,
    /// `(env step, what)` for every kill, death and restart of the env server.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub env_events: Vec<(u64, String)>,
}

fn is_zero(x: &u64) -> bool {
    *x == 0
}

/// The env server's flag that makes it take over a run whose agents are still running.
pub const TAKE_OVER: &str = "--take-over";

/// How many times the launcher replaces an env server that died on its own, in one run,
/// before it gives up (an env server that keeps dying has a bug to read in its log).
pub const MAX_ENV_CRASHES: u64 = 3;

/// A child process with its log file (an open team's agent that has not joined yet has
/// no process).
struct Proc {
    name: String,
    child: Option<Child>,
    log: PathBuf,
    status: Option<ExitStatus>,
    bin: PathBuf,
    args: Vec<String>,
    /// Stopped by a fault on purpose: its exit is not a failure.
    killed_on_purpose: bool,
    /// Extra environment variables of the process.
    vars: Vec<(String, std::ffi::OsString)>,
    /// An env server that a new one can replace (`--take-over`); false for the
    /// PettingZoo host, whose environments' state dies with it.
    replaceable: bool,
}

impl Proc {
    /// Starts `bin args` now, its output appended to `log`.
    fn spawn(name: &str, bin: &Path, args: &[String], log: &Path) -> Result<Self> {
        let mut p = Proc::later(name, bin, args, log);
        p.start()?;
        Ok(p)
    }

    /// A process to start later ([`Proc::start`]).
    fn later(name: &str, bin: &Path, args: &[String], log: &Path) -> Self {
        Self {
            name: name.to_owned(),
            child: None,
            log: log.to_owned(),
            status: None,
            bin: bin.to_owned(),
            args: args.to_vec(),
            killed_on_purpose: false,
            vars: Vec::new(),
            replaceable: true,
        }
    }

    /// Starts the process if none runs yet (made with [`Proc::later`], or after
    /// [`Proc::respawn_resumed`] took the old one away).
    fn start(&mut self) -> Result<()> {
        if self.child.is_some() {
            return Ok(());
        }
        let out = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.log)
            .with_context(|| format!("creating {}", self.log.display()))?;
        let err = out
            .try_clone()
            .with_context(|| format!("opening {}", self.log.display()))?;
        let child = crate::child::die_with_launcher(&mut Command::new(&self.bin))
            .args(&self.args)
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .env(
                "RUST_LOG",
                std::env::var("RUST_LOG").unwrap_or_else(|_| "info,zenoh=warn".into()),
            )
            .env("NO_COLOR", "1")
            .envs(self.vars.iter().map(|(k, v)| (k, v)))
            .spawn()
            .with_context(|| format!("starting {} ({})", self.name, self.bin.display()))?;
        self.child = Some(child);
        self.status = None;
        self.killed_on_purpose = false;
        Ok(())
    }

    /// Whether there is no process running: never started, or exited.
    fn gone(&mut self) -> bool {
        self.child.is_none() || self.poll().is_some()
    }

    /// A new env server in place of this one (which has exited) that takes the run over
    /// at `lock_step` or after the newest step its running agents announce.
    fn respawn_taking_over(&mut self, lock_step: u64) -> Result<()> {
        let prefix = format!("{START_STEP}=");
        self.args
            .retain(|a| !a.starts_with(&prefix) && a != TAKE_OVER);
        self.args.push(format!("{prefix}{lock_step}"));
        self.args.push(TAKE_OVER.into());
        self.child = None;
        self.start()
    }

    /// A new process in place of this one (which has exited), resuming from its
    /// checkpoint.
    fn respawn_resumed(&mut self) -> Result<()> {
        if !self.args.iter().any(|a| a == "--resume") {
            self.args.push("--resume".into());
        }
        self.child = None;
        self.start()
    }

    fn poll(&mut self) -> Option<ExitStatus> {
        if self.status.is_none() {
            if let Some(Ok(Some(s))) = self.child.as_mut().map(|c| c.try_wait()) {
                self.status = Some(s);
            }
        }
        self.status
    }

    fn signal(&self, sig: i32) {
        if let (None, Some(child)) = (self.status, &self.child) {
            // SAFETY: kill(2) on our own child's pid; at worst the pid has exited.
            unsafe {
                libc::kill(child.id() as i32, sig);
            }
        }
    }

    /// SIGKILL, and waits for it (so [`Proc::gone`] is true at once).
    fn kill_now(&mut self) {
        if let (None, Some(c)) = (self.status, &mut self.child) {
            let _ = c.kill();
            if let Ok(s) = c.wait() {
                self.status = Some(s);
            }
        }
    }
}

/// The last `lines` lines of a log file.
pub fn tail(path: &Path, lines: usize) -> String {
    let Ok(mut f) = File::open(path) else {
        return String::new();
    };
    let len = f.metadata().map(|m| m.len()).unwrap_or(0);
    let _ = f.seek(SeekFrom::Start(len.saturating_sub(16 * 1024)));
    let mut bytes = Vec::new();
    let _ = f.read_to_end(&mut bytes);
    // The cut may fall inside a character.
    last_lines(&String::from_utf8_lossy(&bytes), lines)
}

/// The last `lines` lines of a child's log, ending at its error: a backtrace after the
/// last `Error: …` (anyhow's report, printed when `RUST_BACKTRACE` is set) is left out,
/// so that the message itself is what the user sees.
fn last_lines(s: &str, lines: usize) -> String {
    let v: Vec<&str> = s.lines().collect();
    let end = v
        .iter()
        .rposition(|l| l.starts_with("Error: "))
        .and_then(|e| {
            v[e..]
                .iter()
                .position(|l| l.starts_with("Stack backtrace:"))
                .map(|b| e + b)
        })
        .unwrap_or(v.len());
    let end = v[..end]
        .iter()
        .rposition(|l| !l.trim().is_empty())
        .map_or(0, |i| i + 1);
    v[end.saturating_sub(lines)..end]
        .join("\n")
        .trim_end()
        .to_owned()
}

/// How a launched run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The env server finished its budget and every agent left cleanly.
    Finished,
    /// The user interrupted the run (SIGINT/SIGTERM).
    Interrupted,
}

/// Finds the sibling binaries `env-server` and `agent`.
pub fn default_bin_dir() -> Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the launcher binary")?;
    let dir = exe
        .parent()
        .context("the launcher binary has no parent folder")?
        .to_path_buf();
    Ok(dir)
}

fn check_bin(dir: &Path, name: &str) -> Result<PathBuf> {
    let p = dir.join(name);
    if !p.is_file() {
        bail!(
            "{} not found; build it with `cargo build --release -p env-server -p agent` or pass --bin-dir",
            p.display()
        );
    }
    Ok(p)
}

/// Starts the env server and the agents of `cfg`, shows progress, and waits for the end.
/// Every child is stopped before this returns, whatever happens.
pub fn launch(
    cfg: &RunConfig,
    cancel: &Arc<AtomicBool>,
    progress: &mut Progress,
) -> Result<Outcome> {
    let env_bin = check_bin(&cfg.bin_dir, "env-server")?;
    let agent_bin = check_bin(&cfg.bin_dir, "agent")?;
    let logs = cfg.env_out.as_ref().unwrap_or(&cfg.run_dir).join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    // What a writer killed mid-write left (no one writes the folder now: it is ours).
    for p in crate::folder::clean_temporary(&cfg.run_dir, cfg.agents) {
        tracing::info!(path = %p.display(), "removed a temporary file of an earlier writer");
    }

    let pettingzoo = cfg.env.pettingzoo().is_some();
    let (env_bin, mut env_args) = if pettingzoo {
        let mut a = crate::pettingzoo::host_args("serve");
        a.extend(crate::pettingzoo::env_flags(&cfg.env)?);
        (crate::pettingzoo::python(), a)
    } else {
        let mut env = cfg.env.clone();
        env.agents = Some(cfg.open_team.as_ref().map_or(cfg.agents, |o| o.start));
        let mut a = vec!["serve".to_owned()];
        a.extend(env.to_args());
        (env_bin, a)
    };
    if cfg.open_team.is_some() {
        env_args.extend(["--max-agents".to_owned(), cfg.agents.to_string()]);
    }
    env_args.extend(
        [
            "--run",
            &cfg.run_id,
            "--copies",
            &cfg.copies.to_string(),
            "--seed",
            &cfg.seed.to_string(),
            "--train-steps",
            &cfg.steps.to_string(),
            "--eval-episodes",
            &cfg.eval_episodes.to_string(),
            "--listen",
            &cfg.listen,
            "--run-dir",
            &cfg.env_out
                .as_ref()
                .unwrap_or(&cfg.run_dir)
                .display()
                .to_string(),
        ]
        .map(String::from),
    );
    // The agents' communication mode and K, for the run information: an agent started
    // with others (by hand, on another host) refuses to join.
    let k = crate::settings::codebook_size(&cfg.env_name()?, &cfg.agent_args)?;
    env_args.extend([
        "--comm".to_owned(),
        cfg.comm.to_string(),
        "--k".to_owned(),
        k.value.to_string(),
    ]);
    env_args.extend(cfg.env_args.iter().cloned());

    // Fresh logs (a restarted agent appends to its own, and so does a resumed run).
    for name in std::iter::once("env-server".to_owned())
        .chain((0..cfg.agents).map(|k| format!("agent-{k}")))
        .filter(|_| cfg.resume_at().is_none())
    {
        let log = logs.join(format!("{name}.log"));
        File::create(&log).with_context(|| format!("creating {}", log.display()))?;
    }
    let mut procs = Vec::new();
    let mut env_proc = Proc::later(
        "env-server",
        &env_bin,
        &env_args,
        &logs.join("env-server.log"),
    );
    if pettingzoo {
        env_proc.name = "pettingzoo host".into();
        env_proc.vars = vec![("PYTHONPATH".into(), crate::pettingzoo::python_path())];
        env_proc.replaceable = false;
    }
    env_proc.start()?;
    procs.push(env_proc);
    for k in 0..cfg.agents {
        let mut a = vec![
            "--run".to_owned(),
            cfg.run_id.clone(),
            "--id".into(),
            k.to_string(),
            "--run-dir".into(),
            cfg.run_dir.join(format!("agent-{k}")).display().to_string(),
            "--comm".into(),
            cfg.comm.to_string(),
            "--seed".into(),
            cfg.seed.to_string(),
            "--connect".into(),
            cfg.listen.clone(),
            "--listen".into(),
            cfg.agent_listen[k].clone(),
        ];
        if cfg.resume {
            a.push("--resume".into());
            if let Some(c) = cfg.checkpoints.get(k) {
                a.push(format!("--checkpoint={}", c.name()));
            }
        }
        a.extend(cfg.agent_args.iter().cloned());
        a.extend(cfg.faults.agent_args(k));
        let (name, log) = (format!("agent-{k}"), logs.join(format!("agent-{k}.log")));
        if let Some(o) = cfg.open_team.as_ref().filter(|o| k >= o.start) {
            // Started by its --join.
            if let Some(mate) = o.init_from {
                a.push("--init-from".into());
                a.push(
                    cfg.run_dir
                        .join(format!("agent-{mate}"))
                        .display()
                        .to_string(),
                );
            }
            procs.push(Proc::later(&name, &agent_bin, &a, &log));
            continue;
        }
        match Proc::spawn(&name, &agent_bin, &a, &log) {
            Ok(p) => procs.push(p),
            Err(e) => {
                stop_all(&mut procs);
                return Err(e);
            }
        }
    }
    let result = supervise(&mut procs, cfg, cancel, progress);
    stop_all(&mut procs);
    result
}

/// Does the due fault actions.
fn inject(
    procs: &mut [Proc],
    plan: &[crate::faults::Action],
    next: &mut usize,
    env_steps: u64,
    copies: u64,
    log: &mut FaultLog,
) -> Result<()> {
    while let Some(a) = plan.get(*next) {
        if a.at > env_steps {
            break;
        }
        *next += 1;
        let Some(agent) = a.agent else {
            let env = &mut procs[0];
            env.killed_on_purpose = true;
            env.kill_now();
            // After a kill the supervisor sees it dead and replaces it, as after a crash.
            let what = if a.what == ActionKind::Restart {
                env.respawn_taking_over(env_steps / copies.max(1))?;
                log.env_restarts += 1;
                "restart"
            } else {
                "kill"
            };
            tracing::warn!(env_steps, what, "fault injected on the env server");
            eprintln!("fault: {what} env-server at {env_steps} env steps");
            log.env_events.push((env_steps, what.to_owned()));
            continue;
        };
        let p = &mut procs[1 + agent];
        let what = match a.what {
            ActionKind::Kill => {
                p.killed_on_purpose = true;
                // Reaped here, so a restart due in the same poll sees it gone and does
                // not count a second kill.
                p.kill_now();
                log.kills[agent] += 1;
                "kill"
            }
            ActionKind::Restart => {
                if !p.gone() {
                    p.killed_on_purpose = true;
                    p.signal(libc::SIGCONT);
                    p.kill_now();
                    log.kills[agent] += 1;
                }
                p.respawn_resumed()?;
                log.restarts[agent] += 1;
                "restart"
            }
            ActionKind::Stop => {
                p.signal(libc::SIGSTOP);
                log.pauses[agent] += 1;
                "stop"
            }
            ActionKind::Cont => {
                p.signal(libc::SIGCONT);
                "continue"
            }
            ActionKind::Join => {
                p.start()?;
                "join"
            }
            ActionKind::Leave => {
                p.killed_on_purpose = true;
                p.signal(libc::SIGCONT);
                p.signal(libc::SIGTERM);
                "leave"
            }
        };
        // A join or a leave is a change of an open team, not a fault.
        let kind = match a.what {
            ActionKind::Join | ActionKind::Leave => "team",
            _ => {
                tracing::warn!(agent, env_steps, what, "fault injected");
                "fault"
            }
        };
        eprintln!("{kind}: {what} {} at {env_steps} env steps", p.name);
        log.events.push((env_steps, agent, what.to_owned()));
    }
    Ok(())
}

fn supervise(
    procs: &mut [Proc],
    cfg: &RunConfig,
    cancel: &AtomicBool,
    progress: &mut Progress,
) -> Result<Outcome> {
    let plan = cfg.faults.actions();
    // A resumed run does not do again what the run before it did.
    let from = cfg.resume_at().unwrap_or(0) * cfg.copies as u64;
    let next = plan.iter().take_while(|a| a.at < from).count();
    let out_dir = cfg.env_out.as_ref().unwrap_or(&cfg.run_dir).clone();
    let path = out_dir.join("faults.json");
    // A resumed run goes on with what the launchers before it did (each wrote the log as
    // it went: one killed mid-run loses nothing).
    let earlier = cfg
        .resume_at()
        .and_then(|_| std::fs::read_to_string(&path).ok())
        .and_then(|t| serde_json::from_str::<FaultLog>(&t).ok())
        .filter(|l| l.kills.len() == cfg.agents);
    let mut flog = earlier.unwrap_or_else(|| FaultLog {
        kills: vec![0; cfg.agents],
        restarts: vec![0; cfg.agents],
        pauses: vec![0; cfg.agents],
        ..Default::default()
    });
    let mut faults = Faults {
        plan: &plan,
        next,
        copies: cfg.copies as u64,
        log: &mut flog,
        path: &path,
    };
    let result = supervise_inner(procs, cancel, progress, &mut faults);
    if !cfg.faults.is_empty() || flog.env_restarts > 0 {
        write_fault_log(&path, &flog);
    }
    result
}

fn write_fault_log(path: &Path, log: &FaultLog) {
    if let Err(e) = crate::summary::write_json(path, log) {
        tracing::error!(error = %e, path = %path.display(), "writing the fault log");
    }
}

/// The fault plan as a run goes: its actions, the next one due, and the log of what was
/// done (written to `path` as it grows).
struct Faults<'a> {
    plan: &'a [crate::faults::Action],
    next: usize,
    copies: u64,
    log: &'a mut FaultLog,
    path: &'a Path,
}

fn supervise_inner(
    procs: &mut [Proc],
    cancel: &AtomicBool,
    progress: &mut Progress,
    faults: &mut Faults<'_>,
) -> Result<Outcome> {
    let (plan, copies, log_path) = (faults.plan, faults.copies, faults.path);
    let next = &mut faults.next;
    let flog = &mut *faults.log;
    let mut env_done_at: Option<Instant> = None;
    let logged = |l: &FaultLog| l.events.len() + l.env_events.len();
    let mut written = logged(flog);
    // An agent leaves cleanly right after the env server's shutdown message, which can
    // be a moment before the env server process itself has exited.
    let mut agent_left_at: Option<Instant> = None;
    loop {
        progress.tick();
        if env_done_at.is_none() {
            inject(procs, plan, next, progress.env_steps(), copies, flog)?;
        }
        if logged(flog) != written {
            write_fault_log(log_path, flog);
            written = logged(flog);
        }
        if cancel.load(Ordering::Relaxed) {
            progress.finish("interrupted");
            for p in procs.iter() {
                p.signal(libc::SIGCONT);
            }
            // The env server first: it tells the agents to checkpoint and leave.
            procs[0].signal(libc::SIGTERM);
            wait_all(procs, Duration::from_secs(5));
            for p in procs.iter() {
                p.signal(libc::SIGTERM);
            }
            wait_all(procs, Duration::from_secs(15));
            return Ok(Outcome::Interrupted);
        }
        let mut release = false;
        for (i, p) in procs.iter_mut().enumerate() {
            if let Some(status) = p.poll() {
                let env_finished_ok = i == 0 && status.success();
                let agent_after_env = i > 0 && env_done_at.is_some() && status.success();
                if env_finished_ok {
                    if env_done_at.is_none() {
                        env_done_at = Some(Instant::now());
                        release = true;
                    }
                    continue;
                }
                if i == 0
                    && env_done_at.is_none()
                    && replace_env(p, &status, progress, copies, flog)?
                {
                    continue;
                }
                if agent_after_env || (i > 0 && p.killed_on_purpose) {
                    continue;
                }
                if i > 0 && status.success() {
                    let t = *agent_left_at.get_or_insert_with(Instant::now);
                    if t.elapsed() < Duration::from_secs(10) {
                        continue;
                    }
                }
                progress.finish("failed");
                bail!(
                    "{} exited unexpectedly ({status}); last lines of {}:\n{}",
                    p.name,
                    p.log.display(),
                    tail(&p.log, 25)
                );
            }
        }
        if release {
            // A pause that outlasts the run ends with it.
            for p in procs.iter() {
                p.signal(libc::SIGCONT);
            }
        }
        if let Some(t) = env_done_at {
            if procs.iter_mut().all(Proc::gone) {
                progress.finish("done");
                return Ok(Outcome::Finished);
            }
            if t.elapsed() > Duration::from_secs(60) {
                let stuck: Vec<String> = procs
                    .iter_mut()
                    .filter_map(|p| (!p.gone()).then(|| p.name.clone()))
                    .collect();
                progress.finish("failed");
                bail!("the env server finished but {stuck:?} did not leave within 60 s");
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// An env server that exited without finishing the run: replaced by one that takes the
/// run over (the agents wait for it) when it was killed by the plan, or died after it had
/// started stepping (a crash, a kill from outside) and fewer than [`MAX_ENV_CRASHES`]
/// did so before. Returns whether it was replaced; an env server that failed before its
/// first step (a bad flag, a port in use) is not, its error is the run's.
fn replace_env(
    p: &mut Proc,
    status: &ExitStatus,
    progress: &Progress,
    copies: u64,
    flog: &mut FaultLog,
) -> Result<bool> {
    use std::os::unix::process::ExitStatusExt;
    let env_steps = progress.env_steps();
    let planned = p.killed_on_purpose;
    if !p.replaceable {
        return Ok(false);
    }
    if !planned {
        if (env_steps == 0 && status.signal().is_none()) || flog.env_crashes >= MAX_ENV_CRASHES {
            return Ok(false);
        }
        flog.env_crashes += 1;
        tracing::error!(%status, env_steps, log = %p.log.display(), "the env server died; starting one that takes the run over");
        eprintln!(
            "env-server died ({status}) at {env_steps} env steps; a new one takes the run over \
             (last lines of {}:\n{})",
            p.log.display(),
            tail(&p.log, 5)
        );
        flog.env_events.push((env_steps, "died".into()));
    }
    p.respawn_taking_over(env_steps / copies.max(1))?;
    flog.env_restarts += 1;
    flog.env_events.push((env_steps, "restart".into()));
    Ok(true)
}

fn wait_all(procs: &mut [Proc], timeout: Duration) {
    let start = Instant::now();
    while start.elapsed() < timeout {
        if procs.iter_mut().all(Proc::gone) {
            return;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn stop_all(procs: &mut [Proc]) {
    for p in procs.iter() {
        p.signal(libc::SIGCONT);
        p.signal(libc::SIGTERM);
    }
    wait_all(procs, Duration::from_secs(10));
    for p in procs.iter_mut() {
        if !p.gone() {
            p.kill_now();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{last_lines, test_config_json, RunConfig};

    #[test]
    fn a_moved_run_folder_reads_its_own_paths() {
        let root = tempfile::tempdir().unwrap();
        let run = root.path().join("run");
        let eval = run.join("eval-1");
        std::fs::create_dir_all(&eval).unwrap();
        let mut cfg: RunConfig = serde_json::from_value(test_config_json(16, 512, 0)).unwrap();
        cfg.run_dir = run.clone();
        cfg.write(&run).unwrap();
        let mut e = cfg.clone();
        e.env_out = Some(eval.clone());
        e.agent_args = vec![
            format!("--record-messages={}", eval.display()),
            "--k=8".into(),
        ];
        e.write(&eval).unwrap();
        let text = std::fs::read_to_string(eval.join("config.json")).unwrap();
        assert!(!text.contains(&root.path().display().to_string()), "{text}");
        let moved = root.path().join("elsewhere/copy");
        std::fs::create_dir_all(moved.parent().unwrap()).unwrap();
        std::fs::rename(&run, &moved).unwrap();
        assert_eq!(RunConfig::read(&moved).unwrap().run_dir, moved);
        let e = RunConfig::read(&moved.join("eval-1")).unwrap();
        assert_eq!(e.run_dir, moved);
        assert_eq!(e.env_out, Some(moved.join("eval-1")));
        assert_eq!(e.agent_args, ["--record-messages=.", "--k=8"]);
        // A folder written with absolute paths (before they were relative) is read where
        // it is, not where its first writer put it.
        let legacy = root.path().join("legacy");
        std::fs::create_dir_all(&legacy).unwrap();
        std::fs::write(
            legacy.join("config.json"),
            test_config_json(16, 512, 0).to_string(),
        )
        .unwrap();
        assert_eq!(RunConfig::read(&legacy).unwrap().run_dir, legacy);
    }

    #[test]
    fn a_childs_error_is_shown_without_its_backtrace() {
        let log = "starting\nError: invalid configuration: --device cuda: no GPU\n\nStack backtrace:\n   0: anyhow::x\n   1: main\n";
        assert_eq!(
            last_lines(log, 2),
            "starting\nError: invalid configuration: --device cuda: no GPU"
        );
        // Without an error (or a backtrace) it is the plain tail.
        assert_eq!(last_lines("a\nb\nc\n", 2), "b\nc");
        assert_eq!(last_lines("a\nError: x\nb\n", 5), "a\nError: x\nb");
        assert_eq!(last_lines("", 3), "");
    }

    #[test]
    fn a_kill_and_a_restart_due_in_one_poll_count_one_kill() {
        use super::{inject, FaultLog, Proc};
        use crate::faults::{Action, ActionKind};
        let dir = tempfile::tempdir().unwrap();
        let sleep = std::path::Path::new("/bin/sleep");
        let args = vec!["30".to_owned()];
        let mut procs = vec![
            Proc::spawn("env-server", sleep, &args, &dir.path().join("env.log")).unwrap(),
            Proc::spawn("agent-0", sleep, &args, &dir.path().join("a0.log")).unwrap(),
        ];
        let first = procs[1].child.as_ref().map(|c| c.id());
        let plan = [
            Action {
                at: 6000,
                agent: Some(0),
                what: ActionKind::Kill,
            },
            Action {
                at: 10000,
                agent: Some(0),
                what: ActionKind::Restart,
            },
        ];
        let mut log = FaultLog {
            kills: vec![0],
            restarts: vec![0],
            pauses: vec![0],
            ..FaultLog::default()
        };
        let mut next = 0;
        inject(&mut procs, &plan, &mut next, 11296, 16, &mut log).unwrap();
        assert_eq!(next, 2);
        assert_eq!((log.kills[0], log.restarts[0]), (1, 1), "{log:?}");
        // The restart started a new process (resuming), and the old one is gone.
        assert!(!procs[1].gone());
        assert_ne!(procs[1].child.as_ref().map(|c| c.id()), first);
        assert!(procs[1].args.iter().any(|a| a == "--resume"));
        // The env server's restart replaces it by one that takes the run over where the
        // run is (a --start-step of an earlier resumption gives way).
        procs[0].args.push("--start-step=7".into());
        let env_first = procs[0].child.as_ref().map(|c| c.id());
        let plan = [Action {
            at: 12000,
            agent: None,
            what: ActionKind::Restart,
        }];
        let mut next = 0;
        inject(&mut procs, &plan, &mut next, 12800, 16, &mut log).unwrap();
        assert_eq!((log.env_restarts, log.env_crashes), (1, 0));
        assert_eq!(log.env_events, [(12800, "restart".to_owned())]);
        assert_ne!(procs[0].child.as_ref().map(|c| c.id()), env_first);
        assert_eq!(procs[0].args, ["30", "--start-step=800", "--take-over"]);
        for p in &mut procs {
            p.kill_now();
        }
    }
}
