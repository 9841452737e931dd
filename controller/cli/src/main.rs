//! The `madrpc` command.

use clap::{Parser, Subcommand};
use madrpc::config::BackendKind;
use madrpc::factory::ControllerKind;
use madrpc::metrics;
use madrpc_cli::{bench, loops, report};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(name = "madrpc", version, about = "Modified Active Disturbance Rejection Predictive Control")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Closed loop in one process (plant and controller, no IPC): prints the metrics and writes
    /// trace.csv and metrics.json.
    Sim {
        /// Built-in scenario name or path to a scenario TOML file.
        #[arg(long, default_value = "dcmotor")]
        scenario: String,
        /// Controller to run.
        #[arg(long, default_value = "madrpc")]
        controller: ControllerKind,
        /// Output folder (default: a fresh folder under ./runs/).
        #[arg(long)]
        out: Option<PathBuf>,
        /// QP backend of MADRPC (overrides the scenario's `[controller.madrpc] backend`).
        #[arg(long)]
        backend: Option<BackendKind>,
        /// Refuse a loop file whose run would need more memory than this (estimated before
        /// anything is allocated), e.g. `512M`, `8GiB`.
        #[arg(long, default_value = "2GiB", value_parser = shared_types::number::parse_bytes)]
        max_memory: u64,
        /// Also write the closed-loop figure of the run, `fig.png` and `fig.svg`, into the folder.
        #[arg(long)]
        plot: bool,
    },
    /// Convert a binary trace (`madrpc run --trace-format bin`: trace.bin) into the trace.csv the
    /// CSV writer would have written.
    TraceConvert {
        /// The binary trace.
        input: PathBuf,
        /// The CSV to write (`-`: standard output).
        output: PathBuf,
    },
    /// Latency benchmarks.
    Bench {
        #[command(subcommand)]
        which: bench::BenchCommand,
    },
    /// Controller and plant as separate processes over iceoryx2 shared memory: spawns
    /// `plant-process` (or waits for an external plant), runs the deadline-aware loop, and writes
    /// trace.csv, metrics.json, latency.json and .hgrm histograms.
    Run(RunArgs),
    /// Several named loops in one controller process, one thread per loop (each a loop file,
    /// its plant spawned or external, its own output folder): per-loop reports and a service
    /// summary (service.json and a table). SIGINT/SIGTERM stop every loop.
    Serve {
        /// The service file (TOML: `[service]` and one `[[loops]]` table per loop).
        #[arg(long)]
        config: PathBuf,
        /// Output folder (default: the service file's `out`, else a fresh folder under ./runs/).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// The paper's comparison: every scenario with every controller the paper compares on it;
    /// writes metrics.json, report.md, per-run traces and PNG figures.
    Reproduce {
        /// Output folder.
        #[arg(long, default_value = "reproduce")]
        out: PathBuf,
        /// Quick variant (CI): shorter CSTR experiment and checks, every row still reported.
        #[arg(long)]
        quick: bool,
    },
    /// Identify the plant of a loop file by a safe open-loop test over the sample protocol (or
    /// from a recorded CSV), fit the modified plant, choose and check a tuning, and write
    /// DIR/tuned.toml, DIR/identification.json and DIR/identification.png.
    Identify(IdentifyArgs),
    /// Live commands to a running loop (`madrpc run --loop NAME`): prints the reply as JSON.
    Ctl(CtlArgs),
    /// Make a plant of this machine (iceoryx2, the protocol of docs/protocol.md, any language)
    /// reachable by a controller on another machine over Zenoh: forwards the loop's samples both
    /// ways until SIGINT/SIGTERM and reports what it added (a build with `--features zenoh`).
    Bridge(BridgeArgs),
    /// List the built-in scenarios.
    Scenarios,
}

