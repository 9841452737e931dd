//! `madrpc bench loop --transport zenoh` under network faults (issue 14): the same loop at 1 ms
//! and 10 ms over Zenoh's UDP link on this machine's loopback, three ways — direct, through the
//! test harness's fault-injecting forwarder with no fault (what the user-space hop itself adds),
//! and through it with a fault profile (default 0.2 ± 0.1 ms added delay and 1 % loss, each way).
//! The forwarder is the test harness's (`madrpc_tests::fault_forwarder`), not the product's: the
//! spawned plant connects to it (`--plant-connect`), it forwards to the controller's `--listen`.
//!
//! ```text
//! cargo build --release -p madrpc-cli --features zenoh
//! cargo run --release -p madrpc-tests --example zenoh_loop_faults -- [--steps N] [--delay 200us] [--jitter 100us] [--loss 0.01] [--out DIR]
//! ```
//!
//! Prints one table row per configuration (round trip p50/p99/p99.9/max, deadline misses, the
//! forwarder's lost datagrams) and writes each run's `bench loop` folder and JSON under `--out`.

use madrpc_tests::fault_forwarder::{FaultForwarder, FaultProfile};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn arg<T>(args: &[String], flag: &str, default: T, parse: impl Fn(&str) -> Option<T>) -> T {
    match args.iter().position(|a| a == flag) {
        Some(i) => {
            let v = args.get(i + 1).unwrap_or_else(|| panic!("{flag} needs a value"));
            parse(v).unwrap_or_else(|| panic!("{flag} {v:?}: not a valid value"))
        }
        None => default,
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dur = |s: &str| shared_types::duration::parse_duration(s).ok();
    let steps: usize = arg(&args, "--steps", 10_000, |s| s.parse().ok());
    let delay = arg(&args, "--delay", Duration::from_micros(200), dur);
    let jitter = arg(&args, "--jitter", Duration::from_micros(100), dur);
    let loss: f64 = arg(&args, "--loss", 0.01, |s| s.parse().ok());
    let out: PathBuf =
        arg(&args, "--out", std::env::temp_dir().join(format!("zenoh-loop-faults-{}", std::process::id())), |s| Some(PathBuf::from(s)));
    let madrpc = std::env::current_exe().unwrap().parent().unwrap().parent().unwrap().join("madrpc");
    assert!(madrpc.is_file(), "{} is missing: cargo build --release -p madrpc-cli --features zenoh", madrpc.display());
    let faulty = FaultProfile { delay, jitter, loss, seed: 14, ..FaultProfile::none() };
    faulty.validate().expect("the fault profile");
    std::fs::create_dir_all(&out).unwrap();

    println!("| Ts_wall | link | round trip p50 µs (answers in time) | p99 | p99.9 | max | deadline misses | datagrams lost (to controller / to plant) |");
    println!("|---|---|---:|---:|---:|---:|---:|---:|");
    for (label, profile) in
        [("direct", None), ("forwarder, no fault", Some(FaultProfile::none())), ("forwarder, fault profile", Some(faulty.clone()))]
    {
        let controller_port = free_udp_port();
        let listen = format!("udp/127.0.0.1:{controller_port}");
        let forwarder = profile.map(|p| {
            let at: SocketAddr = ([127, 0, 0, 1], free_udp_port()).into();
            FaultForwarder::start(at, ([127, 0, 0, 1], controller_port).into(), p, None).expect("start the forwarder")
        });
        let json = out.join(format!("{}.json", label.replace([' ', ','], "-")));
        let mut cmd = Command::new(&madrpc);
        cmd.args(["bench", "loop", "--transport", "zenoh", "--listen", &listen, "--ts-wall", "1ms,10ms", "--wait", "event"])
            .args(["--placement", "separate", "--floor-share", "0", "--steps", &steps.to_string(), "--json"])
            .arg(&json)
            .arg("--out")
            .arg(out.join(label.replace([' ', ','], "-")));
        if let Some(f) = &forwarder {
            cmd.args(["--plant-connect", &format!("udp/{}", f.listen_addr())]);
        }
        let status = cmd.status().expect("run madrpc bench loop");
        assert!(status.success(), "{label}: madrpc bench loop failed ({status})");
        let records: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        let lost = forwarder.as_ref().map(|f| f.counts()).map(|c| format!("{} / {}", c.to_upstream.lost, c.to_client.lost));
        for r in records.as_array().unwrap() {
            let rt = &r["latency"]["histograms"]["round_trip"];
            let us = |k: &str| rt[k].as_f64().map(|v| format!("{:.1}", v / 1e3)).unwrap_or_else(|| "–".into());
            println!(
                "| {} ms | {label} | {} | {} | {} | {} | {} | {} |",
                r["ts_wall_ns"].as_u64().unwrap_or(0) as f64 / 1e6,
                us("p50_ns"),
                us("p99_ns"),
                us("p999_ns"),
                us("max_ns"),
                r["deadline_misses"],
                lost.clone().unwrap_or_else(|| "–".into())
            );
        }
    }
    println!("\n(forwarder profile: {faulty:?}; runs under {})", out.display());
}
