//! The raw zenoh round trip: this process pings `launcher zenoh-echo` children.

use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::RecvTimeoutError;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use bus::zenoh::Wait;
use env_server::cli::EnvArgs;
use protocol::{encode, Act, Control, Keys, Obs, Phase, Role};

use super::procfs::self_cpu_us;
use super::stats::{percentiles, Percentiles};
use super::{Ctx, EchoArgs, RttCpu, RttSetup, ENV, WARMUP_PINGS};
use crate::run;

/// A child process that is killed and reaped when dropped.
struct Reaped(Child);

impl Drop for Reaped {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            let _ = self.0.kill();
        }
        let _ = self.0.wait();
    }
}

/// Sizes of a lock-step's payloads: an observation of `agents` agents' Bottleneck with
/// `copies` copies, and the action message that answers it.
fn payload_sizes(agents: usize, copies: usize) -> Result<(usize, usize)> {
    let spec = EnvArgs::named(ENV, Some(agents)).to_config()?.spec();
    let obs = Obs {
        step: 1,
        phase: Phase::Eval,
        obs: vec![0; copies * spec.obs_dim],
        rewards: vec![0.0; copies],
        dones: vec![false; copies],
        successes: vec![false; copies],
        truncated: vec![false; copies],
        final_obs: Vec::new(),
        dense: Vec::new(),
        final_dense: Vec::new(),
        missed: false,
    };
    let act = Act {
        step: 1,
        actions: vec![0; copies],
    };
    Ok((encode(&obs).len(), encode(&act).len()))
}

/// Times `pings` round trips to `echoes` `launcher zenoh-echo` children (1: the plain
/// round trip; 2: the fan-out of a 2-agent lock-step): each round puts one ping on every
/// echo's observation key of a bench-only run and ends when every echo has replied on its
/// action key. Bytes only (the first 8 carry a sequence number), published with the
/// lock-step publishers' settings; the clock starts when the last put returns (as the env
/// server's lock-step clock does) and stops when the last reply reaches the main thread
/// through a channel (as actions reach the env server's step loop).
pub(super) fn zenoh_rtt(
    ctx: &Ctx,
    pings: usize,
    echoes: usize,
) -> Result<(Percentiles, RttSetup, RttCpu)> {
    let (ping_bytes, pong_bytes) = payload_sizes(2, 16)?;
    let keys = Keys::new(&format!("bench-rtt-{:08x}", rand::random::<u32>()))?;
    let endpoint = format!(
        "tcp/127.0.0.1:{}",
        bus::free_port().context("finding a free port")?
    );
    let session = bus::open(&bus::ZenohArgs {
        config: ctx.zenoh_config.clone(),
        listen: vec![endpoint.clone()],
        ..Default::default()
    })
    .context("opening the bench's zenoh session")?;
    let shape = PingShape {
        pings,
        echoes,
        ping_bytes,
        pong_bytes,
    };
    let result = ping_echo(ctx, &session, &keys, &endpoint, &shape);
    bus::close(session, Duration::from_secs(1));
    let mut timed = result?;
    let per_round = |us: f64| us / pings as f64;
    Ok((
        percentiles(&mut timed.samples),
        RttSetup {
            echoes,
            samples: pings,
            ping_bytes,
            pong_bytes,
        },
        RttCpu {
            pinger: per_round(timed.pinger_cpu_us),
            echoes: timed.echo_cpu_us.into_iter().map(per_round).collect(),
        },
    ))
}

/// What [`ping_echo`] measured over the timed rounds.
struct Timed {
    /// Each round's time, µs.
    samples: Vec<f64>,
    /// CPU time of this process over the timed rounds, µs.
    pinger_cpu_us: f64,
    /// CPU time of each echo process over the timed rounds, µs.
    echo_cpu_us: Vec<f64>,
}

/// Byte of a ping that asks the echo to put its own CPU time so far (µs, from getrusage)
/// in its reply, after the sequence number. Only the round before the timed ones and the
/// last timed one ask, so the timed work of the echo has no extra system call: its CPU
/// time per round trip is the difference over the timed rounds, exact to the
/// microsecond, where /proc/<pid>/stat would count 10 ms clock ticks over a window of a
/// few tenths of a second.
const REPORT_CPU: usize = 8;

/// What [`ping_echo`] sends.
struct PingShape {
    pings: usize,
    echoes: usize,
    ping_bytes: usize,
    pong_bytes: usize,
}