#[derive(clap::Args)]
struct CtlArgs {
    /// The loop to command (as given to `madrpc run --loop`).
    #[arg(long = "loop", default_value = shared_types::DEFAULT_LOOP_NAME)]
    loop_name: String,
    /// How long to wait for the reply (a tune is answered when the new controller is in place).
    #[arg(long, default_value = "5s", value_parser = shared_types::duration::parse_duration)]
    timeout: std::time::Duration,
    #[command(flatten)]
    transport: madrpc_cli::transport_args::TransportArgs,
    #[command(subcommand)]
    command: CtlCommand,
}

#[derive(clap::Args)]
struct BridgeArgs {
    /// The local loop (the plant's `--loop`); the same name on the Zenoh side.
    #[arg(long = "loop", default_value = shared_types::DEFAULT_LOOP_NAME)]
    loop_name: String,
    /// Listen for the controller on this endpoint, `tcp/ADDR:PORT` or `udp/ADDR:PORT` (repeatable).
    #[arg(long)]
    listen: Vec<String>,
    /// Connect to the controller's endpoint (repeatable).
    #[arg(long)]
    connect: Vec<String>,
    /// A Zenoh configuration file (JSON5; e.g. TLS and access control, docs/protocol.md §10a).
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    /// `event` (block until a sample comes; little CPU) or `spin` (busy-poll both sides).
    #[arg(long, default_value = "event")]
    wait: shared_types::WaitStrategy,
    /// End once the plant's end-of-run measurement was forwarded (else: until SIGINT/SIGTERM).
    #[arg(long)]
    exit_after_run: bool,
    /// Write the report (counts, added latency) as JSON to this file.
    #[arg(long)]
    report: Option<PathBuf>,
}

#[cfg(feature = "zenoh")]
fn bridge(a: BridgeArgs) -> u8 {
    let loop_name = match shared_types::LoopName::new(&a.loop_name) {
        Ok(l) => l,
        Err(e) => {
            eprintln!("error: --loop: {e}");
            return 2;
        }
    };
    if a.wait == shared_types::WaitStrategy::Hybrid {
        eprintln!("error: --wait hybrid: the bridge waits on two transports at once; use event or spin");
        return 2;
    }
    if a.listen.is_empty() && a.connect.is_empty() && a.zenoh_config.is_none() {
        eprintln!("error: madrpc bridge needs --listen, --connect or --zenoh-config (explicit endpoints only)");
        return 2;
    }
    let opts = madrpc_cli::bridge::BridgeOptions {
        loop_name: loop_name.clone(),
        zenoh: shared_types::transport::ZenohEndpoints { listen: a.listen, connect: a.connect, config_file: a.zenoh_config },
        wait: a.wait,
        exit_after_run: a.exit_after_run,
    };
    eprintln!("madrpc bridge: loop `{}` between iceoryx2 and Zenoh ({} wait)", loop_name.as_str(), a.wait);
    match madrpc_cli::bridge::run(&opts) {
        Ok(report) => {
            eprintln!("{}", report.summary(&loop_name));
            if let Some(path) = &a.report {
                let text = serde_json::to_string_pretty(&report.to_json()).expect("a JSON value serialises");
                if let Err(e) = std::fs::write(path, text) {
                    eprintln!("error: write {}: {e}", path.display());
                    return 1;
                }
            }
            0
        }
        Err(e) => {
            eprintln!("error: {e}");
            1
        }
    }
}

#[cfg(not(feature = "zenoh"))]
fn bridge(_: BridgeArgs) -> u8 {
    eprintln!("error: madrpc bridge carries a loop over Zenoh: this build has no Zenoh transport (build with `--features zenoh`)");
    2
}

