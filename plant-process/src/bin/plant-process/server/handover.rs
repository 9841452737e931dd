//! Who controls the plant, and how a new controller takes the loop over (docs/protocol.md §5):
//! state requests are answered with a re-sent PlantHello carrying the current state; a
//! ControllerHello of the session from a new node is accepted when the controller in charge is
//! gone (its process died, or it missed `silence` samples in a row) or the newcomer asks to take
//! over; every decision is announced with a re-sent PlantHello.

use shared_types::transport::{Origin, PlantPorts, TransportError};
use shared_types::{Announce, ControllerHello, PlantHello};

/// ControllerHellos read per look (bounded work per sample).
pub const HELLOS_PER_LOOK: usize = 4;

/// The controller in charge and the hand-shake counters.
#[derive(Debug, Clone)]
pub struct Seat {
    /// Node that published the accepted hello: only its actuations are applied.
    pub node: u128,
    pub pid: i32,
    pub hello: ControllerHello,
    /// The plant's own hello, re-sent with the state and the reason of each announcement.
    pub plant_hello: PlantHello,
    /// Accepted hand-shakes (the first one included).
    pub handshakes: u64,
    /// Refused hand-shakes (the controller in charge was alive and no take-over was asked).
    pub refused: u64,
    /// Hand-shakes accepted with the take-over flag while the previous controller was alive.
    pub take_overs: u64,
    /// State requests answered.
    pub state_requests: u64,
    /// Processes seen subscribing to the measurements while they were not the controller in
    /// charge (nor this plant), in the order first seen.
    pub foreign_subscribers: Vec<i32>,
}

/// The plant's state announced in a re-sent hello.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantState {
    pub k: u64,
    pub y: f64,
    pub u_applied: f64,
    /// Consecutive samples without a valid actuation of the controller in charge.
    pub consecutive_misses: u32,
}

impl Seat {
    pub fn new(hello: ControllerHello, origin: Origin, plant_hello: PlantHello) -> Seat {
        Seat {
            node: origin.node,
            pid: origin.pid,
            hello,
            plant_hello,
            handshakes: 1,
            refused: 0,
            take_overs: 0,
            state_requests: 0,
            foreign_subscribers: Vec::new(),
        }
    }

    /// Re-send the plant's hello with `state` and the reason.
    pub fn announce(&mut self, ports: &PlantPorts, why: Announce, state: PlantState) -> Result<(), TransportError> {
        let h = &mut self.plant_hello;
        h.header.seq += 1;
        h.header.stamp_ns = shared_types::clock::mono_ns();
        h.k = state.k;
        h.y = state.y;
        h.u_applied = state.u_applied;
        h.controller_pid = self.pid.max(0) as u32;
        h.announce = why as u32;
        ports.hello.send(h)?;
        Ok(())
    }

    /// Record the measurement subscribers that are neither this plant nor the controller in
    /// charge; returns the ones not seen before. Called at the moments a foreign reader matters
    /// (start, before a change of controller, the first foreign actuation, end), not per sample:
    /// a subscriber that came and went between two surveys is not seen.
    pub fn survey(&mut self, ports: &PlantPorts) -> Vec<i32> {
        let me = std::process::id() as i32;
        let mut new = Vec::new();
        for p in ports.measurement.subscriber_pids() {
            if p != me && p != self.pid && !self.foreign_subscribers.contains(&p) {
                self.foreign_subscribers.push(p);
                new.push(p);
            }
        }
        new
    }

    /// Read up to [`HELLOS_PER_LOOK`] ControllerHellos and act on each; `silence` is the
    /// number of consecutive misses after which the controller in charge counts as gone (0 =
    /// never).
    pub fn look(&mut self, ports: &PlantPorts, state: PlantState, silence: u32, loop_name: &str) -> Result<(), TransportError> {
        let mut answered_request = false;
        for _ in 0..HELLOS_PER_LOOK {
            let Some((h, origin)) = ports.controller_hello.try_receive_from()? else { break };
            if h.check().is_err() {
                continue;
            }
            if h.is_state_request() {
                if !answered_request {
                    answered_request = true;
                    self.state_requests += 1;
                    self.announce(ports, Announce::State, state)?;
                }
                continue;
            }
            if h.header.session != self.plant_hello.header.session || origin.node == self.node {
                continue;
            }
            let old_alive = pid_alive(self.pid);
            let old_silent = silence > 0 && state.consecutive_misses >= silence;
            if h.takes_over() || !old_alive || old_silent {
                if old_alive && !old_silent {
                    self.take_overs += 1;
                }
                let why = if !old_alive {
                    "the previous controller is gone"
                } else if old_silent {
                    "the previous controller is silent"
                } else {
                    "it asked to take over"
                };
                eprintln!(
                    "plant-process: controller `{}` ({origin}) said hello at sample {}: it controls loop `{loop_name}` from now on ({why})",
                    h.controller_name(),
                    state.k
                );
                // Who read the loop under the controller that is leaving (the newcomer among them).
                for p in self.survey(ports) {
                    eprintln!("plant-process: warning: a foreign process subscribes to the measurements of loop `{loop_name}`: pid {p}");
                }
                self.node = origin.node;
                self.pid = origin.pid;
                self.hello = h;
                self.handshakes += 1;
                self.announce(ports, Announce::Accepted, state)?;
            } else {
                self.refused += 1;
                eprintln!(
                    "plant-process: REFUSED the hand-shake of controller `{}` ({origin}) at sample {}: controller pid {} is alive and in control (a new controller must pass --take-over)",
                    h.controller_name(),
                    state.k,
                    self.pid
                );
                self.announce(ports, Announce::Refused, state)?;
            }
        }
        Ok(())
    }
}

/// Whether process `pid` runs (exists and is not a zombie).
pub fn pid_alive(pid: i32) -> bool {
    if pid <= 0 {
        return false;
    }
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        // `pid (comm) S ...`: the state follows the last `)`.
        Ok(s) => s.rsplit_once(')').and_then(|(_, rest)| rest.trim_start().chars().next()).is_some_and(|c| c != 'Z' && c != 'X'),
        Err(_) => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pid_alive_sees_this_process_and_not_a_reaped_child_or_a_zombie() {
        assert!(pid_alive(std::process::id() as i32));
        assert!(!pid_alive(0) && !pid_alive(-3));
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let pid = child.id() as i32;
        // a zombie until reaped
        for _ in 0..500 {
            if !pid_alive(pid) {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
        assert!(!pid_alive(pid), "an exited, unreaped child is a zombie: not alive");
        child.wait().unwrap();
        assert!(!pid_alive(pid));
    }
}
