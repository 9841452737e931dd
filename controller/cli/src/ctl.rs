//! `madrpc ctl --loop NAME …`: the client of a running loop's live commands (docs/protocol.md
//! §11). Sends one request on `madrpc/<loop>/command`, waits for the reply and prints it as JSON.

use serde_json::{json, Value};
use shared_types::clock::mono_ns;
use shared_types::transport::{CommandClient, Link, TransportKind};
use shared_types::{
    reply_state, CommandKind, CommandReply, CommandRequest, LoopName, RefusalCode, ReplyStatus, NOT_APPLIED, STEP_PATH_NAMES,
};
use std::io::Write as _;
use std::time::Duration;

/// Exit codes of `madrpc ctl` (the README lists them).
pub mod exit {
    /// The command was accepted (for `status`: the state was read).
    pub const ACCEPTED: u8 = 0;
    /// Transport or I/O error.
    pub const ERROR: u8 = 1;
    /// Usage error (an unknown key, a value that is not a number).
    pub const USAGE: u8 = 2;
    /// No controller serves the loop, or none answered within `--timeout`.
    pub const NO_CONTROLLER: u8 = 4;
    /// The controller refused the command (the JSON says why).
    pub const REFUSED: u8 = 6;
}

/// Build the request of `kind` from `key=value` arguments (`limits`, `tune`).
pub fn request_from_assignments(kind: CommandKind, assignments: &[String]) -> Result<CommandRequest, String> {
    let names = kind.arg_names();
    let mut req = CommandRequest::new(kind, 0, 0);
    for a in assignments {
        let Some((key, value)) = a.split_once('=') else {
            return Err(format!("`{a}`: expected KEY=VALUE with KEY one of {}", names.join(", ")));
        };
        let Some(i) = names.iter().position(|n| *n == key.trim()) else {
            return Err(format!("`{key}`: unknown key of `{}` (expected one of {})", kind.as_str(), names.join(", ")));
        };
        let v: f64 = value.trim().parse().map_err(|_| format!("`{key}` = `{value}`: not a number"))?;
        if req.arg(i).is_some() {
            return Err(format!("`{key}` given twice"));
        }
        req = req.with_arg(i, v);
    }
    if assignments.is_empty() {
        return Err(format!(
            "`{}` needs at least one of {}",
            kind.as_str(),
            names.iter().map(|n| format!("{n}=…")).collect::<Vec<_>>().join(", ")
        ));
    }
    Ok(req)
}

/// The reply as the JSON `madrpc ctl` prints.
pub fn reply_json(loop_name: &str, kind: CommandKind, r: &CommandReply) -> Value {
    let opt_k = |k: u64| if k == NOT_APPLIED { Value::Null } else { json!(k) };
    let accepted = r.status == ReplyStatus::Accepted as u32;
    let paths: serde_json::Map<String, Value> = STEP_PATH_NAMES.iter().zip(r.paths).map(|(n, c)| ((*n).to_owned(), json!(c))).collect();
    let mut j = json!({
        "loop": loop_name,
        "command": kind.as_str(),
        "status": if accepted { "accepted" } else { "refused" },
        "code": RefusalCode::from_u32(r.code).map_or("unknown", |c| c.as_str()),
        "message": r.message_text(),
        "applied_k": opt_k(r.applied_k),
        "session": format!("{:#x}", r.header.session),
        "k": opt_k(r.k),
        "y": r.y, "r": r.r, "u": r.u,
    });
    if accepted {
        j["state"] = json!({
            "held": r.state & reply_state::HELD != 0,
            "ramping": r.state & reply_state::RAMPING != 0,
            "rebuilding": r.state & reply_state::REBUILDING != 0,
            "stopping": r.state & reply_state::STOPPING != 0,
            "setpoint_overridden": r.state & reply_state::SETPOINT_OVERRIDDEN != 0,
        });
        j["paths"] = Value::Object(paths);
        let [p50, p99, p999, max] = r.latency_ns;
        j["latency_ns"] = json!({ "p50": p50, "p99": p99, "p999": p999, "max": max });
        let [received, handled, rejected, lost, timeouts, refused] = r.faults;
        j["faults"] = json!({
            "received": received, "handled": handled, "rejected": rejected,
            "lost_samples": lost, "timeouts": timeouts, "commands_refused": refused,
        });
    }
    j
}

/// Send `request` to loop `loop_name`, print the reply as JSON; the exit code.
pub fn main(loop_name: &LoopName, request: CommandRequest, timeout: Duration, transport: &TransportKind) -> u8 {
    let kind = CommandKind::from_u32(request.command).unwrap_or(CommandKind::Status);
    if let Err(e) = shared_types::signal::install_termination_handler() {
        eprintln!("error: {e}");
        return exit::ERROR;
    }
    let link = match Link::open(transport, &format!("madrpc-ctl-{loop_name}-{}", std::process::id())) {
        Ok(n) => n,
        Err(e) => {
            eprintln!("error: {e}");
            return exit::ERROR;
        }
    };
    // the same name over both transports: `madrpc/<loop>/command`
    let client = match CommandClient::open_on(&link, &loop_name.services().command) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: loop `{loop_name}`: {e}");
            return exit::NO_CONTROLLER;
        }
    };
    let seq = u64::from(std::process::id()) << 16;
    let mut req = request;
    req.header.seq = seq;
    req.header.stamp_ns = mono_ns();
    match client.request(&req, mono_ns() + timeout.as_nanos() as u64) {
        Err(e) => {
            eprintln!("error: {e}");
            exit::ERROR
        }
        Ok(None) => {
            eprintln!("error: no reply from the controller of loop `{loop_name}` within {timeout:?}");
            exit::NO_CONTROLLER
        }
        Ok(Some(r)) => {
            if let Err(e) = r.check() {
                eprintln!("error: {e}");
                return exit::ERROR;
            }
            // A closed stdout (`| head`) is not an error of the command.
            let text = serde_json::to_string_pretty(&reply_json(loop_name.as_str(), kind, &r)).unwrap_or_default();
            let _ = writeln!(std::io::stdout(), "{text}");
            if r.status == ReplyStatus::Accepted as u32 {
                exit::ACCEPTED
            } else {
                exit::REFUSED
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn assignments_name_their_key() {
        let r = request_from_assignments(CommandKind::Tune, &["wo=12".into(), "p=30".into()]).unwrap();
        assert_eq!((r.arg(0), r.arg(3), r.arg(1)), (Some(12.0), Some(30.0), None));
        assert_eq!(r.check(), Ok(CommandKind::Tune));
        let l = request_from_assignments(CommandKind::Limits, &["u_min=-5".into(), "du_max=0.5".into()]).unwrap();
        assert_eq!((l.arg(0), l.arg(3)), (Some(-5.0), Some(0.5)));
        for (bad, says) in [("x=1", "unknown key"), ("wo", "KEY=VALUE"), ("wo=abc", "not a number")] {
            let e = request_from_assignments(CommandKind::Tune, &[bad.into()]).unwrap_err();
            assert!(e.contains(says), "{bad}: {e}");
        }
        assert!(request_from_assignments(CommandKind::Tune, &["wo=1".into(), "wo=2".into()]).unwrap_err().contains("twice"));
        assert!(request_from_assignments(CommandKind::Limits, &[]).is_err());
    }
}
