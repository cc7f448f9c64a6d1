//! Embeds an rpath to the libtorch `lib` folder so that the agent binaries and tests run
//! without `LD_LIBRARY_PATH`. The folder comes from torch-sys (`DEP_TCH_LIBTORCH_LIB`).
//! `--disable-new-dtags` writes DT_RPATH, which also serves the libraries' own
//! dependencies (libtorch_cpu needs libcudart), unlike DT_RUNPATH.
//!
//! With a CUDA libtorch (`CLUSTERCOMM_TORCH=cuda`), `libtorch_cuda` is linked with
//! `--no-as-needed`: nothing in the binary names its symbols, so the linker would drop it
//! and libtorch would then see no GPU (`--device cuda` would say so), the well-known tch
//! pitfall. The CPU build links as before.

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,--disable-new-dtags");
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
        if let Some(v) = libtorch_version(std::path::Path::new(&lib)) {
            println!("cargo:rustc-env=CLUSTERCOMM_LIBTORCH_VERSION={v}");
        }
        if std::path::Path::new(&lib).join("libtorch_cuda.so").exists() {
            println!("cargo:rustc-link-arg=-Wl,--no-as-needed,-ltorch_cuda,--as-needed");
        }
    }
}

/// The libtorch version beside its `lib` folder: the `build-version` file of the CPU view
/// `scripts/env.sh` makes, or the `version.py` of a PyPI torch.
fn libtorch_version(lib: &std::path::Path) -> Option<String> {
    let root = lib.parent()?;
    if let Ok(v) = std::fs::read_to_string(root.join("build-version")) {
        return Some(v.trim().to_owned());
    }
    let py = std::fs::read_to_string(root.join("version.py")).ok()?;
    py.lines()
        .find_map(|l| l.strip_prefix("__version__ = "))
        .map(|v| v.trim().trim_matches(['\'', '"']).to_owned())
}