#[derive(Subcommand)]
enum CtlCommand {
    /// The loop's state: k, y, r, u, path counts, the last interval's latency percentiles, faults.
    Status,
    /// Override the loop file's reference schedule from the next sample on.
    Setpoint {
        /// The new reference.
        #[arg(allow_hyphen_values = true)]
        r: f64,
        /// Ramp to it at this rate (output units per time unit) instead of a step.
        #[arg(long)]
        ramp: Option<f64>,
    },
    /// New input limits `u_min=… u_max=… du_min=… du_max=…` (each optional), inside the plant's hard limits.
    Limits {
        #[arg(required = true, allow_hyphen_values = true)]
        assignments: Vec<String>,
    },
    /// New tuning `wo=… gamma=… lambda=… p=… c=…` (each optional), checked by the start-up rules,
    /// swapped in bumplessly.
    Tune {
        #[arg(required = true, allow_hyphen_values = true)]
        assignments: Vec<String>,
    },
    /// Apply the last input from the next sample on (the observer keeps running).
    Hold,
    /// End a hold.
    Resume,
    /// End the run (as SIGTERM; the report is written).
    Stop,
}

fn ctl(a: CtlArgs) -> u8 {
    use madrpc_cli::ctl::{exit, request_from_assignments};
    use shared_types::{CommandKind, CommandRequest};
    let loop_name = match shared_types::LoopName::new(&a.loop_name) {
        Ok(l) => l,
        Err(e) => {
            eprintln!("error: --loop: {e}");
            return exit::USAGE;
        }
    };
    let transport = match a.transport.kind() {
        Ok(t) => t,
        Err(e) => {
            eprintln!("error: {e}");
            return exit::USAGE;
        }
    };
    let request = match a.command {
        CtlCommand::Status => Ok(CommandRequest::new(CommandKind::Status, 0, 0)),
        CtlCommand::Setpoint { r, ramp } => {
            let req = CommandRequest::new(CommandKind::Setpoint, 0, 0).with_arg(0, r);
            Ok(match ramp {
                Some(v) => req.with_arg(1, v),
                None => req,
            })
        }
        CtlCommand::Limits { assignments } => request_from_assignments(CommandKind::Limits, &assignments),
        CtlCommand::Tune { assignments } => request_from_assignments(CommandKind::Tune, &assignments),
        CtlCommand::Hold => Ok(CommandRequest::new(CommandKind::Hold, 0, 0)),
        CtlCommand::Resume => Ok(CommandRequest::new(CommandKind::Resume, 0, 0)),
        CtlCommand::Stop => Ok(CommandRequest::new(CommandKind::Stop, 0, 0)),
    };
    match request {
        Ok(r) if r.check().is_ok() => madrpc_cli::ctl::main(&loop_name, r, a.timeout, &transport),
        Ok(r) => {
            eprintln!("error: {}", r.check().unwrap_err());
            exit::USAGE
        }
        Err(e) => {
            eprintln!("error: {e}");
            exit::USAGE
        }
    }
}

#[derive(clap::Args)]
struct IdentifyArgs {
    /// Built-in scenario name or path to the loop file (its plant, Ts, u_ss and limits).
    #[arg(long)]
    scenario: String,
    /// Do not spawn `plant-process`: drive a plant (any language) speaking the protocol.
    #[arg(long)]
    external_plant: bool,
    /// Loop name: namespaces the iceoryx2 services.
    #[arg(long = "loop", default_value = shared_types::DEFAULT_LOOP_NAME)]
    loop_name: String,
    /// Output folder (default: a fresh folder under ./runs/).
    #[arg(long)]
    out: Option<PathBuf>,
    /// `lockstep` or `realtime` (for the test and the check run).
    #[arg(long, default_value = "lockstep")]
    mode: shared_types::Mode,
    /// Real-time sample period (default: the loop's Ts).
    #[arg(long, value_parser = shared_types::duration::parse_duration)]
    ts_wall: Option<std::time::Duration>,
    /// Wake-up strategy: `spin`, `event` or `hybrid`.
    #[arg(long, default_value = "event")]
    wait: shared_types::WaitStrategy,
    /// Test signal: `step`, `doublet`, `prbs` or `staircase` (across the setpoint range; a
    /// plant whose gain or dynamics change with the operating point). Default: a step, and a
    /// staircase after it when the closed-loop check shows the plant changes over the setpoint
    /// range (a step's prediction off by more than 25 %, or a segment that does not settle).
    #[arg(long)]
    signal: Option<madrpc::identify::Signal>,
    /// Test amplitude (input units; default 10 % of the input range).
    #[arg(long, allow_hyphen_values = true)]
    du: Option<f64>,
    /// Output guard `MIN:MAX` (either side may be empty; default the loop file's y_min, y_max).
    #[arg(long, allow_hyphen_values = true)]
    y_guard: Option<String>,
    /// Longest test, in the loop's time unit (default: the loop file's duration).
    #[arg(long)]
    max_duration: Option<f64>,
    /// Target closed-loop settling time (2 %), in the loop's time unit (default: from the fit).
    #[arg(long)]
    settle: Option<f64>,
    /// Skip the closed-loop check on the real plant.
    #[arg(long)]
    no_verify: bool,
    /// Fit a recorded experiment (CSV with `u` and `y` columns) instead of running a test.
    #[arg(long, requires = "ts")]
    from_csv: Option<PathBuf>,
    /// Sample time of the CSV rows.
    #[arg(long)]
    ts: Option<f64>,
    /// How long to wait for the plant's hello.
    #[arg(long, default_value = "60s", value_parser = shared_types::duration::parse_duration)]
    connect_timeout: std::time::Duration,
    #[command(flatten)]
    transport: madrpc_cli::transport_args::TransportArgs,
}

