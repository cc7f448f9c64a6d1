//! The zenoh edge shared by every ClusterComm process.
//!
//! [`ZenohArgs`] is the flattened flag group every binary takes (`--zenoh-config`,
//! `--mode`, `-e/--connect`, `-l/--listen`, `--multicast-scouting`), as in zenoh's own
//! examples; [`open`] turns it into a session with this project's defaults (peer mode,
//! multicast scouting off). [`publisher`] declares the lock-step publishers (congestion
//! control `Block`, express), [`BadPayloadLog`] counts bad payloads and logs them at a bounded
//! rate. [`build_info`] is the git commit the binary was built from (baked in by this
//! crate's build script). Only this crate and the binaries touch zenoh; the libraries
//! that learn and simulate do not.

// A library logs through `tracing`; printing is for the binaries, and a stray debug print
// fails clippy.
#![cfg_attr(not(test), deny(clippy::print_stdout, clippy::print_stderr))]

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use protocol::{decode, Expect, Keys, Payload};
use zenoh::pubsub::Subscriber;
use zenoh::qos::CongestionControl;
use zenoh::sample::Locality;
use zenoh::{Session, Wait};

pub use zenoh;

pub mod build_info;
pub mod window;
pub use build_info::BuildInfo;
pub use window::{parse_steps, StepWindow};

/// Errors of the bus crate.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The zenoh configuration could not be built from the flags or file.
    #[error("zenoh configuration: {0}")]
    Config(String),
    /// Zenoh refused an operation (open, declare, put).
    #[error("zenoh: {0}")]
    Zenoh(String),
}

impl Error {
    fn zenoh(e: impl std::fmt::Display) -> Self {
        Error::Zenoh(e.to_string())
    }
}

/// Result alias of the bus crate.
pub type Result<T> = std::result::Result<T, Error>;

/// Zenoh session mode.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Peer: talks to the peers it is linked to (default).
    Peer,
    /// Client: talks through one router or peer.
    Client,
    /// Router.
    Router,
}

impl Mode {
    fn as_str(self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Client => "client",
            Mode::Router => "router",
        }
    }
}

/// The zenoh flags every ClusterComm binary takes.
#[derive(clap::Args, Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ZenohArgs {
    /// A zenoh configuration file (JSON5); the flags below override it.
    #[arg(long = "zenoh-config", value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Zenoh session mode [default: peer].
    #[arg(long, value_enum)]
    pub mode: Option<Mode>,
    /// Endpoints to connect to, e.g. tcp/10.0.0.1:7447 (repeatable).
    #[arg(short = 'e', long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Endpoints to listen on, e.g. tcp/127.0.0.1:7447 (repeatable).
    #[arg(short = 'l', long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Enable multicast scouting (off by default: containers have no multicast, and it
    /// costs time at open).
    #[arg(long)]
    pub multicast_scouting: bool,
}

impl ZenohArgs {
    /// The zenoh configuration these flags describe.
    pub fn to_config(&self) -> Result<zenoh::Config> {
        let mut c = match &self.config {
            Some(path) => zenoh::Config::from_file(path)
                .map_err(|e| Error::Config(format!("{}: {e}", path.display())))?,
            None => zenoh::Config::default(),
        };
        let set = |c: &mut zenoh::Config, k: &str, v: String| {
            c.insert_json5(k, &v)
                .map_err(|e| Error::Config(format!("{k} = {v}: {e}")))
        };
        if self.config.is_none() || self.mode.is_some() {
            let mode = self.mode.unwrap_or(Mode::Peer);
            set(&mut c, "mode", format!("\"{}\"", mode.as_str()))?;
        }
        if !self.connect.is_empty() {
            set(&mut c, "connect/endpoints", json_list(&self.connect))?;
        }
        if !self.listen.is_empty() {
            set(&mut c, "listen/endpoints", json_list(&self.listen))?;
        }
        if self.config.is_none() || self.multicast_scouting {
            set(
                &mut c,
                "scouting/multicast/enabled",
                self.multicast_scouting.to_string(),
            )?;
        }
        if self.config.is_none() {
            // Our publishers block rather than drop (lock-step traffic must not be lost).
            // zenoh's default lets a put towards a peer whose link just died wait 5 s,
            // which stalls the healthy processes too (measured with a cut link in
            // tests/tests/multihost.rs: 8–9 missed deadlines); 1 s bounds that stall.
            set(
                &mut c,
                "transport/link/tx/queue/congestion_control/block/wait_before_close",
                "1000000".into(),
            )?;
        }
        Ok(c)
    }

