//! The run folder as a whole: paths inside it are stored relative to it, so that a
//! folder copied or moved elsewhere is read from where it now is and nowhere else; one
//! launcher at a time writes it ([`Lock`], [`claim`]).

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::os::fd::AsRawFd;
use std::path::{Component, Path, PathBuf};
use std::sync::Mutex;

use anyhow::{bail, Context, Result};

/// The lock file of a run folder: `flock`ed by the launcher that writes the folder and
/// holding its pid and command, for the message of the one refused.
pub const LOCK_FILE: &str = ".lock";

/// A run folder held by this process: an exclusive `flock` on its [`LOCK_FILE`], which
/// the kernel releases when the process exits, however it dies (children do not inherit
/// it: the descriptor is close-on-exec).
#[derive(Debug)]
pub struct Lock {
    _file: File,
}

/// Takes `folder`'s lock for `command` (e.g. `launcher up`), or says who holds it.
pub fn lock(folder: &Path, command: &str) -> Result<Lock> {
    let path = folder.join(LOCK_FILE);
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .with_context(|| format!("opening {}", path.display()))?;
    // SAFETY: flock(2) on a descriptor this function owns.
    if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
        let e = std::io::Error::last_os_error();
        if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
            let holder = std::fs::read_to_string(&path).unwrap_or_default();
            let holder = match holder.trim() {
                "" => "another launcher",
                h => h,
            };
            bail!(
                "{} is in use: {holder} writes it. Wait for it to end (or stop it), or give \
                 another folder",
                folder.display()
            );
        }
        return Err(e).with_context(|| format!("locking {}", path.display()));
    }
    file.set_len(0)
        .and_then(|()| write!(file, "`{command}` (pid {})", std::process::id()))
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(Lock { _file: file })
}

/// Keeps `lock` until this process exits: the folder of a command stays its own to the
/// end, through every path out of it.
pub fn hold_until_exit(lock: Lock) {
    static HELD: Mutex<Vec<Lock>> = Mutex::new(Vec::new());
    HELD.lock().unwrap_or_else(|e| e.into_inner()).push(lock);
}

/// Whether `folder` holds a run: a configuration, a summary, episodes or an agent's
/// folder (an experiment's cell folder holding only its `up.log` does not).
pub fn holds_run(folder: &Path) -> bool {
    ["config.json", "summary.json", "episodes.csv"]
        .iter()
        .any(|f| folder.join(f).exists())
        || std::fs::read_dir(folder)
            .into_iter()
            .flatten()
            .flatten()
            .any(|e| e.file_name().to_string_lossy().starts_with("agent-") && e.path().is_dir())
}

/// Makes `folder` this `launcher up`'s and locks it. A folder that already holds a run
/// is refused, unless `overwrite`: then that run is moved aside to
/// `<folder>.old-<time>` first (and the new path is printed). A folder another launcher
/// writes is refused either way.
pub fn claim(folder: &Path, overwrite: bool) -> Result<Lock> {
    if holds_run(folder) {
        let old = lock(folder, "launcher up --overwrite")?;
        let aside = aside_name(folder);
        if !overwrite {
            bail!(
                "{} already holds a run; give another --run-dir, or --overwrite to move that \
                 run aside to {} first",
                folder.display(),
                aside.display()
            );
        }
        std::fs::rename(folder, &aside)
            .with_context(|| format!("moving {} aside to {}", folder.display(), aside.display()))?;
        drop(old);
        eprintln!(
            "moved the run that was in {} to {}",
            folder.display(),
            aside.display()
        );
    }
    std::fs::create_dir_all(folder).with_context(|| format!("creating {}", folder.display()))?;
    lock(folder, "launcher up")
}

/// Takes the run in `folder` for `launcher up --resume` and locks it: the folder must
/// hold a run that has not finished (no `summary.json`). A folder another launcher writes
/// is refused.
pub fn claim_resume(folder: &Path) -> Result<Lock> {
    if !folder.join("config.json").is_file() {
        bail!(
            "{} holds no run to resume (no config.json); start one with `launcher up --run-dir {}`",
            folder.display(),
            folder.display()
        );
    }
    let lock = lock(folder, "launcher up --resume")?;
    if folder.join("summary.json").exists() {
        bail!(
            "the run in {} has finished (it has its summary.json): there is nothing to resume; \
             evaluate it with `launcher eval {}`, or train it again with `launcher up --run-dir \
             {} --overwrite`",
            folder.display(),
            folder.display(),
            folder.display()
        );
    }
    Ok(lock)
}

