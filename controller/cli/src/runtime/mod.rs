//! `madrpc run`: the controller and the plant as separate processes over iceoryx2 (the
//! product's shape). The controller side: hand-shake, the deadline-aware loop of docs/method.md §5a with
//! latency histograms, fault handling (lost, late, bad or duplicate samples; a plant that dies
//! and comes back), supervision of the plant child, and the run's report.

pub mod cli;
pub mod command;
pub mod latency;
pub mod plant_clock;
pub mod session;
pub mod stream;
pub mod supervisor;

use crate::loops::build_controller;
use latency::{LatencyReport, LatencySet, Percentiles};
use madrpc::control::StepPath;
use madrpc::metrics::OnlineMetrics;
use madrpc::trace::Trace;
use madrpc::ControllerKind;
use serde_json::{json, Value};
use session::{EventLog, FaultCounters, LoopEvent, LoopSettings, Session, SessionEnd};
use shared_types::clock::mono_ns;
use shared_types::transport::{controller_node_name, ControllerPorts, Origin, TransportKind, ZenohEndpoints};
use shared_types::Scenario;
use shared_types::{
    controller_hello_flags, encode_name, Announce, ControllerHello, Header, LoopName, MessageKind, Mode, PlantHello, WaitStrategy,
};
use std::ffi::OsString;
use std::path::PathBuf;
use std::time::Duration;
use supervisor::PlantChild;

/// Everything `madrpc run` is told.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Built-in scenario name or path (passed on to the plant child as given).
    pub scenario_arg: String,
    pub controller: ControllerKind,
    pub mode: Mode,
    /// Real-time sample period; default the scenario's `Ts` in real time.
    pub ts_wall: Option<Duration>,
    pub wait: WaitStrategy,
    pub out: PathBuf,
    pub external_plant: bool,
    /// Take the loop over even from a controller that still runs (docs/protocol.md §5).
    pub take_over: bool,
    /// Only a plant that starts a run (its first hello, `Announce::Start`) opens a session: no
    /// state request, never a take-over of a running plant. `madrpc identify` needs each of its
    /// runs (the experiment, the check) from the plant's initial state; a plant still serving
    /// the previous run, which that run left early, is not one to continue.
    pub fresh_run_only: bool,
    pub loop_name: LoopName,
    pub settings: LoopSettings,
    /// How long to wait for a plant to announce itself.
    pub connect_timeout: Duration,
    /// How many times a crashed plant child is restarted.
    pub max_restarts: u32,
    /// Extra arguments for the plant child (e.g. `--watchdog-misses 5`).
    pub plant_args: Vec<OsString>,
    /// Pin the controller / the plant child to these CPUs.
    pub cpu: Option<usize>,
    pub plant_cpu: Option<usize>,
    /// SCHED_FIFO priority for both processes, when permitted.
    pub fifo: Option<i32>,
    /// mlockall in both processes, when permitted.
    pub mlock: bool,
    /// Also write `fig.png` and `fig.svg` of the run into `out`.
    pub plot: bool,
    /// An open-ended run (`--duration unbounded`): the plant announces
    /// [`shared_types::UNBOUNDED_SAMPLES`] and the loop runs until a signal or the plant's end.
    pub unbounded: bool,
    /// The streamed trace and the watch of the run (`--trace-format`, `--trace-max-mb`,
    /// `--report-every`, `--quiet`).
    pub stream: stream::StreamOptions,
    /// iceoryx2 (default) or Zenoh with its endpoints (`--transport`, docs/protocol.md §12).
    pub transport: TransportKind,
    /// Zenoh with a spawned plant: the endpoint the plant connects to instead of the controller's
    /// first `--listen` (e.g. a relay or a fault-injecting forwarder in front of it).
    pub plant_connect: Option<String>,
}