    /// These flags as command-line arguments, to pass them on to a child process.
    pub fn to_args(&self) -> Vec<String> {
        let mut v = Vec::new();
        if let Some(p) = &self.config {
            v.push("--zenoh-config".into());
            v.push(p.display().to_string());
        }
        if let Some(m) = self.mode {
            v.push("--mode".into());
            v.push(m.as_str().into());
        }
        for e in &self.connect {
            v.push("--connect".into());
            v.push(e.clone());
        }
        for e in &self.listen {
            v.push("--listen".into());
            v.push(e.clone());
        }
        if self.multicast_scouting {
            v.push("--multicast-scouting".into());
        }
        v
    }
}

fn json_list(items: &[String]) -> String {
    let quoted: Vec<String> = items
        .iter()
        .map(|s| format!("\"{}\"", s.replace('\\', "\\\\").replace('"', "\\\"")))
        .collect();
    format!("[{}]", quoted.join(","))
}

/// Opens a zenoh session from the flags (blocking).
pub fn open(args: &ZenohArgs) -> Result<Session> {
    let config = args.to_config()?;
    zenoh::open(config).wait().map_err(Error::zenoh)
}

/// A publisher for lock-step traffic: congestion control `Block` (zenoh's default
/// `Drop` loses messages silently under load) and express (no batching delay).
pub fn publisher(session: &Session, key: String) -> Result<zenoh::pubsub::Publisher<'static>> {
    session
        .declare_publisher(key)
        .congestion_control(CongestionControl::Block)
        .express(true)
        .wait()
        .map_err(Error::zenoh)
}

/// Publishes `bytes` on `publisher`, logging (not failing) on error: a lost stats
/// message must not stop a run.
pub fn put(publisher: &zenoh::pubsub::Publisher<'_>, bytes: &[u8]) {
    if let Err(e) = publisher.put(bytes.to_vec()).wait() {
        tracing::warn!(key = %publisher.key_expr(), error = %e, "publish failed");
    }
}

/// Declares a liveliness token; presence lasts while it is held.
pub fn alive(session: &Session, key: String) -> Result<zenoh::liveliness::LivelinessToken> {
    session
        .liveliness()
        .declare_token(key)
        .wait()
        .map_err(Error::zenoh)
}

/// Counts bad payloads (malformed, forged, out of range) and logs them at most once per
/// `every` (the count of the suppressed ones goes with the next line), so that a flood
/// cannot flood the log. (The launcher's `run::FaultLog` is another thing: the faults a
/// run injected on purpose.)
#[derive(Debug)]
pub struct BadPayloadLog {
    what: &'static str,
    count: AtomicU64,
    every: Duration,
    state: Mutex<(Option<Instant>, u64)>,
}

impl BadPayloadLog {
    /// A counter for faults of kind `what`, logging at most once per `every`.
    pub fn new(what: &'static str, every: Duration) -> Self {
        Self {
            what,
            count: AtomicU64::new(0),
            every,
            state: Mutex::new((None, 0)),
        }
    }

    /// Counts one fault and logs it unless a line was logged less than `every` ago.
    pub fn record(&self, key: &str, error: &dyn std::fmt::Display) {
        let total = self.count.fetch_add(1, Ordering::Relaxed) + 1;
        let Ok(mut st) = self.state.lock() else {
            return;
        };
        let now = Instant::now();
        let due =
            st.0.is_none_or(|last| now.duration_since(last) >= self.every);
        if due {
            let suppressed = st.1;
            *st = (Some(now), 0);
            drop(st);
            tracing::warn!(what = self.what, key, %error, total, suppressed, "dropped a bad payload");
        } else {
            st.1 += 1;
        }
    }

    /// Faults counted so far.
    pub fn count(&self) -> u64 {
        self.count.load(Ordering::Relaxed)
    }
}

/// Closes `session`, waiting at most `timeout` (closing can take up to 10 s when peers
/// are gone; nothing is lost by not waiting for it).
pub fn close(session: Session, timeout: Duration) {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = session.close().wait();
        let _ = tx.send(());
    });
    let _ = rx.recv_timeout(timeout);
}

/// Subscribes to `key` and hands every payload that decodes and validates against
/// `expect` to `handler` with its key; the others are counted and logged by `faults`.
/// Only other sessions' publications arrive (`Locality::Remote`): no process wants its
/// own lock-step traffic back, and an agent that listens to every agent's messages would
/// otherwise decode and drop its own at each of its puts.
pub fn subscribe<T, F>(
    session: &Session,
    key: String,
    expect: Expect,
    faults: std::sync::Arc<BadPayloadLog>,
    handler: F,
) -> Result<Subscriber<()>>
where
    T: Payload,
    F: Fn(&str, T) + Send + Sync + 'static,
{
    session
        .declare_subscriber(key)
        .allowed_origin(Locality::Remote)
        .callback(move |sample| {
            let key = sample.key_expr().as_str();
            match decode::<T>(&sample.payload().to_bytes(), &expect) {
                Ok(v) => handler(key, v),
                Err(e) => faults.record(key, &e),
            }
        })
        .wait()
        .map_err(Error::zenoh)
}

