//! Where an agent keeps its checkpoints in its run folder: the agent writes and reads
//! them (`agent::checkpoint`), and the launcher checks that a run it is asked to evaluate
//! has one for every agent before it starts anything, without linking the agent (and so
//! libtorch).
//!
//! `<agent folder>/checkpoints/ckpt-<update>/` holds [`TENSORS`] and [`STATE`];
//! [`LATEST`] names the newest one. A folder without both files is not a checkpoint
//! (a writer was killed before its rename).

use std::path::{Path, PathBuf};

/// The checkpoint folder inside an agent's run folder.
pub const CHECKPOINTS: &str = "checkpoints";
/// The start of every checkpoint's folder name (`ckpt-<update>`).
pub const CHECKPOINT_PREFIX: &str = "ckpt-";
/// The tensors of a checkpoint (parameters, Adam moments, the churn probe set).
pub const TENSORS: &str = "tensors.safetensors";
/// The JSON half of a checkpoint (counters, RNG, codebook, configuration).
pub const STATE: &str = "state.json";
/// The one-line file naming the newest checkpoint.
pub const LATEST: &str = "LATEST";

/// The complete checkpoints in `dir` (an agent's `checkpoints` folder), oldest first;
/// empty when `dir` does not exist.
pub fn checkpoints(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(CHECKPOINT_PREFIX))
                && p.join(TENSORS).is_file()
                && p.join(STATE).is_file()
        })
        .collect();
    v.sort();
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_folders_with_both_files_are_checkpoints() {
        let base = std::env::temp_dir().join(format!("cc-layout-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&base);
        assert!(checkpoints(&base).is_empty(), "a missing folder has none");
        let make = |name: &str, files: &[&str]| {
            let d = base.join(name);
            std::fs::create_dir_all(&d).unwrap();
            for f in files {
                std::fs::write(d.join(f), b"x").unwrap();
            }
        };
        make("ckpt-00000002", &[TENSORS, STATE]);
        make("ckpt-00000001", &[TENSORS, STATE]);
        make("ckpt-00000003", &[TENSORS]);
        make(".ckpt-00000004.tmp-1", &[TENSORS, STATE]);
        make("other", &[TENSORS, STATE]);
        let names: Vec<String> = checkpoints(&base)
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, ["ckpt-00000001", "ckpt-00000002"]);
        std::fs::remove_dir_all(&base).unwrap();
    }
}
