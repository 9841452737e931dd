//! The `madrpc` command.

use clap::{Parser, Subcommand};
use madrpc::config::BackendKind;
use madrpc::factory::ControllerKind;
use madrpc::{bench, metrics, report, sim};
use plant_process::Scenario;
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
        #[arg(long, value_enum, default_value = "madrpc")]
        controller: ControllerKind,
        /// Output folder (default: a fresh folder under ./runs/).
        #[arg(long)]
        out: Option<PathBuf>,
        /// QP backend of MADRPC (overrides the scenario's `[controller.madrpc] backend`).
        #[arg(long, value_enum)]
        backend: Option<BackendKind>,
    },
    /// Latency benchmarks.
    Bench {
        #[command(subcommand)]
        which: bench::BenchCommand,
    },
    /// List the built-in scenarios.
    Scenarios,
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
            for name in Scenario::builtin_names() {
                let s = Scenario::builtin(name)?;
                println!("{name:<20} {}", s.description);
            }
            Ok(())
        }
        Command::Bench { which } => bench::run(which),
        Command::Sim { scenario, controller, out, backend } => {
            let mut scenario = Scenario::load(&scenario)?;
            if let Some(b) = backend {
                if !b.apply_to(&mut scenario) {
                    return Err(format!("--backend: scenario `{}` has no [controller.madrpc] table", scenario.name).into());
                }
            }
            let (trace, warnings) = sim::run(&scenario, controller)?;
            for w in warnings {
                eprintln!("warning: {w}");
            }
            let m = metrics::compute(&scenario, controller.as_str(), &trace);
            let dir = match out {
                Some(d) => d,
                None => report::fresh_run_dir(&format!("sim-{}-{}", scenario.name, controller.as_str()))?,
            };
            report::write_run(&dir, &trace, &m)?;
            print!("{}", report::metrics_table(&m, &scenario.time_unit));
            println!("wrote {}", dir.display());
            Ok(())
        }
    }
}
