//! Remote trust with real processes (issue 14, item 4; docs/protocol.md §10a): `plant-process` and
//! `madrpc run --external-plant` over Zenoh TLS with mutual authentication and the access rules
//! of `zenoh_secure_config`, each given its configuration file with `--zenoh-config`. A third
//! peer with a certificate of the loop's authority but a common name the rules do not name runs
//! `madrpc run --take-over` against the running loop: it never sees the plant (exit 4), the
//! plant never sees its hand-shake or an actuation of it, and the run completes under the named
//! controller alone. Certificates from `examples/zenoh-tls-certs.sh` (skipped without openssl).
//! Serialised with the other real-process tests; no timing is asserted.
#![cfg(feature = "zenoh-tls")]

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use shared_types::testing::{process_test_lock, wait_exit};
use shared_types::zenoh_secure::{zenoh_secure_config, LoopAcl, ZenohTls};
use shared_types::LoopName;

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// `target/<profile>/NAME`: the test binary lives in `target/<profile>/deps/`.
fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let p = exe.parent().unwrap().parent().unwrap().join(name);
    assert!(p.is_file(), "{} is missing: build it with `cargo build -p madrpc-cli -p plant-process --features zenoh-tls`", p.display());
    p
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

struct TempDir(PathBuf);
impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A peer configuration with explicit endpoints and no scouting.
fn base(listen: &[String], connect: &[String]) -> zenoh::Config {
    let mut c = zenoh::Config::default();
    let list = |v: &[String]| serde_json::to_string(v).unwrap();
    c.insert_json5("mode", "\"peer\"").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    c.insert_json5("scouting/gossip/enabled", "false").unwrap();
    c.insert_json5("listen/endpoints", &list(listen)).unwrap();
    c.insert_json5("connect/endpoints", &list(connect)).unwrap();
    c
}

/// Write `name`'s secure configuration into `dir` and return its path.
fn config_file(dir: &Path, name: &str, listen: &[String], connect: &[String], acl: &LoopAcl) -> PathBuf {
    let tls =
        ZenohTls { ca: dir.join("ca.pem"), cert: dir.join(format!("{name}.pem")), key: dir.join(format!("{name}.key")), verify_name: true };
    let config = zenoh_secure_config(base(listen, connect), &tls, acl).expect("secure configuration");
    let path = dir.join(format!("{name}-zenoh.json5"));
    std::fs::write(&path, config.to_string()).unwrap();
    path
}

#[test]
fn an_intruder_with_a_certificate_the_rules_do_not_name_cannot_take_over_the_plant() {
    let _lock = process_test_lock();
    if Command::new("openssl").arg("version").output().is_err() {
        // CI installs it (.ci/run): there the test must run
        assert!(std::env::var_os("CI").is_none(), "CI must provide the openssl command-line tool for the TLS tests");
        eprintln!("SKIPPED: the openssl command-line tool is not installed (needed to make the test certificates)");
        return;
    }
    let dir = TempDir(std::env::temp_dir().join(format!("madrpc-zenoh-trust-{}-{}", std::process::id(), shared_types::clock::mono_ns())));
    let out = Command::new("bash")
        .arg(repo_root().join("examples/zenoh-tls-certs.sh"))
        .arg(&dir.0)
        .args(["ctl", "plant", "intruder"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let d = &dir.0;
    let loop_name = format!("trust-{}", std::process::id());
    let acl = LoopAcl {
        loop_name: LoopName::new(&loop_name).unwrap(),
        controllers: vec!["ctl".into()],
        plants: vec!["plant".into()],
        operators: vec![],
    };
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let endpoint = vec![format!("tls/localhost:{port}")];
    let plant_cfg = config_file(d, "plant", &endpoint, &[], &acl);
    let ctl_cfg = config_file(d, "ctl", &[], &endpoint, &acl);
    let intruder_cfg = config_file(d, "intruder", &[], &endpoint, &acl);
    // dcmotor for 20 s of its time: 400 samples of 10 ms
    let scenario = d.join("dcmotor-trust.toml");
    let text = std::fs::read_to_string(repo_root().join("plant-process/scenarios/dcmotor.toml"))
        .unwrap()
        .replace("duration = 15.0", "duration = 20.0");
    std::fs::write(&scenario, text).unwrap();

    let mut plant = Command::new(binary("plant-process"))
        .arg("--scenario")
        .arg(&scenario)
        .args(["--loop", &loop_name, "--mode", "realtime", "--ts-wall", "10ms", "--start-timeout", "60s", "--transport", "zenoh"])
        .arg("--zenoh-config")
        .arg(&plant_cfg)
        .arg("--report")
        .arg(d.join("plant.json"))
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let run = |cfg: &Path, out: &str, extra: &[&str]| {
        Command::new(binary("madrpc"))
            .arg("run")
            .arg("--scenario")
            .arg(&scenario)
            .args(["--loop", &loop_name, "--mode", "realtime", "--ts-wall", "10ms", "--external-plant", "--quiet", "--transport", "zenoh"])
            .arg("--zenoh-config")
            .arg(cfg)
            .args(extra)
            .arg("--out")
            .arg(d.join(out))
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let mut controller = run(&ctl_cfg, "run", &[]);
    // the intruder starts once the loop runs (the named controller's trace is being written)
    let t0 = Instant::now();
    while !d.join("run/trace.csv").exists() {
        assert!(t0.elapsed() < Duration::from_secs(60), "the named controller's run did not start");
        if let Ok(Some(s)) = controller.try_wait() {
            panic!("the controller ended before the intruder came: {s}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut intruder = run(&intruder_cfg, "intruder", &["--take-over", "--connect-timeout", "3s"]);
    let (ic, iout, ierr) = wait_exit(&mut intruder, Duration::from_secs(60));
    let (cc, cout, cerr) = wait_exit(&mut controller, Duration::from_secs(120));
    let (pc, pout, perr) = wait_exit(&mut plant, Duration::from_secs(60));
    assert_eq!(ic, 4, "the intruder should find no plant (exit 4):\n{iout}\n{ierr}");
    assert_eq!(cc, 0, "the named controller:\n{cout}\n{cerr}");
    assert_eq!(pc, 0, "the plant:\n{pout}\n{perr}");
    let p = json(&d.join("plant.json"));
    eprintln!(
        "plant: handshakes {} refused {} take-overs {} rejected {}",
        p["controller_handshakes"], p["refused_handshakes"], p["take_overs"], p["rejected"]
    );
    assert_eq!(p["completed"], true, "{p}");
    // the plant applied nothing of the intruder: it saw no hand-shake and no actuation of it
    assert_eq!(p["controller_handshakes"], 1, "{p}");
    assert_eq!(p["take_overs"], 0, "{p}");
    assert_eq!(p["refused_handshakes"], 0, "the intruder's hand-shake reached the plant: {p}");
    assert_eq!(p["rejected"]["foreign"], 0, "{p}");
    assert_eq!(p["clamps"]["count"], 0, "{p}");
    assert_eq!(p["every_actuation_counted"], true);
    let lat = json(&d.join("run/latency.json"));
    assert_eq!(lat["faults"]["end"], "completed", "{}", lat["faults"]);
}
