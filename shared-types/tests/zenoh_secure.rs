//! `zenoh_secure_config` with real Zenoh sessions over TLS on loopback (docs/protocol.md §10,
//! "Over the network"): the named controller's actuations reach the plant's subscriber; a peer
//! with a certificate of the loop's authority but another common name, a plant publishing
//! actuations, a peer whose certificate another authority signed, and a plaintext peer get
//! nothing through. A control case without the access rules shows that the refused peer's puts
//! would otherwise arrive (so the test can fail).
//!
//! Certificates come from `examples/zenoh-tls-certs.sh` (skipped with a message without openssl).
#![cfg(feature = "zenoh-tls")]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use shared_types::zenoh_secure::{zenoh_secure_config, LoopAcl, SecureConfigError, ZenohTls};
use shared_types::LoopName;
use zenoh::Wait;

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

struct TempDir(PathBuf);
impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// `examples/zenoh-tls-certs.sh DIR NAME…`, or `None` (skip) without openssl.
fn certificates(dir: &Path, names: &[&str]) -> Option<()> {
    if Command::new("openssl").arg("version").output().is_err() {
        // CI installs it (.ci/run): there the test must run
        assert!(std::env::var_os("CI").is_none(), "CI must provide the openssl command-line tool for the TLS tests");
        eprintln!("SKIPPED: the openssl command-line tool is not installed (needed to make the test certificates)");
        return None;
    }
    let out = Command::new("bash")
        .arg(repo_root().join("examples/zenoh-tls-certs.sh"))
        .arg(dir)
        .args(names)
        .output()
        .expect("run zenoh-tls-certs.sh");
    assert!(out.status.success(), "zenoh-tls-certs.sh: {}", String::from_utf8_lossy(&out.stderr));
    Some(())
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A peer configuration with explicit endpoints and no scouting (as the transport's).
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

fn tls(dir: &Path, name: &str) -> ZenohTls {
    ZenohTls { ca: dir.join("ca.pem"), cert: dir.join(format!("{name}.pem")), key: dir.join(format!("{name}.key")), verify_name: true }
}

fn open(config: zenoh::Config) -> zenoh::Session {
    zenoh::open(config).wait().expect("open the zenoh session")
}

/// Put `payload` on `key` every 10 ms for `for_`, stopping early when `until` says so.
fn keep_putting(session: &zenoh::Session, key: &str, payload: &[u8], for_: Duration, mut until: impl FnMut() -> bool) {
    let end = Instant::now() + for_;
    while Instant::now() < end && !until() {
        session.put(key, payload.to_vec()).wait().expect("put");
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Everything the subscriber received so far.
fn drain(sub: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>) -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    while let Ok(Some(s)) = sub.try_recv() {
        out.push(s.payload().to_bytes().to_vec());
    }
    out
}

fn peer_count(s: &zenoh::Session) -> usize {
    s.info().peers_zid().wait().count()
}

#[test]
fn only_the_named_controller_can_publish_actuations() {
    let dir = TempDir(std::env::temp_dir().join(format!("madrpc-zenoh-tls-{}", std::process::id())));
    let other = TempDir(dir.0.with_extension("other-ca"));
    if certificates(&dir.0, &["ctl", "plant", "intruder"]).is_none() {
        return;
    }
    certificates(&other.0, &["ctl"]).unwrap();
    let loop_name = LoopName::new(&format!("tls{}", std::process::id())).unwrap();
    let acl = LoopAcl { loop_name: loop_name.clone(), controllers: vec!["ctl".into()], plants: vec!["plant".into()], operators: vec![] };
    let key = format!("madrpc/{loop_name}/actuation");
    let port = free_port();
    let endpoint = vec![format!("tls/localhost:{port}")];

    // the plant's configuration goes through a file, as `--zenoh-config FILE` takes it
    let plant_config = zenoh_secure_config(base(&endpoint, &[]), &tls(&dir.0, "plant"), &acl).expect("plant config");
    let file = dir.0.join("plant-zenoh.json5");
    std::fs::write(&file, plant_config.to_string()).unwrap();
    let plant = open(zenoh::Config::from_file(&file).expect("the written configuration loads"));
    let sub = plant.declare_subscriber(&key).wait().expect("subscriber");

    // the named controller gets through
    let ctl = open(zenoh_secure_config(base(&[], &endpoint), &tls(&dir.0, "ctl"), &acl).expect("controller config"));
    let mut got = Vec::new();
    keep_putting(&ctl, &key, b"from-ctl", Duration::from_secs(20), || {
        got.extend(drain(&sub));
        !got.is_empty()
    });
    assert!(got.iter().any(|p| p == b"from-ctl"), "the named controller's actuation never arrived");

    // a certificate of the loop's authority whose common name the rules do not name: it has a
    // session (TLS accepts it), but nothing it publishes is taken
    let intruder = open(zenoh_secure_config(base(&[], &endpoint), &tls(&dir.0, "intruder"), &acl).expect("intruder config"));
    let connected = (0..200).any(|_| {
        std::thread::sleep(Duration::from_millis(20));
        peer_count(&intruder) > 0
    });
    assert!(connected, "the intruder's TLS session did not open (the control case below needs it)");
    keep_putting(&intruder, &key, b"from-intruder", Duration::from_millis(800), || false);

    // the plant's certificate used to publish actuations: a plant may not
    let fake_ctl = open(zenoh_secure_config(base(&[], &endpoint), &tls(&dir.0, "plant"), &acl).expect("config"));
    keep_putting(&fake_ctl, &key, b"from-a-plant", Duration::from_millis(800), || false);

    // the controller's common name, signed by another authority: no TLS session
    let outsider = open(zenoh_secure_config(base(&[], &endpoint), &tls(&other.0, "ctl"), &acl).expect("config"));
    keep_putting(&outsider, &key, b"from-outsider", Duration::from_millis(800), || false);
    assert_eq!(peer_count(&outsider), 0, "a certificate of another authority got a session");

    // plaintext to the TLS port: no session
    let plain = open(base(&[], &[format!("tcp/127.0.0.1:{port}")]));
    keep_putting(&plain, &key, b"from-plaintext", Duration::from_millis(800), || false);
    assert_eq!(peer_count(&plain), 0, "a plaintext peer got a session");

    ctl.put(&key, b"from-ctl-again".to_vec()).wait().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let got = drain(&sub);
    let refused: Vec<_> = got.iter().filter(|p| !p.starts_with(b"from-ctl")).map(|p| String::from_utf8_lossy(p).into_owned()).collect();
    assert!(refused.is_empty(), "the plant received {refused:?}");
    assert!(got.iter().any(|p| p == b"from-ctl-again"), "the named controller was cut off as well");
    for s in [intruder, fake_ctl, outsider, plain, ctl, plant] {
        s.close().wait().unwrap();
    }

    // control case: the same intruder against TLS without the access rules gets through
    let open_acl = LoopAcl { controllers: vec!["intruder".into()], ..acl };
    let port = free_port();
    let endpoint = vec![format!("tls/localhost:{port}")];
    let plant = open(zenoh_secure_config(base(&endpoint, &[]), &tls(&dir.0, "plant"), &open_acl).unwrap());
    let sub = plant.declare_subscriber(&key).wait().unwrap();
    let intruder = open(zenoh_secure_config(base(&[], &endpoint), &tls(&dir.0, "intruder"), &open_acl).unwrap());
    let mut got = Vec::new();
    keep_putting(&intruder, &key, b"from-intruder", Duration::from_secs(20), || {
        got.extend(drain(&sub));
        !got.is_empty()
    });
    assert!(!got.is_empty(), "control case: an allowed intruder's puts never arrived, so the refusal above proves nothing");
}

#[test]
fn plaintext_endpoints_and_multicast_scouting_are_refused() {
    let dir = TempDir(std::env::temp_dir().join(format!("madrpc-zenoh-tls-refuse-{}", std::process::id())));
    if certificates(&dir.0, &["ctl"]).is_none() {
        return;
    }
    let acl = LoopAcl {
        loop_name: LoopName::new("x").unwrap(),
        controllers: vec!["ctl".into()],
        plants: vec!["plant".into()],
        operators: vec![],
    };
    let e = zenoh_secure_config(base(&["tcp/127.0.0.1:7447".into()], &[]), &tls(&dir.0, "ctl"), &acl).unwrap_err();
    assert!(matches!(e, SecureConfigError::PlaintextEndpoint { field: "listen", .. }), "{e}");
    let e = zenoh_secure_config(base(&[], &["udp/127.0.0.1:7447".into()]), &tls(&dir.0, "ctl"), &acl).unwrap_err();
    assert!(e.to_string().contains("`connect`") && e.to_string().contains("bypass"), "{e}");
    let mut scouting = base(&[], &[]);
    scouting.insert_json5("scouting/multicast/enabled", "true").unwrap();
    let e = zenoh_secure_config(scouting, &tls(&dir.0, "ctl"), &acl).unwrap_err();
    assert!(matches!(e, SecureConfigError::MulticastScouting), "{e}");
    // zenoh's own default (tcp/[::]:0 for a peer) is plaintext: refused as well
    let e = zenoh_secure_config(zenoh::Config::default(), &tls(&dir.0, "ctl"), &acl).unwrap_err();
    assert!(matches!(e, SecureConfigError::PlaintextEndpoint { .. } | SecureConfigError::MulticastScouting), "{e}");
    let e = zenoh_secure_config(base(&[], &[]), &ZenohTls { key: dir.0.join("nope.key"), ..tls(&dir.0, "ctl") }, &acl).unwrap_err();
    assert!(e.to_string().contains("`key`"), "{e}");
}
