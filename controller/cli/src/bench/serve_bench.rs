//! `madrpc bench serve`: how many loops one `madrpc serve` process hosts in real time. For each
//! count `N` of `--loops`, a service of `N` identical loops (the scenario stretched to `--steps`
//! samples, as `bench loop` does, each loop with its own spawned plant, placed round-robin on the
//! CPUs) runs at `--ts-wall`; the counts are measured in turn, `--repeat` rounds interleaved, so
//! that a change of the machine's load hits every count alike. The report gives each count's
//! per-loop deadline miss rate (the mean over its loops and rounds, and the worst loop's), round
//! trip and CPU share. The answer is the largest `N` whose mean per-loop miss rate is at most the
//! single loop's (`N = 1`, same run) plus one miss per run (`1 / steps`, so that a single loop
//! without any miss does not make every larger count fail on one miss).

use crate::runtime::session::LoopSettings;
use crate::serve::config::{LoopSpec, Placement, ServiceSpec};
use crate::serve::{self, LoopOutcome, ServiceSummary};
use madrpc::ControllerKind;
use shared_types::{LoopName, Mode, WaitStrategy};
use std::error::Error;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::Duration;

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// Scenario every loop runs (its setpoint pattern repeated over the run).
    #[arg(long, default_value = "dcmotor")]
    pub scenario: String,
    /// Loop counts to measure, comma-separated (1 is always measured first: the baseline).
    #[arg(long, value_delimiter = ',', default_value = "1,2,4,8")]
    pub loops: Vec<usize>,
    /// Sample period of every loop.
    #[arg(long, default_value = "1ms", value_parser = shared_types::duration::parse_duration)]
    pub ts_wall: Duration,
    /// Wake-up strategy of every loop and plant.
    #[arg(long, default_value = "event")]
    pub wait: WaitStrategy,
    /// Control steps per loop.
    #[arg(long, default_value_t = 5_000)]
    pub steps: usize,
    /// Rounds over all counts (interleaved); figures are over every round.
    #[arg(long, default_value_t = 1)]
    pub repeat: usize,
    /// SCHED_FIFO priority of every loop thread and plant (when permitted); 0 = do not ask.
    #[arg(long, default_value_t = 50)]
    pub fifo: i32,
    /// How long each plant busy-polls before its deadline (its event wait sleeps until then):
    /// short, because N plants share the CPUs with the loops.
    #[arg(long, default_value = "50us", value_parser = shared_types::duration::parse_duration)]
    pub spin_margin: Duration,
    /// Output folder (default: a fresh folder under ./runs/).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Also write every figure to this JSON file.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// Per-count figures.
struct Count {
    loops: usize,
    /// One per round.
    summaries: Vec<ServiceSummary>,
    controller_cpu_pct: f64,
    plant_cpu_pct: f64,
}

impl Count {
    /// (worst, mean) per-loop miss rate over every loop of every round; a loop that did not complete counts as rate 1.
    fn miss_rates(&self) -> (f64, f64) {
        let rates: Vec<f64> = self
            .summaries
            .iter()
            .flat_map(|s| s.loops.iter())
            .map(|l| match &l.outcome {
                LoopOutcome::Ran(f) if f.end == "completed" => f.deadline_misses as f64 / f.samples.max(1) as f64,
                _ => 1.0,
            })
            .collect();
        let worst = rates.iter().cloned().fold(0.0, f64::max);
        (worst, rates.iter().sum::<f64>() / rates.len().max(1) as f64)
    }

    fn worst_round_trip_p999(&self) -> u64 {
        self.summaries
            .iter()
            .flat_map(|s| s.loops.iter())
            .filter_map(|l| if let LoopOutcome::Ran(f) = &l.outcome { f.round_trip_p999_ns } else { None })
            .max()
            .unwrap_or(0)
    }
}