/// Like [`subscribe`] on a per-agent key expression (`cc/<run>/<topic>/*`): hands over the
/// sender's agent id, read from the key; a key that names no agent below `agents` is a
/// fault.
pub fn subscribe_agents<T, F>(
    session: &Session,
    key: String,
    keys: &Keys,
    agents: usize,
    expect: Expect,
    faults: std::sync::Arc<BadPayloadLog>,
    handler: F,
) -> Result<Subscriber<()>>
where
    T: Payload,
    F: Fn(usize, T) + Send + Sync + 'static,
{
    let keys = keys.clone();
    let f = faults.clone();
    subscribe(session, key, expect, faults, move |key, v: T| {
        match keys.agent_of(key, agents) {
            Some(k) => handler(k, v),
            None => f.record(key, &"key names no agent of this run"),
        }
    })
}

/// Follows the agents' liveliness tokens (`cc/<run>/alive/agent/*`, history included):
/// `handler(agent, alive)`.
pub fn watch_agents<F>(
    session: &Session,
    keys: &Keys,
    agents: usize,
    handler: F,
) -> Result<Subscriber<()>>
where
    F: Fn(usize, bool) + Send + Sync + 'static,
{
    let k = keys.clone();
    session
        .liveliness()
        .declare_subscriber(keys.alive_agents())
        .history(true)
        .callback(move |sample| {
            if let Some(agent) = k.agent_of(sample.key_expr().as_str(), agents) {
                handler(agent, sample.kind() == zenoh::sample::SampleKind::Put);
            }
        })
        .wait()
        .map_err(Error::zenoh)
}

/// Follows the env server's liveliness token (`cc/<run>/alive/env`, history included):
/// `handler(alive)`.
pub fn watch_env<F>(session: &Session, keys: &Keys, handler: F) -> Result<Subscriber<()>>
where
    F: Fn(bool) + Send + Sync + 'static,
{
    session
        .liveliness()
        .declare_subscriber(keys.alive(protocol::Role::Env))
        .history(true)
        .callback(move |sample| handler(sample.kind() == zenoh::sample::SampleKind::Put))
        .wait()
        .map_err(Error::zenoh)
}

/// zenoh's thread pools for a run on one machine (the `ZENOH_RUNTIME` syntax), which the
/// launcher sets for itself and its children: the accept, net and rx pools handed over to
/// the one-thread `app` pool, so that a socket's readiness, the read and our receive
/// callback run on one thread; tx keeps its own thread. zenoh's default spreads the
/// receive path over acc or net (the socket's reactor) and rx (the read), so each message
/// crosses one more thread; on two cores shared by N + 1 processes those wake-ups were
/// most of the lock-step (docs/PERFORMANCE.md has the A/B).
///
/// Not for separate hosts: there a stalled link can hold zenoh's one receive thread (a
/// blocking push towards it, up to `wait_before_close`) long enough for the healthy
/// links' leases to expire; the multi-host e2e test (a cut link, short leases) loses the
/// healthy agent that way. The standalone binaries keep zenoh's default layout.
///
/// tx stays apart on purpose: the agent publishes its action from the receive callback,
/// and with tx on the same thread a put that finds the queue full would wait for the
/// thread it blocks (zenoh then closes the link; the hostile e2e test caught it).
pub const LOCKSTEP_RUNTIME: &str =
    "(rx: (handover: app), acc: (handover: app), net: (handover: app))";

/// Makes [`LOCKSTEP_RUNTIME`] this process's zenoh thread layout, unless `ZENOH_RUNTIME`
/// is set already (a user's own layout wins). Call it first in `main`, before any thread
/// starts and before the first zenoh session; child processes inherit it. Returns the
/// layout in force.
pub fn init_zenoh_runtime() -> String {
    match std::env::var("ZENOH_RUNTIME") {
        Ok(v) => v,
        Err(_) => {
            // Single-threaded at this point (the caller's contract), so no other thread
            // reads the environment while it changes.
            std::env::set_var("ZENOH_RUNTIME", LOCKSTEP_RUNTIME);
            LOCKSTEP_RUNTIME.to_string()
        }
    }
}

/// Installs the `tracing` subscriber of a binary: logs to stderr, filtered by `RUST_LOG`
/// or else `default`.
pub fn init_tracing(default: &str) {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| default.into()),
        )
        .with_writer(std::io::stderr)
        .init();
}

