//! The `madrpc` command.

use clap::{Parser, Subcommand};
use madrpc::factory::ControllerKind;
use madrpc::{metrics, report, sim};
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
        Command::Reproduce { out, quick } => madrpc::reproduce::main(out, quick),
        Command::Sim { scenario, controller, out } => {
            let scenario = Scenario::load(&scenario)?;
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
