//! A loop file of one's own plant (`[plant] model = "external"`, the disturbance windowed by a
//! `marker` event) drives an external plant process through `madrpc run --external-plant`, and
//! `madrpc run`'s exit code says whether the job was done. Real processes, real iceoryx2
//! services; serialised with the other two-process tests.

use shared_types::clock::mono_ns;
use shared_types::testing::{process_test_lock as serial, wait_exit};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

mod common;
use common::{json, madrpc_exe, plant_exe};

fn tmpdir(tag: &str) -> PathBuf {
    common::tmpdir("extlf", tag)
}

fn loop_name(tag: &str) -> String {
    common::loop_name("extlf", tag)
}

/// `gf`'s loop file as the owner of an unknown plant would write it: no model, the
/// disturbance the plant has at t = 15 windowed by a marker.
fn external_loop_file(dir: &Path) -> PathBuf {
    let gf = plant_process::scenarios::builtin_source("gf").unwrap();
    let text = gf
        .replace("model = \"gf\"\nk = 1.0\nb = 0.5", "model = \"external\"")
        .replace("kind = \"input_disturbance\"\nvalue = 1.0", "kind = \"marker\"\nlabel = \"load change in the plant\"");
    assert!(text.contains("model = \"external\"") && text.contains("kind = \"marker\""), "gf.toml changed shape");
    let path = dir.join("mine.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn an_external_loop_file_with_a_marker_drives_an_external_plant() {
    let _s = serial();
    let dir = tmpdir("marker");
    let l = loop_name("marker");
    let mine = external_loop_file(&dir);
    let mut plant = Command::new(plant_exe())
        .args(["--scenario", "gf", "--loop", &l, "--mode", "lockstep"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut run = Command::new(madrpc_exe())
        .args(["run", "--external-plant", "--mode", "lockstep", "--loop", &l, "--scenario"])
        .arg(&mine)
        .arg("--out")
        .arg(dir.join("run"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (code, out, err) = wait_exit(&mut run, Duration::from_secs(120));
    assert_eq!(code, 0, "{out}\n{err}");
    let (code, _, perr) = wait_exit(&mut plant, Duration::from_secs(30));
    assert_eq!(code, 0, "{perr}");
    // The controller saw the same plant as `madrpc sim --scenario gf`, with the same tuning:
    // the lockstep trace is the simulation's, sample by sample.
    let sim = Command::new(madrpc_exe()).args(["sim", "--scenario", "gf", "--out"]).arg(dir.join("sim")).output().unwrap();
    assert!(sim.status.success(), "{}", String::from_utf8_lossy(&sim.stderr));
    let a = std::fs::read_to_string(dir.join("run/trace.csv")).unwrap();
    let b = std::fs::read_to_string(dir.join("sim/trace.csv")).unwrap();
    assert_eq!(a, b, "lockstep trace of the external loop file equals the simulation of gf");
    // The marker's regulatory window is in the run's metrics, as the built-in disturbance's is
    // in the simulation's.
    let m = json(&dir.join("run/metrics.json"));
    let reg: Vec<&serde_json::Value> = m["segments"].as_array().unwrap().iter().filter(|s| s["kind"] == "regulatory").collect();
    assert_eq!(reg.len(), 1, "{m}");
    assert!((reg[0]["t_start"].as_f64().unwrap() - 15.0).abs() < 1e-9, "{m}");
    let ms = json(&dir.join("sim/metrics.json"));
    assert_eq!(m["segments"], ms["segments"], "same windows and figures as the built-in disturbance");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn exit_codes_say_whether_the_run_did_its_job() {
    let _s = serial();
    let dir = tmpdir("exit");
    let mine = external_loop_file(&dir);
    let run = |args: &[&str]| {
        let mut c = Command::new(madrpc_exe());
        c.arg("run").args(args).arg("--out").arg(dir.join(format!("run-{}", mono_ns()))).stdout(Stdio::piped()).stderr(Stdio::piped());
        c
    };
    // No plant on the loop: 4.
    let l = loop_name("none");
    let o = run(&["--external-plant", "--loop", &l, "--connect-timeout", "1s", "--scenario", mine.to_str().unwrap()]).output().unwrap();
    assert_eq!(o.status.code(), Some(4), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no plant announced itself"));
    // An external model cannot be spawned: refused before anything runs, 1.
    let o = run(&["--loop", &l, "--scenario", mine.to_str().unwrap()]).output().unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--external-plant"));
    // `madrpc sim` cannot simulate it either, and says why.
    let o = Command::new(madrpc_exe()).args(["sim", "--scenario"]).arg(&mine).arg("--out").arg(dir.join("sim")).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("external"), "{}", String::from_utf8_lossy(&o.stderr));
    // The plant goes away mid-run and does not come back: the run did not complete, 5.
    let l = loop_name("gone");
    let mut plant = Command::new(plant_exe())
        .args(["--scenario", "gf", "--loop", &l, "--mode", "realtime", "--ts-wall", "20ms"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut r = run(&["--external-plant", "--loop", &l, "--connect-timeout", "3s", "--scenario", mine.to_str().unwrap()]).spawn().unwrap();
    // Let the session start (the plant publishes its hello at once), then kill the plant.
    std::thread::sleep(Duration::from_millis(1500));
    let _ = Command::new("kill").args(["-9", &plant.id().to_string()]).status();
    let _ = plant.wait();
    let (code, out, err) = wait_exit(&mut r, Duration::from_secs(120));
    assert_eq!(code, 5, "{out}\n{err}");
    assert!(err.contains("did not complete"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
