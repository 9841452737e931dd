//! `plant-process`: serves one scenario's plant over iceoryx2 to a controller process.
//!
//! ```text
//! plant-process --scenario NAME|PATH [--loop NAME] [--mode lockstep|realtime] [--ts-wall DUR]
//!               [--wait spin|event|hybrid] [--watchdog-misses N] [--safe-input U] [--session ID]
//!               [--give-up DUR] [--start-timeout DUR] [--spin-margin DUR] [--report FILE]
//!               [--duration unbounded]
//!               [--transport iceoryx2|zenoh [--listen EP]... [--connect EP]... [--zenoh-config FILE]]
//! ```
//!
//! Exit codes: 0 run completed (or stopped by SIGINT/SIGTERM), 1 set-up error, 2 usage,
//! 3 incompatible controller (magic/version/fingerprint), 4 no controller / gave up waiting.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, ValueEnum};
use plant_process::scenarios;
use server::{RunSpec, ServerConfig};
use shared_types::duration::parse_duration;

mod server;
use shared_types::transport::WaitStrategy;
use shared_types::{LoopName, Mode};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum WaitArg {
    Spin,
    Event,
    Hybrid,
}

/// Serve a benchmark plant over iceoryx2 shared memory (see docs/protocol.md).
#[derive(Debug, Parser)]
#[command(name = "plant-process", version)]
struct Args {
    /// Built-in scenario name or path to a scenario TOML file.
    #[arg(long)]
    scenario: String,
    /// Loop name: the services are `madrpc/<loop>/...`.
    #[arg(long = "loop", default_value = shared_types::DEFAULT_LOOP_NAME)]
    loop_name: LoopName,
    /// Lockstep (deterministic, waits for every answer) or realtime (own clock).
    #[arg(long, default_value = "lockstep")]
    mode: Mode,
    /// Realtime: wall-clock sample period (`1ms`, `100us`, `0.05s`); default = Ts in real time.
    #[arg(long, value_parser = parse_duration)]
    ts_wall: Option<Duration>,
    /// How to wait for actuations: busy-poll, block on the event service, or `hybrid` (sleep
    /// until shortly before the expected answer, poll, then the event wait; its own schedule
    /// with an adaptive margin instead of --spin-margin; SCHED_FIFO 50 in real time unless
    /// --fifo is given). Default: `hybrid` in real time, `event` in lockstep.
    #[arg(long, value_enum)]
    wait: Option<WaitArg>,
    /// Consecutive missing actuations that engage the actuator watchdog (0 = never).
    #[arg(long, default_value_t = 5)]
    watchdog_misses: u32,
    /// Input the watchdog ramps to (default: the scenario's u_ss).
    #[arg(long, allow_negative_numbers = true)]
    safe_input: Option<f64>,
    /// Session id (decimal or 0x-hex); default: random.
    #[arg(long, value_parser = parse_session)]
    session: Option<u64>,
    /// Lockstep: give up after waiting this long for one actuation (exit code 4).
    #[arg(long, value_parser = parse_duration, default_value = "10s")]
    give_up: Duration,
    /// Wait this long for the controller's hello (exit code 4).
    #[arg(long, value_parser = parse_duration, default_value = "60s")]
    start_timeout: Duration,
    /// Realtime with --wait event: spin this long before each deadline for precision (hybrid
    /// adapts its own margin).
    #[arg(long, value_parser = parse_duration, default_value = "200us")]
    spin_margin: Duration,
    /// Write the JSON summary here and the round-trip distribution as FILE with extension .hgrm.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Pin the plant to this CPU.
    #[arg(long)]
    cpu: Option<usize>,
    /// Run under SCHED_FIFO at this priority (1..=99) when permitted.
    #[arg(long, value_parser = clap::value_parser!(i32).range(1..=99))]
    fifo: Option<i32>,
    /// Lock the plant's memory (mlockall) when permitted.
    #[arg(long)]
    mlock: bool,
    /// Refuse a loop file whose run would need more memory than this (estimated before anything
    /// is allocated), e.g. `512M`, `8GiB`.
    #[arg(long, default_value = "2GiB", value_parser = shared_types::number::parse_bytes)]
    max_memory: u64,
    /// `unbounded`: an open-ended run (the hello announces it, docs/protocol.md §6), served until
    /// SIGINT/SIGTERM; the setpoints and events of the loop file happen as scheduled, the last
    /// ones stay in force. Default: the loop file's `duration`.
    #[arg(long, value_parser = parse_run_length)]
    duration: Option<Unbounded>,
    /// `iceoryx2` (this machine, shared memory) or `zenoh` (over the network, docs/protocol.md
    /// §12; a build with the `zenoh` feature).
    #[arg(long, default_value = "iceoryx2")]
    transport: String,
    /// Zenoh: listen on this endpoint, `tcp/ADDR:PORT` or `udp/ADDR:PORT` (repeatable).
    #[arg(long)]
    listen: Vec<String>,
    /// Zenoh: connect to this peer, `tcp/HOST:PORT` (repeatable).
    #[arg(long)]
    connect: Vec<String>,
    /// Zenoh: a configuration file (JSON5); --listen/--connect replace its endpoints, multicast
    /// scouting is always off.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
}

