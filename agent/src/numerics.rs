//! Pinned numerics: the same seed gives the same floats on any x86-64 CPU with AVX2.
//!
//! libtorch and the MKL inside it pick their kernels by the CPU they find: MKL's GEMM and
//! LAPACK (the orthogonal initialisation's QR) have one code path per instruction set,
//! and libtorch's vectorised operators (reductions, `tanh`, the optimiser's square root)
//! another per vector width (AVX2's 8 floats, AVX-512's 16), each rounding differently.
//! An agent therefore pins them before libtorch starts ([`pin_or_reexec`], the first
//! thing the `agent` binary does): MKL's conditional numerical reproducibility on its
//! `COMPATIBLE` branch in strict mode, libtorch's and oneDNN's dispatch at AVX2, one
//! thread for OpenMP and MKL. MKL's `COMPATIBLE` is the one branch it runs on every
//! x86-64 CPU: its `AVX2` branch is refused on AMD processors (`mkl_cbwr_set` answers
//! "unsupported branch" and the environment variable silently becomes `AUTO`, the
//! machine's own choice), so it would pin Intel machines only. These are read by the libraries when they load or first run, so the
//! process sets them in its environment and replaces itself with a fresh copy of its own
//! binary (`exec`, same pid, same arguments), which then finds them set; an agent started
//! by hand on another host pins itself the same way.
//!
//! The code of our own that touches floats does not depend on the CPU either: the acting
//! copy's AVX2 build gives the bits of its portable build ([`crate::fastnet`]), and the
//! losses, the optimiser and the K-Means refit run in plain Rust with libm's double `exp`
//! and `ln` and IEEE square roots.
//!
//! `CLUSTERCOMM_NUMERICS=native` leaves the machine's choices (and any of these variables
//! set by hand) alone: the floats then depend on the CPU, and the update is a few percent
//! faster on CPUs with AVX-512 (docs/PERFORMANCE.md).

use std::collections::BTreeMap;
use std::ffi::{c_char, c_int, OsString};

use protocol::build::Numerics;

/// The variable that turns the pinning off (`native`) or on (`pinned`, the default).
pub const MODE_VAR: &str = "CLUSTERCOMM_NUMERICS";

/// What MKL must report of its branch in a pinned process ([`mkl_cbwr`]).
pub const MKL_PINNED: &str = "COMPATIBLE,STRICT";

/// The variable that forbids the AVX2 build of our own acting passes (`off`), for tests
/// and benchmarks: the results are the same bits, only slower.
pub const SIMD_VAR: &str = "CLUSTERCOMM_SIMD";

/// The environment of a pinned process: each variable and its value.
pub const PINS: [(&str, &str); 7] = [
    // MKL's conditional numerical reproducibility: the code path it runs on every x86-64
    // CPU, Intel's or AMD's, strict (the same bits whatever the memory alignment).
    ("MKL_CBWR", "COMPATIBLE,STRICT"),
    // libtorch's own kernels at AVX2 (it picks AVX-512 where the CPU has it).
    ("ATEN_CPU_CAPABILITY", "avx2"),
    // oneDNN's, under its current and its former name.
    ("ONEDNN_MAX_CPU_ISA", "AVX2"),
    ("DNNL_MAX_CPU_ISA", "AVX2"),
    // One thread: a parallel reduction's order would follow the number of cores.
    ("OMP_NUM_THREADS", "1"),
    ("MKL_NUM_THREADS", "1"),
    ("MKL_DYNAMIC", "FALSE"),
];

/// Whether this process is to pin its numerics (`CLUSTERCOMM_NUMERICS` is not `native`).
pub fn wanted() -> bool {
    !std::env::var(MODE_VAR).is_ok_and(|v| v.eq_ignore_ascii_case("native"))
}

/// Whether every pinning variable holds its pinned value in this process's environment.
pub fn in_place() -> bool {
    PINS.iter()
        .all(|(k, v)| std::env::var_os(k).is_some_and(|x| x == *v))
}

/// Whether our own passes may use their AVX2 build (`CLUSTERCOMM_SIMD` is not `off`), as
/// the environment said when this was first asked.
pub fn simd_allowed() -> bool {
    static ALLOWED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ALLOWED.get_or_init(|| !std::env::var(SIMD_VAR).is_ok_and(|v| v.eq_ignore_ascii_case("off")))
}

/// Pins the numerics of this process: where they are wanted and not yet in place, sets
/// [`PINS`] in the environment and replaces the process by a fresh start of its own binary
/// with the same arguments (it returns only if that fails, with the reason). Call it first
/// in `main`, before any thread or libtorch call.
pub fn pin_or_reexec() -> std::io::Result<()> {
    if !wanted() || in_place() {
        return Ok(());
    }
    use std::os::unix::process::CommandExt;
    let exe = std::env::current_exe()?;
    let args: Vec<OsString> = std::env::args_os().skip(1).collect();
    let mut cmd = std::process::Command::new(exe);
    cmd.args(args);
    // argv[0] as it was, so that the process looks the same to `ps` and to the launcher.
    if let Some(arg0) = std::env::args_os().next() {
        cmd.arg0(arg0);
    }
    for (k, v) in PINS {
        cmd.env(k, v);
    }
    Err(cmd.exec())
}