fn parse_guard(s: &str) -> Result<(Option<f64>, Option<f64>), String> {
    let (a, b) = s.split_once(':').ok_or_else(|| format!("--y-guard {s:?}: expected MIN:MAX (either may be empty)"))?;
    let p = |v: &str| -> Result<Option<f64>, String> {
        if v.trim().is_empty() {
            Ok(None)
        } else {
            v.trim().parse::<f64>().map(Some).map_err(|_| format!("--y-guard: {v:?} is not a number"))
        }
    };
    let (lo, hi) = (p(a)?, p(b)?);
    if let (Some(l), Some(h)) = (lo, hi) {
        if l >= h {
            return Err(format!("--y-guard {s:?}: MIN must be < MAX"));
        }
    }
    Ok((lo, hi))
}

#[derive(clap::Args)]
struct RunArgs {
    /// Built-in scenario name or path to a scenario TOML file.
    #[arg(long, default_value = "dcmotor")]
    scenario: String,
    /// Controller to run.
    #[arg(long, default_value = "madrpc")]
    controller: ControllerKind,
    /// `lockstep` (deterministic: the plant waits for each answer) or `realtime` (the plant runs
    /// on its own clock every Ts_wall and holds the input when an answer is late).
    #[arg(long, default_value = "realtime")]
    mode: shared_types::Mode,
    /// Real-time sample period, e.g. `1ms`, `100us`, `0.05s` (default: the scenario's Ts).
    #[arg(long, value_parser = shared_types::duration::parse_duration)]
    ts_wall: Option<std::time::Duration>,
    /// Wake-up strategy: `spin` (busy-poll, lowest latency, burns a core; refused when the
    /// plant child is pinned to the controller's CPU), `event`, or `hybrid` (sleep until shortly
    /// before each sample's instant, poll, then the event wait; asks for SCHED_FIFO 50 in real
    /// time unless --fifo is given). Default: `hybrid` in real time, `event` in lockstep.
    #[arg(long)]
    wait: Option<shared_types::WaitStrategy>,
    /// Output folder (default: a fresh folder under ./runs/).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Do not spawn `plant-process`: wait for a plant (any language) speaking the protocol of
    /// docs/protocol.md on the same loop.
    #[arg(long)]
    external_plant: bool,
    /// Take the loop over from a controller that still runs (it then exits with code 6);
    /// without it a running plant is taken over only when its controller is gone
    /// (docs/protocol.md §5).
    #[arg(long, requires = "external_plant")]
    take_over: bool,
    /// Loop name: namespaces the iceoryx2 services so several loops can coexist.
    #[arg(long = "loop", default_value = shared_types::DEFAULT_LOOP_NAME)]
    loop_name: String,
    /// Share of Ts_wall the QP may use in real-time mode.
    #[arg(long, default_value_t = 0.5)]
    qp_budget: f64,
    /// Consecutive rejected or missing samples after which the plant is declared lost.
    #[arg(long, default_value_t = 3)]
    lost_after: u32,
    /// Measurements with |y| above this are rejected as implausible.
    #[arg(long, default_value_t = 1e9)]
    y_plausible: f64,
    /// How long to wait for the plant's hello.
    #[arg(long, default_value = "60s", value_parser = shared_types::duration::parse_duration)]
    connect_timeout: std::time::Duration,
    /// How many times a crashed plant child is restarted.
    #[arg(long, default_value_t = 3)]
    restart_plant: u32,
    /// Consecutive missing actuations after which the plant's watchdog moves to the safe input.
    #[arg(long)]
    watchdog_misses: Option<u32>,
    /// Pin the controller to this CPU.
    #[arg(long)]
    cpu: Option<usize>,
    /// Pin the plant child to this CPU.
    #[arg(long)]
    plant_cpu: Option<usize>,
    /// SCHED_FIFO priority (1..=99) for both processes, when permitted (reported when refused).
    #[arg(long, value_parser = clap::value_parser!(i32).range(1..=99))]
    fifo: Option<i32>,
    /// Lock both processes' memory (mlockall), when permitted (reported when refused).
    #[arg(long)]
    mlock: bool,
    /// Refuse a loop file whose run would need more memory than this (estimated before
    /// anything is allocated), e.g. `512M`, `8GiB`.
    #[arg(long, default_value = "2GiB", value_parser = shared_types::number::parse_bytes)]
    max_memory: u64,
    /// Also write the closed-loop figure of the run, `fig.png` and `fig.svg`, into the folder
    /// (keeps the trace in memory: bounded runs only).
    #[arg(long)]
    plot: bool,
    /// `unbounded`: an open-ended run (the plant child is started with `--duration unbounded`;
    /// an external plant must announce one); it runs until SIGINT/SIGTERM or the plant's end.
    #[arg(long, value_parser = parse_run_length)]
    duration: Option<RunLength>,
    /// File format of the streamed trace: `csv` (trace.csv) or `bin` (trace.bin, compact;
    /// `madrpc trace-convert` makes the CSV).
    #[arg(long, default_value = "csv")]
    trace_format: madrpc_cli::runtime::stream::TraceFormat,
    /// Start a new trace file (trace.1.csv, trace.2.csv, …) when one would exceed this many MB
    /// (10^6 bytes); default: one file.
    #[arg(long)]
    trace_max_mb: Option<f64>,
    /// Keep only the newest N trace parts (with --trace-max-mb): the oldest is deleted when a
    /// new part opens, and the deleted parts and rows are counted in the report.
    #[arg(long, value_name = "N")]
    trace_keep: Option<u32>,
    /// Interval of the latency snapshots while the run runs (latency.json, latency.hlog).
    #[arg(long, default_value = "10s", value_parser = shared_types::duration::parse_duration)]
    report_every: std::time::Duration,
    /// No status line on stderr while the loop runs.
    #[arg(long)]
    quiet: bool,
    #[command(flatten)]
    transport: madrpc_cli::transport_args::TransportArgs,
}

