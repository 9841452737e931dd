//! Bring your own plant: `madrpc run --external-plant` against the example plant written in
//! Python (`plant-process/python/madrpc_plant.py`, iceoryx2 from PyPI, ctypes structs of
//! docs/protocol.md). Real processes, real iceoryx2 services; serialised with the other
//! two-process tests.

use shared_types::clock::mono_ns;
use shared_types::testing::wait_exit;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use shared_types::testing::process_test_lock as serial;

fn python_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../plant-process/python")
}

/// The plant's virtual environment (created by `setup_venv.sh`). Without Python's venv the test
/// is skipped with a message, except in CI, where that is an error.
fn venv_python() -> Option<PathBuf> {
    let venv_ok = Command::new("python3").args(["-c", "import venv, ensurepip"]).stdout(Stdio::null()).stderr(Stdio::null()).status();
    if !matches!(venv_ok, Ok(s) if s.success()) {
        assert!(std::env::var_os("CI").is_none(), "CI must provide python3 with venv for the external-plant test");
        eprintln!("SKIPPED: python3 with venv is unavailable on this machine");
        return None;
    }
    let out = Command::new("bash").arg(python_dir().join("setup_venv.sh")).stderr(Stdio::inherit()).output().unwrap();
    assert!(out.status.success(), "setup_venv.sh failed");
    let py = PathBuf::from(String::from_utf8(out.stdout).unwrap().lines().last().unwrap().trim());
    assert!(py.exists());
    Some(py)
}

fn csv(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap().split(',').map(str::to_owned).collect();
    (header, lines.map(|l| l.split(',').map(str::to_owned).collect()).collect())
}

fn run_against_python(scenario: &str, mode_args: &[&str], tag: &str) -> Option<PathBuf> {
    let py = venv_python()?;
    let dir = std::env::temp_dir().join(format!("madrpc-ext-{tag}-{}-{}", std::process::id(), mono_ns()));
    let lp = format!("ext-{tag}-{}-{}", std::process::id(), mono_ns() % 1_000_000_000);
    let mut plant = Command::new(&py)
        .arg(python_dir().join("madrpc_plant.py"))
        .args(["--scenario", scenario, "--loop", &lp, "--start-timeout", "60s"])
        .args(mode_args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut run = Command::new(env!("CARGO_BIN_EXE_madrpc"))
        .args(["run", "--scenario", scenario, "--external-plant", "--loop", &lp])
        .args(mode_args)
        .arg("--out")
        .arg(&dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (code, out, err) = wait_exit(&mut run, Duration::from_secs(300));
    assert_eq!(code, 0, "madrpc: {out}\n{err}");
    let (pcode, perr, _) = wait_exit(&mut plant, Duration::from_secs(30));
    assert_eq!(pcode, 0, "python plant: {perr}");
    Some(dir)
}

#[test]
fn madrpc_drives_the_python_plant_in_lockstep_like_the_simulation() {
    let _s = serial();
    let Some(dir) = run_against_python("gf", &["--mode", "lockstep"], "lock") else { return };
    let sim = Command::new(env!("CARGO_BIN_EXE_madrpc")).args(["sim", "--scenario", "gf", "--out"]).arg(dir.join("sim")).output().unwrap();
    assert!(sim.status.success());
    let (h, a) = csv(&dir.join("sim/trace.csv"));
    let (_, b) = csv(&dir.join("trace.csv"));
    assert_eq!(a.len(), b.len());
    // The Python plant integrates with its own matrix exponential: equal to rounding.
    for name in ["y", "u", "xh3"] {
        let i = h.iter().position(|c| c == name).unwrap();
        for (k, (ra, rb)) in a.iter().zip(&b).enumerate() {
            let (x, y): (f64, f64) = (ra[i].parse().unwrap(), rb[i].parse().unwrap());
            assert!((x - y).abs() <= 1e-7 * (1.0 + x.abs()), "{name} at sample {k}: sim {x}, python {y}");
        }
    }
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap();
    assert!(m["audit"]["u_violation_max"].as_f64().unwrap() <= 1e-9);
}

#[test]
fn madrpc_drives_the_python_plant_in_real_time() {
    let _s = serial();
    let Some(dir) = run_against_python("dcmotor", &["--mode", "realtime", "--ts-wall", "10ms"], "rt") else { return };
    let lat: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("latency.json")).unwrap()).unwrap();
    assert_eq!(lat["faults"]["end"], "completed");
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap();
    assert!(m["audit"]["u_violation_max"].as_f64().unwrap() <= 1e-9);
}

/// A controller SIGKILLed in the middle of a real-time run of the Python plant: a new
/// `madrpc run --external-plant` takes the loop over from the plant's state hello and completes
/// the run; the Python plant counts both hand-shakes and never had to clamp an input.
#[test]
fn a_new_controller_takes_over_the_python_plant_after_a_sigkill() {
    let _s = serial();
    let Some(py) = venv_python() else { return };
    let dir = std::env::temp_dir().join(format!("madrpc-ext-take-{}-{}", std::process::id(), mono_ns()));
    std::fs::create_dir_all(&dir).unwrap();
    let lp = format!("ext-take-{}-{}", std::process::id(), mono_ns() % 1_000_000_000);
    // the dcmotor loop run to 40 s: 801 samples, 8 s at 10 ms per sample
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../plant-process/scenarios/dcmotor.toml")).unwrap();
    let file = dir.join("dcmotor-40s.toml");
    std::fs::write(&file, text.replace("duration = 15.0", "duration = 40.0")).unwrap();
    let args = ["--scenario", file.to_str().unwrap(), "--loop", &lp, "--mode", "realtime", "--ts-wall", "10ms"];
    let mut plant = Command::new(&py)
        .arg(python_dir().join("madrpc_plant.py"))
        .args(args)
        .arg("--report")
        .arg(dir.join("plant.json"))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let run = |out: &Path| {
        Command::new(env!("CARGO_BIN_EXE_madrpc"))
            .arg("run")
            .args(args)
            .arg("--external-plant")
            .arg("--out")
            .arg(out)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let mut a = run(&dir.join("a"));
    // let it start and control for a while of the 8 s run, then kill it without warning
    std::thread::sleep(Duration::from_millis(2500));
    assert!(a.try_wait().unwrap().is_none(), "the first controller is still running");
    // SAFETY: kill(2) of a process this test started.
    assert_eq!(unsafe { libc::kill(a.id() as libc::pid_t, libc::SIGKILL) }, 0);
    let _ = wait_exit(&mut a, Duration::from_secs(10));
    let mut b = run(&dir.join("b"));
    let (code, out, err) = wait_exit(&mut b, Duration::from_secs(120));
    assert_eq!(code, 0, "the successor completes the run:\n{out}\n{err}");
    assert!(err.contains("taking over loop") && out.contains("end: completed"), "{out}\n{err}");
    let (pcode, _, perr) = wait_exit(&mut plant, Duration::from_secs(30));
    assert_eq!(pcode, 0, "python plant: {perr}");
    let j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("plant.json")).unwrap()).unwrap();
    assert_eq!(j["controller_handshakes"], 2, "{j}");
    assert!(j["state_requests"].as_u64().unwrap() >= 1, "{j}");
    assert_eq!(j["actuator"]["clamps"], 0, "{j}");
    let _ = std::fs::remove_dir_all(&dir);
}
