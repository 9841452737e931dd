//! `madrpc serve` with real processes over real iceoryx2 services (no mocks): several loops in one
//! service each produce the trace the same loop produces alone; a refused service file names the
//! field and the rule and runs nothing; a loop whose plant is killed is reported while the others
//! complete; SIGTERM stops every loop and leaves no plant process behind. No timing is asserted.

use shared_types::testing::process_test_lock as serial;
use shared_types::testing::wait_exit;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::{json, madrpc_exe, plant_exe};

fn serve(config: &Path, out: &Path) -> Command {
    let mut c = Command::new(madrpc_exe());
    c.args(["serve", "--config"]).arg(config).arg("--out").arg(out).stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped());
    c
}

/// One `[[loops]]` table: name, scenario, extra keys.
type LoopTable<'a> = (&'a str, &'a str, &'a str);

/// `[[loops]]` tables, one per `(name, scenario, extra keys)`.
fn service_file(dir: &Path, loops: &[LoopTable]) -> std::path::PathBuf {
    let mut text = String::from("[service]\nplacement = \"round_robin\"\n");
    for (name, scenario, extra) in loops {
        text.push_str(&format!("[[loops]]\nname = \"{name}\"\nscenario = \"{scenario}\"\n{extra}\n"));
    }
    let p = dir.join("service.toml");
    std::fs::write(&p, text).unwrap();
    p
}

fn loop_record<'a>(service: &'a serde_json::Value, name: &str) -> &'a serde_json::Value {
    service["loops"].as_array().unwrap().iter().find(|l| l["name"] == name).unwrap_or_else(|| panic!("no loop {name} in {service}"))
}

/// Plant processes that are children of `parent` and serve `loop_name`.
fn plant_children(parent: u32, loop_name: &str) -> Vec<i32> {
    let mut found = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else { continue };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else { continue };
        // `pid (comm) state ppid ...`: the fields after the last `)`.
        let ppid = stat.rsplit_once(')').and_then(|(_, r)| r.split_whitespace().nth(1)).and_then(|p| p.parse::<u32>().ok());
        if ppid != Some(parent) {
            continue;
        }
        let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        let args: Vec<String> = cmd.split(|b| *b == 0).map(|a| String::from_utf8_lossy(a).into_owned()).collect();
        if args.iter().any(|a| a == loop_name) && args.first().is_some_and(|a| a.ends_with("plant-process")) {
            found.push(pid);
        }
    }
    found
}