/// Removes what a writer killed in the middle of a write left in the run folder `run_dir`
/// and its agents' folders: checkpoint folders `.ckpt-*.tmp-<pid>` and files
/// `.<name>.tmp-<pid>`. Only for a folder no one writes (held with [`lock`]). Returns
/// what it removed.
pub fn clean_temporary(run_dir: &Path, agents: usize) -> Vec<PathBuf> {
    let mut removed = Vec::new();
    let agent = |k: usize| run_dir.join(format!("agent-{k}"));
    let folders = std::iter::once(run_dir.to_path_buf())
        .chain((0..agents).map(agent))
        .chain((0..agents).map(|k| agent(k).join(protocol::layout::CHECKPOINTS)));
    for dir in folders {
        for e in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
            let name = e.file_name();
            if !is_temporary(&name.to_string_lossy()) {
                continue;
            }
            let p = e.path();
            let gone = if p.is_dir() {
                std::fs::remove_dir_all(&p)
            } else {
                std::fs::remove_file(&p)
            };
            match gone {
                Ok(()) => removed.push(p),
                Err(err) => {
                    tracing::warn!(path = %p.display(), error = %err, "cannot remove a temporary file")
                }
            }
        }
    }
    removed
}

/// Whether `name` is a temporary name of an atomic write: `.<name>.tmp-<pid>`.
fn is_temporary(name: &str) -> bool {
    name.starts_with('.')
        && name
            .rsplit_once(".tmp-")
            .is_some_and(|(_, pid)| !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit()))
}

/// A free name beside `folder` for the run that was in it.
fn aside_name(folder: &Path) -> PathBuf {
    let name = folder
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "run".into());
    let base = format!("{name}.old-{}", crate::cli::chrono_like_now());
    let mut p = folder.with_file_name(&base);
    let mut n = 2;
    while p.exists() {
        p = folder.with_file_name(format!("{base}-{n}"));
        n += 1;
    }
    p
}

/// `path` relative to the folder `base` (`.` for `base` itself, `..` for its parent),
/// lexically, after making both absolute against the working directory; `path` as it is
/// where it cannot be made absolute.
pub fn relative(path: &Path, base: &Path) -> PathBuf {
    let (Ok(path), Ok(base)) = (std::path::absolute(path), std::path::absolute(base)) else {
        return path.to_path_buf();
    };
    let (path, base) = (normalize(&path), normalize(&base));
    let p: Vec<Component> = path.components().collect();
    let b: Vec<Component> = base.components().collect();
    let common = p.iter().zip(&b).take_while(|(x, y)| x == y).count();
    let mut out = PathBuf::new();
    for _ in common..b.len() {
        out.push("..");
    }
    for c in &p[common..] {
        out.push(c);
    }
    if out.as_os_str().is_empty() {
        out.push(".");
    }
    out
}

/// `path` (as stored in a file of the folder `base`) where it is now: a relative path
/// joined to `base`, without `.` and `x/..` steps; an absolute one as it is.
pub fn resolve(path: &Path, base: &Path) -> PathBuf {
    if path.is_absolute() {
        return path.to_path_buf();
    }
    normalize(&base.join(path))
}

/// `path` without `.` components and with each `name/..` pair removed, lexically (a
/// leading `..` of a relative path is kept).
fn normalize(path: &Path) -> PathBuf {
    let mut out: Vec<Component> = Vec::new();
    for c in path.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir => match out.last() {
                Some(Component::Normal(_)) => {
                    out.pop();
                }
                Some(Component::RootDir | Component::Prefix(_)) => {}
                _ => out.push(c),
            },
            c => out.push(c),
        }
    }
    if out.is_empty() {
        return PathBuf::from(".");
    }
    out.iter().collect()
}

