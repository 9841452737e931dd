//! Live commands (docs/protocol.md §11) with real processes: `madrpc run` in lockstep against its
//! `plant-process` child, commanded by `madrpc ctl` (and by the Python example client) while it
//! runs. Checked: the sample each acknowledgement names is where the trace (setpoint, hold,
//! limits) and the event log show the change; the applied input never leaves its limits or its
//! rate limit across a tune or a limits change; refused commands change nothing and malformed
//! requests are refused and counted. No timing is asserted: the loop file is long, and `stop`
//! ends the run.

use serde_json::Value;
use shared_types::clock::mono_ns;
use shared_types::testing::process_test_lock as serial;
use shared_types::transport::{open_node, CommandClient};
use shared_types::{CommandKind, CommandRequest, LoopName, RefusalCode, ReplyStatus, LAYOUT_FINGERPRINT};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

mod common;
use common::{json, madrpc_exe};

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The DC motor loop (Ts = 0.05 s, |u| <= 24, |du| <= 5) with a run far longer than the test.
fn long_loop_file(dir: &Path) -> PathBuf {
    let text = std::fs::read_to_string(repo_root().join("plant-process/scenarios/dcmotor.toml")).unwrap();
    let text: String =
        text.lines().map(|l| if l.starts_with("duration") { "duration = 40000.0" } else { l }).collect::<Vec<_>>().join("\n");
    let p = dir.join("long-dcmotor.toml");
    std::fs::write(&p, text + "\n").unwrap();
    p
}

struct Run {
    child: Child,
    loop_name: String,
    out: PathBuf,
}

