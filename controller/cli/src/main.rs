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
        /// Also write the closed-loop figure of the run, `fig.png` and `fig.svg`, into the folder.
        #[arg(long)]
        plot: bool,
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
    /// List the built-in scenarios.
    Scenarios,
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
    /// Wake-up strategy: `spin` (busy-poll, lowest latency, burns a core) or `event`.
    #[arg(long, default_value = "event")]
    wait: shared_types::WaitStrategy,
    /// Output folder (default: a fresh folder under ./runs/).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Do not spawn `plant-process`: wait for a plant (any language) speaking the protocol of
    /// docs/protocol.md on the same loop.
    #[arg(long)]
    external_plant: bool,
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
    /// Also write the closed-loop figure of the run, `fig.png` and `fig.svg`, into the folder.
    #[arg(long)]
    plot: bool,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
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
        Command::Run(a) => madrpc_cli::runtime::cli::run(a.into_options()?),
        Command::Reproduce { out, quick } => madrpc_cli::reproduce::main(out, quick),
        Command::Bench { which } => bench::run(which),
        Command::Sim { scenario, controller, out, backend, plot } => {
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
        if !(self.qp_budget > 0.0 && self.qp_budget <= 1.0) {
            return Err(format!("--qp-budget = {}: must be in (0, 1] (a share of Ts_wall)", self.qp_budget).into());
        }
        if self.lost_after == 0 {
            return Err("--lost-after = 0: must be >= 1".into());
        }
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
            wait: self.wait,
            out,
            external_plant: self.external_plant,
            loop_name,
            settings,
            connect_timeout: self.connect_timeout,
            max_restarts: self.restart_plant,
            plant_args,
            cpu: self.cpu,
            plant_cpu: self.plant_cpu,
            fifo: self.fifo,
            mlock: self.mlock,
            plot: self.plot,
        })
    }
}
