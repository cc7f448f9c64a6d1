//! Helpers for the end-to-end tests in `tests/tests/`: they start the real `env-server`
//! and `agent` binaries as processes and talk to them over a real zenoh session.
//!
//! * [`env_server_bin`], [`agent_bin`]: the built binaries (next to the test executable's
//!   `deps/` folder, or `CC_ENV_SERVER_BIN` / `CC_AGENT_BIN`).
//! * [`Scratch`]: a temporary folder per test, kept (and its path printed) when the test
//!   fails.
//! * [`Child`]: a child process whose stdout and stderr go to log files in the scratch
//!   folder; it is SIGKILLed on drop, and prints its log tail when the test panics.
//! * [`Bus`]: a zenoh session of the test, connected to one endpoint, multicast scouting
//!   off; closed with a bounded wait on drop. [`Recorder`] keeps every sample of a key
//!   expression.
//! * [`start_env_server`]: `env-server serve` on a free loopback port, up and declared.
//! * [`wait_until`], [`run_id`], [`free_port`], [`run_cli`], [`read_json`].
//!
//! Every wait here is bounded: a test fails, it never hangs.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

pub use bus;
pub use protocol;

use bus::zenoh::sample::Sample;
use bus::zenoh::{Session, Wait};
use protocol::{Keys, Role};

/// How long a whole training run of the real binaries may take before a test gives up.
pub const RUN_TIMEOUT: Duration = Duration::from_secs(120);
/// How long a process may take to start and declare itself on the bus.
pub const START_TIMEOUT: Duration = Duration::from_secs(30);
/// How long a command-line call that does no training may take.
pub const CLI_TIMEOUT: Duration = Duration::from_secs(30);

/// Path of the built binary `name`: `$<env_var>` if set, else `<target>/<profile>/<name>`
/// beside the `deps/` folder of the running test executable. Panics with a hint when
/// the binary is missing.
pub fn binary(name: &str, env_var: &str) -> PathBuf {
    if let Some(p) = std::env::var_os(env_var) {
        let p = PathBuf::from(p);
        assert!(
            p.is_file(),
            "{env_var}={} does not name a file; unset it or build the binaries with \
             `cargo build -p env-server -p agent`",
            p.display()
        );
        return p;
    }
    let exe = std::env::current_exe().expect("path of the test executable");
    // <target>/<profile>/deps/<test>-<hash>  →  <target>/<profile>/<name>
    let profile_dir = exe
        .parent()
        .and_then(|deps| deps.parent())
        .expect("the test executable lives in <target>/<profile>/deps/");
    let p = profile_dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    assert!(
        p.is_file(),
        "the `{name}` binary is missing at {}: run `cargo build -p env-server -p agent` \
         first (with the same CARGO_TARGET_DIR and profile as the tests), or point {env_var} \
         at it",
        p.display()
    );
    p
}

/// The `env-server` binary.
pub fn env_server_bin() -> PathBuf {
    binary("env-server", "CC_ENV_SERVER_BIN")
}

/// The `agent` binary.
pub fn agent_bin() -> PathBuf {
    binary("agent", "CC_AGENT_BIN")
}

/// A run id no other test (in this or another process) uses: `e2e-<tag>-<pid>-<n>`.
pub fn run_id(tag: &str) -> String {
    static N: AtomicU64 = AtomicU64::new(0);
    let n = N.fetch_add(1, Ordering::Relaxed);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos());
    let tag: String = tag
        .chars()
        .filter(|c| c.is_ascii_alphanumeric() || *c == '-' || *c == '_')
        .take(24)
        .collect();
    let id = format!("e2e-{tag}-{}-{n}-{nanos:x}", std::process::id());
    Keys::new(&id).expect("run ids built here are valid");
    id
}

/// A free TCP port on loopback.
pub fn free_port() -> u16 {
    bus::free_port().expect("a free loopback port")
}

