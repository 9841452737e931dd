//! `madrpc identify` over the sample protocol: a spawned built-in plant (identify, then the
//! tuned loop on the real plant), an external plant in lockstep (the same fit as in process),
//! and the same experiment fitted from its recorded CSV. Real processes, real iceoryx2
//! services; serialised with the other two-process tests.

use madrpc::control::Controller;
use madrpc::identify::{self, experiment, Experiment, ExperimentConfig, Signal};
use serde_json::Value;
use shared_types::clock::mono_ns;
use shared_types::testing::{process_test_lock as serial, wait_exit};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

fn tmp(tag: &str) -> (PathBuf, String) {
    let dir = std::env::temp_dir().join(format!("madrpc-identify-{tag}-{}-{}", std::process::id(), mono_ns()));
    (dir, format!("id-{tag}-{}-{}", std::process::id(), mono_ns() % 1_000_000_000))
}

fn identify(args: &[&str], dir: &PathBuf) -> (String, Value) {
    let mut c = Command::new(env!("CARGO_BIN_EXE_madrpc"))
        .arg("identify")
        .args(args)
        .arg("--out")
        .arg(dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (code, out, err) = wait_exit(&mut c, Duration::from_secs(300));
    assert_eq!(code, 0, "madrpc identify: {out}\n{err}");
    let j: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("identification.json")).unwrap()).unwrap();
    (out, j)
}

/// For the DC motor (spawned as in `madrpc run`): the identified `b0`, `tau` equal the plant's
/// `K/T`, `T` within 1 %, the tuned loop run on the real plant keeps its limits, is offset-free
/// and settles within the predicted time ± 25 %.
#[test]
fn dc_motor_identify_then_run_settles_as_predicted() {
    let _s = serial();
    let (dir, lp) = tmp("dc");
    let (_, j) = identify(&["--scenario", "dcmotor", "--loop", &lp], &dir);
    assert!(!dir.join("step-test").exists(), "a plant the step test describes is identified once");
    let b0 = j["fit"]["modified"]["b0"].as_f64().unwrap();
    let tau = j["fit"]["modified"]["tau"].as_f64().unwrap();
    assert!((b0 / (2.5 / 0.9) - 1.0).abs() < 0.01 && (tau / 0.9 - 1.0).abs() < 0.01, "b0 {b0} tau {tau}");
    assert_eq!(j["fit"]["integrating"], true);
    let v = &j["verification"];
    assert_eq!(v["audit"]["u_violation_max"].as_f64(), Some(0.0));
    assert!(v["audit"]["du_violation_max"].as_f64().unwrap() <= 1e-9);
    assert_eq!(v["audit"]["slack_fallbacks"].as_u64(), Some(0));
    let cmp = j["servo_predicted_vs_measured"].as_array().unwrap();
    assert_eq!(cmp.len(), 3);
    for c in cmp {
        let (p, m) = (c["predicted_t98"].as_f64().unwrap(), c["measured_t98"].as_f64().unwrap());
        assert!((m - p).abs() <= 0.25 * p, "t98 predicted {p}, measured {m}");
        assert!(c["measured_os_pct"].as_f64().unwrap() <= 5.0);
    }
    let trace = std::fs::read_to_string(dir.join("verify/trace.csv")).unwrap();
    let last: Vec<f64> = trace.lines().last().unwrap().split(',').take(3).map(|v| v.parse().unwrap()).collect();
    assert!((last[2] - last[1]).abs() <= 0.01 * 15.0, "offset at the end: y {} r {}", last[2], last[1]);
    // tuned.toml is a loop file `madrpc run` accepts, with the old comments kept.
    let tuned = std::fs::read_to_string(dir.join("tuned.toml")).unwrap();
    assert!(tuned.contains("# DC motor, nominal plant") && tuned.contains("[controller.pid]"));
    madrpc_cli::loops::load(dir.join("tuned.toml").to_str().unwrap()).unwrap();
    assert!(dir.join("identification.png").is_file());
    let _ = std::fs::remove_dir_all(&dir);
}

/// The servo segments `(t98, os_pct)` of a `metrics.json` (or of the `verification` of
/// `identification.json`, the same object).
fn servo_of(m: &Value) -> Vec<(Option<f64>, f64)> {
    m["segments"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| s["kind"] == "servo")
        .map(|s| (s["t98"].as_f64(), s["os_pct"].as_f64().unwrap()))
        .collect()
}