fn wait_for_plants(parent: u32, loop_name: &str, within: Duration) -> Vec<i32> {
    let t0 = Instant::now();
    loop {
        let p = plant_children(parent, loop_name);
        if !p.is_empty() || t0.elapsed() > within {
            return p;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn process_exists(pid: i32) -> bool {
    // SAFETY: signal 0 only checks for existence.
    unsafe { libc::kill(pid, 0) == 0 }
}

#[test]
fn three_loops_in_one_service_each_trace_equals_the_loop_run_alone() {
    let _s = serial();
    plant_exe();
    let dir = common::tmpdir("serve", "three");
    let names: Vec<String> = ["gf", "dc", "cstr"].iter().map(|t| common::loop_name("srv", t)).collect();
    let scenarios = ["gf", "dcmotor", "cstr"];
    let loops: Vec<LoopTable> = names.iter().zip(scenarios).map(|(n, s)| (n.as_str(), s, "mode = \"lockstep\"")).collect();
    let config = service_file(&dir, &loops);
    let mut child = serve(&config, &dir.join("service")).spawn().unwrap();
    let (code, out, err) = wait_exit(&mut child, Duration::from_secs(600));
    assert_eq!(code, 0, "{out}\n{err}");
    let service = json(&dir.join("service/service.json"));
    assert_eq!(service["all_ok"], true, "{service}");
    for (name, scenario) in names.iter().zip(scenarios) {
        let rec = loop_record(&service, name);
        assert_eq!(rec["end"], "completed", "{rec}");
        assert!(out.contains(name.as_str()), "the table names loop {name}:\n{out}");
        // The same loop alone, `madrpc run` in lockstep, on a loop name of its own.
        let alone = dir.join(format!("alone-{scenario}"));
        let solo = common::loop_name("solo", scenario);
        let mut run = Command::new(madrpc_exe())
            .args(["run", "--scenario", scenario, "--mode", "lockstep", "--loop", &solo, "--out"])
            .arg(&alone)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let (code, o, e) = wait_exit(&mut run, Duration::from_secs(300));
        assert_eq!(code, 0, "{o}\n{e}");
        let served = std::fs::read(dir.join("service").join(name).join("trace.csv")).unwrap();
        let single = std::fs::read(alone.join("trace.csv")).unwrap();
        assert!(served.len() > 1000, "{scenario}: trace too short");
        assert!(served == single, "{scenario}: the served loop's trace.csv differs from the loop run alone");
        for f in ["metrics.json", "latency.json", "plant.json"] {
            assert!(dir.join("service").join(name).join(f).is_file(), "{name}/{f}");
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn an_invalid_service_file_is_refused_with_field_and_rule_and_nothing_runs() {
    let dir = common::tmpdir("serve", "invalid");
    let cases: [(&[LoopTable], &str, &str); 4] = [
        (&[("a", "gf", ""), ("a", "dcmotor", "")], "loops[1].name", "loop names must be unique"),
        (&[("a", "gf", "out = \"same\""), ("b", "dcmotor", "out = \"same\"")], "loops[1].out", "may not write the same folder"),
        (&[("a", "gf", "mode = \"sometimes\"")], "loops[0].mode", "lockstep"),
        (&[("a", "no-such-loop-file", "")], "loops[0].scenario", "no-such-loop-file"),
    ];
    for (loops, field, rule) in cases {
        let config = service_file(&dir, loops);
        let out = dir.join("out");
        let mut child = serve(&config, &out).spawn().unwrap();
        let (code, o, e) = wait_exit(&mut child, Duration::from_secs(60));
        assert_eq!(code, 1, "{field}: {o}\n{e}");
        assert!(e.contains(field) && e.contains(rule), "{field} / {rule} not named in:\n{e}");
        assert!(!out.exists(), "{field}: a refused service wrote {}", out.display());
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_loop_whose_plant_is_killed_is_reported_and_the_others_complete() {
    let _s = serial();
    plant_exe();
    let dir = common::tmpdir("serve", "kill");
    let victim = common::loop_name("srv", "victim");
    let a = common::loop_name("srv", "a");
    let b = common::loop_name("srv", "b");
    // Real time at Ts_wall = 10 ms: about 3 s per loop, so the others still run when the
    // victim's plant is killed (which the test does not rely on: they must complete either way).
    let config = service_file(
        &dir,
        &[
            (&victim, "dcmotor", "mode = \"realtime\"\nts_wall = \"10ms\"\nrestart_plant = 0"),
            (&a, "gf", "mode = \"realtime\"\nts_wall = \"10ms\""),
            (&b, "dcmotor", "mode = \"lockstep\""),
        ],
    );
    let mut child = serve(&config, &dir.join("service")).spawn().unwrap();
    let plants = wait_for_plants(child.id(), &victim, Duration::from_secs(60));
    assert_eq!(plants.len(), 1, "the victim's plant child");
    std::thread::sleep(Duration::from_millis(300));
    // SAFETY: SIGKILL to the plant child found above.
    unsafe { libc::kill(plants[0], libc::SIGKILL) };
    let (code, out, err) = wait_exit(&mut child, Duration::from_secs(300));
    assert_eq!(code, 5, "a loop that did not complete makes the service exit 5:\n{out}\n{err}");
    let service = json(&dir.join("service/service.json"));
    assert_eq!(service["all_ok"], false);
    let v = loop_record(&service, &victim);
    assert_eq!(v["ok"], false, "{v}");
    assert!(v["end"] == "plant_gone" || v["end"] == "plant_interrupted" || v["end"] == "failed", "{v}");
    assert!(out.contains(v["end"].as_str().unwrap()), "the table reports the victim:\n{out}");
    for other in [&a, &b] {
        let r = loop_record(&service, other);
        assert_eq!(r["end"], "completed", "{r}");
        assert_eq!(r["samples"], 301, "{r}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn sigterm_stops_every_loop_and_leaves_no_plant_behind() {
    let _s = serial();
    plant_exe();
    let dir = common::tmpdir("serve", "term");
    let names: Vec<String> = ["x", "y"].iter().map(|t| common::loop_name("srv", t)).collect();
    // Real time at the scenario's Ts (15 s): SIGTERM arrives long before the end.
    let config = service_file(&dir, &[(&names[0], "dcmotor", ""), (&names[1], "gf", "mode = \"realtime\"")]);
    let mut child = serve(&config, &dir.join("service")).spawn().unwrap();
    let mut plants = Vec::new();
    for n in &names {
        plants.extend(wait_for_plants(child.id(), n, Duration::from_secs(60)));
    }
    assert_eq!(plants.len(), 2, "one plant child per loop");
    std::thread::sleep(Duration::from_millis(500));
    // SAFETY: SIGTERM to our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let (code, out, err) = wait_exit(&mut child, Duration::from_secs(120));
    assert_eq!(code, 0, "stopped by a signal is a job done:\n{out}\n{err}");
    let service = json(&dir.join("service/service.json"));
    for n in &names {
        let r = loop_record(&service, n);
        assert_eq!(r["end"], "signal", "{r}");
        assert!(dir.join("service").join(n).join("latency.json").is_file());
    }
    for p in plants {
        assert!(!process_exists(p), "plant pid {p} outlived the service");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bench_serve_measures_each_loop_count_and_reports_the_largest_served() {
    let _s = serial();
    plant_exe();
    let dir = common::tmpdir("serve", "bench");
    let o = Command::new(madrpc_exe())
        .args(["bench", "serve", "--loops", "2", "--steps", "200", "--ts-wall", "2ms", "--fifo", "0", "--repeat", "2", "--out"])
        .arg(dir.join("out"))
        .arg("--json")
        .arg(dir.join("serve.json"))
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j = json(&dir.join("serve.json"));
    let counts = j["counts"].as_array().unwrap();
    // The single loop is always measured first (the baseline), then the counts asked for.
    assert_eq!(counts.iter().map(|c| c["loops"].as_u64().unwrap()).collect::<Vec<_>>(), [1, 2]);
    for c in counts {
        let n = c["loops"].as_u64().unwrap();
        assert_eq!(c["rounds"], 2);
        assert_eq!(c["per_loop"].as_array().unwrap().len() as u64, 2 * n, "{c}");
        for l in c["per_loop"].as_array().unwrap() {
            assert_eq!(l["samples"], 200, "{l}");
        }
        assert!(c["mean_miss_rate"].as_f64().unwrap() <= c["worst_miss_rate"].as_f64().unwrap());
    }
    let served = j["served"].as_u64().unwrap();
    assert!(served == 1 || served == 2, "{j}");
    assert!(std::fs::read_to_string(dir.join("out/summary.md")).unwrap().contains("Largest count served"));
    assert!(dir.join("out/round1-loops2/service.json").is_file());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `madrpc ctl --loop NAME ARGS`: exit code and the JSON reply.
fn ctl(loop_name: &str, args: &[&str]) -> (i32, serde_json::Value) {
    let out = Command::new(madrpc_exe()).args(["ctl", "--loop", loop_name, "--timeout", "1s"]).args(args).output().unwrap();
    (out.status.code().unwrap_or(-1), serde_json::from_slice(&out.stdout).unwrap_or(serde_json::Value::Null))
}

#[test]
fn ctl_addresses_one_loop_of_a_service_and_stop_ends_that_loop_alone() {
    let _s = serial();
    plant_exe();
    let dir = common::tmpdir("serve", "ctl");
    let (a, b) = (common::loop_name("srv", "ctla"), common::loop_name("srv", "ctlb"));
    // Real time at the scenario's Ts (15 s): both still run when the commands arrive.
    let config = service_file(&dir, &[(&a, "dcmotor", "restart_plant = 0"), (&b, "gf", "restart_plant = 0")]);
    let mut child = serve(&config, &dir.join("service")).spawn().unwrap();
    let t0 = Instant::now();
    for l in [&a, &b] {
        loop {
            let (code, j) = ctl(l, &["status"]);
            if code == 0 && j["k"].as_u64().is_some_and(|k| k > 2) {
                break;
            }
            assert!(t0.elapsed() < Duration::from_secs(60), "loop {l} never answered status (last: exit {code}, {j})");
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    let (code, j) = ctl(&a, &["stop"]);
    assert_eq!(code, 0, "stop of {a}: {j}");
    // The other loop still runs and answers after the first one stopped.
    let (code, j) = ctl(&b, &["status"]);
    assert_eq!(code, 0, "{b} after stopping {a}: {j}");
    // SAFETY: SIGTERM to our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let (code, out, err) = wait_exit(&mut child, Duration::from_secs(120));
    assert_eq!(code, 0, "a stopped loop and a signalled one are both done:\n{out}\n{err}");
    let service = json(&dir.join("service/service.json"));
    assert_eq!(loop_record(&service, &a)["end"], "stopped", "{service}");
    assert_eq!(loop_record(&service, &b)["end"], "signal", "{service}");
    std::fs::remove_dir_all(&dir).unwrap();
}
