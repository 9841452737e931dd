//! A fault-injecting UDP forwarder between the two namespaces of [`crate::netns`]: the kernel of
//! this machine has no `netem` qdisc, so delay ± jitter, loss, duplication and reordering are
//! made here, in user space, by a seeded random generator, and every decision is counted.
//!
//! **Why UDP.** Zenoh has a TCP and a UDP link. Over TCP a "lost" segment is retransmitted by the
//! kernel: loss would only show as retransmission delay (and a forwarder that drops whole zenoh
//! batches out of a TCP byte stream breaks the framing, hence the session). Over zenoh's UDP link
//! (best effort) a datagram carries whole zenoh batches, so a dropped datagram is exactly a lost
//! sample — which is what the loop's deadline and fault logic (docs/protocol.md §7, §8) must
//! count. The network-fault tests therefore connect the controller to the plant with
//! `udp/ADDR:PORT` through this forwarder; a link cut is `ip link set … down` on the veth (see
//! [`crate::netns::NetnsPair::set_link`]), for either link.
//!
//! **Topology.** The forwarder listens on `listen` (the plant's veth address, its sockets created
//! inside the plant's namespace by [`FaultForwarder::start`]) and forwards every client's
//! datagrams to `upstream` (the plant's endpoint on the namespace's loopback) from a socket of its
//! own per client (at most [`MAX_CLIENTS`]); answers go back to that client from `listen`. Faults
//! apply in both directions, each with its own generator (seeded from the profile's seed).
//!
//! **Faults** per datagram, in this order: lost with probability `loss`; else delayed by
//! `delay` + uniform(−`jitter`, +`jitter`) (at least 0), never overtaking the previous datagram of
//! its direction (jitter alone does not reorder); held back by another `reorder_extra` with
//! probability `reorder` (those are overtaken by the datagrams that follow: the reordering); sent
//! twice with probability `duplicate`. A direction holds at most `queue_limit` datagrams: more are
//! dropped and counted as `overflow` (bounded memory whatever the input rate).
//!
//! **Counts** per direction ([`DirectionCounts`]): `received = lost + overflow + admitted`,
//! `admitted + duplicated = sent + send_errors + pending` (`pending`: still queued), checked by
//! [`DirectionCounts::consistent`].

use std::collections::{BinaryHeap, HashMap};
use std::io::ErrorKind;
use std::net::{SocketAddr, UdpSocket};
use std::os::fd::AsRawFd;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The most clients (source addresses) one forwarder serves; datagrams of further ones are
/// counted as `unknown_client` and dropped.
pub const MAX_CLIENTS: usize = 8;

/// The largest datagram forwarded (a UDP payload).
const MAX_DATAGRAM: usize = 65_536;

/// Datagrams at least this long are counted apart when lost (`lost_large`): zenoh batches that can
/// hold a wire struct (the smallest, a Measurement, is 72 bytes, docs/protocol.md §3), as opposed to
/// keep-alives and other control messages of a few bytes.
pub const LARGE_DATAGRAM: usize = 72;

/// What the forwarder does to the traffic (both directions alike).
#[derive(Clone, Debug, PartialEq)]
pub struct FaultProfile {
    /// Added one-way delay.
    pub delay: Duration,
    /// Uniform jitter around `delay` (the delay never goes below 0).
    pub jitter: Duration,
    /// Probability that a datagram is lost.
    pub loss: f64,
    /// Probability that a datagram is sent twice.
    pub duplicate: f64,
    /// Probability that a datagram is held back by `reorder_extra` (overtaken by later ones).
    pub reorder: f64,
    /// How long a reordered datagram is held back beyond its delay.
    pub reorder_extra: Duration,
    /// Seed of the generators (the same seed and traffic give the same decisions).
    pub seed: u64,
    /// The most datagrams queued per direction.
    pub queue_limit: usize,
}

impl FaultProfile {
    /// Forward everything at once: no fault.
    pub fn none() -> FaultProfile {
        FaultProfile {
            delay: Duration::ZERO,
            jitter: Duration::ZERO,
            loss: 0.0,
            duplicate: 0.0,
            reorder: 0.0,
            reorder_extra: Duration::ZERO,
            seed: 1,
            queue_limit: 4096,
        }
    }

