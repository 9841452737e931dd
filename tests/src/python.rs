//! The Python example plant (`plant-process/python/madrpc_plant.py`, iceoryx2 from PyPI) for the
//! tests that drive it: its virtual environment, made once per test binary.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// `plant-process/python`.
pub fn python_dir() -> PathBuf {
    repo_root().join("plant-process/python")
}

/// The venv's interpreter, created by `setup_venv.sh` once per test binary (default
/// `<repo>/.venv-plant`, or `$MADRPC_PLANT_VENV`); `None` (skip, with a message) when
/// `python3 -m venv` is not available on this machine — never under CI, which provides it.
pub fn venv_python() -> Option<PathBuf> {
    static PY: OnceLock<Option<PathBuf>> = OnceLock::new();
    PY.get_or_init(|| {
        // `venv` with `ensurepip` (Debian splits the latter into python3-venv)
        let venv_ok = Command::new("python3").args(["-c", "import venv, ensurepip"]).stdout(Stdio::null()).stderr(Stdio::null()).status();
        if !matches!(venv_ok, Ok(s) if s.success()) {
            assert!(std::env::var_os("CI").is_none(), "CI must provide python3 with venv for the Python plant tests");
            eprintln!("SKIPPED: `python3 -m venv` is unavailable on this machine; the Python plant tests need Python >= 3.11 with venv");
            return None;
        }
        let out =
            Command::new("bash").arg(python_dir().join("setup_venv.sh")).stderr(Stdio::inherit()).output().expect("run setup_venv.sh");
        assert!(out.status.success(), "setup_venv.sh failed ({}); stdout:\n{}", out.status, String::from_utf8_lossy(&out.stdout));
        let stdout = String::from_utf8(out.stdout).unwrap();
        let py = PathBuf::from(stdout.lines().last().expect("setup_venv.sh prints the interpreter").trim());
        assert!(py.exists(), "{} does not exist", py.display());
        Some(py)
    })
    .clone()
}
