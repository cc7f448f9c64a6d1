//! Checkpoints that survive SIGKILL at any moment.
//!
//! Each checkpoint is a folder `ckpt-<update>` holding `tensors.safetensors` (parameters,
//! Adam moments, the churn probe set) and `state.json` (counters, RNG, codebook, the
//! configuration it was trained with). It is written under a temporary name, fsynced and
//! renamed; then the one-line file `LATEST` is replaced the same way. A reader follows
//! `LATEST`, and falls back to the newest complete folder if `LATEST` is missing or
//! points at something unreadable. The two newest checkpoints are kept.

use std::fs;
use std::path::{Path, PathBuf};

use protocol::layout::{checkpoints, CHECKPOINT_PREFIX, LATEST, STATE, TENSORS};
use serde::{Deserialize, Serialize};
use tch::Tensor;

use crate::config::Resolved;
use crate::learner::{LearnerSpec, LearnerState};
use crate::{Error, Result};

/// The JSON half of a checkpoint.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CheckpointState {
    /// Format version of this file.
    pub version: u32,
    /// The learner's counters, RNG and codebook.
    pub learner: LearnerState,
    /// The configuration it was trained with.
    pub config: Resolved,
    /// The learner spec.
    pub spec: LearnerSpec,
}

use runfiles::{fsync_dir, write_synced as write_file};

/// Writes a checkpoint into `dir` atomically and returns its folder. An error names the
/// file or folder that failed; the temporary folder of a failed write is removed (one
/// left by a writer that was killed goes at the next save, or when the launcher starts
/// the run again).
pub fn save(
    dir: &Path,
    update: u64,
    tensors: &[(String, Tensor)],
    state: &CheckpointState,
) -> Result<PathBuf> {
    fs::create_dir_all(dir).map_err(|e| Error::at(dir, e))?;
    let name = format!("{CHECKPOINT_PREFIX}{update:08}");
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    if let Err(e) = write_folder(&tmp, tensors, state) {
        let _ = fs::remove_dir_all(&tmp);
        return Err(e);
    }
    let dst = dir.join(&name);
    if dst.exists() {
        fs::remove_dir_all(&dst).map_err(|e| Error::at(&dst, e))?;
    }
    if let Err(e) = fs::rename(&tmp, &dst) {
        let _ = fs::remove_dir_all(&tmp);
        return Err(Error::at(&dst, e));
    }
    fsync_dir(dir);
    let latest = dir.join(LATEST);
    runfiles::write_atomic(&latest, name.as_bytes()).map_err(|e| Error::at(&latest, e))?;
    prune(dir, 2);
    Ok(dst)
}

/// The two files of a checkpoint in the new folder `tmp`, synced.
fn write_folder(tmp: &Path, tensors: &[(String, Tensor)], state: &CheckpointState) -> Result<()> {
    if tmp.exists() {
        fs::remove_dir_all(tmp).map_err(|e| Error::at(tmp, e))?;
    }
    fs::create_dir_all(tmp).map_err(|e| Error::at(tmp, e))?;
    let t = tmp.join(TENSORS);
    Tensor::write_safetensors(tensors, &t)
        .map_err(|e| Error::Checkpoint(format!("writing {}: {e}", t.display())))?;
    fs::File::open(&t)
        .and_then(|f| f.sync_all())
        .map_err(|e| Error::at(&t, e))?;
    let s = tmp.join(STATE);
    write_file(&s, &serde_json::to_vec_pretty(state)?).map_err(|e| Error::at(&s, e))?;
    fsync_dir(tmp);
    Ok(())
}

fn prune(dir: &Path, keep: usize) {
    let all = checkpoints(dir);
    let latest = fs::read_to_string(dir.join(LATEST)).unwrap_or_default();
    for p in all.iter().rev().skip(keep) {
        if p.file_name().and_then(|n| n.to_str()) != Some(latest.trim()) {
            let _ = fs::remove_dir_all(p);
        }
    }
    // Temporary folders of a writer that was killed.
    for e in fs::read_dir(dir).into_iter().flatten().flatten() {
        let n = e.file_name();
        let n = n.to_string_lossy();
        if n.starts_with(&format!(".{CHECKPOINT_PREFIX}"))
            && !n.ends_with(&format!("-{}", std::process::id()))
        {
            let _ = fs::remove_dir_all(e.path());
        }
    }
}