impl Drop for Run {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `madrpc ctl --loop L ARGS…`: exit code and the printed JSON (Null when none).
fn ctl(loop_name: &str, args: &[&str]) -> (i32, Value) {
    ctl_within(loop_name, "20s", args)
}

fn ctl_within(loop_name: &str, timeout: &str, args: &[&str]) -> (i32, Value) {
    let out = Command::new(madrpc_exe()).args(["ctl", "--loop", loop_name, "--timeout", timeout]).args(args).output().unwrap();
    let code = out.status.code().unwrap_or(-1);
    let j = serde_json::from_slice(&out.stdout).unwrap_or(Value::Null);
    if j.is_null() {
        eprintln!("ctl {args:?}: exit {code}, stderr: {}", String::from_utf8_lossy(&out.stderr));
    }
    (code, j)
}

fn accepted_k(loop_name: &str, args: &[&str]) -> u64 {
    let (code, j) = ctl(loop_name, args);
    assert_eq!(code, 0, "ctl {args:?} refused: {j}");
    assert_eq!(j["status"], "accepted", "{j}");
    j["applied_k"].as_u64().unwrap_or_else(|| panic!("ctl {args:?}: no applied_k in {j}"))
}

/// Start the long lockstep run and wait until it answers `status` beyond sample `past_k` (after
/// the loop file's own setpoint steps at 5 s and 10 s).
fn start(tag: &str, past_k: u64) -> Run {
    let dir = common::tmpdir("ctl", tag);
    let file = long_loop_file(&dir);
    let loop_name = common::loop_name("ctl", tag);
    let out = dir.join("run");
    let child = Command::new(madrpc_exe())
        .args(["run", "--mode", "lockstep", "--restart-plant", "0", "--loop", &loop_name, "--scenario"])
        .arg(&file)
        .arg("--out")
        .arg(&out)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let run = Run { child, loop_name, out };
    let t0 = Instant::now();
    loop {
        let (code, j) = ctl_within(&run.loop_name, "1s", &["status"]);
        if code == 0 && j["k"].as_u64().is_some_and(|k| k > past_k) {
            return run;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "the run never answered status beyond sample {past_k} (last: exit {code}, {j})");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn finish(mut run: Run) -> (PathBuf, Value) {
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = run.child.try_wait().unwrap() {
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "the run did not end after `stop`");
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut err = String::new();
    use std::io::Read;
    let _ = run.child.stderr.take().unwrap().read_to_string(&mut err);
    assert_eq!(status.code(), Some(0), "madrpc run after stop: {status}\n{err}");
    let latency = json(&run.out.join("latency.json"));
    (run.out.clone(), latency)
}

/// `trace.csv` columns `r`, `u`, `path` by sample (row `k` is sample `k`: one session, lockstep).
fn trace(out: &Path) -> (Vec<f64>, Vec<f64>, Vec<String>) {
    let text = std::fs::read_to_string(out.join("trace.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |n: &str| header.iter().position(|c| *c == n).unwrap();
    let (ri, ui, pi) = (col("r"), col("u"), col("path"));
    let (mut r, mut u, mut p) = (Vec::new(), Vec::new(), Vec::new());
    for l in lines {
        let f: Vec<&str> = l.split(',').collect();
        r.push(f[ri].parse().unwrap());
        u.push(f[ui].parse().unwrap());
        p.push(f[pi].to_owned());
    }
    (r, u, p)
}

fn event_lines(latency: &Value) -> Vec<String> {
    latency["faults"]["events"].as_array().unwrap().iter().map(|e| e.as_str().unwrap().to_owned()).collect()
}

/// The event log has `command NAME …` in effect from sample `k`.
fn assert_logged(events: &[String], name: &str, k: u64) {
    let tail = format!("in effect from sample {k}");
    assert!(
        events.iter().any(|e| e.starts_with(&format!("command {name}")) && e.ends_with(&tail)),
        "no `command {name} … {tail}` in the event log: {events:#?}"
    );
}

#[test]
fn ctl_changes_setpoint_tuning_and_limits_of_a_running_loop() {
    let _serial = serial();
    let run = start("main", 300);
    let l = run.loop_name.clone();

    let k_ramp = accepted_k(&l, &["setpoint", "20", "--ramp", "5"]);
    let k_tune = accepted_k(&l, &["tune", "wo=12", "gamma=3", "p=30", "c=5"]);
    // Refused by the start-up rules (docs/method.md §9.3) or the plant's hard limits: nothing changes.
    let (code, j) = ctl(&l, &["tune", "wo=-1"]);
    assert_eq!((code, j["code"].as_str()), (6, Some("forbidden")), "{j}");
    assert!(j["message"].as_str().unwrap().contains("controller.madrpc.wo"), "{j}");
    assert!(j["applied_k"].is_null());
    let (code, j) = ctl(&l, &["limits", "u_max=100"]);
    assert_eq!((code, j["code"].as_str()), (6, Some("forbidden")), "{j}");
    assert!(j["message"].as_str().unwrap().contains("hard limit"), "{j}");
    let (code, _) = ctl(&l, &["tune", "nonsense=1"]);
    assert_eq!(code, 2, "a usage error is refused by the client");
    let k_limits = accepted_k(&l, &["limits", "u_max=20", "du_min=-2", "du_max=2"]);

    // Malformed requests from a client of this process: refused with a reason, counted.
    let node = open_node(&format!("madrpc-ctl-test-{}", std::process::id())).unwrap();
    let client = CommandClient::open(&node.node, &LoopName::new(&l).unwrap().services().command).unwrap();
    let good = CommandRequest::new(CommandKind::Status, 1, mono_ns());
    let mut bad_fingerprint = good;
    bad_fingerprint.header.fingerprint = LAYOUT_FINGERPRINT;
    let unknown = CommandRequest { command: 42, ..good };
    let stray_arg = CommandRequest::new(CommandKind::Hold, 3, 0).with_arg(0, 1.0);
    for (req, field) in [(bad_fingerprint, "header.fingerprint"), (unknown, "command"), (stray_arg, "present")] {
        let r = client.request(&req, mono_ns() + 20_000_000_000).unwrap().expect("a reply to a malformed request");
        assert_eq!((r.status, r.code), (ReplyStatus::Refused as u32, RefusalCode::Malformed as u32));
        assert!(r.message_text().contains(field), "{}", r.message_text());
        assert_eq!(r.header.seq, req.header.seq, "the reply names the request");
    }
    drop(client);

    let k_step = accepted_k(&l, &["setpoint", "40"]);
    let k_hold = accepted_k(&l, &["hold"]);
    let k_resume = accepted_k(&l, &["resume"]);
    let k_stop = accepted_k(&l, &["stop"]);
    assert!(k_ramp < k_tune && k_tune < k_limits && k_limits < k_step && k_step < k_hold && k_hold < k_resume && k_resume < k_stop);
    let (out, latency) = finish(run);

    let (r, u, path) = trace(&out);
    assert_eq!(r.len() as u64, k_stop, "the run stops before sample {k_stop}");
    let at = |k: u64| k as usize;
    // Setpoint: the schedule (15 from 10 s on) up to the acknowledged sample, then 5/s = 0.25 per sample.
    assert!(r[..at(k_ramp)].iter().skip(201).all(|v| *v == 15.0), "the schedule until the setpoint command");
    assert!((r[at(k_ramp)] - 15.25).abs() < 1e-12, "r at the acknowledged sample {k_ramp}: {}", r[at(k_ramp)]);
    assert_eq!(r[at(k_step) - 1], 20.0);
    assert_eq!(r[at(k_step)], 40.0, "the step at its acknowledged sample");
    // Hold: the applied input of the sample before, from the acknowledged sample until resume.
    assert_ne!(path[at(k_hold) - 1], "hold");
    assert!(path[at(k_hold)..at(k_resume)].iter().all(|p| p == "hold"), "path hold from {k_hold} to {k_resume}");
    assert!(u[at(k_hold)..at(k_resume)].iter().all(|v| *v == u[at(k_hold) - 1]), "the held input");
    assert_ne!(path[at(k_resume)], "hold");
    // The limits in effect at every sample, the rate limit across every change.
    let mut max_rise_after_limits = 0.0f64;
    for k in 1..u.len() {
        let (umax, dumax) = if k as u64 >= k_limits { (20.0, 2.0) } else { (24.0, 5.0) };
        let du = u[k] - u[k - 1];
        assert!(u[k] <= umax + 1e-9 && u[k] >= -24.0 - 1e-9, "u[{k}] = {} outside its limits", u[k]);
        assert!(du.abs() <= dumax + 1e-9, "du[{k}] = {du} beyond the rate limit {dumax} (tune at {k_tune}, limits at {k_limits})");
        if k as u64 >= k_step {
            max_rise_after_limits = max_rise_after_limits.max(du);
        }
    }
    assert!(max_rise_after_limits > 2.0 - 1e-6, "the new rate limit binds in the step to 40 (max rise {max_rise_after_limits})");

    // Every acknowledgement is in the event log at its sample; refusals too; every request counted.
    let events = event_lines(&latency);
    for (name, k) in [
        ("setpoint", k_ramp),
        ("tune", k_tune),
        ("limits", k_limits),
        ("setpoint", k_step),
        ("hold", k_hold),
        ("resume", k_resume),
        ("stop", k_stop),
    ] {
        assert_logged(&events, name, k);
    }
    assert_eq!(
        events.iter().filter(|e| e.starts_with("command tune") && e.contains("in effect")).count(),
        1,
        "only the valid tune: {events:#?}"
    );
    assert!(events.iter().any(|e| e.starts_with("command tune wo=-1") && e.ends_with("refused: forbidden")), "{events:#?}");
    let c = &latency["faults"]["commands"];
    assert_eq!(c["malformed"], 3, "{c}");
    assert_eq!(c["forbidden"], 2, "{c}");
    assert_eq!(latency["faults"]["every_command_counted"], true, "{c}");
    assert_eq!(latency["faults"]["end"], "stopped");
}

/// The venv of the Python example (plant-process/python/setup_venv.sh); `None` (skip) without
/// `python3 -m venv`.
fn venv_python() -> Option<PathBuf> {
    static PY: OnceLock<Option<PathBuf>> = OnceLock::new();
    PY.get_or_init(|| {
        let ok = Command::new("python3").args(["-c", "import venv, ensurepip"]).stdout(Stdio::null()).stderr(Stdio::null()).status();
        if !matches!(ok, Ok(s) if s.success()) {
            eprintln!("SKIPPED: `python3 -m venv` is unavailable; the Python client test needs Python >= 3.11 with venv");
            return None;
        }
        let out =
            Command::new("bash").arg(repo_root().join("plant-process/python/setup_venv.sh")).stderr(Stdio::inherit()).output().unwrap();
        assert!(out.status.success(), "setup_venv.sh failed");
        Some(PathBuf::from(String::from_utf8(out.stdout).unwrap().lines().last().unwrap().trim()))
    })
    .clone()
}

fn py_ctl(py: &Path, loop_name: &str, args: &[&str]) -> (i32, Value) {
    let out = Command::new(py)
        .arg(repo_root().join("plant-process/python/madrpc_ctl.py"))
        .args(["--loop", loop_name, "--timeout", "20"])
        .args(args)
        .output()
        .unwrap();
    let j = serde_json::from_slice(&out.stdout).unwrap_or(Value::Null);
    if j.is_null() {
        eprintln!("madrpc_ctl.py {args:?}: stderr: {}", String::from_utf8_lossy(&out.stderr));
    }
    (out.status.code().unwrap_or(-1), j)
}

#[test]
fn the_python_client_reads_the_status_and_commands_the_loop() {
    let Some(py) = venv_python() else { return };
    let _serial = serial();
    let run = start("py", 300);
    let l = run.loop_name.clone();
    let (code, s) = py_ctl(&py, &l, &["status"]);
    assert_eq!(code, 0, "{s}");
    assert!(s["k"].as_u64().unwrap() > 300 && s["paths"]["optimal"].as_u64().unwrap() > 300, "{s}");
    let (code, j) = py_ctl(&py, &l, &["setpoint", "17"]);
    assert_eq!((code, j["status"].as_str()), (0, Some("accepted")), "{j}");
    let k_set = j["applied_k"].as_u64().unwrap();
    let (code, j) = py_ctl(&py, &l, &["tune", "wo=0"]);
    assert_eq!((code, j["code"].as_str()), (6, Some("forbidden")), "{j}");
    let (code, j) = py_ctl(&py, &l, &["stop"]);
    assert_eq!(code, 0, "{j}");
    let k_stop = j["applied_k"].as_u64().unwrap();
    let (out, latency) = finish(run);
    let (r, _, _) = trace(&out);
    assert_eq!(r.len() as u64, k_stop);
    assert_eq!((r[k_set as usize - 1], r[k_set as usize]), (15.0, 17.0), "the setpoint at its acknowledged sample");
    assert_logged(&event_lines(&latency), "setpoint", k_set);
}