/// Calls `on_signal` (on a thread of its own) at every SIGINT or SIGTERM.
pub fn on_signals<F>(mut on_signal: F) -> std::io::Result<()>
where
    F: FnMut() + Send + 'static,
{
    let mut signals = signal_hook::iterator::Signals::new([
        signal_hook::consts::SIGINT,
        signal_hook::consts::SIGTERM,
    ])?;
    std::thread::spawn(move || {
        for _ in signals.forever() {
            on_signal();
        }
    });
    Ok(())
}

/// A free TCP port on loopback (bound and released; racy by nature, fine for tests and
/// for a launcher that starts its children right away).
///
/// Drawn below the kernel's ephemeral range where there is room: a port the kernel hands
/// out for `bind(0)` is one that any outgoing connection (a zenoh peer linking to
/// another) may also take before our child binds it, which happened between parallel
/// runs. Falls back to `bind(0)`.
pub fn free_port() -> std::io::Result<u16> {
    Ok(free_ports(1)?[0])
}

/// `n` distinct free TCP ports on loopback, as [`free_port`]: each is held bound until
/// all are drawn, so no two are the same (drawn one by one and released, 17 ports for a
/// 16-agent run collide about once in a hundred runs).
pub fn free_ports(n: usize) -> std::io::Result<Vec<u16>> {
    let mut held = Vec::with_capacity(n);
    for _ in 0..n {
        held.push(bind_free()?);
    }
    held.iter()
        .map(|l| l.local_addr().map(|a| a.port()))
        .collect()
}

/// A listener on a free loopback port (below the ephemeral range where there is room).
fn bind_free() -> std::io::Result<std::net::TcpListener> {
    let first_ephemeral = std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<u16>().ok())
        .unwrap_or(32768);
    const LOWEST: u16 = 20_000;
    if first_ephemeral > LOWEST + 1000 {
        let span = u64::from(first_ephemeral - LOWEST);
        let mut x = port_seed();
        for _ in 0..64 {
            // xorshift64: a different sequence per process and call.
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let port = LOWEST + (x % span) as u16;
            if let Ok(l) = std::net::TcpListener::bind(("127.0.0.1", port)) {
                return Ok(l);
            }
        }
    }
    std::net::TcpListener::bind("127.0.0.1:0")
}

/// A seed that differs between processes and between calls of one process.
fn port_seed() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static CALLS: AtomicU64 = AtomicU64::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    let calls = CALLS.fetch_add(1, Ordering::Relaxed);
    (nanos ^ (u64::from(std::process::id()) << 32) ^ calls.wrapping_mul(0x9e37_79b9_7f4a_7c15)) | 1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn free_ports_are_bindable_and_below_the_ephemeral_range() {
        let first_ephemeral = std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range")
            .ok()
            .and_then(|s| s.split_whitespace().next()?.parse::<u16>().ok());
        let mut seen = std::collections::BTreeSet::new();
        for _ in 0..20 {
            let p = free_port().expect("a free port");
            std::net::TcpListener::bind(("127.0.0.1", p)).expect("still free");
            if let Some(e) = first_ephemeral.filter(|&e| e > 21_000) {
                assert!((20_000..e).contains(&p), "{p} not in 20000..{e}");
            }
            seen.insert(p);
        }
        assert!(seen.len() >= 15, "ports repeat: {seen:?}");
    }

    #[test]
    fn ports_drawn_together_are_distinct_and_free_afterwards() {
        for _ in 0..20 {
            let ports = free_ports(40).expect("free ports");
            let distinct: std::collections::BTreeSet<u16> = ports.iter().copied().collect();
            assert_eq!(distinct.len(), 40, "{ports:?}");
            for p in ports {
                std::net::TcpListener::bind(("127.0.0.1", p)).expect("released");
            }
        }
    }

    #[test]
    fn flags_become_config_and_args() {
        let a = ZenohArgs {
            connect: vec!["tcp/127.0.0.1:7447".into()],
            listen: vec!["tcp/127.0.0.1:7448".into()],
            ..Default::default()
        };
        a.to_config().expect("valid config");
        assert_eq!(
            a.to_args(),
            vec![
                "--connect",
                "tcp/127.0.0.1:7447",
                "--listen",
                "tcp/127.0.0.1:7448"
            ]
        );
    }

    #[test]
    fn bad_endpoint_is_a_config_error() {
        let a = ZenohArgs {
            connect: vec!["nonsense".into()],
            ..Default::default()
        };
        assert!(matches!(a.to_config(), Err(Error::Config(_))));
    }

    #[test]
    fn fault_log_counts_everything_and_logs_rarely() {
        let f = BadPayloadLog::new("test", Duration::from_secs(3600));
        for _ in 0..100 {
            f.record("k", &"bad");
        }
        assert_eq!(f.count(), 100);
        assert_eq!(f.state.lock().unwrap().1, 99);
    }
}
