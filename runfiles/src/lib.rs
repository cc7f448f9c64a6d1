//! The files of a run folder, written so that nothing is lost when a process dies.
//!
//! Every process of a run (env server, agents, launcher) writes its reports and tables
//! through [`write_atomic`] / [`write_json_atomic`]: the bytes go to a temporary file in
//! the same folder, which is flushed to disk (`fsync`) before it is renamed over the
//! target, and the folder is flushed after the rename. A process killed at any moment
//! leaves the old file or the new one, never a torn one, and a machine that loses power
//! after the call returned keeps the new one. [`peak_rss_kb`] and [`vm_hwm_kb`] read the
//! peak resident memory the reports carry. [`metrics`] writes and reads the agents'
//! `metrics.csv`; [`report`] holds the env server's `env-stats.json` and
//! [`counters`] each agent's `counters.json`; [`tensorboard`] writes the event files
//! TensorBoard reads.

// A library logs through `tracing`; printing is for the binaries, and a stray debug print
// fails clippy.
#![cfg_attr(not(test), deny(clippy::print_stdout, clippy::print_stderr))]

pub mod counters;
pub mod metrics;
pub mod report;
pub mod tensorboard;

use std::fs;
use std::io::{self, Write};
use std::path::{Path, PathBuf};

use serde::Serialize;

/// The temporary file [`write_atomic`] writes before the rename: `.<name>.tmp-<pid>` in
/// the same folder (a rename within one file system is atomic; the pid keeps two
/// processes writing one file apart).
fn tmp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

/// Flushes a folder's entries (a rename in it) to disk; errors are ignored, as some file
/// systems cannot open a folder for that.
pub fn fsync_dir(dir: &Path) {
    if let Ok(f) = fs::File::open(dir) {
        let _ = f.sync_all();
    }
}

/// Writes `bytes` to `path` and flushes them to disk (no rename: for files inside a
/// folder that is itself renamed into place).
pub fn write_synced(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let mut f = fs::File::create(path)?;
    f.write_all(bytes)?;
    f.sync_all()
}

/// Replaces `path` with `bytes` atomically and durably (temporary file, fsync, rename,
/// fsync of the folder). On an error the temporary file is removed and `path` is as it
/// was.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let tmp = tmp_path(path);
    let res = write_synced(&tmp, bytes).and_then(|()| fs::rename(&tmp, path));
    if res.is_err() {
        let _ = fs::remove_file(&tmp);
        return res;
    }
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        fsync_dir(dir);
    }
    Ok(())
}

/// [`write_atomic`] of `value` as pretty JSON with a final newline.
pub fn write_json_atomic<T: Serialize + ?Sized>(path: &Path, value: &T) -> io::Result<()> {
    let mut text = serde_json::to_vec_pretty(value).map_err(io::Error::other)?;
    text.push(b'\n');
    write_atomic(path, &text)
}

/// A `kB` field of a `/proc/<pid>/status` text (`VmHWM:`, `VmRSS:`), KiB.
pub fn status_kb(status: &str, field: &str) -> Option<u64> {
    status
        .lines()
        .find_map(|l| l.strip_prefix(field))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

/// Peak resident memory (`VmHWM`) of process `pid` (`"self"` for this one), KiB; `None`
/// where the kernel does not say (not Linux, or the process is gone).
pub fn vm_hwm_kb(pid: &str) -> Option<u64> {
    let s = fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status_kb(&s, "VmHWM:")
}

/// Peak resident memory of this process, KiB ([`vm_hwm_kb`] of `self`).
pub fn peak_rss_kb() -> Option<u64> {
    vm_hwm_kb("self")
}

/// CPU time this process has used so far (user + system, every thread), µs, from
/// `getrusage`: exact to the microsecond, where /proc/<pid>/stat counts clock ticks;
/// `None` if the call fails.
pub fn cpu_us() -> Option<u64> {
    // SAFETY: an all-zero rusage is a valid value for the call to overwrite.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: `u` is a valid rusage for the call to write into.
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) } != 0 {
        return None;
    }
    let us = |t: libc::timeval| t.tv_sec as u64 * 1_000_000 + t.tv_usec as u64;
    Some(us(u.ru_utime) + us(u.ru_stime))
}

/// [`cpu_us`] in seconds.
pub fn cpu_seconds() -> Option<f64> {
    cpu_us().map(|us| us as f64 * 1e-6)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_atomic_write_replaces_the_file_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.json");
        write_atomic(&p, b"old").unwrap();
        write_json_atomic(&p, &serde_json::json!({"k": 1})).unwrap();
        assert_eq!(fs::read_to_string(&p).unwrap(), "{\n  \"k\": 1\n}\n");
        let names: Vec<String> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, ["a.json"]);
    }

    #[test]
    fn a_failed_write_keeps_the_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x");
        write_atomic(&p, b"old").unwrap();
        // A folder in the way of the rename: the write fails, the old bytes stay.
        let blocked = dir.path().join("sub");
        fs::create_dir(&blocked).unwrap();
        fs::write(blocked.join("inside"), b"").unwrap();
        assert!(write_atomic(&blocked, b"new").is_err());
        assert_eq!(fs::read(&p).unwrap(), b"old");
        assert!(!tmp_path(&blocked).exists());
    }

    #[test]
    fn status_fields_parse() {
        let status = "Name:\tagent\nVmPeak:\t 1000 kB\nVmHWM:\t  151932 kB\n";
        assert_eq!(status_kb(status, "VmHWM:"), Some(151_932));
        assert_eq!(status_kb(status, "VmRSS:"), None);
        assert!(peak_rss_kb().is_some_and(|kb| kb > 0));
        // Some CPU time is spent between two readings that burn a little.
        let before = cpu_seconds().expect("getrusage");
        let mut x = 0u64;
        while cpu_seconds().is_some_and(|t| t < before + 0.01) {
            x = x.wrapping_add(std::hint::black_box(1));
        }
        assert!(x > 0 && cpu_seconds().is_some_and(|t| t >= before + 0.01));
    }
}