/// What this process's numerics are, for its records: the mode, the pinning variables as
/// it sees them, MKL's reproducibility branch and version as MKL reports them, the
/// libtorch version it was built against, whether our passes run their AVX2 build, and
/// the CPU.
pub fn describe(simd: bool) -> Numerics {
    let settings: BTreeMap<String, String> = PINS
        .iter()
        .filter_map(|(k, _)| std::env::var(k).ok().map(|v| (k.to_string(), v)))
        .collect();
    let mode = if !wanted() {
        "native"
    } else if in_place() {
        "pinned"
    } else {
        // The library used in a process that did not pin (tests, embedding).
        "unpinned"
    };
    Numerics {
        mode: mode.to_owned(),
        settings,
        mkl_cbwr: mkl_cbwr(),
        mkl_version: mkl_version(),
        libtorch_version: option_env!("CLUSTERCOMM_LIBTORCH_VERSION").map(str::to_owned),
        simd: Some(simd),
        cpu_model: protocol::build::cpu_model(),
    }
}

/// Logs how this process computes its floats, with a warning where pinning was wanted and
/// is not in force (MKL reports another branch, or the variables are not in place).
pub fn log_start() {
    let n = describe(simd_allowed());
    if n.mode == "pinned" && n.mkl_cbwr.as_deref().is_some_and(|b| b != MKL_PINNED) {
        tracing::warn!(
            mkl_cbwr = n.mkl_cbwr.as_deref().unwrap_or("?"),
            want = MKL_PINNED,
            "MKL did not take the pinned branch: this run's floats may differ on other CPUs"
        );
    } else if n.mode == "unpinned" {
        tracing::warn!("numerics not pinned: this run's floats may differ on other CPUs");
    }
    tracing::info!(
        mode = %n.mode,
        mkl_cbwr = n.mkl_cbwr.as_deref().unwrap_or("?"),
        cpu = n.cpu_model.as_deref().unwrap_or("?"),
        "numerics"
    );
}

/// A symbol of the libraries this process loaded (libtorch's MKL), if it has it.
fn symbol(name: &std::ffi::CStr) -> Option<*mut libc::c_void> {
    // SAFETY: dlsym with RTLD_DEFAULT only looks the name up in the loaded objects.
    let p = unsafe { libc::dlsym(libc::RTLD_DEFAULT, name.as_ptr()) };
    (!p.is_null()).then_some(p)
}

/// MKL's conditional-numerical-reproducibility setting as MKL itself reports it
/// (`mkl_cbwr_get(MKL_CBWR_ALL)`), e.g. `COMPATIBLE,STRICT`; it is what MKL made of
/// `MKL_CBWR`, which a branch the CPU does not support leaves at `AUTO`.
pub fn mkl_cbwr() -> Option<String> {
    let p = symbol(c"mkl_serv_cbwr_get").or_else(|| symbol(c"mkl_cbwr_get"))?;
    // SAFETY: MKL's `int mkl_cbwr_get(int)`, by its documented signature.
    let get: extern "C" fn(c_int) -> c_int = unsafe { std::mem::transmute(p) };
    let all = get(!0);
    let branch = match all & 0xffff {
        0 => "OFF",
        1 => "BRANCH_OFF",
        2 => "AUTO",
        3 => "COMPATIBLE",
        4 => "SSE2",
        6 => "SSSE3",
        7 => "SSE4_1",
        8 => "SSE4_2",
        9 => "AVX",
        10 => "AVX2",
        11 => "AVX512_MIC",
        12 => "AVX512",
        13 => "AVX512_MIC_E1",
        14 => "AVX512_E1",
        _ => return Some(format!("code {all}")),
    };
    Some(if all & 0x10000 != 0 {
        format!("{branch},STRICT")
    } else {
        branch.to_owned()
    })
}

/// MKL's version string (`MKL_Get_Version_String`).
fn mkl_version() -> Option<String> {
    let p = symbol(c"MKL_Get_Version_String")?;
    // SAFETY: MKL's `void MKL_Get_Version_String(char *buf, int len)`.
    let get: extern "C" fn(*mut c_char, c_int) = unsafe { std::mem::transmute(p) };
    let mut buf = [0u8; 256];
    get(buf.as_mut_ptr().cast(), buf.len() as c_int);
    let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    let s = String::from_utf8_lossy(&buf[..end]).trim().to_owned();
    (!s.is_empty()).then_some(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pins_name_each_variable_once() {
        let mut names: Vec<&str> = PINS.iter().map(|p| p.0).collect();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), PINS.len());
    }

    #[test]
    fn mkl_reports_its_version_and_branch() {
        // libtorch from PyPI carries MKL on x86-64; its service functions are exported.
        let _ = tch::Tensor::from_slice(&[1.0f32]).matmul(&tch::Tensor::from_slice(&[2.0f32]));
        if cfg!(target_arch = "x86_64") {
            let v = mkl_version().expect("MKL_Get_Version_String is exported");
            assert!(
                v.contains("Math Kernel Library") || v.contains("oneMKL"),
                "{v}"
            );
            assert!(mkl_cbwr().is_some());
        }
    }
}