    /// Refuse probabilities outside `[0, 1]` and an empty queue, naming the field.
    pub fn validate(&self) -> Result<(), String> {
        for (name, p) in [("loss", self.loss), ("duplicate", self.duplicate), ("reorder", self.reorder)] {
            if !(0.0..=1.0).contains(&p) {
                return Err(format!("fault profile: `{name}` must be a probability in [0, 1], got {p}"));
            }
        }
        if self.queue_limit == 0 {
            return Err("fault profile: `queue_limit` must be at least 1".to_string());
        }
        Ok(())
    }
}

/// SplitMix64: a small, seeded, well-mixed generator (the decisions must be reproducible).
#[derive(Clone, Debug)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> SplitMix64 {
        SplitMix64(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)` (53 random bits).
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

/// The fate of one datagram.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Fate {
    Lost,
    /// Sent after `delay` (relative to its arrival), `copies` times (1 or 2); `held_back` when the
    /// reorder fault added `reorder_extra`.
    Forwarded {
        delay: Duration,
        copies: u8,
        held_back: bool,
    },
}

/// The random decisions of one direction, independent of sockets and clocks (unit-tested).
#[derive(Clone, Debug)]
pub struct FaultDecider {
    profile: FaultProfile,
    rng: SplitMix64,
}

impl FaultDecider {
    /// `stream` separates the directions (and clients): each gets its own sequence.
    pub fn new(profile: &FaultProfile, stream: u64) -> FaultDecider {
        let seed = profile.seed ^ stream.wrapping_mul(0xa076_1d64_78bd_642f);
        FaultDecider { profile: profile.clone(), rng: SplitMix64::new(seed) }
    }

    /// Decide the next datagram's fate. Every fault draws its number whether or not an earlier
    /// one applied, so one profile change does not shift the others' sequences.
    pub fn decide(&mut self) -> Fate {
        let p = &self.profile;
        let lost = self.rng.next_f64() < p.loss;
        let jitter_draw = self.rng.next_f64() * 2.0 - 1.0; // [-1, 1)
        let held_back = self.rng.next_f64() < p.reorder;
        let duplicated = self.rng.next_f64() < p.duplicate;
        if lost {
            return Fate::Lost;
        }
        let mut delay_s = p.delay.as_secs_f64() + jitter_draw * p.jitter.as_secs_f64();
        if delay_s < 0.0 {
            delay_s = 0.0;
        }
        let mut delay = Duration::from_secs_f64(delay_s);
        if held_back {
            delay += p.reorder_extra;
        }
        Fate::Forwarded { delay, copies: if duplicated { 2 } else { 1 }, held_back }
    }
}

/// Counters of one direction (atomics: read while the forwarder runs).
#[derive(Default, Debug)]
pub struct DirectionStats {
    received: AtomicU64,
    lost: AtomicU64,
    lost_large: AtomicU64,
    overflow: AtomicU64,
    admitted: AtomicU64,
    duplicated: AtomicU64,
    reordered: AtomicU64,
    sent: AtomicU64,
    send_errors: AtomicU64,
    pending: AtomicU64,
    unknown_client: AtomicU64,
    max_queued: AtomicU64,
}

/// A snapshot of [`DirectionStats`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DirectionCounts {
    pub received: u64,
    pub lost: u64,
    /// Of `lost`, datagrams of at least [`LARGE_DATAGRAM`] bytes.
    pub lost_large: u64,
    pub overflow: u64,
    pub admitted: u64,
    pub duplicated: u64,
    pub reordered: u64,
    pub sent: u64,
    /// `send` failed (e.g. the link is down: ENETUNREACH): the datagram is gone.
    pub send_errors: u64,
    pub pending: u64,
    pub unknown_client: u64,
    /// The longest the queue was.
    pub max_queued: u64,
}

impl DirectionCounts {
    /// Every datagram received is accounted for exactly once.
    pub fn consistent(&self) -> bool {
        self.received == self.lost + self.overflow + self.admitted
            && self.admitted + self.duplicated == self.sent + self.send_errors + self.pending
            && self.lost_large <= self.lost
            && self.reordered <= self.admitted
    }
}

impl DirectionStats {
    fn snapshot(&self) -> DirectionCounts {
        let r = |a: &AtomicU64| a.load(Ordering::Acquire);
        DirectionCounts {
            received: r(&self.received),
            lost: r(&self.lost),
            lost_large: r(&self.lost_large),
            overflow: r(&self.overflow),
            admitted: r(&self.admitted),
            duplicated: r(&self.duplicated),
            reordered: r(&self.reordered),
            sent: r(&self.sent),
            send_errors: r(&self.send_errors),
            pending: r(&self.pending),
            unknown_client: r(&self.unknown_client),
            max_queued: r(&self.max_queued),
        }
    }
}

fn bump(a: &AtomicU64) {
    a.fetch_add(1, Ordering::AcqRel);
}

/// Counters of both directions.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ForwarderCounts {
    /// Client → upstream (controller → plant in the tests).
    pub to_upstream: DirectionCounts,
    /// Upstream → client (plant → controller).
    pub to_client: DirectionCounts,
}

/// One queued copy: send `bytes` at `at` through output `out` (to `dest`, or connected).
struct Queued {
    at: Instant,
    order: u64,
    out: usize,
    dest: Option<SocketAddr>,
    bytes: Vec<u8>,
}

impl PartialEq for Queued {
    fn eq(&self, other: &Self) -> bool {
        (self.at, self.order) == (other.at, other.order)
    }
}
impl Eq for Queued {}
impl PartialOrd for Queued {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Queued {
    // reversed: BinaryHeap is a max-heap, the earliest release must come first
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        (other.at, other.order).cmp(&(self.at, self.order))
    }
}

/// The delay queue of one direction: decisions, the bounded queue and its counters.
struct DirectionQueue {
    decider: FaultDecider,
    limit: usize,
    heap: BinaryHeap<Queued>,
    order: u64,
    /// The release time of the last datagram not held back: later ones never overtake it.
    fifo_floor: Option<Instant>,
    stats: Arc<DirectionStats>,
}

impl DirectionQueue {
    fn new(profile: &FaultProfile, stream: u64, stats: Arc<DirectionStats>) -> DirectionQueue {
        DirectionQueue {
            decider: FaultDecider::new(profile, stream),
            limit: profile.queue_limit,
            heap: BinaryHeap::new(),
            order: 0,
            fifo_floor: None,
            stats,
        }
    }

    fn admit(&mut self, now: Instant, bytes: &[u8], out: usize, dest: Option<SocketAddr>) {
        bump(&self.stats.received);
        match self.decider.decide() {
            Fate::Lost => {
                bump(&self.stats.lost);
                if bytes.len() >= LARGE_DATAGRAM {
                    bump(&self.stats.lost_large);
                }
            }
            Fate::Forwarded { delay, copies, held_back } => {
                if self.heap.len() + usize::from(copies) > self.limit {
                    bump(&self.stats.overflow);
                    return;
                }
                bump(&self.stats.admitted);
                let mut at = now + delay;
                if held_back {
                    bump(&self.stats.reordered);
                } else {
                    if let Some(floor) = self.fifo_floor {
                        at = at.max(floor);
                    }
                    self.fifo_floor = Some(at);
                }
                for copy in 0..copies {
                    if copy == 1 {
                        bump(&self.stats.duplicated);
                    }
                    self.order += 1;
                    self.heap.push(Queued { at, order: self.order, out, dest, bytes: bytes.to_vec() });
                }
                self.stats.pending.store(self.heap.len() as u64, Ordering::Release);
                self.stats.max_queued.fetch_max(self.heap.len() as u64, Ordering::AcqRel);
            }
        }
    }

    /// How long until the next release (None: nothing queued).
    fn next_in(&self, now: Instant) -> Option<Duration> {
        self.heap.peek().map(|q| q.at.saturating_duration_since(now))
    }

    /// Send every copy that is due.
    fn release(&mut self, now: Instant, outputs: &[UdpSocket]) {
        while self.heap.peek().is_some_and(|q| q.at <= now) {
            let q = self.heap.pop().expect("peeked");
            let result = match q.dest {
                Some(dest) => outputs[q.out].send_to(&q.bytes, dest),
                None => outputs[q.out].send(&q.bytes),
            };
            match result {
                Ok(_) => bump(&self.stats.sent),
                Err(_) => bump(&self.stats.send_errors),
            }
        }
        self.stats.pending.store(self.heap.len() as u64, Ordering::Release);
    }
}

/// Wait until `socket` is readable or `timeout` passed (ppoll: nanosecond timeout, unlike
/// `SO_RCVTIMEO`'s jiffies).
fn wait_readable(socket: &UdpSocket, timeout: Duration) -> bool {
    let mut pfd = libc::pollfd { fd: socket.as_raw_fd(), events: libc::POLLIN, revents: 0 };
    let ts = libc::timespec { tv_sec: timeout.as_secs() as libc::time_t, tv_nsec: timeout.subsec_nanos() as libc::c_long };
    // SAFETY: one valid pollfd, a valid timespec, no signal mask change.
    let n = unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
    n > 0 && pfd.revents & libc::POLLIN != 0
}

/// The longest a pump waits before it looks at its stop flag again.
const STOP_CHECK: Duration = Duration::from_millis(5);

/// A running forwarder; stopped (threads joined, queued datagrams discarded) on drop.
pub struct FaultForwarder {
    listen: SocketAddr,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
    to_upstream: Arc<DirectionStats>,
    to_client: Arc<DirectionStats>,
}

impl FaultForwarder {
    /// Bind `listen` (inside network namespace `netns` when given, see
    /// [`crate::netns::enter_namespace`]) and forward to `upstream` with `profile`'s faults.
    pub fn start(listen: SocketAddr, upstream: SocketAddr, profile: FaultProfile, netns: Option<String>) -> Result<FaultForwarder, String> {
        profile.validate()?;
        let stop = Arc::new(AtomicBool::new(false));
        let to_upstream = Arc::new(DirectionStats::default());
        let to_client = Arc::new(DirectionStats::default());
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<SocketAddr, String>>();
        let thread = {
            let (stop, to_upstream, to_client) = (stop.clone(), to_upstream.clone(), to_client.clone());
            std::thread::Builder::new()
                .name("fault-forwarder".into())
                .spawn(move || {
                    let set_up = || -> Result<UdpSocket, String> {
                        if let Some(ns) = &netns {
                            crate::netns::enter_namespace(ns).map_err(|e| e.to_string())?;
                        }
                        let socket = UdpSocket::bind(listen).map_err(|e| format!("bind {listen}: {e}"))?;
                        socket.set_nonblocking(true).map_err(|e| e.to_string())?;
                        Ok(socket)
                    };
                    match set_up() {
                        Ok(socket) => {
                            let _ = ready_tx.send(Ok(socket.local_addr().expect("bound")));
                            pump_to_upstream(socket, upstream, profile, stop, to_upstream, to_client);
                        }
                        Err(e) => {
                            let _ = ready_tx.send(Err(e));
                        }
                    }
                })
                .map_err(|e| format!("spawn the forwarder thread: {e}"))?
        };
        let listen = ready_rx.recv().map_err(|_| "the forwarder thread ended during set-up".to_string())??;
        Ok(FaultForwarder { listen, stop, threads: vec![thread], to_upstream, to_client })
    }

    /// The bound listening address (the port resolved when 0 was asked).
    pub fn listen_addr(&self) -> SocketAddr {
        self.listen
    }

    pub fn counts(&self) -> ForwarderCounts {
        ForwarderCounts { to_upstream: self.to_upstream.snapshot(), to_client: self.to_client.snapshot() }
    }
}

impl Drop for FaultForwarder {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// Client → upstream: demultiplex clients by source address, one upstream socket (and one
/// upstream → client pump thread) each.
fn pump_to_upstream(
    listen: UdpSocket,
    upstream: SocketAddr,
    profile: FaultProfile,
    stop: Arc<AtomicBool>,
    stats: Arc<DirectionStats>,
    back_stats: Arc<DirectionStats>,
) {
    let mut queue = DirectionQueue::new(&profile, 0, stats.clone());
    let mut outputs: Vec<UdpSocket> = Vec::new();
    let mut clients: HashMap<SocketAddr, usize> = HashMap::new();
    let mut back_threads: Vec<JoinHandle<()>> = Vec::new();
    let mut buf = vec![0u8; MAX_DATAGRAM];
    while !stop.load(Ordering::Acquire) {
        let now = Instant::now();
        let timeout = queue.next_in(now).map_or(STOP_CHECK, |d| d.min(STOP_CHECK));
        if wait_readable(&listen, timeout) {
            // bounded work per wake-up: at most 64 datagrams before releasing what is due
            for _ in 0..64 {
                let (n, from) = match listen.recv_from(&mut buf) {
                    Ok(x) => x,
                    Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                    Err(_) => break,
                };
                let out = match clients.get(&from) {
                    Some(&i) => Some(i),
                    None if clients.len() < MAX_CLIENTS => {
                        match open_upstream(upstream, from, &listen, &profile, clients.len() as u64 + 1, &stop, &back_stats) {
                            Ok((socket, thread)) => {
                                outputs.push(socket);
                                back_threads.push(thread);
                                clients.insert(from, outputs.len() - 1);
                                Some(outputs.len() - 1)
                            }
                            Err(_) => None,
                        }
                    }
                    None => None,
                };
                match out {
                    Some(i) => queue.admit(Instant::now(), &buf[..n], i, None),
                    None => {
                        bump(&stats.received);
                        bump(&stats.unknown_client);
                        bump(&stats.overflow);
                    }
                }
            }
        }
        queue.release(Instant::now(), &outputs);
    }
    for t in back_threads {
        let _ = t.join();
    }
}

/// A socket connected to `upstream` for client `client`, and the thread that pumps its answers
/// back to the client through `listen`.
fn open_upstream(
    upstream: SocketAddr,
    client: SocketAddr,
    listen: &UdpSocket,
    profile: &FaultProfile,
    stream: u64,
    stop: &Arc<AtomicBool>,
    stats: &Arc<DirectionStats>,
) -> std::io::Result<(UdpSocket, JoinHandle<()>)> {
    let bind: SocketAddr = if upstream.is_ipv4() { "0.0.0.0:0".parse().unwrap() } else { "[::]:0".parse().unwrap() };
    let socket = UdpSocket::bind(bind)?;
    socket.connect(upstream)?;
    socket.set_nonblocking(true)?;
    let input = socket.try_clone()?;
    let output = listen.try_clone()?;
    let mut queue = DirectionQueue::new(profile, stream.wrapping_mul(2) + 1, stats.clone());
    let stop = stop.clone();
    let thread = std::thread::Builder::new().name("fault-forwarder-back".into()).spawn(move || {
        let outputs = [output];
        let mut buf = vec![0u8; MAX_DATAGRAM];
        while !stop.load(Ordering::Acquire) {
            let now = Instant::now();
            let timeout = queue.next_in(now).map_or(STOP_CHECK, |d| d.min(STOP_CHECK));
            if wait_readable(&input, timeout) {
                for _ in 0..64 {
                    match input.recv(&mut buf) {
                        Ok(n) => queue.admit(Instant::now(), &buf[..n], 0, Some(client)),
                        Err(_) => break, // WouldBlock, or ECONNREFUSED of an earlier send
                    }
                }
            }
            queue.release(Instant::now(), &outputs);
        }
    })?;
    Ok((socket, thread))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn profile(loss: f64, duplicate: f64, reorder: f64) -> FaultProfile {
        FaultProfile {
            delay: Duration::from_micros(500),
            jitter: Duration::from_micros(200),
            loss,
            duplicate,
            reorder,
            reorder_extra: Duration::from_millis(2),
            seed: 42,
            queue_limit: 1024,
        }
    }

    /// |observed − n p| within 6 standard deviations of a binomial count (a seeded sequence:
    /// it either passes always or never).
    fn within_binomial(observed: u64, n: u64, p: f64) -> bool {
        let mean = n as f64 * p;
        let sd = (n as f64 * p * (1.0 - p)).sqrt();
        (observed as f64 - mean).abs() <= 6.0 * sd + 1.0
    }

    #[test]
    fn decisions_follow_the_profile() {
        let p = profile(0.01, 0.02, 0.05);
        let mut d = FaultDecider::new(&p, 0);
        let n = 100_000u64;
        let (mut lost, mut dup, mut held, mut delay_sum) = (0u64, 0u64, 0u64, 0.0f64);
        let (mut dmin, mut dmax) = (f64::MAX, 0.0f64);
        for _ in 0..n {
            match d.decide() {
                Fate::Lost => lost += 1,
                Fate::Forwarded { delay, copies, held_back } => {
                    dup += u64::from(copies == 2);
                    held += u64::from(held_back);
                    let base = delay.as_secs_f64() - if held_back { 0.002 } else { 0.0 };
                    delay_sum += base;
                    dmin = dmin.min(base);
                    dmax = dmax.max(base);
                }
            }
        }
        assert!(within_binomial(lost, n, 0.01), "lost {lost} of {n}");
        let forwarded = n - lost;
        assert!(within_binomial(dup, forwarded, 0.02), "duplicated {dup} of {forwarded}");
        assert!(within_binomial(held, forwarded, 0.05), "held back {held} of {forwarded}");
        // delay uniform in [300, 700] µs: mean 500 µs, extremes near the ends
        let mean = delay_sum / forwarded as f64;
        assert!((mean - 500e-6).abs() < 5e-6, "mean delay {mean}");
        assert!((300e-6 - 1e-9..301e-6).contains(&dmin), "min delay {dmin}");
        assert!(dmax <= 700e-6 + 1e-9 && dmax > 699e-6, "max delay {dmax}");
    }

    #[test]
    fn the_same_seed_gives_the_same_decisions_and_another_does_not() {
        let p = profile(0.1, 0.1, 0.1);
        let a: Vec<Fate> = (0..1000).scan(FaultDecider::new(&p, 3), |d, _| Some(d.decide())).collect();
        let b: Vec<Fate> = (0..1000).scan(FaultDecider::new(&p, 3), |d, _| Some(d.decide())).collect();
        assert_eq!(a, b);
        let other = FaultProfile { seed: 43, ..p.clone() };
        let c: Vec<Fate> = (0..1000).scan(FaultDecider::new(&other, 3), |d, _| Some(d.decide())).collect();
        assert_ne!(a, c);
        let d: Vec<Fate> = (0..1000).scan(FaultDecider::new(&p, 4), |d, _| Some(d.decide())).collect();
        assert_ne!(a, d, "the directions draw independent sequences");
    }

    #[test]
    fn a_profile_without_faults_forwards_everything_at_once() {
        let mut d = FaultDecider::new(&FaultProfile::none(), 0);
        for _ in 0..1000 {
            assert_eq!(d.decide(), Fate::Forwarded { delay: Duration::ZERO, copies: 1, held_back: false });
        }
    }

    #[test]
    fn probabilities_outside_zero_one_are_refused_by_name() {
        let e = FaultProfile { loss: 1.5, ..FaultProfile::none() }.validate().unwrap_err();
        assert!(e.contains("`loss`"), "{e}");
        let e = FaultProfile { reorder: f64::NAN, ..FaultProfile::none() }.validate().unwrap_err();
        assert!(e.contains("`reorder`"), "{e}");
        let e = FaultProfile { queue_limit: 0, ..FaultProfile::none() }.validate().unwrap_err();
        assert!(e.contains("`queue_limit`"), "{e}");
    }

    #[test]
    fn the_queue_is_bounded_and_its_overflow_counted() {
        let stats = Arc::new(DirectionStats::default());
        let p = FaultProfile { delay: Duration::from_secs(10), queue_limit: 16, ..FaultProfile::none() };
        let mut q = DirectionQueue::new(&p, 0, stats.clone());
        let now = Instant::now();
        for i in 0..100u8 {
            q.admit(now, &[i; 100], 0, None);
        }
        let c = stats.snapshot();
        assert_eq!((c.received, c.admitted, c.overflow, c.pending, c.max_queued), (100, 16, 84, 16, 16));
        assert!(c.consistent(), "{c:?}");
    }

    #[test]
    fn jitter_does_not_reorder_but_held_back_datagrams_are_overtaken() {
        let stats = Arc::new(DirectionStats::default());
        let p = FaultProfile {
            delay: Duration::from_millis(1),
            jitter: Duration::from_millis(1),
            reorder: 0.2,
            reorder_extra: Duration::from_millis(50),
            queue_limit: 10_000,
            ..FaultProfile::none()
        };
        let mut q = DirectionQueue::new(&p, 0, stats.clone());
        let t0 = Instant::now();
        for i in 0..1000u32 {
            q.admit(t0 + Duration::from_micros(100 * u64::from(i)), &i.to_le_bytes(), 0, None);
        }
        // release order = heap order: the in-order datagrams are increasing, the held-back ones
        // come after datagrams that followed them
        let mut order = Vec::new();
        while let Some(item) = q.heap.pop() {
            order.push(u32::from_le_bytes(item.bytes[..4].try_into().unwrap()));
        }
        let held = stats.snapshot().reordered;
        assert!(held > 100 && held < 300, "held back {held} of 1000");
        let overtaken = order.windows(2).filter(|w| w[0] > w[1]).count();
        assert!(overtaken > 0, "nothing was reordered");
        // removing the held-back ones leaves the rest in order (jitter alone never reorders)
        let mut in_order = Vec::new();
        let mut d = FaultDecider::new(&p, 0);
        for i in 0..1000u32 {
            if let Fate::Forwarded { held_back: false, .. } = d.decide() {
                in_order.push(i);
            }
        }
        let filtered: Vec<u32> = order.iter().copied().filter(|i| in_order.contains(i)).collect();
        assert_eq!(filtered, in_order);
    }

    /// Real sockets on loopback: an echo server behind the forwarder, 2000 datagrams through it
    /// with 5 % loss and 5 % duplication each way; every datagram accounted for on both sides.
    #[test]
    fn forwards_through_real_sockets_and_counts_every_datagram() {
        let echo = UdpSocket::bind("127.0.0.1:0").unwrap();
        let echo_addr = echo.local_addr().unwrap();
        let echo_stop = Arc::new(AtomicBool::new(false));
        let echoed = Arc::new(AtomicU64::new(0));
        let echo_thread = {
            let (stop, echoed) = (echo_stop.clone(), echoed.clone());
            echo.set_read_timeout(Some(Duration::from_millis(5))).unwrap();
            std::thread::spawn(move || {
                let mut buf = [0u8; 2048];
                while !stop.load(Ordering::Acquire) {
                    if let Ok((n, from)) = echo.recv_from(&mut buf) {
                        echoed.fetch_add(1, Ordering::AcqRel);
                        let _ = echo.send_to(&buf[..n], from);
                    }
                }
            })
        };
        let p = FaultProfile {
            delay: Duration::from_micros(200),
            jitter: Duration::from_micros(100),
            loss: 0.05,
            duplicate: 0.05,
            reorder: 0.0,
            reorder_extra: Duration::ZERO,
            seed: 7,
            queue_limit: 4096,
        };
        let fwd = FaultForwarder::start("127.0.0.1:0".parse().unwrap(), echo_addr, p, None).unwrap();
        let client = UdpSocket::bind("127.0.0.1:0").unwrap();
        client.set_read_timeout(Some(Duration::from_millis(1))).unwrap();
        let n = 2000u64;
        let mut got = 0u64;
        let mut buf = [0u8; 2048];
        for i in 0..n {
            client.send_to(&[i as u8; 80], fwd.listen_addr()).unwrap();
            if i % 50 == 49 {
                // pace the sender so the loopback socket buffers never overflow
                while client.recv(&mut buf).is_ok() {
                    got += 1;
                }
            }
        }
        // drain until the forwarder has nothing queued and answers stop coming
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            while client.recv(&mut buf).is_ok() {
                got += 1;
            }
            let c = fwd.counts();
            if (c.to_upstream.pending == 0 && c.to_client.pending == 0 && c.to_client.received == echoed.load(Ordering::Acquire))
                || Instant::now() > deadline
            {
                std::thread::sleep(Duration::from_millis(20));
                while client.recv(&mut buf).is_ok() {
                    got += 1;
                }
                break;
            }
        }
        let c = fwd.counts();
        drop(fwd);
        echo_stop.store(true, Ordering::Release);
        echo_thread.join().unwrap();
        assert!(c.to_upstream.consistent() && c.to_client.consistent(), "{c:?}");
        assert_eq!(c.to_upstream.received, n);
        assert_eq!((c.to_upstream.send_errors, c.to_client.send_errors), (0, 0), "{c:?}");
        assert!(within_binomial(c.to_upstream.lost, n, 0.05), "{c:?}");
        assert!(within_binomial(c.to_upstream.duplicated, c.to_upstream.admitted, 0.05), "{c:?}");
        // what the echo server received is what the forwarder sent upstream (loopback loses nothing)
        assert_eq!(echoed.load(Ordering::Acquire), c.to_upstream.sent, "{c:?}");
        assert_eq!(c.to_client.received, c.to_upstream.sent, "{c:?}");
        assert_eq!(got, c.to_client.sent, "{c:?}");
        assert!(c.to_client.lost > 0 && c.to_client.duplicated > 0, "{c:?}");
    }
}
