//! Two network namespaces joined by a veth pair, for the network-fault tests (issue 14): the
//! controller runs in one, the plant in the other, and nothing but the veth link joins them.
//!
//! Created with `ip netns add` / `ip link add … type veth peer …` (root only), removed on drop —
//! also when the test panics, since `Drop` runs during unwinding. Names carry the test's pid and
//! a counter, so concurrent tests (and other worktrees) never collide; pairs left by a test that
//! was SIGKILLed are removed by the next [`NetnsPair::create`] (their pid no longer runs).
//!
//! Where the kernel or the user's rights forbid namespaces, [`NetnsPair::create`] returns
//! [`NetnsError::Unavailable`] and the test prints a `SKIPPED:` line and returns.

use std::fmt;
use std::net::Ipv4Addr;
use std::os::fd::AsRawFd;
use std::process::{Command, Output};
use std::sync::atomic::{AtomicU32, Ordering};

/// Prefix of every namespace this harness creates: `mzn<pid>-<n>-<side>`.
const PREFIX: &str = "mzn";

/// The side of the pair: the controller's namespace or the plant's.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    Controller,
    Plant,
}

#[derive(Debug)]
pub enum NetnsError {
    /// Namespaces cannot be created here (not root, no `ip`, a kernel without netns or veth).
    Unavailable(String),
    /// A set-up command failed after namespaces were shown to work.
    Command { command: String, detail: String },
    /// Entering a namespace (setns) failed.
    Enter { namespace: String, error: std::io::Error },
}

impl fmt::Display for NetnsError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            NetnsError::Unavailable(why) => write!(f, "network namespaces are unavailable here: {why}"),
            NetnsError::Command { command, detail } => write!(f, "`{command}` failed: {detail}"),
            NetnsError::Enter { namespace, error } => write!(f, "cannot enter network namespace {namespace}: {error}"),
        }
    }
}

impl std::error::Error for NetnsError {}

/// Two namespaces, `controller` and `plant`, each with `lo` up and one end of a veth pair:
/// [`NetnsPair::CONTROLLER_ADDR`] and [`NetnsPair::PLANT_ADDR`] in `10.77.0.0/24`. The addresses are
/// the same in every pair: they exist only inside the pair's namespaces.
pub struct NetnsPair {
    controller: String,
    plant: String,
    veth_controller: String,
    veth_plant: String,
}

fn run(args: &[&str]) -> Result<Output, NetnsError> {
    Command::new(args[0]).args(&args[1..]).output().map_err(|e| NetnsError::Unavailable(format!("cannot run `{}`: {e}", args.join(" "))))
}

fn run_ok(args: &[&str]) -> Result<(), NetnsError> {
    let out = run(args)?;
    if out.status.success() {
        Ok(())
    } else {
        Err(NetnsError::Command {
            command: args.join(" "),
            detail: format!("{}: {}", out.status, String::from_utf8_lossy(&out.stderr).trim()),
        })
    }
}

/// Remove namespaces of this harness whose creating process no longer runs (a SIGKILLed test).
fn remove_stale_namespaces() {
    let Ok(out) = run(&["ip", "netns", "list"]) else { return };
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let name = line.split_whitespace().next().unwrap_or("");
        let Some(rest) = name.strip_prefix(PREFIX) else { continue };
        let Some(pid) = rest.split('-').next().and_then(|p| p.parse::<u32>().ok()) else { continue };
        if !std::path::Path::new(&format!("/proc/{pid}")).exists() {
            let _ = run(&["ip", "netns", "del", name]);
        }
    }
}

impl NetnsPair {
    pub const CONTROLLER_ADDR: Ipv4Addr = Ipv4Addr::new(10, 77, 0, 1);
    pub const PLANT_ADDR: Ipv4Addr = Ipv4Addr::new(10, 77, 0, 2);

