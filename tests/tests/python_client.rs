//! The Python client's wire codec (`python/clustercomm/wire.py`) against the Rust
//! encoder: `python/tests/test_wire.py` decodes every payload of `tests/golden/wire.json`
//! (the bytes `golden.rs` checks the Rust encoder against) to the contents the Rust test
//! built, and encodes them back byte for byte. Needs only a `python3` (no packages).

use std::path::Path;
use std::process::Command;

#[test]
fn the_python_codec_speaks_the_rust_wire_format_byte_for_byte() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let python = std::env::var("CLUSTERCOMM_PYTHON").unwrap_or_else(|_| "python3".into());
    let out = Command::new(&python)
        .arg(root.join("python/tests/test_wire.py"))
        .arg("-v")
        .output()
        .unwrap_or_else(|e| panic!("running {python}: {e} (set CLUSTERCOMM_PYTHON)"));
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "python/tests/test_wire.py failed:\n{log}"
    );
    // The byte-for-byte test ran (unittest -v names every test) and everything passed.
    assert!(
        log.contains("test_rust_bytes_decode_to_the_contents_and_encode_back_byte_for_byte")
            && log.trim_end().ends_with("OK"),
        "{log}"
    );
}