fn read_one(path: &Path) -> Result<(Vec<(String, Tensor)>, CheckpointState)> {
    let s = path.join(STATE);
    let bytes = fs::read(&s).map_err(|e| Error::at(&s, e))?;
    let state: CheckpointState = serde_json::from_slice(&bytes)
        .map_err(|e| Error::Checkpoint(format!("{}: {e}", s.display())))?;
    let t = path.join(TENSORS);
    let tensors = Tensor::read_safetensors(&t)
        .map_err(|e| Error::Checkpoint(format!("{}: {e}", t.display())))?;
    Ok((tensors, state))
}

/// A loaded checkpoint: its folder, its tensors and its state.
pub type Loaded = (PathBuf, Vec<(String, Tensor)>, CheckpointState);

/// Loads the checkpoint an agent started with `--resume` goes on from. Where the run
/// trains (`trains`), none is a fresh start, `Ok(None)` (an agent restarted before its
/// first checkpoint); a run that only evaluates has nothing to evaluate without one:
/// [`Error::NoCheckpoint`].
pub fn load_to_resume(dir: &Path, trains: bool) -> Result<Option<Loaded>> {
    match load(dir)? {
        None if !trains => Err(Error::NoCheckpoint(dir.to_owned())),
        loaded => Ok(loaded),
    }
}

/// Loads exactly the checkpoint `name` (a `ckpt-<update>` folder) of `dir`: an error
/// that names the file when it cannot be read, never an older one instead.
pub fn load_exact(dir: &Path, name: &str) -> Result<Loaded> {
    if !name.starts_with(CHECKPOINT_PREFIX) || name.contains(['/', '\\']) {
        return Err(Error::Checkpoint(format!(
            "--checkpoint {name}: expected the name of a checkpoint folder in {} ({CHECKPOINT_PREFIX}<update>)",
            dir.display()
        )));
    }
    let path = dir.join(name);
    let (tensors, state) = read_one(&path)?;
    Ok((path, tensors, state))
}

/// Loads the newest readable checkpoint in `dir`; `Ok(None)` when there is none.
pub fn load(dir: &Path) -> Result<Option<Loaded>> {
    let mut candidates = Vec::new();
    if let Ok(name) = fs::read_to_string(dir.join(LATEST)) {
        candidates.push(dir.join(name.trim()));
    }
    candidates.extend(checkpoints(dir).into_iter().rev());
    let mut last_err = None;
    for c in candidates {
        match read_one(&c) {
            Ok((t, s)) => return Ok(Some((c, t, s))),
            Err(e) => {
                tracing::warn!(path = %c.display(), error = %e, "unreadable checkpoint, trying an older one");
                last_err = Some(e);
            }
        }
    }
    match last_err {
        Some(e) => Err(Error::Checkpoint(format!(
            "no readable checkpoint in {}: {e}",
            dir.display()
        ))),
        None => Ok(None),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_evaluation_without_a_checkpoint_is_an_error_and_training_starts_fresh() {
        let dir = tempfile::tempdir().unwrap();
        let ckpt = dir.path().join("checkpoints");
        assert!(load_to_resume(&ckpt, true).unwrap().is_none());
        let err = load_to_resume(&ckpt, false).unwrap_err();
        assert!(matches!(err, Error::NoCheckpoint(_)), "{err}");
        let msg = err.to_string();
        assert!(msg.contains(&ckpt.display().to_string()), "{msg}");
        assert!(msg.contains("train"), "{msg}");
    }

    #[test]
    fn an_unreadable_checkpoint_is_named_by_its_file() {
        let dir = tempfile::tempdir().unwrap();
        let ckpt = dir.path().join("ckpt-00000003");
        fs::create_dir_all(&ckpt).unwrap();
        fs::write(ckpt.join(STATE), b"garbage").unwrap();
        fs::write(ckpt.join(TENSORS), b"garbage").unwrap();
        let msg = load(dir.path()).unwrap_err().to_string();
        assert!(
            msg.contains(&ckpt.join(STATE).display().to_string()),
            "{msg}"
        );
        // Named exactly, it is an error of its own, with the file; so is a path.
        let msg = load_exact(dir.path(), "ckpt-00000003")
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains(&ckpt.join(STATE).display().to_string()),
            "{msg}"
        );
        let msg = load_exact(dir.path(), "../x").unwrap_err().to_string();
        assert!(msg.contains("--checkpoint"), "{msg}");
    }
}
