//! The network-fault harness itself (`madrpc_tests::netns`, `madrpc_tests::fault_forwarder`):
//! two namespaces joined only by their veth link, the forwarder between them, a link cut that
//! stops the traffic and a restoration that resumes it, and nothing left behind — also when the
//! test panics. Skipped with a message where namespaces cannot be created.

use std::net::{SocketAddr, UdpSocket};
use std::time::{Duration, Instant};

use madrpc_tests::fault_forwarder::{FaultForwarder, FaultProfile};
use madrpc_tests::netns::{enter_namespace, pair_or_skip, NetnsPair, Side};

fn namespaces() -> String {
    let out = std::process::Command::new("ip").args(["netns", "list"]).output().expect("ip netns list");
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A UDP socket bound inside namespace `ns` (a helper thread enters it; the socket keeps it).
fn socket_in(ns: &str, bind: &str) -> UdpSocket {
    let (ns, bind) = (ns.to_string(), bind.to_string());
    std::thread::spawn(move || {
        enter_namespace(&ns).expect("enter the namespace");
        UdpSocket::bind(bind.as_str()).expect("bind")
    })
    .join()
    .expect("socket thread")
}

/// Send one datagram and wait up to `within` for its echo.
fn echo_round(client: &UdpSocket, to: SocketAddr, within: Duration) -> bool {
    client.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
    let _ = client.send_to(b"ping-through-the-veth-link", to);
    let deadline = Instant::now() + within;
    let mut buf = [0u8; 64];
    while Instant::now() < deadline {
        if let Ok(n) = client.recv(&mut buf) {
            return &buf[..n] == b"ping-through-the-veth-link";
        }
    }
    false
}

#[test]
fn the_namespaces_are_joined_only_through_the_forwarder_and_a_cut_stops_the_traffic() {
    let Some(pair) = pair_or_skip("netns_harness") else { return };
    let (cns, pns) = (pair.name(Side::Controller).to_string(), pair.name(Side::Plant).to_string());
    assert!(namespaces().contains(&cns) && namespaces().contains(&pns));

    // an echo server on the plant namespace's loopback
    let echo = socket_in(&pns, "127.0.0.1:0");
    let echo_addr = echo.local_addr().unwrap();
    echo.set_read_timeout(Some(Duration::from_millis(10))).unwrap();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let echo_thread = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let mut buf = [0u8; 2048];
            while !stop.load(std::sync::atomic::Ordering::Acquire) {
                if let Ok((n, from)) = echo.recv_from(&mut buf) {
                    let _ = echo.send_to(&buf[..n], from);
                }
            }
        })
    };
    let listen: SocketAddr = format!("{}:0", NetnsPair::PLANT_ADDR).parse().unwrap();
    let fwd = FaultForwarder::start(listen, echo_addr, FaultProfile::none(), Some(pns.clone())).expect("forwarder");
    let client = socket_in(&cns, "0.0.0.0:0");

    // the plant's loopback is not reachable from the controller's namespace, the forwarder is
    let direct: SocketAddr = format!("127.0.0.1:{}", echo_addr.port()).parse().unwrap();
    assert!(!echo_round(&client, direct, Duration::from_millis(200)), "the namespaces share a loopback");
    assert!(echo_round(&client, fwd.listen_addr(), Duration::from_secs(5)), "no echo through the forwarder");

    pair.set_link(false).expect("cut the link");
    assert!(!pair.link_is_up().unwrap());
    for _ in 0..3 {
        assert!(!echo_round(&client, fwd.listen_addr(), Duration::from_millis(200)), "an echo crossed a cut link");
    }
    pair.set_link(true).expect("restore the link");
    assert!(pair.link_is_up().unwrap());
    // the carrier comes back within a moment; then the echoes return
    let back = (0..100).any(|_| echo_round(&client, fwd.listen_addr(), Duration::from_millis(100)));
    assert!(back, "no echo after the link was restored");
    let c = fwd.counts();
    assert!(c.to_upstream.consistent() && c.to_client.consistent(), "{c:?}");
    assert_eq!(c.to_upstream.lost + c.to_client.lost, 0);

    drop(fwd);
    stop.store(true, std::sync::atomic::Ordering::Release);
    echo_thread.join().unwrap();
    drop(pair);
    let left = namespaces();
    assert!(!left.contains(&cns) && !left.contains(&pns), "namespaces left behind: {left}");
}

#[test]
fn a_panicking_test_leaves_no_namespace_behind() {
    let names = std::panic::catch_unwind(|| -> Option<()> {
        let pair = pair_or_skip("netns_harness panic")?;
        let names = (pair.name(Side::Controller).to_string(), pair.name(Side::Plant).to_string());
        std::panic::panic_any(names)
    });
    match names {
        Ok(None) => {} // skipped
        Ok(Some(_)) => unreachable!(),
        Err(payload) => {
            let (c, p) = payload.downcast_ref::<(String, String)>().expect("the names").clone();
            let left = namespaces();
            assert!(!left.contains(&c) && !left.contains(&p), "namespaces left behind after a panic: {left}");
        }
    }
}