/// `--duration unbounded`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Unbounded;

fn parse_run_length(s: &str) -> Result<Unbounded, String> {
    match s {
        "unbounded" => Ok(Unbounded),
        _ => Err(format!("--duration {s:?}: only `unbounded` (the loop file's duration is the default)")),
    }
}

/// Bytes the plant server keeps per event of the schedule (its share of the memory estimate; the
/// server keeps nothing per sample).
const PLANT_BYTES_PER_EVENT: u64 = 64;

fn parse_session(s: &str) -> Result<u64, String> {
    let v = if let Some(hex) = s.strip_prefix("0x").or_else(|| s.strip_prefix("0X")) { u64::from_str_radix(hex, 16) } else { s.parse() };
    match v {
        Ok(0) => Err("session id must not be 0".into()),
        Ok(v) => Ok(v),
        Err(e) => Err(format!("session id {s:?}: {e}")),
    }
}

fn main() -> ExitCode {
    let args = Args::parse();
    if let Err(e) = shared_types::signal::install_termination_handler() {
        eprintln!("plant-process: cannot install signal handlers: {e}");
        return ExitCode::from(1);
    }
    shared_types::clock::minimise_timer_slack();
    let lp = match scenarios::load(&args.scenario) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("plant-process: {e}");
            return ExitCode::from(1);
        }
    };
    let scenario = &lp.scenario;
    let parts = [("events".to_owned(), (scenario.events.len() as u64).saturating_mul(PLANT_BYTES_PER_EVENT))];
    if let Err(e) = shared_types::loop_file::check_memory(&format!("`{}`", args.scenario), &parts, args.max_memory) {
        eprintln!("plant-process: {e}");
        return ExitCode::from(1);
    }
    let spec = match RunSpec::from_scenario(scenario) {
        Ok(mut s) => {
            if args.duration.is_some() {
                s.n_samples = shared_types::UNBOUNDED_SAMPLES;
            }
            s
        }
        Err(e) => {
            eprintln!("plant-process: {e}");
            return ExitCode::from(e.exit_code() as u8);
        }
    };
    let mut plant = match lp.build() {
        Ok(p) => p,
        Err(e) => {
            eprintln!("plant-process: scenario `{}`: {e}", scenario.name);
            return ExitCode::from(1);
        }
    };
    let mode = args.mode;
    let mut cfg = ServerConfig::new(args.loop_name, mode);
    cfg.ts_wall = args.ts_wall;
    cfg.wait = match args.wait {
        Some(WaitArg::Spin) => WaitStrategy::Spin,
        Some(WaitArg::Event) => WaitStrategy::Event,
        Some(WaitArg::Hybrid) => WaitStrategy::Hybrid,
        None => shared_types::rt::default_wait(mode == Mode::Realtime),
    };
    cfg.watchdog_misses = args.watchdog_misses;
    cfg.safe_input = args.safe_input;
    if let Some(s) = args.session {
        cfg.session = s;
    }
    cfg.give_up = args.give_up;
    cfg.start_timeout = args.start_timeout;
    cfg.spin_margin = args.spin_margin;
    cfg.transport = match shared_types::transport::TransportKind::from_flags(&args.transport, args.listen, args.connect, args.zenoh_config)
    {
        Ok(t) => t,
        Err(e) => {
            eprintln!("plant-process: {e}");
            return ExitCode::from(2);
        }
    };

    let fifo = shared_types::rt::fifo_for(cfg.wait, mode == Mode::Realtime, args.fifo);
    if args.cpu.is_some() || fifo.is_some() || args.mlock {
        eprintln!("plant-process: real-time set-up: {}", shared_types::rt::setup(args.cpu, fifo, args.mlock));
    }
    eprintln!(
        "plant-process: serving scenario `{}` ({}) on loop `{}`, session {:#x}, {} / {}; waiting for a controller",
        spec.scenario,
        plant.model(),
        cfg.loop_name,
        cfg.session,
        mode.as_str(),
        cfg.wait
    );
    let outcome = match server::serve(plant.as_mut(), &spec, &cfg) {
        Ok(o) => o,
        Err(e) => {
            eprintln!("plant-process: {e}");
            return ExitCode::from(e.exit_code() as u8);
        }
    };
    eprintln!("{}", outcome.report.summary());
    if let Some(path) = &args.report {
        match outcome.report.write(path) {
            Ok(hgrm) => eprintln!("plant-process: report {} and {}", path.display(), hgrm.display()),
            Err(e) => {
                eprintln!("plant-process: cannot write report {}: {e}", path.display());
                return ExitCode::from(1);
            }
        }
    }
    if let server::StopReason::GaveUp { k } = outcome.report.stop {
        eprintln!("plant-process: gave up: no valid actuation for sample {k} within {:?}", cfg.give_up);
    }
    ExitCode::from(outcome.exit_code() as u8)
}