    /// Create a fresh pair (unique names with this process's pid), or say why it cannot be.
    pub fn create() -> Result<NetnsPair, NetnsError> {
        static COUNTER: AtomicU32 = AtomicU32::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        remove_stale_namespaces();
        let controller = format!("{PREFIX}{pid}-{n}-c");
        let plant = format!("{PREFIX}{pid}-{n}-p");
        // interface names are at most 15 bytes: "vz" + pid in hex (<= 6) + n + side
        let veth_controller = format!("vz{pid:x}n{n}c");
        let veth_plant = format!("vz{pid:x}n{n}p");
        // The first command decides whether namespaces work at all here.
        let out = run(&["ip", "netns", "add", &controller])?;
        if !out.status.success() {
            return Err(NetnsError::Unavailable(format!(
                "`ip netns add` failed ({}): {}",
                out.status,
                String::from_utf8_lossy(&out.stderr).trim()
            )));
        }
        // From here on, drop removes whatever was made.
        let pair = NetnsPair { controller, plant, veth_controller, veth_plant };
        run_ok(&["ip", "netns", "add", &pair.plant])?;
        let out = run(&[
            "ip",
            "link",
            "add",
            &pair.veth_controller,
            "netns",
            &pair.controller,
            "type",
            "veth",
            "peer",
            "name",
            &pair.veth_plant,
            "netns",
            &pair.plant,
        ])?;
        if !out.status.success() {
            return Err(NetnsError::Unavailable(format!(
                "cannot create a veth pair ({}): {}",
                out.status,
                String::from_utf8_lossy(&out.stderr).trim()
            )));
        }
        for (ns, veth, addr) in
            [(&pair.controller, &pair.veth_controller, Self::CONTROLLER_ADDR), (&pair.plant, &pair.veth_plant, Self::PLANT_ADDR)]
        {
            run_ok(&["ip", "-n", ns, "link", "set", "lo", "up"])?;
            run_ok(&["ip", "-n", ns, "addr", "add", &format!("{addr}/24"), "dev", veth])?;
            run_ok(&["ip", "-n", ns, "link", "set", veth, "up"])?;
        }
        Ok(pair)
    }

    /// The namespace's name (for `ip netns exec NAME …`).
    pub fn name(&self, side: Side) -> &str {
        match side {
            Side::Controller => &self.controller,
            Side::Plant => &self.plant,
        }
    }

    /// The address of `side`'s end of the veth link.
    pub fn addr(side: Side) -> Ipv4Addr {
        match side {
            Side::Controller => Self::CONTROLLER_ADDR,
            Side::Plant => Self::PLANT_ADDR,
        }
    }

    /// A command that runs `program` inside `side`'s namespace (`ip netns exec`); the caller adds
    /// arguments, I/O and spawns it. The child keeps the namespace alive until it exits, so the
    /// test must end its children before the pair is dropped.
    pub fn command(&self, side: Side, program: impl AsRef<std::ffi::OsStr>) -> Command {
        let mut cmd = Command::new("ip");
        cmd.args(["netns", "exec", self.name(side)]).arg(program);
        cmd
    }

    /// Move the calling thread into `side`'s namespace (setns): sockets it creates afterwards
    /// belong to that namespace (the fault forwarder's, `crate::fault_forwarder`). Only this
    /// thread changes namespace.
    pub fn enter(&self, side: Side) -> Result<(), NetnsError> {
        enter_namespace(self.name(side))
    }

    /// Cut (`up = false`) or restore the link: `ip link set … down|up` on the plant's end (the
    /// controller's end loses its carrier with it).
    pub fn set_link(&self, up: bool) -> Result<(), NetnsError> {
        run_ok(&["ip", "-n", &self.plant, "link", "set", &self.veth_plant, if up { "up" } else { "down" }])
    }

    /// Whether the plant's end of the link is up (administratively), as `ip link` reports it.
    pub fn link_is_up(&self) -> Result<bool, NetnsError> {
        let out = run(&["ip", "-n", &self.plant, "-o", "link", "show", &self.veth_plant])?;
        if !out.status.success() {
            return Err(NetnsError::Command {
                command: format!("ip -n {} link show {}", self.plant, self.veth_plant),
                detail: String::from_utf8_lossy(&out.stderr).trim().to_string(),
            });
        }
        let text = String::from_utf8_lossy(&out.stdout);
        Ok(text.contains("state UP") || text.contains(",UP"))
    }
}

/// Move the calling thread into the named namespace (`/var/run/netns/NAME`, where `ip netns add`
/// mounts it).
pub fn enter_namespace(name: &str) -> Result<(), NetnsError> {
    let path = format!("/var/run/netns/{name}");
    let file = std::fs::File::open(&path).map_err(|error| NetnsError::Enter { namespace: name.to_string(), error })?;
    // SAFETY: a valid descriptor of a network namespace file; setns changes only this thread.
    if unsafe { libc::setns(file.as_raw_fd(), libc::CLONE_NEWNET) } != 0 {
        return Err(NetnsError::Enter { namespace: name.to_string(), error: std::io::Error::last_os_error() });
    }
    Ok(())
}

impl Drop for NetnsPair {
    fn drop(&mut self) {
        // Deleting a namespace deletes the veth end inside it, and with it its peer.
        for ns in [&self.controller, &self.plant] {
            if let Err(e) = run_ok(&["ip", "netns", "del", ns]) {
                eprintln!("netns clean-up: {e}");
            }
        }
    }
}

/// The pair, or `None` after printing why the test is skipped.
pub fn pair_or_skip(test: &str) -> Option<NetnsPair> {
    match NetnsPair::create() {
        Ok(pair) => Some(pair),
        Err(NetnsError::Unavailable(why)) => {
            eprintln!("SKIPPED {test}: network namespaces are unavailable here ({why}); run the test as root on Linux");
            None
        }
        Err(e) => panic!("{test}: setting up the network namespaces failed: {e}"),
    }
}
