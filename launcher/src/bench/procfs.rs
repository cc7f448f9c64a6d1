//! What /proc tells about processes: CPU time, peak memory, children.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, SystemTime};

/// What a child process runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum ChildKind {
    /// An agent with this `--id`.
    Agent(usize),
    /// Anything else (the env server).
    Other,
}

/// What the sampler saw of one child process.
#[derive(Clone, Debug, Default)]
pub(super) struct ProcSamples {
    /// `None` until the child has exec'd its binary (a fresh fork still runs ours).
    pub(super) kind: Option<ChildKind>,
    /// Peak resident memory, KiB.
    pub(super) kb: u64,
    /// (when, CPU seconds so far), every sample while it ran.
    pub(super) cpu: Vec<(SystemTime, f64)>,
}

/// Samples `VmHWM` and the CPU time of this process's children every 50 ms on a thread
/// of its own (`VmHWM` is a high-water mark, so a sample just before the exit is the peak
/// up to then).
pub(super) struct Sampler {
    stop: Arc<AtomicBool>,
    handle: JoinHandle<BTreeMap<u32, ProcSamples>>,
}

impl Sampler {
    /// Starts sampling; the children are looked up in /proc until `expected` are found.
    pub(super) fn start(expected: usize) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let handle = std::thread::spawn(move || {
            let me = std::process::id();
            let own = std::fs::read("/proc/self/cmdline").unwrap_or_default();
            let tick = clock_tick();
            let mut procs: BTreeMap<u32, ProcSamples> = BTreeMap::new();
            while !s.load(Ordering::Relaxed) {
                if procs.len() < expected {
                    for pid in children_of(me) {
                        procs.entry(pid).or_default();
                    }
                }
                for (pid, p) in procs.iter_mut() {
                    if p.kind.is_none() {
                        p.kind = std::fs::read(format!("/proc/{pid}/cmdline"))
                            .ok()
                            .and_then(|c| classify(&c, &own));
                    }
                    if p.kind.is_none() {
                        continue;
                    }
                    if let Some(kb) = vm_hwm_kb(&pid.to_string()) {
                        p.kb = p.kb.max(kb);
                    }
                    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"));
                    if let Some(ticks) = stat.ok().as_deref().and_then(cpu_ticks) {
                        p.cpu.push((SystemTime::now(), ticks as f64 / tick));
                    }
                }
                std::thread::sleep(Duration::from_millis(50));
            }
            procs
        });
        Self { stop, handle }
    }

    /// Stops sampling and returns what was seen, by pid.
    pub(super) fn stop(self) -> BTreeMap<u32, ProcSamples> {
        self.stop.store(true, Ordering::Relaxed);
        self.handle.join().unwrap_or_default()
    }
}

/// Clock ticks per second of the CPU times in /proc/<pid>/stat.
fn clock_tick() -> f64 {
    // SAFETY: sysconf only reads a configuration value.
    let t = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if t > 0 {
        t as f64
    } else {
        100.0
    }
}

/// CPU time (user + system, every thread) of this process so far, µs
/// ([`runfiles::cpu_us`]); 0 if it cannot be read.
pub(super) fn self_cpu_us() -> u64 {
    runfiles::cpu_us().unwrap_or(0)
}

/// utime + stime (clock ticks, every thread of the process) in the text of
/// /proc/<pid>/stat.
fn cpu_ticks(stat: &str) -> Option<u64> {
    let rest = &stat[stat.rfind(')')? + 1..];
    let mut f = rest.split_whitespace().skip(11);
    let utime: u64 = f.next()?.parse().ok()?;
    let stime: u64 = f.next()?.parse().ok()?;
    Some(utime + stime)
}

/// Pids whose parent is `parent` (from /proc/<pid>/stat).
fn children_of(parent: u32) -> Vec<u32> {
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    dir.filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u32>().ok())
        .filter(|pid| {
            std::fs::read_to_string(format!("/proc/{pid}/stat"))
                .ok()
                .and_then(|s| parent_pid(&s))
                == Some(parent)
        })
        .collect()
}

/// The parent pid in the text of /proc/<pid>/stat (`pid (comm) state ppid …`; the command
/// name may hold spaces and parentheses, so the fields are read after the last `)`).
fn parent_pid(stat: &str) -> Option<u32> {
    let rest = &stat[stat.rfind(')')? + 1..];
    rest.split_whitespace().nth(1)?.parse().ok()
}

/// What a child runs, from its NUL-separated command line: an `agent` binary with its
/// `--id`, or something else; `None` while it is still a fork of this process (`own`, our
/// command line) or has no command line.
fn classify(cmdline: &[u8], own: &[u8]) -> Option<ChildKind> {
    if cmdline.is_empty() || cmdline == own {
        return None;
    }
    let args: Vec<&[u8]> = cmdline.split(|&b| b == 0).collect();
    let exe = Path::new(std::str::from_utf8(args.first()?).ok()?);
    if exe.file_name().is_none_or(|n| n != "agent") {
        return Some(ChildKind::Other);
    }
    let id = args
        .iter()
        .position(|a| *a == b"--id")
        .and_then(|i| std::str::from_utf8(args.get(i + 1)?).ok()?.parse().ok());
    Some(id.map_or(ChildKind::Other, ChildKind::Agent))
}

pub(super) use runfiles::vm_hwm_kb;

pub(super) fn kb_to_mb(kb: u64) -> f64 {
    kb as f64 * 1024.0 / 1e6
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn proc_fields_are_read_after_the_command_name() {
        assert_eq!(parent_pid("42 (a (b) c) S 7 42 42 0"), Some(7));
        assert_eq!(parent_pid("garbage"), None);
        let stat = "42 (my prog) S 1 42 42 0 -1 4194560 100 0 0 0 250 30 0 0 20 0 9";
        assert_eq!(cpu_ticks(stat), Some(280));
        assert_eq!(cpu_ticks("42 (x) S 1"), None);
        assert!(vm_hwm_kb("self").is_some_and(|kb| kb > 0));
        // Spinning shows up in this process's CPU time (to the microsecond, not in ticks).
        let before = self_cpu_us();
        let spin = std::time::Instant::now();
        while self_cpu_us() < before + 10_000 && spin.elapsed() < Duration::from_secs(10) {
            std::hint::black_box(spin.elapsed());
        }
        let used = self_cpu_us() - before;
        assert!(used >= 10_000, "spinning counted {used} µs of CPU");
    }

    #[test]
    fn children_are_classified_once_they_run_their_binary() {
        let own = b"/bin/launcher\0bench\0";
        assert_eq!(classify(own, own), None, "a fork that has not exec'd yet");
        assert_eq!(classify(b"", own), None);
        assert_eq!(
            classify(b"/x/agent\0--run\0r\0--id\x003\0", own),
            Some(ChildKind::Agent(3))
        );
        assert_eq!(
            classify(b"/x/env-server\0serve\0--id\x003\0", own),
            Some(ChildKind::Other)
        );
        assert_eq!(
            classify(b"/x/agent\0--id\0x\0", own),
            Some(ChildKind::Other)
        );
    }
}