/// The "Done when", for every built-in plant (docs/method.md §10.5): `madrpc identify`
/// (lockstep, spawned plant; the CSTR with `--signal staircase`, its gain changes 3-fold over
/// the schedule), then the check run of `DIR/tuned.toml` on the real plant (`madrpc run
/// --scenario DIR/tuned.toml`): the input limits kept exactly, no slack fallback, every
/// setpoint segment ends settled and the run ends offset-free, every step settles within the
/// predicted time +-25 %; the DC motor's `b0`, `tau` are its own `K/T`, `T` within 1 %; on the
/// CSTR the overshoot stays <= 5 % and the loop file's hand tuning, run the same way, is at
/// most 1.25 x faster on the slowest step and on the mean step. Deterministic: identifying
/// `gf` twice writes the same `tuned.toml`.
#[test]
fn every_builtin_plant_meets_the_done_when() {
    let _s = serial();
    let mut table = Vec::new();
    for name in ["dcmotor", "dcmotor-uncertain", "gf", "gf-uncertain", "gf-uncertain-plus", "gr", "gr-uncertain", "cstr"] {
        let (dir, lp) = tmp(name);
        let mut args = vec!["--scenario", name, "--loop", &lp];
        if name == "cstr" {
            args.extend(["--signal", "staircase"]);
        }
        let (_, j) = identify(&args, &dir);
        if name == "dcmotor" {
            let b0 = j["fit"]["modified"]["b0"].as_f64().unwrap();
            let tau = j["fit"]["modified"]["tau"].as_f64().unwrap();
            assert!((b0 / (2.5 / 0.9) - 1.0).abs() < 0.01 && (tau / 0.9 - 1.0).abs() < 0.01, "b0 {b0} tau {tau}");
        }
        let v = &j["verification"];
        assert_eq!(v["audit"]["u_violation_max"].as_f64(), Some(0.0), "{name}");
        assert!(v["audit"]["du_violation_max"].as_f64().unwrap() <= 1e-9, "{name}");
        assert_eq!(v["audit"]["slack_fallbacks"].as_u64(), Some(0), "{name}");
        assert_eq!(j["verification_unsettled_segments"].as_array().map(|a| a.len()), Some(0), "{name}: segments not ending settled");
        let trace = std::fs::read_to_string(dir.join("verify/trace.csv")).unwrap();
        let last: Vec<f64> = trace.lines().last().unwrap().split(',').take(3).map(|v| v.parse().unwrap()).collect();
        let steps: Vec<f64> = v["segments"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|s| s["kind"] == "servo")
            .map(|s| (s["r_to"].as_f64().unwrap() - s["r_from"].as_f64().unwrap()).abs())
            .collect();
        let largest = steps.iter().fold(0.0f64, |a, b| a.max(*b));
        assert!((last[2] - last[1]).abs() <= 0.005 * largest, "{name}: offset at the end: y {} r {}", last[2], last[1]);
        let cmp = j["servo_predicted_vs_measured"].as_array().unwrap();
        assert_eq!(cmp.len(), steps.len(), "{name}");
        for c in cmp {
            let (p, m) = (c["predicted_t98"].as_f64(), c["measured_t98"].as_f64());
            let (Some(p), Some(m)) = (p, m) else { panic!("{name}: a step does not settle: {c}") };
            assert!((m - p).abs() <= 0.25 * p, "{name}: t98 predicted {p}, measured {m}");
            table.push(format!(
                "{name} {:.3}: predicted {p:.3} / {:.2} %, measured {m:.3} / {:.2} %",
                c["t_start"].as_f64().unwrap(),
                c["predicted_os_pct"].as_f64().unwrap(),
                c["measured_os_pct"].as_f64().unwrap()
            ));
        }
        if name == "cstr" {
            assert!(cmp.iter().all(|c| c["measured_os_pct"].as_f64().unwrap() <= 5.0), "overshoot");
            let hand_dir = dir.join("hand");
            let mut run = Command::new(env!("CARGO_BIN_EXE_madrpc"))
                .args(["run", "--scenario", "cstr", "--mode", "lockstep", "--loop", &lp, "--out"])
                .arg(&hand_dir)
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap();
            let (code, out, err) = wait_exit(&mut run, Duration::from_secs(120));
            assert_eq!(code, 0, "madrpc run cstr: {out}\n{err}");
            let hand: Vec<f64> = servo_of(&serde_json::from_str(&std::fs::read_to_string(hand_dir.join("metrics.json")).unwrap()).unwrap())
                .iter()
                .map(|s| s.0.unwrap())
                .collect();
            let ident: Vec<f64> = servo_of(v).iter().map(|s| s.0.unwrap()).collect();
            let max = |x: &[f64]| x.iter().fold(0.0f64, |a, b| a.max(*b));
            let mean = |x: &[f64]| x.iter().sum::<f64>() / x.len() as f64;
            table.push(format!("cstr hand tuning t98 {hand:?}; identified {ident:?}"));
            assert!(max(&ident) <= 1.25 * max(&hand), "slowest step {} against the hand tuning's {}", max(&ident), max(&hand));
            assert!(mean(&ident) <= 1.25 * mean(&hand), "mean step {} against the hand tuning's {}", mean(&ident), mean(&hand));
        }
        if name == "gf" {
            let (dir2, lp2) = tmp("gf-again");
            identify(&["--scenario", "gf", "--loop", &lp2, "--no-verify"], &dir2);
            assert_eq!(std::fs::read(dir.join("tuned.toml")).unwrap(), std::fs::read(dir2.join("tuned.toml")).unwrap(), "deterministic");
            let _ = std::fs::remove_dir_all(&dir2);
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
    eprintln!("{}", table.join("\n"));
}

/// An external plant (here `plant-process` started by hand) identified over the protocol in
/// lockstep gives the same fit as the experiment run in process; and the recorded experiment
/// (`experiment/trace.csv`) fitted with `--from-csv` gives it again.
#[test]
fn external_plant_in_lockstep_gives_the_in_process_fit() {
    let _s = serial();
    let (dir, lp) = tmp("ext");
    let mut plant = Command::new(madrpc_cli::runtime::supervisor::plant_executable())
        .args(["--scenario", "gf", "--loop", &lp, "--mode", "lockstep"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let (_, j) = identify(&["--scenario", "gf", "--external-plant", "--loop", &lp, "--no-verify", "--max-duration", "25"], &dir);
    let _ = plant.kill();
    let _ = plant.wait();

    // The same experiment in process.
    let sc = madrpc_cli::loops::builtin("gf").unwrap();
    let mut p = madrpc_cli::loops::build_plant(&sc).unwrap();
    let cfg = ExperimentConfig {
        ts: sc.ts,
        u_ss: sc.u_ss,
        limits: sc.limits,
        signal: Signal::Step,
        du: ExperimentConfig::default_du(sc.u_ss, &sc.limits),
        y_min: sc.limits.y_min,
        y_max: sc.limits.y_max,
        baseline_samples: 20,
        max_samples: 250,
        prbs_hold: 5,
        span: None,
    };
    let mut e = Experiment::new(cfg);
    let rec = experiment::run_in_process(p.as_mut(), &mut e, 1000);
    assert!(e.finished());
    let f = identify::fit(&rec).unwrap();
    assert_eq!(j["experiment"]["samples"].as_u64(), Some(rec.y.len() as u64));
    let same = |a: f64, b: f64| (a - b).abs() <= 1e-9 * a.abs().max(b.abs()).max(1e-12);
    let jb0 = j["fit"]["modified"]["b0"].as_f64().unwrap();
    let jtau = j["fit"]["modified"]["tau"].as_f64().unwrap();
    assert!(
        same(jb0, f.modified.b0) && same(jtau, f.modified.tau),
        "protocol {jb0}, {jtau}; in process {}, {}",
        f.modified.b0,
        f.modified.tau
    );
    assert_eq!(j["fit"]["model"]["delay_samples"].as_u64(), Some(f.model.delay_samples as u64));

    // From the recorded CSV.
    let dir2 = dir.join("csv");
    let csv = dir.join("experiment/trace.csv");
    let (_, j2) = identify(&["--scenario", "gf", "--from-csv", csv.to_str().unwrap(), "--ts", "0.1", "--no-verify"], &dir2);
    assert!(same(j2["fit"]["modified"]["b0"].as_f64().unwrap(), jb0));
    assert!(same(j2["fit"]["modified"]["tau"].as_f64().unwrap(), jtau));
    assert_eq!(j2["tuning"]["madrpc"], j["tuning"]["madrpc"]);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The plant the team had not seen: the non-linear two-tank level system in Python
/// (`plant-process/python/two_tank_plant.py`, measurement noise 0.02 cm), identified and checked
/// over the protocol in lockstep, with noise seeds 1 to 5. The open-loop test follows the slow
/// S-shaped response to its end, and the tuning it writes tracks every setpoint step with
/// overshoot <= 5 %, settles, keeps the limits and never leaves the optimal path. Skipped
/// (except in CI) without Python's venv, as the other Python-plant tests.
#[test]
fn two_tank_python_plant_is_identified_and_tuned() {
    let _s = serial();
    let venv_ok = Command::new("python3").args(["-c", "import venv, ensurepip"]).stdout(Stdio::null()).stderr(Stdio::null()).status();
    if !matches!(venv_ok, Ok(s) if s.success()) {
        assert!(std::env::var_os("CI").is_none(), "CI must provide python3 with venv for the Python plant tests");
        eprintln!("SKIPPED: python3 with venv is unavailable on this machine");
        return;
    }
    let here = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../plant-process/python");
    let out = Command::new("bash").arg(here.join("setup_venv.sh")).stderr(Stdio::inherit()).output().unwrap();
    assert!(out.status.success(), "setup_venv.sh failed");
    let py = PathBuf::from(String::from_utf8(out.stdout).unwrap().lines().last().unwrap().trim());
    let loop_file = here.join("two_tank.toml");
    // Five noise seeds: the open-loop test must follow every one of them to its end (with seed
    // 3 the rule before docs/method.md §10.1 item 4's noise band ended it 20 s into the response).
    for seed in ["1", "2", "3", "4", "5"] {
        let (dir, lp) = tmp(&format!("tank{seed}"));
        let spawn = || {
            Command::new(&py)
                .arg(here.join("two_tank_plant.py"))
                .args(["--scenario", loop_file.to_str().unwrap(), "--loop", &lp, "--mode", "lockstep", "--give-up", "2s"])
                .args(["--noise", "0.02", "--seed", seed, "--start-timeout", "60s"])
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .unwrap()
        };
        // One plant process per session: the test, then the check run.
        let mut first = spawn();
        let mut c = Command::new(env!("CARGO_BIN_EXE_madrpc"))
            .args(["identify", "--scenario", loop_file.to_str().unwrap(), "--external-plant", "--loop", &lp, "--out"])
            .arg(&dir)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let _ = wait_exit(&mut first, Duration::from_secs(120));
        let mut second = spawn();
        let (code, out, err) = wait_exit(&mut c, Duration::from_secs(300));
        let _ = wait_exit(&mut second, Duration::from_secs(30));
        assert_eq!(code, 0, "seed {seed}: madrpc identify: {out}\n{err}");
        let j: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("identification.json")).unwrap()).unwrap();
        assert_eq!(j["fit"]["integrating"], false, "seed {seed}");
        // The open-loop response (it takes about 150 s to settle) was followed to its end.
        let Some(end) = j["experiment"]["end"]["k"].as_u64() else { panic!("seed {seed}: {}", j["experiment"]["end"]) };
        assert!(
            j["experiment"]["end"]["reason"] == "settled" && end as f64 * 0.5 >= 120.0,
            "seed {seed}: the test ended at {}",
            j["experiment"]["end"]
        );
        assert!(j["fit"]["noise_std"].as_f64().unwrap() > 0.01 && j["fit"]["noise_std"].as_f64().unwrap() < 0.03);
        let v = &j["verification"];
        assert_eq!(v["audit"]["u_violation_max"].as_f64(), Some(0.0));
        assert!(v["audit"]["du_violation_max"].as_f64().unwrap() <= 1e-9);
        assert_eq!(v["audit"]["slack_fallbacks"].as_u64(), Some(0));
        assert_eq!(v["audit"]["warm_point_uses"].as_u64(), Some(0));
        let cmp = j["servo_predicted_vs_measured"].as_array().unwrap();
        assert_eq!(cmp.len(), 3);
        for s in cmp {
            assert!(s["measured_t98"].as_f64().is_some(), "seed {seed}: a step never settles: {s}");
            assert!(s["measured_os_pct"].as_f64().unwrap() <= 5.0, "seed {seed}: overshoot: {s}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}

/// Real-time identification (the plant paced by `--ts-wall`): the input within its limits at
/// every sample of the recorded experiment, progress lines on stderr, and the DC motor's `b0`,
/// `tau` within 1 % of `K/T`, `T`: the record holds the plant's echo of the input it applied
/// (`Measurement.u_applied`), so a late answer, which leaves the plant on the previous input,
/// is in the record as it happened and does not bias the fit (measured on a loaded machine:
/// 0.0000 % off in three runs).
#[test]
fn dc_motor_identified_in_real_time() {
    let _s = serial();
    let (dir, lp) = tmp("rt");
    let mut c = Command::new(env!("CARGO_BIN_EXE_madrpc"))
        .args(["identify", "--scenario", "dcmotor", "--loop", &lp, "--mode", "realtime", "--ts-wall", "5ms", "--no-verify", "--out"])
        .arg(&dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (code, out, err) = wait_exit(&mut c, Duration::from_secs(120));
    assert_eq!(code, 0, "madrpc identify: {out}\n{err}");
    assert!(err.contains("identify: t = ") && err.contains("done"), "progress lines: {err}");
    let j: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("identification.json")).unwrap()).unwrap();
    let b0 = j["fit"]["modified"]["b0"].as_f64().unwrap();
    let tau = j["fit"]["modified"]["tau"].as_f64().unwrap();
    assert!((b0 / (2.5 / 0.9) - 1.0).abs() < 0.01 && (tau / 0.9 - 1.0).abs() < 0.01, "b0 {b0} tau {tau}");
    let trace = std::fs::read_to_string(dir.join("experiment/trace.csv")).unwrap();
    let mut prev = 0.0;
    for line in trace.lines().skip(1) {
        let u: f64 = line.split(',').nth(3).unwrap().parse().unwrap();
        assert!(u.abs() <= 24.0 && (u - prev).abs() <= 5.0 + 1e-9, "u {u} after {prev}");
        prev = u;
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The CSTR identified without `--signal`: the step test's check run departs from its
/// prediction (the gain changes threefold over the setpoint range), so identify keeps that
/// result in `step-test/` and identifies again with a staircase (docs/method.md §10.1). The
/// staircase's stages cover the loop file's setpoint range within the
/// input limits, every settled stage is fitted, every full one is an operating point of the
/// tuning, which is admissible at every one of them, and the
/// check run over the full schedule keeps the limits exactly, settles every step with
/// overshoot <= 5 % and ends every setpoint segment settled (docs/method.md §10.5).
#[test]
fn cstr_staircase_over_the_protocol() {
    let _s = serial();
    let (dir, lp) = tmp("stair");
    let (out, j) = identify(&["--scenario", "cstr", "--loop", &lp], &dir);
    assert!(out.contains("the step test's result is kept in"), "{out}");
    let step: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("step-test/identification.json")).unwrap()).unwrap();
    assert_eq!(step["experiment"]["config"]["signal"], "step");
    assert_eq!(j["experiment"]["config"]["signal"], "staircase");
    let stages = j["experiment"]["stages"].as_array().unwrap();
    assert!(stages.len() >= 4, "{} stages", stages.len());
    let ends: Vec<f64> = stages.iter().map(|s| s["y_end"].as_f64().unwrap()).collect();
    let (lo, hi) = (0.05, 0.135);
    let near = 0.02 * (hi - lo) + 1e-12;
    assert!(ends.iter().any(|y| *y >= hi - near) && ends.iter().any(|y| *y <= lo + near), "stage ends {ends:?}");
    for s in stages {
        let u = s["stage"]["u_to"].as_f64().unwrap();
        assert!((80.0..=115.0).contains(&u));
    }
    // Every full stage is an operating point (docs/method.md §10.3 item 8: not one shortened at
    // the end of the range, whose input moved less than half the largest stage's).
    let moved: Vec<f64> =
        stages.iter().map(|s| (s["stage"]["u_to"].as_f64().unwrap() - s["stage"]["u_from"].as_f64().unwrap()).abs()).collect();
    let largest = moved.iter().fold(0.0f64, |a, b| a.max(*b));
    let full = moved.iter().filter(|m| **m >= 0.5 * largest).count();
    assert!(full < stages.len(), "the top stage is shortened");
    assert_eq!(j["tuning"]["points"].as_array().unwrap().len(), full);
    assert_eq!(j["tuning"]["predicted_check"]["admissible"], true, "a tuning admissible at every operating point");
    let v = &j["verification"];
    assert_eq!(v["audit"]["u_violation_max"].as_f64(), Some(0.0));
    assert!(v["audit"]["du_violation_max"].as_f64().unwrap() <= 1e-9);
    assert_eq!(j["verification_unsettled_segments"].as_array().map(|a| a.len()), Some(0), "segments not ending settled");
    for s in j["servo_predicted_vs_measured"].as_array().unwrap() {
        assert!(s["measured_t98"].as_f64().is_some(), "a step never settles: {s}");
        assert!(s["measured_os_pct"].as_f64().unwrap() <= 5.0, "overshoot: {s}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