/// `--duration` of `madrpc run`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RunLength {
    Unbounded,
}

fn parse_run_length(s: &str) -> Result<RunLength, String> {
    match s {
        "unbounded" => Ok(RunLength::Unbounded),
        _ => Err(format!("--duration {s:?}: only `unbounded` (the loop file's duration is the default)")),
    }
}

fn main() -> ExitCode {
    use madrpc_cli::runtime::cli::{exit, exit_code};
    let cli = Cli::parse();
    if let Command::Ctl(a) = cli.command {
        return ExitCode::from(ctl(a));
    }
    if let Command::Bridge(a) = cli.command {
        return ExitCode::from(bridge(a));
    }
    if let Command::Run(a) = cli.command {
        let code = match a.into_options() {
            Ok(opts) => madrpc_cli::runtime::cli::run(opts).unwrap_or_else(|e| {
                eprintln!("error: {e}");
                exit_code(&e)
            }),
            Err(e) => {
                eprintln!("error: {e}");
                exit::ERROR
            }
        };
        return ExitCode::from(code);
    }
    if let Command::Serve { config, out } = cli.command {
        return ExitCode::from(madrpc_cli::serve::main(&config, out));
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(exit::ERROR)
        }
    }
}

fn run(cli: Cli) -> Result<(), Box<dyn std::error::Error>> {
    match cli.command {
        Command::Scenarios => {
            for name in plant_process::scenarios::builtin_names() {
                let s = loops::builtin(name)?;
                println!("{name:<20} {}", s.description);
            }
            Ok(())
        }
        Command::Run(_) | Command::Ctl(_) | Command::Bridge(_) | Command::Serve { .. } => unreachable!("handled in main"),
        Command::Identify(a) => {
            let loop_name = shared_types::LoopName::new(&a.loop_name).map_err(|e| format!("--loop: {e}"))?;
            if a.from_csv.is_some() && a.external_plant {
                return Err("--from-csv and --external-plant exclude each other".into());
            }
            if let Some(ts) = a.ts {
                if !(ts > 0.0 && ts.is_finite()) {
                    return Err(format!("--ts = {ts}: must be a finite number > 0").into());
                }
            }
            let out = match a.out {
                Some(d) => d,
                None => report::fresh_run_dir(&format!("identify-{}", a.scenario.replace(['/', '.'], "_")))?,
            };
            madrpc_cli::identify::main(madrpc_cli::identify::IdentifyOptions {
                scenario_arg: a.scenario,
                external_plant: a.external_plant,
                loop_name,
                out,
                mode: a.mode,
                ts_wall: a.ts_wall,
                wait: a.wait,
                signal: a.signal.unwrap_or(madrpc::identify::Signal::Step),
                staircase_if_needed: a.signal.is_none(),
                du: a.du,
                y_guard: a.y_guard.as_deref().map(parse_guard).transpose()?.unwrap_or((None, None)),
                max_duration: a.max_duration,
                settle: a.settle,
                verify: !a.no_verify,
                from_csv: a.from_csv.map(|p| (p, a.ts.unwrap_or(f64::NAN))),
                connect_timeout: a.connect_timeout,
                transport: a.transport.kind()?,
            })
        }
        Command::TraceConvert { input, output } => {
            let mut r = std::io::BufReader::new(std::fs::File::open(&input).map_err(|e| format!("{}: {e}", input.display()))?);
            let rows = if output.as_os_str() == "-" {
                madrpc::trace_binary::to_csv(&mut r, &mut std::io::BufWriter::new(std::io::stdout().lock()))
            } else {
                let f = std::fs::File::create(&output).map_err(|e| format!("{}: {e}", output.display()))?;
                madrpc::trace_binary::to_csv(&mut r, &mut std::io::BufWriter::new(f))
            }
            .map_err(|e| format!("{}: {e}", input.display()))?;
            if output.as_os_str() != "-" {
                eprintln!("{rows} rows: {} -> {}", input.display(), output.display());
            }
            Ok(())
        }
        Command::Reproduce { out, quick } => madrpc_cli::reproduce::main(out, quick),
        Command::Bench { which } => bench::run(which),
        Command::Sim { scenario, controller, out, backend, max_memory, plot } => {
            loops::set_max_memory(max_memory);
            let mut scenario = loops::load(&scenario)?;
            if let Some(b) = backend {
                if !b.apply_to(&mut scenario) {
                    return Err(format!("--backend: scenario `{}` has no [controller.madrpc] table", scenario.name).into());
                }
            }
            let (trace, warnings, counts) = loops::simulate_counted(&scenario, controller)?;
            for w in warnings {
                eprintln!("warning: {w}");
            }
            let mut m = metrics::compute(&scenario, controller.as_str(), &trace);
            m.audit = m.audit.with_solver_counts(counts);
            let dir = match out {
                Some(d) => d,
                None => report::fresh_run_dir(&format!("sim-{}-{}", scenario.name, controller.as_str()))?,
            };
            report::write_run(&dir, &trace, &m)?;
            if plot {
                madrpc_cli::reproduce::figures::closed_loop_figure(&dir.join("fig"), &scenario, &[(controller.as_str(), &trace)])?;
            }
            print!("{}", report::metrics_table(&m, &scenario.time_unit));
            println!("wrote {}", dir.display());
            Ok(())
        }
    }
}

