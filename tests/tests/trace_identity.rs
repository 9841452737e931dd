//! Behaviour is pinned: the `trace.csv` of every built-in scenario with every controller it can
//! run is identical, byte for byte, to what this version produced before the crates were
//! re-arranged. Each trace is reduced to a 64-bit FNV-1a hash of its CSV text (every column at
//! full precision, so one changed bit of one sample changes the hash).
//!
//! When a change is *meant* to alter a trace, run
//! `MADRPC_PRINT_TRACE_HASHES=1 cargo test -p madrpc-tests --test trace_identity -- --nocapture`
//! and paste the printed table here, saying in the commit why the traces moved.

use madrpc::ControllerKind;

/// `(scenario, controller, FNV-1a 64 of trace.csv, samples)`.
const EXPECTED: &[(&str, &str, u64, usize)] = &[
    ("dcmotor", "madrpc", 0x043fafb72ee57e26, 301),
    ("dcmotor", "ofmpc", 0x0a14c9e034799e02, 301),
    ("dcmotor", "pid", 0x45666f23d36f6eac, 301),
    ("dcmotor-uncertain", "madrpc", 0x8b3cf3936b10a7a6, 301),
    ("dcmotor-uncertain", "ofmpc", 0x93bff7322705020b, 301),
    ("dcmotor-uncertain", "pid", 0xae96230de15fb785, 301),
    ("gf", "madrpc", 0x2444205d500197cd, 301),
    ("gf", "ofmpc", 0x83f63b82a3b2d431, 301),
    ("gf", "ladrc", 0x806e37fea9978602, 301),
    ("gf-uncertain", "madrpc", 0x1455d005714f8c0d, 301),
    ("gf-uncertain", "ofmpc", 0x5729c342b1acfb00, 301),
    ("gf-uncertain", "ladrc", 0x3f8044081c7be886, 301),
    ("gf-uncertain-plus", "madrpc", 0x8fa29d97eef6b22e, 301),
    ("gf-uncertain-plus", "ofmpc", 0x8b84082be6f72f1f, 301),
    ("gf-uncertain-plus", "ladrc", 0x050212419cc8c178, 301),
    ("gr", "madrpc", 0xee124d15cb1b7163, 501),
    ("gr", "ofmpc", 0x0373495e6db709f9, 501),
    ("gr", "ladrc", 0x465cae1a829f3ab8, 501),
    ("gr-uncertain", "madrpc", 0xb3b371bb55f2c821, 501),
    ("gr-uncertain", "ofmpc", 0x6039064f406d037c, 501),
    ("gr-uncertain", "ladrc", 0x03f21f4f584147a6, 501),
    ("cstr", "madrpc", 0xb96b9a81d9123e0f, 4820),
    ("cstr", "ofmpc", 0xb95f682d73a81cee, 4820),
    ("cstr", "ladrc", 0xa83cda747287174b, 4820),
];

fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

#[test]
fn every_builtin_trace_is_unchanged() {
    let print = std::env::var_os("MADRPC_PRINT_TRACE_HASHES").is_some();
    let mut got = Vec::new();
    for &name in plant_process::scenarios::builtin_names() {
        let sc = madrpc_cli::loops::builtin(name).unwrap();
        for k in ControllerKind::ALL {
            if !sc.controller.contains_key(k.as_str()) {
                continue;
            }
            let (trace, _) = madrpc_cli::loops::simulate(&sc, k).unwrap();
            got.push((name, k.as_str(), fnv1a(trace.to_csv().as_bytes()), trace.rows.len()));
        }
    }
    if print {
        for (s, c, h, n) in &got {
            println!("    (\"{s}\", \"{c}\", 0x{h:016x}, {n}),");
        }
    }
    assert_eq!(got.len(), EXPECTED.len(), "scenario x controller pairs changed: {got:?}");
    for ((s, c, h, n), (es, ec, eh, en)) in got.iter().zip(EXPECTED) {
        assert_eq!((*s, *c), (*es, *ec), "pairs in another order");
        assert_eq!(n, en, "{s}/{c}: sample count");
        assert_eq!(*h, *eh, "{s}/{c}: trace.csv differs from the pinned version");
    }
}
