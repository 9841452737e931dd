//! What the real-process tests of this package share: the binaries under test, unique temp
//! folders and loop names (tests of several binaries run at the same time on one machine), and
//! the JSON reports.
#![allow(dead_code)] // each test binary uses its own subset

use shared_types::clock::mono_ns;
use std::path::{Path, PathBuf};

/// The `madrpc` binary under test.
pub fn madrpc_exe() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_madrpc"))
}

/// The `plant-process` binary beside it (`cargo test --workspace` builds it).
pub fn plant_exe() -> PathBuf {
    let p = madrpc_exe().with_file_name("plant-process");
    assert!(p.is_file(), "{} is missing: build it with `cargo build -p plant-process` (`cargo test --workspace` does)", p.display());
    p
}

/// A fresh temp folder `madrpc-<prefix>-<tag>-<pid>-<time>`.
pub fn tmpdir(prefix: &str, tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("madrpc-{prefix}-{tag}-{}-{}", std::process::id(), mono_ns()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A loop name no other test uses at the same time.
pub fn loop_name(prefix: &str, tag: &str) -> String {
    format!("{prefix}-{tag}-{}-{}", std::process::id(), mono_ns() % 1_000_000_000)
}

/// A JSON report, or a panic naming the file.
pub fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

/// `madrpc bench ARGS --out DIR/out --json DIR/NAME`, which must succeed; its JSON records.
pub fn bench_records(args: &[&str], dir: &Path, name: &str) -> Vec<serde_json::Value> {
    let o = std::process::Command::new(madrpc_exe())
        .arg("bench")
        .args(args)
        .arg("--out")
        .arg(dir.join("out"))
        .arg("--json")
        .arg(dir.join(name))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    json(&dir.join(name)).as_array().expect("the records are an array").clone()
}

/// `madrpc run ARGS --out OUT` as a child with piped stdout/stderr (the real-process tests read
/// its report and its messages).
pub fn spawn_run(args: &[&str], out: &Path) -> std::process::Child {
    std::process::Command::new(madrpc_exe())
        .arg("run")
        .args(args)
        .arg("--out")
        .arg(out)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap()
}