/// `tcp/127.0.0.1:<port>`.
pub fn loopback(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// Polls `cond` every few milliseconds until it holds (true) or `timeout` passes (false).
pub fn wait_until(timeout: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let end = Instant::now() + timeout;
    loop {
        if cond() {
            return true;
        }
        if Instant::now() >= end {
            return false;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Serialises the tests that start several heavy processes, so that they do not compete
/// for the cores with each other (a poisoned lock is taken over: one failed test must
/// not fail the others).
pub fn heavy_lock() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// A temporary folder for one test, removed at the end unless the test failed (then its
/// path is printed so that the logs and run folders can be inspected).
pub struct Scratch {
    dir: Option<tempfile::TempDir>,
    path: PathBuf,
}

impl Scratch {
    /// A fresh folder named after `tag`.
    pub fn new(tag: &str) -> Self {
        let dir = tempfile::Builder::new()
            .prefix(&format!("cc-e2e-{tag}-"))
            .tempdir()
            .expect("a temporary folder");
        let path = dir.path().to_path_buf();
        Self {
            dir: Some(dir),
            path,
        }
    }

    /// The folder.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// A path inside the folder.
    pub fn join(&self, rel: impl AsRef<Path>) -> PathBuf {
        self.path.join(rel)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if std::thread::panicking() {
            if let Some(d) = self.dir.take() {
                let kept = d.keep();
                eprintln!(
                    "[e2e] test failed: its files are kept in {}",
                    kept.display()
                );
            }
        }
    }
}

/// A command for one of the binaries with a reproducible log setup: no ANSI colours,
/// `info` logs (override with `CC_E2E_RUST_LOG`).
pub fn command(bin: &Path) -> Command {
    let mut c = Command::new(bin);
    c.env("NO_COLOR", "1");
    c.env(
        "RUST_LOG",
        std::env::var("CC_E2E_RUST_LOG").unwrap_or_else(|_| "info,zenoh=warn".into()),
    );
    c.stdin(Stdio::null());
    c
}

/// A child process of a test. Its stdout and stderr go to `<dir>/<name>.stdout` and
/// `<dir>/<name>.stderr`. Dropping it SIGKILLs the process (if still running) and reaps
/// it; while a test panics, the tail of its logs is printed first.
pub struct Child {
    name: String,
    child: std::process::Child,
    stdout: PathBuf,
    stderr: PathBuf,
    status: Option<ExitStatus>,
}

impl Child {
    /// Starts `cmd` with its output captured in `dir`.
    pub fn spawn(mut cmd: Command, dir: &Path, name: &str) -> Self {
        std::fs::create_dir_all(dir).expect("log folder");
        let stdout = dir.join(format!("{name}.stdout"));
        let stderr = dir.join(format!("{name}.stderr"));
        cmd.stdout(File::create(&stdout).expect("stdout log"));
        cmd.stderr(File::create(&stderr).expect("stderr log"));
        let child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name} ({cmd:?}): {e}"));
        Self {
            name: name.to_owned(),
            child,
            stdout,
            stderr,
            status: None,
        }
    }

    /// The name given at spawn.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The exit status if the process has exited (non-blocking).
    pub fn try_status(&mut self) -> Option<ExitStatus> {
        if self.status.is_none() {
            self.status = self.child.try_wait().expect("try_wait");
        }
        self.status
    }

    /// Waits at most `timeout` for the process to exit.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let end = Instant::now() + timeout;
        loop {
            if let Some(s) = self.try_status() {
                return Some(s);
            }
            if Instant::now() >= end {
                return None;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Waits at most `timeout` for the process to exit and asserts it exited with 0.
    pub fn expect_success(&mut self, timeout: Duration) {
        match self.wait_timeout(timeout) {
            Some(s) if s.success() => {}
            Some(s) => panic!(
                "{} exited with {s}, expected success\n{}",
                self.name,
                self.log_tail(40)
            ),
            None => panic!(
                "{} did not exit within {timeout:?}\n{}",
                self.name,
                self.log_tail(40)
            ),
        }
    }

    /// Sends `signal` (e.g. `libc::SIGTERM`) to the process.
    pub fn signal(&self, signal: i32) {
        // SAFETY: kill(2) on our own child's pid; it has not been reaped while `self.status`
        // is None, so the pid cannot have been reused.
        if self.status.is_none() {
            unsafe {
                libc::kill(self.child.id() as libc::pid_t, signal);
            }
        }
    }

    /// SIGKILLs the process (if running) and reaps it.
    pub fn kill(&mut self) {
        if self.try_status().is_none() {
            let _ = self.child.kill();
            self.status = self.child.wait().ok();
        }
    }

    /// Everything written to stdout so far.
    pub fn stdout(&self) -> String {
        std::fs::read_to_string(&self.stdout).unwrap_or_default()
    }

    /// Everything written to stderr so far (the binaries log there).
    pub fn stderr(&self) -> String {
        std::fs::read_to_string(&self.stderr).unwrap_or_default()
    }

    /// The last `lines` lines of stderr and of stdout, labelled, for failure messages.
    pub fn log_tail(&self, lines: usize) -> String {
        let tail = |s: String| {
            let v: Vec<&str> = s.lines().collect();
            v[v.len().saturating_sub(lines)..].join("\n")
        };
        format!(
            "----- {} stderr (last {lines} lines, {}) -----\n{}\n----- {} stdout -----\n{}\n-----",
            self.name,
            self.stderr.display(),
            tail(self.stderr()),
            self.name,
            tail(self.stdout())
        )
    }
}

impl Drop for Child {
    fn drop(&mut self) {
        let running = self.try_status().is_none();
        if std::thread::panicking() {
            let state = match self.status {
                Some(s) => format!("exited with {s}"),
                None => "still running; killed".into(),
            };
            eprintln!("[e2e] {} ({state})\n{}", self.name, self.log_tail(30));
        }
        if running {
            self.kill();
        }
    }
}

/// What a finished command-line call printed.
#[derive(Debug)]
pub struct CliOutput {
    /// Exit status.
    pub status: ExitStatus,
    /// Standard output.
    pub stdout: String,
    /// Standard error.
    pub stderr: String,
}

/// Runs `bin args…` to completion (killed after [`CLI_TIMEOUT`], which fails the test) and
/// returns its status and output; the logs stay in `dir`.
pub fn run_cli(bin: &Path, args: &[&str], dir: &Path, name: &str) -> CliOutput {
    let mut cmd = command(bin);
    cmd.args(args);
    // Error messages, not backtraces.
    cmd.env("RUST_BACKTRACE", "0");
    let mut child = Child::spawn(cmd, dir, name);
    let Some(status) = child.wait_timeout(CLI_TIMEOUT) else {
        panic!(
            "`{} {}` did not finish within {CLI_TIMEOUT:?}\n{}",
            bin.display(),
            args.join(" "),
            child.log_tail(20)
        );
    };
    CliOutput {
        status,
        stdout: child.stdout(),
        stderr: child.stderr(),
    }
}

/// A zenoh session of the test. Dropping it closes the session in the background with a
/// bounded wait (closing can take seconds once the peers are gone).
pub struct Bus {
    session: Option<Session>,
}

impl Bus {
    /// A peer session connected to `endpoint`, multicast scouting off.
    pub fn connect(endpoint: &str) -> Self {
        let args = bus::ZenohArgs {
            connect: vec![endpoint.to_owned()],
            ..Default::default()
        };
        let session = bus::open(&args).expect("opening the test's zenoh session");
        Self {
            session: Some(session),
        }
    }

    /// The session.
    pub fn session(&self) -> &Session {
        self.session.as_ref().expect("session is open until drop")
    }

    /// Whether a liveliness token on `key` is visible now.
    pub fn is_alive(&self, key: &str) -> bool {
        let Ok(replies) = self
            .session()
            .liveliness()
            .get(key)
            .timeout(Duration::from_millis(300))
            .wait()
        else {
            return false;
        };
        let mut seen = false;
        while let Ok(r) = replies.recv() {
            seen |= r.result().is_ok();
        }
        seen
    }

    /// Keeps every sample published on `key_expr` from now on.
    pub fn record(&self, key_expr: &str) -> Recorder {
        let items: Arc<Mutex<Vec<Received>>> = Arc::default();
        let sink = items.clone();
        let sub = self
            .session()
            .declare_subscriber(key_expr.to_owned())
            .callback(move |s: Sample| {
                let r = Received {
                    key: s.key_expr().as_str().to_owned(),
                    bytes: s.payload().to_bytes().into_owned(),
                    at: Instant::now(),
                };
                sink.lock().unwrap_or_else(|e| e.into_inner()).push(r);
            })
            .wait()
            .expect("declaring a subscriber");
        Recorder { _sub: sub, items }
    }
}

impl Drop for Bus {
    fn drop(&mut self) {
        if let Some(s) = self.session.take() {
            bus::close(s, Duration::from_secs(1));
        }
    }
}

/// One sample seen by a [`Recorder`].
#[derive(Clone, Debug)]
pub struct Received {
    /// Its key.
    pub key: String,
    /// Its payload.
    pub bytes: Vec<u8>,
    /// When the test received it.
    pub at: Instant,
}

/// Every sample of one subscription, in arrival order.
pub struct Recorder {
    _sub: bus::zenoh::pubsub::Subscriber<()>,
    items: Arc<Mutex<Vec<Received>>>,
}

impl Recorder {
    /// A copy of what arrived so far.
    pub fn snapshot(&self) -> Vec<Received> {
        self.items.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// How many samples arrived so far.
    pub fn len(&self) -> usize {
        self.items.lock().unwrap_or_else(|e| e.into_inner()).len()
    }

    /// Whether nothing arrived.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A running `env-server serve`, with the test's session connected to it.
pub struct EnvServer {
    /// The process.
    pub child: Child,
    /// The endpoint it listens on (`tcp/127.0.0.1:<port>`).
    pub endpoint: String,
    /// The test's session, connected to it; the server's liveliness token is visible.
    pub bus: Bus,
}

/// Starts `env-server serve --run <run> --listen tcp/127.0.0.1:<free port> <args…>` with its
/// logs in `dir/<name>.*`, connects a test session to it and waits until the server's
/// liveliness token (declared after its subscriptions and queryable) is visible. Retries
/// with another port when the chosen one was taken in between.
pub fn start_env_server(dir: &Path, name: &str, run: &str, args: &[&str]) -> EnvServer {
    let keys = Keys::new(run).expect("valid run id");
    let mut last_log = String::new();
    for attempt in 0..3 {
        let endpoint = loopback(free_port());
        let mut cmd = command(&env_server_bin());
        cmd.arg("serve")
            .args(["--run", run, "--listen", &endpoint])
            .args(args);
        let mut child = Child::spawn(cmd, dir, &format!("{name}-{attempt}"));
        let bus = Bus::connect(&endpoint);
        let end = Instant::now() + START_TIMEOUT;
        loop {
            if let Some(status) = child.try_status() {
                last_log = child.log_tail(30);
                let err = child.stderr();
                if err.contains("in use") || err.contains("Address already") {
                    break; // the port was taken: try another
                }
                panic!("env-server exited at start with {status}\n{last_log}");
            }
            if bus.is_alive(&keys.alive(Role::Env)) {
                return EnvServer {
                    child,
                    endpoint,
                    bus,
                };
            }
            if Instant::now() >= end {
                panic!(
                    "env-server's liveliness token did not appear within {START_TIMEOUT:?}\n{}",
                    child.log_tail(30)
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    panic!("env-server could not listen on a free port in 3 attempts\n{last_log}");
}

/// Reads and parses a JSON file, with the path in the panic message.
pub fn read_json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{} is not JSON: {e}", path.display()))
}

/// The unsigned integer at JSON pointer `ptr` (e.g. `/counters/malformed`).
pub fn json_u64(v: &serde_json::Value, ptr: &str) -> u64 {
    v.pointer(ptr)
        .and_then(|x| x.as_u64())
        .unwrap_or_else(|| panic!("no unsigned integer at {ptr} in {v:#}"))
}

/// The one folder in `dir` whose name starts with `prefix` (a replay's, an analysis's);
/// fails the test unless there is exactly one.
pub fn only_subdir(dir: &Path, prefix: &str) -> PathBuf {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(dir)
        .expect("list the run folder")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with(prefix))
        })
        .collect();
    assert_eq!(dirs.len(), 1, "one {prefix}* folder: {dirs:?}");
    dirs.pop().unwrap_or_default()
}

/// The array of unsigned integers at JSON pointer `ptr`.
pub fn json_u64s(v: &serde_json::Value, ptr: &str) -> Vec<u64> {
    v.pointer(ptr)
        .and_then(|x| x.as_array())
        .unwrap_or_else(|| panic!("no array at {ptr} in {v:#}"))
        .iter()
        .map(|x| {
            x.as_u64()
                .unwrap_or_else(|| panic!("{ptr}: {x} is no unsigned integer"))
        })
        .collect()
}

/// The median of `xs` (panics when empty).
pub fn median(xs: &[Duration]) -> Duration {
    assert!(!xs.is_empty(), "median of nothing");
    let mut v = xs.to_vec();
    v.sort();
    v[v.len() / 2]
}

/// The run info from the env server's queryable (what a real agent asks first), retried
/// until [`START_TIMEOUT`].
pub fn query_run_info(bus: &Bus, keys: &Keys) -> protocol::RunInfo {
    let end = Instant::now() + START_TIMEOUT;
    loop {
        if let Ok(replies) = bus
            .session()
            .get(keys.info())
            .timeout(Duration::from_millis(500))
            .wait()
        {
            while let Ok(reply) = replies.recv() {
                if let Ok(sample) = reply.result() {
                    if let Ok(info) = protocol::decode::<protocol::RunInfo>(
                        &sample.payload().to_bytes(),
                        &protocol::Expect::default(),
                    ) {
                        return info;
                    }
                }
            }
        }
        assert!(
            Instant::now() < end,
            "no run info on {} within {START_TIMEOUT:?}",
            keys.info()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A `metrics.csv` read strictly: a header, then rows that each have the header's number
/// of cells, every cell a number or empty (NaN); the file ends with a newline.
#[derive(Clone, Debug, PartialEq)]
pub struct MetricsCsv {
    /// Column names.
    pub header: Vec<String>,
    /// One entry per row, in column order (`None`: an empty cell).
    pub rows: Vec<Vec<Option<f64>>>,
}

impl MetricsCsv {
    /// Reads `path`; `Err` says which line is not whole (or why the file is unreadable).
    pub fn read(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
        Self::parse(&text).map_err(|e| format!("{}: {e}", path.display()))
    }

    /// Parses the text of a metrics file (see [`MetricsCsv::read`]).
    pub fn parse(text: &str) -> Result<Self, String> {
        if !text.ends_with('\n') {
            return Err(format!(
                "does not end with a newline (a torn last row?): {:?}",
                text.lines().last().unwrap_or_default()
            ));
        }
        let mut lines = text.lines();
        let header: Vec<String> = lines
            .next()
            .filter(|h| !h.is_empty())
            .ok_or("no header line")?
            .split(',')
            .map(String::from)
            .collect();
        let mut rows = Vec::new();
        for (i, line) in lines.enumerate() {
            let cells: Vec<&str> = line.split(',').collect();
            if cells.len() != header.len() {
                return Err(format!(
                    "row {} has {} cells, the header has {}: {line:?}",
                    i + 1,
                    cells.len(),
                    header.len()
                ));
            }
            let row = cells
                .iter()
                .map(|c| {
                    if c.is_empty() {
                        Ok(None)
                    } else {
                        c.parse::<f64>()
                            .map(Some)
                            .map_err(|e| format!("row {}: {c:?} is no number ({e})", i + 1))
                    }
                })
                .collect::<Result<Vec<_>, String>>()?;
            rows.push(row);
        }
        Ok(Self { header, rows })
    }

    /// The index of column `name`.
    pub fn col(&self, name: &str) -> Option<usize> {
        self.header.iter().position(|h| h == name)
    }

    /// The values of column `name` (panics when there is no such column).
    pub fn column(&self, name: &str) -> Vec<Option<f64>> {
        let c = self
            .col(name)
            .unwrap_or_else(|| panic!("metrics.csv has no column {name}: {:?}", self.header));
        self.rows.iter().map(|r| r[c]).collect()
    }

    /// The last value of column `name`, if any row has it.
    pub fn last(&self, name: &str) -> Option<f64> {
        self.column(name).into_iter().next_back().flatten()
    }
}

/// Starts the launcher (`CC_LAUNCHER_BIN` or the built one) with `args` and no
/// backtraces, its output captured in `dir` as `name`; not waited for.
pub fn start_launcher<S: AsRef<std::ffi::OsStr>>(args: &[S], dir: &Path, name: &str) -> Child {
    let mut cmd = command(&binary("launcher", "CC_LAUNCHER_BIN"));
    cmd.args(args).env("RUST_BACKTRACE", "0");
    Child::spawn(cmd, dir, name)
}

/// The pids of the processes whose command line holds every one of `needles` (this test's
/// own process aside).
pub fn processes_with(needles: &[&str]) -> Vec<u32> {
    let me = std::process::id();
    std::fs::read_dir("/proc")
        .expect("/proc")
        .flatten()
        .filter_map(|e| e.file_name().to_str()?.parse::<u32>().ok())
        .filter(|&pid| pid != me)
        .filter(|pid| {
            std::fs::read(format!("/proc/{pid}/cmdline")).is_ok_and(|c| {
                let cmd = String::from_utf8_lossy(&c).replace('\0', " ");
                needles.iter().all(|n| cmd.contains(n))
            })
        })
        .collect()
}

/// Lines of `log` that contain `needle`.
pub fn count_lines(log: &str, needle: &str) -> usize {
    log.lines().filter(|l| l.contains(needle)).count()
}

impl Bus {
    /// A peer session that listens on a free loopback port (multicast scouting off), so
    /// that processes can connect to the test; returns it with its endpoint.
    pub fn listen() -> (Self, String) {
        let mut last = String::new();
        for _ in 0..3 {
            let endpoint = loopback(free_port());
            let args = bus::ZenohArgs {
                listen: vec![endpoint.clone()],
                ..Default::default()
            };
            match bus::open(&args) {
                Ok(session) => {
                    return (
                        Self {
                            session: Some(session),
                        },
                        endpoint,
                    )
                }
                Err(e) => last = e.to_string(),
            }
        }
        panic!("the test's zenoh session could not listen on a free port: {last}");
    }
}

/// The repository's `deploy/` folder (scripts and configurations the tests exercise), in
/// the checkout that runs the tests: `cargo test` sets `CARGO_MANIFEST_DIR` for the test
/// process, which wins over the path compiled in (a build cache shared between checkouts
/// can hand this checkout test binaries compiled in another, whose path may be gone).
pub fn deploy_dir() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
        .parent()
        .expect("tests/ lives in the workspace root")
        .join("deploy")
}

impl Bus {
    /// A session opened from `args` (e.g. a `--zenoh-config` file with credentials), or
    /// zenoh's error when it cannot open (a client whose router refuses it, for one).
    pub fn open(args: &bus::ZenohArgs) -> Result<Self, bus::Error> {
        Ok(Self {
            session: Some(bus::open(args)?),
        })
    }
}

/// The Python of a venv with `eclipse-zenoh` and PettingZoo (`CLUSTERCOMM_PYCLIENT_PYTHON`,
/// which `./run.sh test` installs and sets); without it the test named `what` says so on
/// stderr and is skipped, unless `CC_E2E_REQUIRE_PYCLIENT=1` (as in CI) makes that a
/// failure.
pub fn pyclient_python(what: &str) -> Option<String> {
    let py = std::env::var("CLUSTERCOMM_PYCLIENT_PYTHON").ok();
    if py.is_none() {
        assert!(
            std::env::var_os("CC_E2E_REQUIRE_PYCLIENT").is_none_or(|v| v != "1"),
            "CC_E2E_REQUIRE_PYCLIENT=1 but CLUSTERCOMM_PYCLIENT_PYTHON is not set (./run.sh test sets it)"
        );
        eprintln!(
            "[e2e] SKIPPED {what}: CLUSTERCOMM_PYCLIENT_PYTHON is not set (./run.sh test \
             installs eclipse-zenoh and sets it)"
        );
    }
    py
}

/// The repository's root.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}