/// Errors that end `madrpc run`.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    Scenario(#[from] shared_types::ScenarioError),
    #[error(transparent)]
    Plant(#[from] shared_types::PlantError),
    #[error(transparent)]
    Config(#[from] madrpc::config::ConfigError),
    #[error(transparent)]
    Transport(#[from] shared_types::TransportError),
    #[error("incompatible plant: {0}")]
    IncompatiblePlant(shared_types::ProtocolError),
    #[error("the plant announced {field} = {plant}, but scenario `{scenario}` says {ours}: start both with the same scenario")]
    ScenarioMismatch { scenario: String, field: &'static str, plant: String, ours: String },
    #[error(
        "loop `{loop_name}` is already served by another plant process ({who}): refusing to control a plant this run did not start (stop it, choose another --loop, or pass --external-plant to control it)"
    )]
    ForeignPlant { loop_name: String, who: String },
    #[error("no plant announced itself on loop `{loop_name}` within {timeout:?}{hint}")]
    NoPlant { loop_name: String, timeout: Duration, hint: String },
    #[error(
        "scenario `{scenario}` has `model = \"external\"`: there is no plant to start; start your plant process and pass --external-plant"
    )]
    ExternalModel { scenario: String },
    #[error("{option} cannot be used with an open-ended run (--duration unbounded): {why}")]
    UnboundedOption { option: &'static str, why: &'static str },
    #[error("cannot take over loop `{loop_name}` at sample {k}: controller `{controller}`: {reason}")]
    CannotTakeOver { loop_name: String, k: u64, controller: String, reason: &'static str },
    /// Busy-polling on both sides of one CPU (`shared_types::rt::spin_on_one_cpu`).
    #[error("refusing the run: {0}")]
    SpinOnOneCpu(String),
    #[error("{0}")]
    Io(#[from] std::io::Error),
}

/// What a finished run reports.
pub struct RunSummary {
    pub out: PathBuf,
    pub time_unit: String,
    /// The last session's rows, kept in memory only when asked ([`stream::StreamOptions::keep_rows`],
    /// `--plot`); else empty (the trace is on disk).
    pub trace: Trace,
    /// Rows of the last session (steps answered or predicted through).
    pub samples: u64,
    /// What the trace writer did (rows written and dropped, the files).
    pub stream: stream::StreamOutcome,
    pub metrics: madrpc::metrics::Metrics,
    pub latency: LatencyReport,
    pub faults: FaultCounters,
    pub sessions: u32,
    pub end: &'static str,
    pub events: Vec<String>,
    /// The loop's histograms (ns).
    pub histograms: LatencySet,
}

fn same(a: f64, b: f64) -> bool {
    a == b || (a - b).abs() <= 1e-12 * a.abs().max(b.abs())
}

/// The plant must run the scenario the controller was configured for.
fn check_hello_matches(h: &PlantHello, s: &Scenario, unbounded: bool) -> Result<(), RunError> {
    let expected = if unbounded { shared_types::UNBOUNDED_SAMPLES } else { s.n_samples() as u64 };
    if h.n_samples != expected {
        let show = |n: u64| if n == shared_types::UNBOUNDED_SAMPLES { "unbounded (an open-ended run)".to_owned() } else { n.to_string() };
        let hint = if unbounded {
            " (this run was started with --duration unbounded)"
        } else if h.n_samples == shared_types::UNBOUNDED_SAMPLES {
            " (pass --duration unbounded to control an open-ended run)"
        } else {
            ""
        };
        return Err(RunError::ScenarioMismatch {
            scenario: s.name.clone(),
            field: "n_samples",
            plant: show(h.n_samples),
            ours: format!("{}{hint}", show(expected)),
        });
    }
    let l = s.limits.bounds();
    let checks: [(&'static str, f64, f64); 6] = [
        ("ts", h.ts, s.ts),
        ("u_ss", h.u_ss, s.u_ss),
        ("u_min", h.u_min, l.u_min),
        ("u_max", h.u_max, l.u_max),
        ("du_min", h.du_min, l.du_min),
        ("du_max", h.du_max, l.du_max),
    ];
    for (field, plant, ours) in checks {
        if !same(plant, ours) {
            return Err(RunError::ScenarioMismatch { scenario: s.name.clone(), field, plant: plant.to_string(), ours: ours.to_string() });
        }
    }
    Ok(())
}

/// Wait for a PlantHello of a session other than `previous` that opens a hand-shake: a plant
/// waiting for its first controller (`Start`), or a running plant's answer to our state request
/// (`State`, stamped after `requested_ns`; docs/protocol.md §5), and check it. The caller
/// answers with [`say_hello`] once its controller is ready. `Ok(None)`: time-out, signal, or
/// the plant child died.
#[allow(clippy::too_many_arguments)]
fn handshake(
    ports: &ControllerPorts,
    scenario: &Scenario,
    any_length: bool,
    unbounded: bool,
    previous: Option<u64>,
    requested_ns: u64,
    pending: Option<(PlantHello, Origin)>,
    timeout: Duration,
    alive: &mut dyn FnMut() -> bool,
    own_plant: Option<u32>,
    loop_name: &LoopName,
) -> Result<Option<(PlantHello, Origin)>, RunError> {
    let (hello, origin) = match pending {
        Some(h) => h,
        None => {
            let deadline = mono_ns() + timeout.as_nanos() as u64;
            let mut origin = Origin::default();
            // the plant's stamp on our clock (another host over Zenoh: docs/protocol.md §12)
            let mut clock = plant_clock::PlantClock::new(ports.link.transport() == "iceoryx2");
            let got = ports.plant_hello.poll_until_from(
                deadline,
                |h, o| {
                    origin = o;
                    clock.observe(h.header.stamp_ns, mono_ns());
                    let opens = match h.announce() {
                        Some(Announce::Start) => true,
                        Some(Announce::State) => clock.local(h.header.stamp_ns) >= requested_ns,
                        // the history of a running plant: not an invitation
                        _ => false,
                    };
                    opens && Some(h.header.session) != previous
                },
                || {
                    // Zenoh keeps no history: our state request again, for a plant that
                    // connected since (iceoryx2: its history to new subscribers).
                    let _ = ports.controller_hello.update_connections();
                    shared_types::signal::termination_requested().is_some() || !alive()
                },
            )?;
            match got.sample() {
                Some(h) => (h, origin),
                None => return Ok(None),
            }
        }
    };
    // A plant child we started must be the one that says hello: another plant already serving
    // the loop (its publisher refuses our child's) is not ours to control.
    if let Some(pid) = own_plant {
        if origin.pid != pid as i32 {
            return Err(RunError::ForeignPlant { loop_name: loop_name.to_string(), who: describe_pid(origin.pid) });
        }
    }
    hello.check().map_err(RunError::IncompatiblePlant)?;
    if any_length && hello.n_samples != shared_types::UNBOUNDED_SAMPLES {
        let s = Scenario { duration: (hello.n_samples.max(1) - 1) as f64 * scenario.ts, ..scenario.clone() };
        check_hello_matches(&hello, &s, false)?;
    } else {
        check_hello_matches(&hello, scenario, unbounded || any_length)?;
    }
    Ok(Some((hello, origin)))
}

/// Our ControllerHello for the session of `hello` (`session = 0`: a state request, §5).
/// Returns when it was sent.
fn say_hello(ports: &ControllerPorts, session: u64, controller_name: &str, wait: WaitStrategy, take_over: bool) -> Result<u64, RunError> {
    let ch = ControllerHello {
        header: Header::new(MessageKind::ControllerHello, session, 0, mono_ns()),
        pid: std::process::id(),
        wait: wait.code(),
        controller: encode_name(controller_name),
        flags: if take_over { controller_hello_flags::TAKE_OVER } else { 0 },
        _reserved0: 0,
    };
    ports.controller_hello.send(&ch)?;
    Ok(ch.header.stamp_ns)
}

/// `pid N (command line)` when /proc tells, else `pid N`.
pub fn describe_pid(pid: i32) -> String {
    match std::fs::read(format!("/proc/{pid}/cmdline")) {
        Ok(c) if !c.is_empty() => {
            let cmd: Vec<String> =
                c.split(|b| *b == 0).filter(|a| !a.is_empty()).map(|a| String::from_utf8_lossy(a).into_owned()).collect();
            format!("pid {pid}: {}", cmd.join(" "))
        }
        _ => format!("pid {pid}"),
    }
}

/// Process ids among `pids` that are neither ours nor the plant's (monitors or intruders).
fn foreign_pids(pids: Vec<i32>, known: &[i32]) -> Vec<i32> {
    let me = std::process::id() as i32;
    pids.into_iter().filter(|p| *p != me && !known.contains(p)).collect()
}

/// The controller's transport, and where a spawned plant connects (Zenoh only): the first
/// `--listen` endpoint (an unspecified address as `127.0.0.1`), or, without one, a free loopback
/// port the controller then listens on. A free port is found by binding port 0 and releasing
/// it, so another process could take it in between (the session then fails to open, and says so).
fn spawned_plant_endpoints(transport: &TransportKind, spawned: bool) -> Result<(TransportKind, Option<String>), RunError> {
    let TransportKind::Zenoh(ep) = transport else { return Ok((transport.clone(), None)) };
    if !spawned {
        return Ok((transport.clone(), None));
    }
    let mut ep: ZenohEndpoints = ep.clone();
    if ep.listen.is_empty() {
        if ep.config_file.is_some() {
            return Err(RunError::Io(std::io::Error::other(
                "--zenoh-config with a spawned plant: give --listen too, so the plant knows where to connect",
            )));
        }
        let port = std::net::TcpListener::bind(("127.0.0.1", 0))?.local_addr()?.port();
        ep.listen.push(format!("tcp/127.0.0.1:{port}"));
    }
    let first = &ep.listen[0];
    let connect = first.replacen("/0.0.0.0:", "/127.0.0.1:", 1).replacen("/[::]:", "/[::1]:", 1);
    Ok((TransportKind::Zenoh(ep), Some(connect)))
}

fn fmt_duration_arg(d: Duration) -> String {
    format!("{}ns", d.as_nanos())
}

/// A controller other than the loop file's (the identification experiment of `madrpc
/// identify`), driven by the same two-process loop.
pub struct CustomController<'a> {
    /// The name announced in the ControllerHello.
    pub name: &'static str,
    /// Builds the controller of a session from the plant's hello.
    pub build: &'a mut dyn FnMut(&PlantHello) -> Box<dyn madrpc::Controller>,
    /// Accept a plant of any run length (an external plant started with its own loop file):
    /// the experiment ends itself ([`madrpc::Controller::finished`]).
    pub any_length: bool,
}

/// Run the two-process loop to its end and write the report files into `opts.out`.
pub fn run(opts: &RunOptions) -> Result<RunSummary, RunError> {
    run_with(opts, None)
}

/// [`run`], with the loop file's controller or a [`CustomController`].
pub fn run_with(opts: &RunOptions, mut custom: Option<CustomController<'_>>) -> Result<RunSummary, RunError> {
    // Everything that can be refused is refused before any process starts (docs/method.md §2).
    let scenario = crate::loops::load(&opts.scenario_arg)?;
    if !opts.external_plant {
        if let Some(why) = shared_types::rt::spin_on_one_cpu(opts.wait, opts.cpu, opts.plant_cpu, shared_types::rt::allowed_cpus()) {
            return Err(RunError::SpinOnOneCpu(why));
        }
    }
    if scenario.is_external() && !opts.external_plant {
        return Err(RunError::ExternalModel { scenario: scenario.name.clone() });
    }
    if custom.is_none() {
        // The probe controller only checks the tuning; an external plant's first output is not
        // known before its hello (the session's controller is built from the hello's y0).
        let y0 = if scenario.is_external() { 0.0 } else { crate::loops::build_plant(&scenario)?.output() };
        let (probe, warnings) = build_controller(opts.controller, &scenario, y0)?;
        if probe.wants_plant_state() {
            return Err(RunError::Config(madrpc::config::ConfigError::new(
                format!("controller.{}.full_state", opts.controller.as_str()),
                true,
                "needs the plant's internal state, which the sample protocol does not carry: use `madrpc sim` for this controller, or set full_state = false",
            )));
        }
        for w in &warnings {
            eprintln!("warning: {w}");
        }
    }
    if opts.unbounded && opts.plot {
        return Err(RunError::UnboundedOption {
            option: "--plot",
            why: "the figure needs the whole trace in memory; plot the trace files instead",
        });
    }
    let controller_name = custom.as_ref().map_or(opts.controller.as_str(), |c| c.name);
    let any_length = custom.as_ref().is_some_and(|c| c.any_length);
    std::fs::create_dir_all(&opts.out)?;
    shared_types::signal::install_termination_handler()?;
    let rt = (opts.cpu.is_some() || opts.fifo.is_some() || opts.mlock).then(|| shared_types::rt::setup(opts.cpu, opts.fifo, opts.mlock));
    if let Some(rt) = &rt {
        eprintln!("madrpc: loop `{}`: real-time set-up: {rt}", opts.loop_name);
    }
    if opts.wait == WaitStrategy::Hybrid {
        // Timed sleeps close to their instant (default slack 50 µs; SCHED_FIFO has none).
        shared_types::clock::minimise_timer_slack();
    }
    // With a spawned plant over Zenoh the controller listens on loopback unless told otherwise;
    // the child connects to it (docs/protocol.md §12).
    let (transport, child_connect) = spawned_plant_endpoints(&opts.transport, !opts.external_plant)?;
    let child_connect = child_connect.map(|own| opts.plant_connect.clone().unwrap_or(own));
    let ports = ControllerPorts::open_with(&opts.loop_name, &controller_node_name(&opts.loop_name), opts.wait, &transport)?;
    // A plant already serving this loop would refuse our child's publishers: say so instead of
    // controlling it (docs/protocol.md §10).
    if !opts.external_plant {
        if let Some(pid) = ports.plant_hello.publisher_pids().first() {
            return Err(RunError::ForeignPlant { loop_name: opts.loop_name.to_string(), who: describe_pid(*pid) });
        }
    }

    // Live commands on madrpc/<loop>/command (docs/protocol.md §11).
    // Without them (another process holds the loop's command server) the loop still runs.
    let mut commands = match command::LiveCommands::open(&ports.link, &ports.names.command, &scenario, opts.controller, custom.is_none()) {
        Ok(c) => Some(c),
        Err(e) => {
            eprintln!("madrpc: warning: no live commands on loop `{}`: {e}", opts.loop_name);
            None
        }
    };

    // The trace streams to disk (never preallocated from the run's length); the writer thread
    // and its ring are set up here, before the first sample.
    let mut stream_opts = opts.stream.clone();
    stream_opts.keep_rows |= opts.plot;
    let (mut sink, writer) = stream::TraceWriter::start(&opts.out, stream_opts)?;
    let plant_report = opts.out.join("plant.json");
    let mut child = if opts.external_plant {
        None
    } else {
        let mut args: Vec<OsString> = vec![
            "--scenario".into(),
            opts.scenario_arg.clone().into(),
            "--loop".into(),
            opts.loop_name.as_str().into(),
            "--mode".into(),
            opts.mode.as_str().into(),
            "--wait".into(),
            opts.wait.as_str().into(),
            "--report".into(),
            plant_report.clone().into(),
        ];
        if let Some(d) = opts.ts_wall {
            args.push("--ts-wall".into());
            args.push(fmt_duration_arg(d).into());
        }
        if let Some(c) = opts.plant_cpu {
            args.push("--cpu".into());
            args.push(c.to_string().into());
        }
        if let Some(p) = opts.fifo {
            args.push("--fifo".into());
            args.push(p.to_string().into());
        }
        if opts.mlock {
            args.push("--mlock".into());
        }
        if opts.unbounded {
            args.push("--duration".into());
            args.push("unbounded".into());
        }
        if let Some(endpoint) = &child_connect {
            args.extend(["--transport".into(), "zenoh".into(), "--connect".into(), endpoint.into()]);
        }
        args.extend(opts.plant_args.iter().cloned());
        Some(PlantChild::spawn(supervisor::plant_executable(), args, opts.max_restarts)?)
    };

    let mut metrics = OnlineMetrics::new(&scenario, opts.controller.as_str());
    let mut latency = LatencySet::default();
    let mut faults = FaultCounters::default();
    let mut events = EventLog::with_capacity(256);
    let mut late_answers = 0u64;
    let mut sessions = 0u32;
    let mut previous: Option<u64> = None;
    let mut pending: Option<(PlantHello, Origin)> = None;
    let mut foreign_subscribers: Vec<i32> = Vec::new();
    let mut first_hello: Option<PlantHello> = None;
    let mut lost_to: Option<(u32, bool)> = None;
    // A plant already running answers a state request with its state (docs/protocol.md §5); a
    // plant still waiting for its first controller ignores it.
    let requested_ns = if opts.fresh_run_only {
        u64::MAX // no State hello is stamped after this: only a Start opens a session
    } else if opts.external_plant {
        say_hello(&ports, 0, controller_name, opts.wait, false)?
    } else {
        mono_ns()
    };
    let end: &'static str;
    loop {
        let own_plant = child.as_ref().map(|c| c.pid());
        let mut alive = || child.as_mut().is_none_or(|c| c.alive());
        let timeout = if sessions == 0 || opts.external_plant { opts.connect_timeout } else { Duration::from_secs(10) };
        let hello = handshake(
            &ports,
            &scenario,
            any_length,
            opts.unbounded,
            previous,
            requested_ns,
            pending.take(),
            timeout,
            &mut alive,
            own_plant,
            &opts.loop_name,
        );
        let hello = match hello {
            Err(e @ RunError::ForeignPlant { .. }) => {
                if let Some(c) = child.as_mut() {
                    c.terminate();
                    c.finish(Duration::from_secs(2));
                }
                return Err(e);
            }
            other => other?,
        };
        let Some((hello, plant_origin)) = hello else {
            if shared_types::signal::termination_requested().is_some() {
                end = "signal";
                break;
            }
            if let Some(c) = child.as_mut() {
                if c.restart()? {
                    continue;
                }
                if sessions == 0 {
                    return Err(RunError::NoPlant {
                        loop_name: opts.loop_name.to_string(),
                        timeout,
                        hint: format!(": the plant process {}", c.exits.last().cloned().unwrap_or_else(|| "did not answer".into())),
                    });
                }
                end = "plant_gone";
                break;
            }
            if sessions == 0 {
                return Err(RunError::NoPlant {
                    loop_name: opts.loop_name.to_string(),
                    timeout,
                    hint: " (start the plant with the same --loop, e.g. `plant-process --scenario ... --loop ...`)".into(),
                });
            }
            end = "plant_gone";
            break;
        };
        sessions += 1;
        previous = Some(hello.header.session);
        first_hello.get_or_insert(hello);
        sink.session = sessions;
        // The metrics are the last session's (a new plant run starts from its initial state).
        metrics = OnlineMetrics::new(&scenario, opts.controller.as_str());
        // A fresh controller per plant run: the new plant starts from its initial state, a
        // running one (a take-over) from the state its hello announces (docs/method.md §4).
        let mut controller = match custom.as_mut() {
            Some(c) => (c.build)(&hello),
            None => build_controller(opts.controller, &scenario, hello.y0)?.0,
        };
        // The observer/QP histograms of the loop: the step reads the clock (off by default).
        controller.set_step_timing(true);
        // Hybrid in real time: a twin for the warm-up's rehearsal (docs/protocol.md §4).
        let warm_up = opts.wait == WaitStrategy::Hybrid && hello.mode == Mode::Realtime as u32;
        let mut twin = if warm_up {
            Some(match custom.as_mut() {
                Some(c) => (c.build)(&hello),
                None => build_controller(opts.controller, &scenario, hello.y0)?.0,
            })
        } else {
            None
        };
        if let Some(t) = twin.as_mut() {
            // The rehearsal runs the step as the loop will (clock readings included).
            t.set_step_timing(true);
        }
        let resume =
            (hello.announce() == Some(Announce::State)).then_some(session::Resume { k: hello.k, y: hello.y, u_applied: hello.u_applied });
        if let Some(r) = resume {
            controller.initialise_at(r.y, r.u_applied).map_err(|reason| RunError::CannotTakeOver {
                loop_name: opts.loop_name.to_string(),
                k: r.k,
                controller: controller_name.to_owned(),
                reason,
            })?;
            eprintln!(
                "madrpc: taking over loop `{}` at sample {} (y = {}, applied u = {}){}",
                opts.loop_name,
                r.k,
                shared_types::number::readable(r.y),
                shared_types::number::readable(r.u_applied),
                if opts.take_over { " from a controller that still runs" } else { "" }
            );
            if let Some(t) = twin.as_mut() {
                let _ = t.initialise_at(r.y, r.u_applied);
            }
        }
        let hello_sent_ns = say_hello(&ports, hello.header.session, controller_name, opts.wait, opts.take_over)?;
        if opts.wait == WaitStrategy::Spin && shared_types::rt::shares_single_cpu_with(plant_origin.pid) {
            // Only an external plant can get here (an own plant child on our CPU is refused at start).
            eprintln!(
                "madrpc: warning: --wait spin, and the plant (pid {}) runs on this process's only CPU: the busy-polling starves it \
                 and nearly every sample will miss its deadline; use --wait hybrid or event, or pin them to different CPUs",
                plant_origin.pid
            );
        }
        let mut alive = || child.as_mut().is_none_or(|c| c.alive());
        for p in foreign_pids(ports.actuation.subscriber_pids(), &[plant_origin.pid]) {
            if !foreign_subscribers.contains(&p) {
                eprintln!(
                    "madrpc: warning: a foreign process subscribes to the actuations of loop `{}`: {}",
                    opts.loop_name,
                    describe_pid(p)
                );
                foreign_subscribers.push(p);
            }
        }
        let mut session = Session {
            ports: &ports,
            hello,
            plant_origin: Some(plant_origin),
            resume,
            hello_sent_ns,
            scenario: &scenario,
            settings: opts.settings,
            controller: &mut controller,
            rehearsal: twin.as_mut(),
            trace: &mut sink,
            metrics: &mut metrics,
            latency: &mut latency,
            faults: &mut faults,
            events: &mut events,
            late_answers: &mut late_answers,
            plant_alive: &mut alive,
            commands: commands.as_mut(),
        };
        match session.run()? {
            SessionEnd::Completed => {
                end = "completed";
                break;
            }
            SessionEnd::Interrupted => {
                end = "plant_interrupted";
                break;
            }
            SessionEnd::Signal(_) => {
                end = "signal";
                break;
            }
            SessionEnd::Stopped => {
                end = "stopped";
                break;
            }
            SessionEnd::ControllerDone => {
                end = "controller_done";
                break;
            }
            SessionEnd::NewSession(h, o) => pending = Some((h, o)),
            SessionEnd::LostLoop { controller_pid, refused } => {
                lost_to = Some((controller_pid, refused));
                end = if refused { "refused" } else { "taken_over" };
                break;
            }
            SessionEnd::PlantGone => {
                if let Some(c) = child.as_mut() {
                    if !c.alive() && !c.restart()? {
                        end = "plant_gone";
                        break;
                    }
                }
            }
        }
    }

    if let Some((pid, refused)) = lost_to {
        if refused {
            eprintln!(
                "madrpc: the plant of loop `{}` refused this controller: controller {} is alive and in control (pass --take-over to replace it)",
                opts.loop_name,
                describe_pid(pid as i32)
            );
        } else {
            eprintln!("madrpc: loop `{}` was taken over by controller {}: this controller stops", opts.loop_name, describe_pid(pid as i32));
        }
    }
    if faults.notification_flood() {
        eprintln!(
            "madrpc: warning: {} notifications for {} measurements on loop `{}`: another process floods the event service",
            faults.notifications, faults.received, opts.loop_name
        );
    }
    if faults.foreign > 0 {
        eprintln!("madrpc: warning: {} measurement(s) from a node other than the plant's were ignored", faults.foreign);
    }
    if end == "signal" || end == "controller_done" || end == "stopped" {
        if let Some(c) = child.as_mut() {
            c.terminate();
        }
    }
    let plant_exit = child.as_mut().map(|c| c.finish(Duration::from_secs(5)));
    let plant_json: Option<Value> =
        if child.is_some() { std::fs::read_to_string(&plant_report).ok().and_then(|t| serde_json::from_str(&t).ok()) } else { None };

    // The report: the last session's rows are the run (trace.csv); the writer renamed earlier
    // sessions' files to trace-session<N>.csv.
    let path_counts_all = sink.paths;
    let outcome = writer.finish(sink);
    if let Some(e) = &outcome.write_error {
        eprintln!("madrpc: warning: {e}");
    }
    let last = Trace { rows: outcome.kept.clone() };
    let metrics_rows = metrics.rows() as u64;
    let metrics = metrics.finish();
    let json = serde_json::to_string_pretty(&metrics).map_err(std::io::Error::other)?;
    std::fs::write(opts.out.join("metrics.json"), json + "\n")?;
    if opts.plot {
        crate::reproduce::figures::closed_loop_figure(&opts.out.join("fig"), &scenario, &[(opts.controller.as_str(), &last)])
            .map_err(|e| std::io::Error::other(format!("--plot: {e}")))?;
    }

    let mut histograms = vec![
        ("read".to_owned(), Percentiles::of(&latency.read)),
        ("observer".to_owned(), Percentiles::of(&latency.observer)),
        ("qp".to_owned(), Percentiles::of(&latency.qp)),
        ("compute".to_owned(), Percentiles::of(&latency.compute)),
        ("answer".to_owned(), Percentiles::of(&latency.answer)),
    ];
    if let Some(p) = plant_json.as_ref().and_then(|j| Percentiles::from_plant_json(&j["round_trip_ns"])) {
        histograms.push(("round_trip".to_owned(), p));
    }
    // The plant's cut of the round trip at the controller's stamps (diagnostic, docs/protocol.md §4).
    for seg in ["to_controller", "in_controller", "to_plant"] {
        if let Some(p) = plant_json.as_ref().and_then(|j| Percentiles::from_plant_json(&j["round_trip_segments_ns"][seg])) {
            histograms.push((format!("round_trip_{seg}"), p));
        }
    }
    let path_counts: Vec<(StepPath, u64)> = StepPath::ALL.iter().map(|p| (*p, path_counts_all[*p as usize])).collect();
    let event_lines: Vec<String> = events
        .events
        .iter()
        .map(|e| match e {
            LoopEvent::PlantLost { session, k, .. } => format!("plant lost (session {session:#x}) at sample {k}"),
            LoopEvent::PlantRecovered { session, k, .. } => format!("plant recovered (session {session:#x}) at sample {k}"),
            LoopEvent::Command { session, kind, k, code, present, args, .. } => {
                command::describe_event(*session, *kind, *k, *code, *present, args)
            }
        })
        .collect();
    let report = LatencyReport {
        mode: opts.mode.as_str().to_owned(),
        wait: opts.wait.as_str().to_owned(),
        ts_wall_ns: first_hello.map_or(0, |h| h.ts_wall_ns),
        histograms,
        late_answers,
        plant_misses: plant_json.as_ref().and_then(|j| j["actuations"]["missed"].as_u64()),
        path_counts,
        faults: json!({
            "counters": faults,
            "sessions": sessions,
            "plant_restarts": child.as_ref().map_or(0, |c| c.restarts),
            "plant_exits": child.as_ref().map(|c| c.exits.clone()).unwrap_or_default(),
            "plant_exit_status": plant_exit.flatten().map(|s| s.to_string()),
            "events": event_lines,
            "events_dropped": events.dropped,
            "commands": commands.as_ref().map(|c| c.counters),
            "every_command_counted": commands.as_ref().is_none_or(|c| c.counters.every_command_counted()),
            "end": end,
            "transport": ports.link.transport(),
            "every_sample_counted": faults.received == faults.classified(),
            "notification_flood": faults.notification_flood(),
            "foreign_subscribers": foreign_subscribers,
            "plant_watchdog": plant_json.as_ref().map(|j| j["watchdog"].clone()),
            "controller_rt": rt.as_ref().map(|r| r.to_string()),
            "trace": {
                "format": opts.stream.format.ext(),
                "rows_written": outcome.rows_written,
                "parts_deleted": outcome.parts_deleted,
                "rows_deleted": outcome.rows_deleted,
                "rows_dropped": outcome.rows_dropped,
                "files": outcome.files.iter().map(|f| f.file_name().map(|n| n.to_string_lossy().into_owned())).collect::<Vec<_>>(),
                "snapshots": outcome.snapshots,
                "write_error": outcome.write_error,
            },
            "controller_hybrid": (opts.wait == WaitStrategy::Hybrid).then(|| hybrid_json(&ports.measurement.hybrid_stats())),
        }),
    };
    std::fs::write(opts.out.join("latency.json"), serde_json::to_string_pretty(&report.to_json()).map_err(std::io::Error::other)? + "\n")?;
    latency::write_hgrms(&opts.out, &latency)?;
    Ok(RunSummary {
        out: opts.out.clone(),
        time_unit: scenario.time_unit.clone(),
        samples: metrics_rows,
        trace: last,
        stream: outcome,
        metrics,
        latency: report,
        faults,
        sessions,
        end,
        events: event_lines,
        histograms: latency,
    })
}

/// What the hybrid waits for measurements did (docs/protocol.md §4): the last margin, the
/// lateness envelope, the largest wake-up lateness, and how the waits ended.
pub fn hybrid_json(s: &shared_types::transport::HybridStats) -> Value {
    json!({
        "margin_ns": s.margin_ns,
        "envelope_ns": s.margin.envelope_ns(),
        "max_lateness_ns": s.margin.max_lateness_ns,
        "poll_after_ns": s.arrival.margin_ns(0),
        "max_arrival_lateness_ns": s.arrival.max_lateness_ns,
        "sleeps": s.sleeps,
        "polled": s.polled,
        "fallbacks": s.fallbacks,
        "warm_ups": s.warm_ups,
        "shared_cpu": s.shared_cpu,
    })
}