impl RunArgs {
    fn into_options(self) -> Result<madrpc_cli::runtime::RunOptions, Box<dyn std::error::Error>> {
        let loop_name = shared_types::LoopName::new(&self.loop_name).map_err(|e| format!("--loop: {e}"))?;
        madrpc_cli::loops::set_max_memory(self.max_memory);
        madrpc_cli::loops::set_trace_streamed(!self.plot);
        let max_part_bytes = match self.trace_max_mb {
            None => None,
            Some(mb) if mb.is_finite() && mb > 0.0 && mb * 1e6 >= 4096.0 => Some((mb * 1e6) as u64),
            Some(mb) => return Err(format!("--trace-max-mb = {mb}: must be a number >= 0.004096 (4096 bytes)").into()),
        };
        match (self.trace_keep, max_part_bytes) {
            (Some(0), _) => return Err("--trace-keep = 0: must be >= 1 (the part being written is kept)".into()),
            (Some(n), None) => return Err(format!("--trace-keep = {n} needs --trace-max-mb (without rotation there is one part)").into()),
            _ => {}
        }
        if !(self.qp_budget > 0.0 && self.qp_budget <= 1.0) {
            return Err(format!("--qp-budget = {}: must be in (0, 1] (a share of Ts_wall)", self.qp_budget).into());
        }
        if self.lost_after == 0 {
            return Err("--lost-after = 0: must be >= 1".into());
        }
        let wait = self.wait.unwrap_or_else(|| shared_types::rt::default_wait(self.mode == shared_types::Mode::Realtime));
        let out = match self.out {
            Some(d) => d,
            None => report::fresh_run_dir(&format!("run-{}-{}", self.scenario.replace(['/', '.'], "_"), self.controller.as_str()))?,
        };
        let mut plant_args = Vec::new();
        if let Some(n) = self.watchdog_misses {
            plant_args.push("--watchdog-misses".into());
            plant_args.push(n.to_string().into());
        }
        let settings = madrpc_cli::runtime::session::LoopSettings {
            qp_budget_share: self.qp_budget,
            lost_after: self.lost_after,
            y_plausible: self.y_plausible,
            ..Default::default()
        };
        Ok(madrpc_cli::runtime::RunOptions {
            scenario_arg: self.scenario,
            controller: self.controller,
            mode: self.mode,
            ts_wall: self.ts_wall,
            wait,
            out,
            external_plant: self.external_plant,
            take_over: self.take_over,
            fresh_run_only: false,
            loop_name,
            settings,
            connect_timeout: self.connect_timeout,
            max_restarts: self.restart_plant,
            plant_args,
            cpu: self.cpu,
            plant_cpu: self.plant_cpu,
            fifo: shared_types::rt::fifo_for(wait, self.mode == shared_types::Mode::Realtime, self.fifo),
            mlock: self.mlock,
            plot: self.plot,
            unbounded: self.duration == Some(RunLength::Unbounded),
            stream: madrpc_cli::runtime::stream::StreamOptions {
                format: self.trace_format,
                max_part_bytes,
                keep_parts: self.trace_keep,
                report_every: self.report_every,
                status_every: self.report_every.min(madrpc_cli::runtime::stream::STATUS_EVERY),
                quiet: self.quiet,
                ..Default::default()
            },
            transport: self.transport.kind()?,
            plant_connect: None,
        })
    }
}
