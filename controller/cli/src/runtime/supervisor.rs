//! The plant process as a child of `madrpc run`: started, watched, restarted after a crash
//! (up to a limit), and stopped cleanly at the end.

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// The `plant-process` executable next to the running `madrpc` (cargo puts both binaries of
/// the workspace in one folder), or on `PATH`.
pub fn plant_executable() -> PathBuf {
    let name = format!("plant-process{}", std::env::consts::EXE_SUFFIX);
    if let Ok(me) = std::env::current_exe() {
        for dir in [me.parent(), me.parent().and_then(Path::parent)].into_iter().flatten() {
            let p = dir.join(&name);
            if p.is_file() {
                return p;
            }
        }
    }
    PathBuf::from(name)
}

pub struct PlantChild {
    exe: PathBuf,
    args: Vec<OsString>,
    child: Child,
    pub restarts: u32,
    pub max_restarts: u32,
    pub exits: Vec<String>,
}

impl PlantChild {
    pub fn spawn(exe: PathBuf, args: Vec<OsString>, max_restarts: u32) -> std::io::Result<PlantChild> {
        let child = Self::start(&exe, &args)?;
        Ok(PlantChild { exe, args, child, restarts: 0, max_restarts, exits: Vec::new() })
    }

    fn start(exe: &Path, args: &[OsString]) -> std::io::Result<Child> {
        Command::new(exe).args(args).stdin(Stdio::null()).spawn().map_err(|e| {
            std::io::Error::new(
                e.kind(),
                format!("cannot start the plant process {}: {e} (build it with `cargo build -p plant-process`)", exe.display()),
            )
        })
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Still running? Records how it ended otherwise.
    pub fn alive(&mut self) -> bool {
        match self.child.try_wait() {
            Ok(None) => true,
            Ok(Some(status)) => {
                if self.exits.len() <= self.restarts as usize {
                    self.exits.push(describe(status));
                }
                false
            }
            Err(_) => false,
        }
    }

    /// Start a new plant process after the previous one died, if restarts are left.
    pub fn restart(&mut self) -> std::io::Result<bool> {
        if self.alive() || self.restarts >= self.max_restarts {
            return Ok(false);
        }
        self.child = Self::start(&self.exe, &self.args)?;
        self.restarts += 1;
        Ok(true)
    }

    /// Ask the plant to stop now (SIGTERM: it publishes END_OF_RUN | INTERRUPTED and exits).
    pub fn terminate(&mut self) {
        if self.alive() {
            // SAFETY: plain kill(2) on our own child's pid.
            unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
        }
    }

    /// Wait for the plant to exit by itself (it ends after END_OF_RUN); after `grace`, ask it to
    /// stop (SIGTERM), then kill it.
    pub fn finish(&mut self, grace: Duration) -> Option<ExitStatus> {
        let t0 = Instant::now();
        let mut termed = false;
        loop {
            if let Ok(Some(st)) = self.child.try_wait() {
                return Some(st);
            }
            if t0.elapsed() > grace && !termed {
                // SAFETY: plain kill(2) on our own child's pid.
                unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
                termed = true;
            }
            if t0.elapsed() > grace * 2 + Duration::from_secs(2) {
                let _ = self.child.kill();
                return self.child.wait().ok();
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

/// A plant child is never left behind by its controller: dropped while still running (an error
/// or a panic of the loop that owns it, e.g. a loop thread of `madrpc serve`), it is stopped as
/// [`PlantChild::finish`] stops it.
impl Drop for PlantChild {
    fn drop(&mut self) {
        if self.alive() {
            self.terminate();
            self.finish(Duration::from_millis(500));
        }
    }
}

fn describe(status: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exited with code {c}"),
        (None, Some(s)) => format!("killed by signal {s}"),
        _ => "ended".to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plant_child_still_running_when_dropped_is_stopped_and_reaped() {
        let child = PlantChild::spawn(PathBuf::from("sleep"), vec!["30".into()], 0).unwrap();
        let pid = child.pid() as libc::pid_t;
        drop(child);
        // SAFETY: signal 0 only checks whether the (reaped) pid still exists.
        let exists = unsafe { libc::kill(pid, 0) } == 0;
        assert!(!exists, "the dropped child {pid} is still there");
    }
}
