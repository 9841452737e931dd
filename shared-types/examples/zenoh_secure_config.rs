//! Print the Zenoh configuration of one process of a loop over TLS with mutual authentication
//! and access control (docs/protocol.md §10a), for `--zenoh-config FILE`:
//!
//! ```sh
//! cargo run -p shared-types --features zenoh-tls --example zenoh_secure_config -- \
//!     --loop NAME (--listen tls/ADDR:PORT | --connect tls/HOST:PORT)... \
//!     --ca certs/ca.pem --cert certs/plant.pem --key certs/plant.key \
//!     --controller CN... --plant CN... [--operator CN...] [--no-verify-name] > plant-zenoh.json5
//! ```
//!
//! Certificates: `examples/zenoh-tls-certs.sh`. Errors name the option and the rule (exit 2).

use std::path::PathBuf;

use shared_types::zenoh_secure::{zenoh_secure_config, LoopAcl, ZenohTls};
use shared_types::LoopName;

fn usage(msg: &str) -> ! {
    eprintln!("zenoh_secure_config: {msg}");
    eprintln!(
        "usage: zenoh_secure_config --loop NAME (--listen EP | --connect EP)... --ca FILE --cert FILE --key FILE \
         --controller CN... --plant CN... [--operator CN...] [--no-verify-name]"
    );
    std::process::exit(2)
}

fn main() {
    let (mut loop_name, mut listen, mut connect) = (None, Vec::new(), Vec::new());
    let (mut ca, mut cert, mut key) = (None, None, None);
    let (mut controllers, mut plants, mut operators, mut verify_name) = (Vec::new(), Vec::new(), Vec::new(), true);
    let mut args = std::env::args().skip(1);
    while let Some(flag) = args.next() {
        if flag == "--no-verify-name" {
            verify_name = false;
            continue;
        }
        let value = args.next().unwrap_or_else(|| usage(&format!("{flag} needs a value")));
        match flag.as_str() {
            "--loop" => loop_name = Some(LoopName::new(&value).unwrap_or_else(|e| usage(&format!("--loop: {e}")))),
            "--listen" => listen.push(value),
            "--connect" => connect.push(value),
            "--ca" => ca = Some(PathBuf::from(value)),
            "--cert" => cert = Some(PathBuf::from(value)),
            "--key" => key = Some(PathBuf::from(value)),
            "--controller" => controllers.push(value),
            "--plant" => plants.push(value),
            "--operator" => operators.push(value),
            other => usage(&format!("unknown option {other}")),
        }
    }
    let need = |v: Option<PathBuf>, f: &str| v.unwrap_or_else(|| usage(&format!("{f} is required")));
    let tls = ZenohTls { ca: need(ca, "--ca"), cert: need(cert, "--cert"), key: need(key, "--key"), verify_name };
    let acl = LoopAcl { loop_name: loop_name.unwrap_or_else(|| usage("--loop is required")), controllers, plants, operators };
    let mut base = zenoh::Config::default();
    let list = |v: &[String]| serde_json::to_string(v).expect("strings");
    for (key, value) in [
        ("mode", "\"peer\"".to_string()),
        ("scouting/multicast/enabled", "false".to_string()),
        ("scouting/gossip/enabled", "false".to_string()),
        ("listen/endpoints", list(&listen)),
        ("connect/endpoints", list(&connect)),
    ] {
        base.insert_json5(key, &value).unwrap_or_else(|e| usage(&format!("{key}: {e}")));
    }
    match zenoh_secure_config(base, &tls, &acl) {
        Ok(config) => println!("{config}"),
        Err(e) => usage(&e.to_string()),
    }
}