fn ping_echo(
    ctx: &Ctx,
    session: &bus::zenoh::Session,
    keys: &Keys,
    endpoint: &str,
    shape: &PingShape,
) -> Result<Timed> {
    let n = shape.echoes;
    let (tx, rx) = std::sync::mpsc::channel::<Reply>();
    let mut replies = Vec::with_capacity(n);
    for k in 0..n {
        let tx = tx.clone();
        replies.push(
            session
                .declare_subscriber(keys.act(k))
                .callback(move |sample| {
                    let bytes = sample.payload().to_bytes();
                    if let Some(seq) = read_word(&bytes, 0) {
                        let cpu_us = read_word(&bytes, 1).unwrap_or(0);
                        let _ = tx.send(Reply {
                            echo: k,
                            seq,
                            cpu_us,
                        });
                    }
                })
                .wait()
                .map_err(z)?,
        );
    }
    let up = Arc::new(std::sync::Mutex::new(vec![false; n]));
    let u = up.clone();
    let _watch = bus::watch_agents(session, keys, n, move |k, alive| {
        if let Ok(mut u) = u.lock() {
            u[k] = alive;
        }
    })?;
    let all_up = || up.lock().map(|u| u.iter().all(|&a| a)).unwrap_or(false);
    let publishers = (0..n)
        .map(|k| bus::publisher(session, keys.obs(k)))
        .collect::<bus::Result<Vec<_>>>()?;
    let control = bus::publisher(session, keys.control())?;

    let exe = std::env::current_exe().context("locating the launcher binary")?;
    let mut children = Vec::with_capacity(n);
    let mut logs = Vec::with_capacity(n);
    for k in 0..n {
        let log = ctx.dir.join(format!("zenoh-echo-{n}-{k}.log"));
        let out =
            std::fs::File::create(&log).with_context(|| format!("creating {}", log.display()))?;
        let mut cmd = Command::new(&exe);
        crate::child::die_with_launcher(&mut cmd);
        cmd.args([
            "zenoh-echo",
            "--run",
            keys.run(),
            "--connect",
            endpoint,
            "--agent",
            &k.to_string(),
            "--pong-bytes",
            &shape.pong_bytes.to_string(),
        ]);
        if let Some(c) = &ctx.zenoh_config {
            cmd.arg("--zenoh-config").arg(c);
        }
        children.push(Reaped(
            cmd.stdin(Stdio::null())
                .stdout(out.try_clone()?)
                .stderr(out)
                .spawn()
                .context("starting a zenoh echo process")?,
        ));
        logs.push(log);
    }
    let joined = Instant::now();
    while !all_up() {
        if ctx.cancel.load(Ordering::Relaxed) {
            bail!("interrupted");
        }
        for (child, log) in children.iter_mut().zip(&logs) {
            if let Ok(Some(status)) = child.0.try_wait() {
                bail!(
                    "a zenoh echo process exited at start ({status}):\n{}",
                    run::tail(log, 20)
                );
            }
        }
        if joined.elapsed() > Duration::from_secs(30) {
            bail!("the zenoh echo processes did not appear on the bus within 30 s");
        }
        std::thread::sleep(Duration::from_millis(10));
    }

    let mut ping = vec![0u8; shape.ping_bytes.max(REPORT_CPU + 1)];
    let mut seq = 0u64;
    // Each echo's CPU time as its last reply that carried one said, µs.
    let mut echo_cpu = vec![0u64; n];
    let mut round = |seq: u64,
                     report: bool,
                     timeout: Duration,
                     echo_cpu: &mut [u64]|
     -> Result<Option<Instant>> {
        ping[..8].copy_from_slice(&seq.to_le_bytes());
        ping[REPORT_CPU] = u8::from(report);
        for p in &publishers {
            p.put(ping.clone()).wait().map_err(z)?;
        }
        let sent = Instant::now();
        Ok(await_all(&rx, n, seq, timeout, echo_cpu)?.then_some(sent))
    };
    // Warm-up: a ping may be lost while the declarations are still propagating, so an
    // unanswered round is sent again.
    let mut answered = 0;
    while answered < WARMUP_PINGS {
        if ctx.cancel.load(Ordering::Relaxed) {
            bail!("interrupted");
        }
        if joined.elapsed() > Duration::from_secs(60) {
            bail!(
                "the zenoh echo processes answered only {answered} of the first rounds within 60 s"
            );
        }
        seq += 1;
        // The last warm-up round asks the echoes for their CPU time at the start.
        let last = answered + 1 == WARMUP_PINGS;
        if round(seq, last, Duration::from_millis(500), &mut echo_cpu)?.is_some() {
            answered += 1;
        }
    }
    let echo_start = echo_cpu.clone();
    let mut samples = Vec::with_capacity(shape.pings);
    let pinger_start = self_cpu_us();
    for i in 0..shape.pings {
        if ctx.cancel.load(Ordering::Relaxed) {
            bail!("interrupted");
        }
        seq += 1;
        let last = i + 1 == shape.pings;
        let Some(sent) = round(seq, last, Duration::from_secs(2), &mut echo_cpu)? else {
            bail!("the zenoh echo processes did not all answer ping {seq} within 2 s");
        };
        samples.push(sent.elapsed().as_secs_f64() * 1e6);
    }
    let pinger_cpu_us = self_cpu_us().saturating_sub(pinger_start) as f64;
    bus::put(
        &control,
        &encode(&Control::Shutdown {
            reason: "bench done".into(),
        }),
    );
    let end = Instant::now();
    while end.elapsed() < Duration::from_secs(3) {
        if children
            .iter_mut()
            .all(|c| matches!(c.0.try_wait(), Ok(Some(_))))
        {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    Ok(Timed {
        samples,
        pinger_cpu_us,
        echo_cpu_us: echo_cpu
            .iter()
            .zip(&echo_start)
            .map(|(end, start)| end.saturating_sub(*start) as f64)
            .collect(),
    })
}

fn z(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("zenoh: {e}")
}

/// A reply of an echo, as its subscriber callback read it.
struct Reply {
    /// Which echo.
    echo: usize,
    /// The sequence number of the ping it answers.
    seq: u64,
    /// The echo's CPU time so far, µs, where the ping asked for it (else 0).
    cpu_us: u64,
}

/// Waits until each of the `n` echoes has sent the reply numbered `seq` (older ones are
/// skipped) and notes the CPU time a reply carries in `cpu[echo]`; false on timeout.
fn await_all(
    rx: &std::sync::mpsc::Receiver<Reply>,
    n: usize,
    seq: u64,
    timeout: Duration,
    cpu: &mut [u64],
) -> Result<bool> {
    let end = Instant::now() + timeout;
    let mut got = 0u64;
    let all = (1u64 << n) - 1;
    while got != all {
        let left = end.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(r) if r.seq == seq && r.echo < n => {
                got |= 1 << r.echo;
                if r.cpu_us > 0 {
                    cpu[r.echo] = r.cpu_us;
                }
            }
            Ok(_) => {}
            Err(RecvTimeoutError::Timeout) => return Ok(false),
            Err(RecvTimeoutError::Disconnected) => bail!("the reply subscription closed"),
        }
    }
    Ok(true)
}

/// The `i`-th little-endian u64 of a payload (0: the sequence number).
fn read_word(bytes: &[u8], i: usize) -> Option<u64> {
    let word: [u8; 8] = bytes.get(8 * i..8 * i + 8)?.try_into().ok()?;
    Some(u64::from_le_bytes(word))
}

/// `launcher zenoh-echo`: answers every ping on agent `--agent`'s observation key of run `--run`
/// with `--pong-bytes` bytes on its action key, straight from the subscriber callback;
/// leaves at the run's shutdown message, a signal, or after `--lifetime-s`.
pub fn echo(a: &EchoArgs, cancel: &AtomicBool) -> Result<()> {
    let keys = Keys::new(&a.run)?;
    let session = bus::open(&bus::ZenohArgs {
        config: a.zenoh_config.clone(),
        connect: vec![a.connect.clone()],
        ..Default::default()
    })
    .context("opening the zenoh session")?;
    let publisher = Arc::new(bus::publisher(&session, keys.act(a.agent))?);
    let pong_len = a.pong_bytes.max(16);
    let p = publisher.clone();
    let pings = session
        .declare_subscriber(keys.obs(a.agent))
        .callback(move |sample| {
            let mut pong = vec![0u8; pong_len];
            let bytes = sample.payload().to_bytes();
            if let Some(seq) = read_word(&bytes, 0) {
                pong[..8].copy_from_slice(&seq.to_le_bytes());
            }
            if bytes.get(REPORT_CPU) == Some(&1) {
                pong[8..16].copy_from_slice(&self_cpu_us().max(1).to_le_bytes());
            }
            if let Err(e) = p.put(pong).wait() {
                tracing::warn!(error = %e, "echo reply failed");
            }
        })
        .wait()
        .map_err(z)?;
    let done = Arc::new(AtomicBool::new(false));
    let d = done.clone();
    let faults = Arc::new(bus::BadPayloadLog::new(
        "zenoh-echo",
        Duration::from_secs(2),
    ));
    let _control = bus::subscribe(
        &session,
        keys.control(),
        protocol::Expect::default(),
        faults,
        move |_, _: Control| d.store(true, Ordering::Relaxed),
    )?;
    let token = bus::alive(&session, keys.alive(Role::Agent(a.agent)))?;
    let start = Instant::now();
    let lifetime = Duration::from_secs(a.lifetime_s);
    while !cancel.load(Ordering::Relaxed)
        && !done.load(Ordering::Relaxed)
        && start.elapsed() < lifetime
    {
        std::thread::sleep(Duration::from_millis(20));
    }
    drop(token);
    drop(pings);
    bus::close(session, Duration::from_secs(1));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn echo_payloads_carry_the_sequence_number() {
        assert_eq!(read_word(&7u64.to_le_bytes(), 0), Some(7));
        assert_eq!(read_word(&[1, 2, 3], 0), None);
        let mut pong = [0u8; 22];
        pong[8..16].copy_from_slice(&1234u64.to_le_bytes());
        assert_eq!(read_word(&pong, 1), Some(1234));
        assert_eq!(read_word(&pong, 2), None, "22 bytes hold two words");
        let (ping, pong) = payload_sizes(2, 16).expect("bottleneck has 2 agents");
        assert!(ping > 16 * 25 && pong > 16, "{ping} {pong}");
    }
}
