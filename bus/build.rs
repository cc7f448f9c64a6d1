//! Bakes the git state of the tree into the bus crate, and so into every binary (they
//! all link it): `CC_BUILD_COMMIT` is `git rev-parse HEAD` or `unknown` (no git, not a
//! repository), `CC_BUILD_DIRTY` is `true` when `git status` lists uncommitted changes to
//! tracked files, `false` when it lists none, `unknown` without a commit.
//!
//! The script runs again when HEAD, the index, the current branch or any tracked file
//! changes. The git files are found with `git rev-parse --git-dir` / `--git-path`: in a
//! worktree `.git` is a file, and the branch refs live in the common git folder.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The trimmed standard output of a git command run in `dir`, `None` if git is missing
/// or the command fails.
fn git(dir: &Path, args: &[&str]) -> Option<String> {
    let out = Command::new("git")
        .arg("-C")
        .arg(dir)
        .arg("--no-optional-locks")
        .args(args)
        .output()
        .ok()?;
    if !out.status.success() {
        return None;
    }
    String::from_utf8(out.stdout)
        .ok()
        .map(|s| s.trim_end().to_owned())
}

fn watch(path: &Path) {
    // A path that does not exist would make cargo run the script at every build.
    if path.exists() {
        println!("cargo:rerun-if-changed={}", path.display());
    }
}

/// Watches the git files that change with a commit, a checkout or `git add`.
fn watch_git(here: &Path) {
    if let Some(dir) = git(here, &["rev-parse", "--absolute-git-dir"]) {
        let dir = PathBuf::from(dir);
        for f in ["HEAD", "index", "logs/HEAD"] {
            watch(&dir.join(f));
        }
    }
    let mut refs = vec!["packed-refs".to_owned()];
    if let Some(branch) = git(here, &["symbolic-ref", "-q", "HEAD"]) {
        refs.push(branch);
    }
    for r in refs {
        if let Some(p) = git(
            here,
            &["rev-parse", "--path-format=absolute", "--git-path", &r],
        ) {
            watch(Path::new(&p));
        }
    }
}

/// Watches every tracked file of the repository, so that an edit anywhere refreshes the
/// dirty flag. Paths are relative to this package where possible, so that a build from
/// another checkout of the same layout looks at its own files.
fn watch_tracked(here: &Path) {
    let Some(top) = git(here, &["rev-parse", "--show-toplevel"]) else {
        return;
    };
    let top = PathBuf::from(top);
    let Some(list) = git(&top, &["ls-files", "-z"]) else {
        return;
    };
    let up = here
        .strip_prefix(&top)
        .ok()
        .map(|rel| "../".repeat(rel.components().count()));
    for f in list.split('\0').filter(|f| !f.is_empty()) {
        let abs = top.join(f);
        if !abs.is_file() {
            continue;
        }
        match &up {
            Some(up) => println!("cargo:rerun-if-changed={up}{f}"),
            None => println!("cargo:rerun-if-changed={}", abs.display()),
        }
    }
}

fn main() {
    let here = PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_else(|| ".".into()));
    println!("cargo:rerun-if-changed=build.rs");
    let commit = git(&here, &["rev-parse", "--verify", "HEAD"])
        .filter(|c| c.len() == 40 && c.bytes().all(|b| b.is_ascii_hexdigit()));
    let dirty = match &commit {
        None => "unknown",
        Some(_) => match git(&here, &["status", "--porcelain", "--untracked-files=no"]) {
            None => "unknown",
            Some(s) if s.is_empty() => "false",
            Some(_) => "true",
        },
    };
    if commit.is_some() {
        watch_git(&here);
        watch_tracked(&here);
    }
    println!(
        "cargo:rustc-env=CC_BUILD_COMMIT={}",
        commit.as_deref().unwrap_or("unknown")
    );
    println!("cargo:rustc-env=CC_BUILD_DIRTY={dirty}");
}