fn service(args: &ServeArgs, scenario: &str, n: usize, round: usize) -> Result<ServiceSpec, Box<dyn Error>> {
    let mut loops = Vec::with_capacity(n);
    for i in 0..n {
        loops.push(LoopSpec {
            name: LoopName::new(&format!("bserve-{}-{round}-{n}-{i}", std::process::id()))?,
            scenario_arg: scenario.to_owned(),
            external_plant: false,
            controller: ControllerKind::Madrpc,
            mode: Mode::Realtime,
            ts_wall: Some(args.ts_wall),
            wait: args.wait,
            out: PathBuf::from(format!("loop{i}")),
            connect_timeout: Duration::from_secs(60),
            restart_plant: 0,
            watchdog_misses: Some(0),
            settings: LoopSettings::default(),
            cpu: None,
            plant_cpu: None,
        });
    }
    Ok(ServiceSpec {
        path: "(bench serve)".into(),
        out: None,
        placement: Placement::RoundRobin,
        fifo: (args.fifo > 0).then_some(args.fifo),
        mlock: true,
        max_memory: crate::loops::max_memory(),
        loops,
    })
}

pub fn run(args: &ServeArgs) -> Result<(), Box<dyn Error>> {
    let max = crate::serve::config::MAX_LOOPS;
    if let Some(n) = args.loops.iter().find(|n| **n == 0 || **n > max) {
        return Err(format!("--loops: {n} is not in 1..={max}").into());
    }
    let machine = super::machine_line();
    let out = match &args.out {
        Some(d) => d.clone(),
        None => crate::report::fresh_run_dir("bench-serve")?,
    };
    std::fs::create_dir_all(&out)?;
    let scenario = super::loop_bench::bench_scenario(&args.scenario, args.steps, &out)?.to_string_lossy().into_owned();
    let mut counts: Vec<usize> = vec![1];
    counts.extend(args.loops.iter().copied().filter(|n| *n != 1));
    let mut results: Vec<Count> =
        counts.iter().map(|&loops| Count { loops, summaries: Vec::new(), controller_cpu_pct: 0.0, plant_cpu_pct: 0.0 }).collect();
    for (round, c) in (0..args.repeat.max(1)).flat_map(|r| (0..counts.len()).map(move |c| (r, c))) {
        if shared_types::signal::termination_requested().is_some() {
            break;
        }
        let n = counts[c];
        eprintln!(
            "bench serve: round {round}, {n} loop(s) of `{}` at {:?} ({}), {} steps ...",
            args.scenario, args.ts_wall, args.wait, args.steps
        );
        let spec = service(args, &scenario, n, round)?;
        let dir = out.join(format!("round{round}-loops{n}"));
        let mut opts: Vec<_> = (0..n).map(|i| serve::run_options(&spec, i, &dir)).collect();
        for o in &mut opts {
            o.plant_args.push("--spin-margin".into());
            o.plant_args.push(format!("{}ns", args.spin_margin.as_nanos().max(1)).into());
        }
        let (self0, child0) = super::floor::cpu_times();
        let wall0 = std::time::Instant::now();
        let summary = serve::run_loops(&spec, &dir, opts)?;
        let wall = wall0.elapsed().as_nanos().max(1) as f64;
        let (self1, child1) = super::floor::cpu_times();
        // CPU shares: the mean over rounds.
        let r = &mut results[c];
        let k = r.summaries.len() as f64;
        r.controller_cpu_pct = (r.controller_cpu_pct * k + 100.0 * (self1 - self0) as f64 / wall) / (k + 1.0);
        r.plant_cpu_pct = (r.plant_cpu_pct * k + 100.0 * (child1 - child0) as f64 / wall) / (k + 1.0);
        r.summaries.push(summary);
    }
    results.retain(|c| !c.summaries.is_empty());

    let base = results.first().map_or(0.0, |c| c.miss_rates().1);
    let tolerance = 1.0 / args.steps.max(1) as f64;
    let served = results.iter().filter(|c| c.miss_rates().1 <= base + tolerance).map(|c| c.loops).max().unwrap_or(0);
    let mut md = String::new();
    let _ = writeln!(md, "# madrpc bench serve\n");
    let _ = writeln!(
        md,
        "Machine: {machine}. Scenario `{}`, {} steps per loop at Ts_wall {:?}, wait {}, real time, {} round(s); one thread per loop, \
         placed round-robin (loop i on CPU i mod n, its plant on CPU i+1 mod n); SCHED_FIFO {} when permitted; plants \
         busy-poll {:?} before each deadline.\n",
        args.scenario,
        args.steps,
        args.ts_wall,
        args.wait,
        args.repeat.max(1),
        if args.fifo > 0 { args.fifo.to_string() } else { "off".into() },
        args.spin_margin
    );
    let _ = writeln!(
        md,
        "Miss = the plant held its input (no valid answer by its deadline) or the answer came after the deadline \
         (`deadline_misses` of latency.json). CPU: the service's and the plants' CPU time over wall time (100 % = one core).\n"
    );
    let _ = writeln!(md, "| loops | completed | mean per-loop miss rate | worst loop miss rate | misses (all loops) | worst round trip p99.9 (µs) | answers > Ts/2 (all) | CPU service / plants |");
    let _ = writeln!(md, "|---:|---:|---:|---:|---:|---:|---:|---:|");
    let mut json = Vec::new();
    for c in &results {
        let (worst, mean) = c.miss_rates();
        let all = || c.summaries.iter().flat_map(|s| s.loops.iter());
        let total = all().count();
        let completed = all().filter(|l| matches!(&l.outcome, LoopOutcome::Ran(f) if f.end == "completed")).count();
        let figs = || all().filter_map(|l| if let LoopOutcome::Ran(f) = &l.outcome { Some(f) } else { None });
        let misses: u64 = figs().map(|f| f.deadline_misses).sum();
        let late_half: u64 = figs().map(|f| f.late_half).sum();
        let _ = writeln!(
            md,
            "| {} | {completed} / {total} | {mean:.1e} | {worst:.1e} | {misses} | {:.1} | {late_half} | {:.0} % / {:.0} % |",
            c.loops,
            c.worst_round_trip_p999() as f64 / 1e3,
            c.controller_cpu_pct,
            c.plant_cpu_pct
        );
        json.push(serde_json::json!({
            "loops": c.loops,
            "completed": completed,
            "worst_miss_rate": worst,
            "mean_miss_rate": mean,
            "deadline_misses": misses,
            "answers_after_half_ts_wall": late_half,
            "worst_round_trip_p999_ns": c.worst_round_trip_p999(),
            "service_cpu_pct": c.controller_cpu_pct,
            "plant_cpu_pct": c.plant_cpu_pct,
            "rounds": c.summaries.len(),
            "per_loop": all().map(|l| serde_json::json!({
                "name": l.name, "cpu": l.cpu, "plant_cpu": l.plant_cpu,
                "end": match &l.outcome { LoopOutcome::Ran(f) => f.end.to_owned(), LoopOutcome::Failed { error, .. } | LoopOutcome::Panicked(error) => error.clone() },
                "deadline_misses": if let LoopOutcome::Ran(f) = &l.outcome { Some(f.deadline_misses) } else { None },
                "samples": if let LoopOutcome::Ran(f) = &l.outcome { Some(f.samples) } else { None },
            })).collect::<Vec<_>>(),
        }));
    }
    let _ = writeln!(
        md,
        "\nLargest count served with the single loop's mean miss rate ({base:.1e}, tolerance one miss per run = {tolerance:.1e}): **{served} loops** (of those measured)."
    );
    std::fs::write(out.join("summary.md"), &md)?;
    if let Some(j) = &args.json {
        std::fs::write(
            j,
            serde_json::to_string_pretty(&serde_json::json!({ "served": served, "baseline_miss_rate": base, "counts": json }))? + "\n",
        )?;
    }
    print!("{md}");
    println!("wrote {}", out.display());
    Ok(())
}