/// A flag value that is a path under `base` (`--flag=PATH` or a bare `PATH`), rewritten
/// relative to `base`; any other argument as it is.
pub fn relative_arg(arg: &str, base: &Path) -> String {
    let (flag, value) = match arg.split_once('=') {
        Some((f, v)) if f.starts_with('-') => (Some(f), v),
        _ => (None, arg),
    };
    let under = |v: &str| -> Option<PathBuf> {
        if v.is_empty() || v.starts_with('-') {
            return None;
        }
        let abs = normalize(&std::path::absolute(v).ok()?);
        let b = normalize(&std::path::absolute(base).ok()?);
        abs.starts_with(&b).then(|| relative(&abs, &b))
    };
    match (flag, under(value)) {
        (Some(f), Some(p)) => format!("{f}={}", p.display()),
        (None, Some(p)) => p.display().to_string(),
        _ => arg.to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_are_stored_relative_to_the_folder_and_found_where_it_now_is() {
        let p = |s: &str| PathBuf::from(s);
        assert_eq!(relative(&p("/a/run"), &p("/a/run")), p("."));
        assert_eq!(relative(&p("/a/run"), &p("/a/run/eval-1")), p(".."));
        assert_eq!(relative(&p("/a/run/eval-1"), &p("/a/run")), p("eval-1"));
        assert_eq!(relative(&p("/a/run/./x/../y"), &p("/a/run/")), p("y"));
        assert_eq!(relative(&p("/b/c"), &p("/a/run")), p("../../b/c"));
        assert_eq!(resolve(&p("."), &p("/moved/run")), p("/moved/run"));
        assert_eq!(resolve(&p(".."), &p("/moved/run/eval-1")), p("/moved/run"));
        assert_eq!(resolve(&p("eval-1"), &p("copy")), p("copy/eval-1"));
        assert_eq!(resolve(&p("/abs"), &p("copy")), p("/abs"));
        assert_eq!(resolve(&p(".."), &p("run")), p("."));
        assert_eq!(resolve(&p("../.."), &p("run")), p(".."));
    }

    #[test]
    fn a_locked_folder_is_refused_with_its_holder_and_freed_on_drop() {
        let dir = tempfile::tempdir().unwrap();
        let held = lock(dir.path(), "launcher up").unwrap();
        // flock locks belong to the open file, so a second open in this process is
        // refused as another process would be.
        let msg = lock(dir.path(), "launcher eval").unwrap_err().to_string();
        assert!(msg.contains("is in use"), "{msg}");
        assert!(
            msg.contains(&format!("`launcher up` (pid {})", std::process::id())),
            "{msg}"
        );
        drop(held);
        lock(dir.path(), "launcher eval").expect("free again");
    }

    #[test]
    fn a_folder_holding_a_run_is_refused_or_moved_aside() {
        let root = tempfile::tempdir().unwrap();
        let run = root.path().join("run");
        // New, or holding only an experiment's up.log: taken.
        drop(claim(&run, false).unwrap());
        std::fs::write(run.join("up.log"), "x").unwrap();
        drop(claim(&run, false).unwrap());
        std::fs::write(run.join("config.json"), "{}").unwrap();
        let msg = claim(&run, false).unwrap_err().to_string();
        assert!(
            msg.contains("already holds a run") && msg.contains("--overwrite"),
            "{msg}"
        );
        assert!(run.join("config.json").exists(), "a refusal moves nothing");
        let _held = claim(&run, true).unwrap();
        assert!(!run.join("config.json").exists(), "the new folder is empty");
        let aside: Vec<_> = std::fs::read_dir(root.path())
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with("run.old-"))
            .collect();
        assert_eq!(aside.len(), 1, "{aside:?}");
        assert!(root.path().join(&aside[0]).join("config.json").exists());
        // A folder in use is refused even with --overwrite.
        std::fs::write(run.join("config.json"), "{}").unwrap();
        let msg = claim(&run, true).unwrap_err().to_string();
        assert!(msg.contains("is in use"), "{msg}");
    }

    #[test]
    fn temporary_files_of_a_killed_writer_are_removed_and_nothing_else() {
        let run = tempfile::tempdir().unwrap();
        let ckpts = run.path().join("agent-1/checkpoints");
        std::fs::create_dir_all(ckpts.join(".ckpt-00000004.tmp-123")).unwrap();
        std::fs::create_dir_all(ckpts.join("ckpt-00000003")).unwrap();
        for f in [".LATEST.tmp-9", "LATEST"] {
            std::fs::write(ckpts.join(f), "x").unwrap();
        }
        for f in [".counters.json.tmp-77", ".lock", ".x.tmp-", "metrics.csv"] {
            std::fs::write(run.path().join(f), "x").unwrap();
        }
        let mut removed: Vec<String> = clean_temporary(run.path(), 2)
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        removed.sort();
        assert_eq!(
            removed,
            [
                ".LATEST.tmp-9",
                ".ckpt-00000004.tmp-123",
                ".counters.json.tmp-77"
            ]
        );
        for kept in [
            "agent-1/checkpoints/ckpt-00000003",
            "agent-1/checkpoints/LATEST",
            ".lock",
            ".x.tmp-",
            "metrics.csv",
        ] {
            assert!(run.path().join(kept).exists(), "{kept}");
        }
    }

    #[test]
    fn only_arguments_naming_a_path_under_the_folder_are_rewritten() {
        let base = Path::new("/r/run/eval-1");
        assert_eq!(
            relative_arg("--record-messages=/r/run/eval-1", base),
            "--record-messages=."
        );
        assert_eq!(
            relative_arg("--record-frames=/r/run/eval-1/frames.jsonl", base),
            "--record-frames=frames.jsonl"
        );
        assert_eq!(relative_arg("/r/run/eval-1/x", base), "x");
        for same in [
            "--k=8",
            "--zenoh-config=/etc/z.json5",
            "--learning-rate=1e-3",
            "-v",
        ] {
            assert_eq!(relative_arg(same, base), same);
        }
    }
}
