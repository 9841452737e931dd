//! `madrpc bench loop`: controller and plant as two processes over iceoryx2 in real time, pinned
//! to separate cores or both to one core, with SCHED_FIFO (not for busy-polling) and locked
//! memory when permitted, for every combination of `Ts_wall`, placement and wake-up strategy.
//! Reports the round trip, the compute time and the deadline misses against `Ts_wall`;
//! busy-polling is the baseline the event-driven and hybrid wake-ups are compared with (a ratio,
//! same run, same placement).

use crate::runtime::latency::Percentiles;
use crate::runtime::session::LoopSettings;
use crate::runtime::{self, RunOptions, RunSummary};
use madrpc::ControllerKind;
use shared_types::SetpointStep;
use shared_types::{LoopName, Mode, WaitStrategy};
use std::error::Error;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::Duration;

#[derive(Debug, clap::Args)]
pub struct LoopArgs {
    /// Scenario whose plant and controller run (its setpoint pattern is repeated over the run).
    #[arg(long, default_value = "dcmotor")]
    pub scenario: String,
    /// Sample periods, comma-separated (`1ms,100us`).
    #[arg(long, value_delimiter = ',', default_value = "1ms,100us", value_parser = shared_types::duration::parse_duration)]
    pub ts_wall: Vec<Duration>,
    /// Wake-up strategies, comma-separated (`spin,event,hybrid`).
    #[arg(long, value_delimiter = ',', default_value = "spin,event,hybrid")]
    pub wait: Vec<WaitStrategy>,
    /// Core placements, comma-separated: `separate` (controller on CPU 1, plant on CPU 0) and
    /// `same` (both on CPU 1: what a user with one spare core gets).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "separate,same")]
    pub placement: Vec<Placement>,
    /// Control steps per configuration.
    #[arg(long, default_value_t = 20_000)]
    pub steps: usize,
    /// Share of Ts_wall the QP may use (the deadline of the issue: half of Ts_wall).
    #[arg(long, default_value_t = 0.5)]
    pub qp_budget: f64,
    /// SCHED_FIFO priority for both processes (when permitted); 0 = do not ask.
    #[arg(long, default_value_t = 50)]
    pub fifo: i32,
    /// Output folder (default: a fresh folder under ./runs/).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Also write every figure to this JSON file.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Length of the floor measurement before each configuration, as a share of its steps
    /// (1 = as many timed sleeps as control steps; 0 = skip the floor).
    #[arg(long, default_value_t = 1.0)]
    pub floor_share: f64,
    #[command(flatten)]
    pub transport: crate::transport_args::TransportArgs,
    /// Zenoh: the endpoint the plant connects to instead of the controller's first `--listen`
    /// (a relay, or a fault-injecting forwarder in front of the controller: see the README's
    /// "Zenoh under network faults").
    #[arg(long)]
    pub plant_connect: Option<String>,
}

/// Where the two processes run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Placement {
    /// Controller on CPU 1, plant on CPU 0.
    Separate,
    /// Both on CPU 1.
    Same,
}

impl Placement {
    pub const fn as_str(self) -> &'static str {
        match self {
            Placement::Separate => "separate",
            Placement::Same => "same",
        }
    }
    /// (controller CPU, plant CPU).
    pub const fn cpus(self) -> (usize, usize) {
        match self {
            Placement::Separate => (1, 0),
            Placement::Same => (1, 1),
        }
    }
}

/// The SCHED_FIFO priority of a configuration: event and hybrid waits sleep between samples and
/// run under FIFO when `fifo > 0`; a busy-polling FIFO task never yields, and the kernel's RT
/// throttling (`sched_rt_runtime_us`, 950 ms per second by default) then stops it for tens of
/// ms every second, so busy-polling runs SCHED_OTHER unless throttling is off.
pub fn fifo_of(wait: WaitStrategy, fifo: i32, rt_throttled: bool) -> Option<i32> {
    (fifo > 0 && (wait != WaitStrategy::Spin || !rt_throttled)).then_some(fifo)
}

/// Why a configuration is not run (`None`: it is): busy-polling on both sides of one core
/// ([`shared_types::rt::spin_on_one_cpu`]).
pub fn skip_reason(placement: Placement, wait: WaitStrategy) -> Option<String> {
    let (c, p) = placement.cpus();
    shared_types::rt::spin_on_one_cpu(wait, Some(c), Some(p), None)
}

/// The diagnostic of where the round trip goes (plant-side cut at the controller's stamps,
/// docs/protocol.md §4): p50 of each segment per configuration, in µs.
fn segments_table(outcomes: &[Outcome]) -> String {
    let mut t = String::from(
        "Round trip in segments (p50, µs; from the stamps an actuation carries): plant publish → controller takes the sample → \
         controller stamps its answer just before sending → plant takes the answer. `read` and `compute` split the middle one.\n\n\
         | Ts_wall | cores | wait | to controller | in controller | (read | compute) | to plant | hybrid warm-ups |\n|---|---|---|---:|---:|---:|---:|---:|---:|\n",
    );
    for o in outcomes {
        let h = &o.summary.latency.histograms;
        let us = |name: &str| format!("{:.2}", pct(h, name).p50_ns as f64 / 1e3);
        let warm = o.summary.latency.faults["controller_hybrid"]["warm_ups"].as_u64().map_or(String::new(), |n| n.to_string());
        let _ = writeln!(
            t,
            "| {:?} | {} | {} | {} | {} | {} | {} | {} | {warm} |",
            o.ts_wall,
            o.placement.as_str(),
            o.wait,
            us("round_trip_to_controller"),
            us("round_trip_in_controller"),
            us("read"),
            us("compute"),
            us("round_trip_to_plant"),
        );
    }
    t
}

/// The scenario stretched to `steps` samples, its setpoint pattern repeated, written to `dir`.
pub(crate) fn bench_scenario(name: &str, steps: usize, dir: &std::path::Path) -> Result<PathBuf, Box<dyn Error>> {
    let mut s = crate::loops::load(name)?;
    let period = s.duration;
    let pattern = s.setpoints.clone();
    s.duration = (steps.max(2) - 1) as f64 * s.ts;
    s.name = format!("{}-bench", s.name);
    let mut setpoints = Vec::new();
    let mut offset = 0.0;
    while offset <= s.duration && !pattern.is_empty() {
        for p in &pattern {
            let t = offset + p.t;
            if t <= s.duration {
                setpoints.push(SetpointStep { t, r: p.r });
            }
        }
        offset += period;
    }
    s.setpoints = setpoints;
    // Scenario events are one-off: keep those within the run.
    let end = s.duration;
    s.events.retain(|e| e.t <= end);
    s.validate()?;
    let path = dir.join(format!("{}.toml", s.name));
    std::fs::write(&path, toml::to_string(&s)?)?;
    Ok(path)
}

struct Outcome {
    ts_wall: Duration,
    wait: WaitStrategy,
    placement: Placement,
    summary: RunSummary,
    /// The machine's wake-up floor in the same window, on the controller's core, same policy.
    floor: Option<super::floor::Floor>,
    /// CPU time of the controller process and of the plant child over the run, in % of the
    /// run's wall time (100 % = one core busy).
    controller_cpu_pct: f64,
    plant_cpu_pct: f64,
}

fn pct(h: &[(String, Percentiles)], name: &str) -> Percentiles {
    h.iter().find(|(n, _)| n == name).map(|(_, p)| *p).unwrap_or_default()
}

/// Whether the kernel throttles real-time tasks (`sched_rt_runtime_us` not -1).
fn rt_runtime_limited() -> bool {
    std::fs::read_to_string("/proc/sys/kernel/sched_rt_runtime_us").map_or(true, |s| s.trim() != "-1")
}

pub fn run(args: &LoopArgs) -> Result<(), Box<dyn Error>> {
    let machine = super::machine_line();
    let out = match &args.out {
        Some(d) => d.clone(),
        None => crate::report::fresh_run_dir("bench-loop")?,
    };
    std::fs::create_dir_all(&out)?;
    let scenario_path = bench_scenario(&args.scenario, args.steps, &out)?;
    let mut outcomes = Vec::new();
    let all: Vec<(Duration, Placement, WaitStrategy)> =
        args.ts_wall.iter().flat_map(|&t| args.placement.iter().flat_map(move |&p| args.wait.iter().map(move |&w| (t, p, w)))).collect();
    // Busy-polling on both sides of one core is refused (`madrpc run` refuses it too): skipped,
    // with the reason in the table and the JSON.
    let (configurations, skipped): (Vec<_>, Vec<_>) = all.into_iter().partition(|c| skip_reason(c.1, c.2).is_none());
    for &(ts_wall, placement, wait) in &skipped {
        eprintln!(
            "bench loop: Ts_wall {ts_wall:?}, {} cores, wait {wait}: skipped ({})",
            placement.as_str(),
            skip_reason(placement, wait).unwrap_or_default()
        );
    }
    for &(ts_wall, placement, wait) in &configurations {
        let (cpu, plant_cpu) = placement.cpus();
        let label = format!("{}us-{}-{}", ts_wall.as_nanos() as f64 / 1e3, placement.as_str(), wait.as_str());
        eprintln!("bench loop: Ts_wall {ts_wall:?}, {} cores, wait {wait}, {} steps ...", placement.as_str(), args.steps);
        let opts = RunOptions {
            scenario_arg: scenario_path.to_string_lossy().into_owned(),
            controller: ControllerKind::Madrpc,
            mode: Mode::Realtime,
            ts_wall: Some(ts_wall),
            wait,
            out: out.join(&label),
            external_plant: false,
            loop_name: LoopName::new(&format!("bench-{}-{}", std::process::id(), label.replace('.', "_")))?,
            settings: LoopSettings { qp_budget_share: args.qp_budget, ..Default::default() },
            connect_timeout: Duration::from_secs(30),
            max_restarts: 0,
            // The plant sleeps until shortly before each deadline (event wait): a margin of
            // Ts_wall/5 keeps it from spinning through whole periods at short Ts_wall.
            plant_args: vec![
                "--watchdog-misses".into(),
                "0".into(),
                "--spin-margin".into(),
                format!("{}ns", (ts_wall.as_nanos() / 5).clamp(1, 200_000)).into(),
            ],
            cpu: Some(cpu),
            plant_cpu: Some(plant_cpu),
            fifo: fifo_of(wait, args.fifo, rt_runtime_limited()),
            mlock: true,
            plot: false,
            take_over: false,
            fresh_run_only: false,
            unbounded: false,
            stream: crate::runtime::stream::StreamOptions::default(),
            transport: args.transport.kind()?,
            plant_connect: args.plant_connect.clone(),
        };
        // The floor first: a timed sleep on the controller's core under the loop's policy.
        let floor_cycles = (args.steps as f64 * args.floor_share.clamp(0.0, 10.0)) as usize;
        let floor = (floor_cycles > 0).then(|| {
            eprintln!("bench loop: floor, {floor_cycles} timed sleeps of {ts_wall:?} on CPUs {cpu} and {plant_cpu} ...");
            super::floor::measure(ts_wall, floor_cycles, ts_wall / 2, (cpu, plant_cpu), opts.fifo)
        });
        let (self0, child0) = super::floor::cpu_times();
        let wall0 = std::time::Instant::now();
        let summary = runtime::run(&opts)?;
        let wall = wall0.elapsed().as_nanos().max(1) as f64;
        let (self1, child1) = super::floor::cpu_times();
        outcomes.push(Outcome {
            ts_wall,
            wait,
            placement,
            summary,
            floor,
            controller_cpu_pct: 100.0 * (self1 - self0) as f64 / wall,
            plant_cpu_pct: 100.0 * (child1 - child0) as f64 / wall,
        });
    }

    // Summary: round trip (plant side), compute, misses; ratio of each configuration's round
    // trip to busy-polling at the same Ts_wall (the baseline).
    let mut md = String::new();
    let _ = writeln!(md, "# madrpc bench loop\n");
    let _ = writeln!(
        md,
        "Machine: {}. Scenario `{}`, {} steps per configuration; placement `separate`: controller on CPU 1, plant on CPU 0; `same`: both on CPU 1.",
        machine, args.scenario, args.steps
    );
    for o in &outcomes {
        if let Some(rt) = o.summary.latency.faults["controller_rt"].as_str() {
            let _ = writeln!(md, "- {:?} {} {}: controller {rt} (the plant is set up alike; spin configurations run SCHED_OTHER: a busy-polling FIFO task is throttled by the kernel).", o.ts_wall, o.placement.as_str(), o.wait);
        }
    }
    md.push('\n');
    let _ = writeln!(
        md,
        "Round trip = measurement published by the plant → matching actuation received by the plant (plant side). Values in µs. \
         `floor`: before each configuration, the machine's own wake-up lateness on the controller's core under the same \
         policy and placement (a `cyclictest`-like absolute timed sleep every Ts_wall, a companion sleeper in phase on the \
         plant's core, as many cycles as steps × `--floor-share`); its \
         late wake-ups (later than Ts_wall/2) are what no software can beat; a round trip needs both processes awake, so \
         `on either core` (cycles in which either sleeper woke late) is the floor of a two-process loop. CPU: process CPU time over the run's wall time.\n"
    );
    let _ = writeln!(
        md,
        "| Ts_wall | cores | wait | histogram | p50 | p90 | p99 | p99.9 | p99.99 | max | p50 vs spin | deadline misses | miss rate | warm points | CPU controller / plant |"
    );
    let _ = writeln!(md, "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    let us = |v: u64| format!("{:.2}", v as f64 / 1e3);
    let mut json = Vec::new();
    for o in &outcomes {
        let h = &o.summary.latency.histograms;
        let base = outcomes
            .iter()
            .find(|b| b.ts_wall == o.ts_wall && b.placement == o.placement && b.wait == WaitStrategy::Spin)
            .map(|b| pct(&b.summary.latency.histograms, "round_trip"));
        let misses = o.summary.latency.deadline_misses();
        let steps = (o.summary.samples as usize).max(1);
        // The deadline for this benchmark: the answer within half of Ts_wall after the
        // measurement was published (controller's view of the round trip), or no answer at all.
        let half = (o.ts_wall.as_nanos() / 2) as u64;
        let answers = &o.summary.histograms.answer;
        let over = |t: u64| answers.count_between(answers.highest_equivalent(t) + 1, u64::MAX);
        // Samples the plant held without any answer, not already counted as a late answer.
        let unanswered = o.summary.latency.plant_misses.unwrap_or(0).saturating_sub(over(o.ts_wall.as_nanos() as u64));
        let late_half = over(half) + unanswered;
        let warm = o.summary.latency.path_counts.iter().find(|(p, _)| *p == madrpc::StepPath::WarmPoint).map_or(0, |(_, n)| *n);
        for name in ["round_trip", "compute"] {
            let p = pct(h, name);
            let ratio = match (name, base) {
                ("round_trip", Some(b)) if b.p50_ns > 0 => format!("{:.2}×", p.p50_ns as f64 / b.p50_ns as f64),
                _ => String::new(),
            };
            let _ = writeln!(
                md,
                "| {:?} | {} | {} | {name} | {} | {} | {} | {} | {} | {} | {ratio} | {} | {} | {} | {} | {} |",
                o.ts_wall,
                o.placement.as_str(),
                o.wait,
                us(p.p50_ns),
                us(p.p90_ns),
                us(p.p99_ns),
                us(p.p999_ns),
                us(p.p9999_ns),
                us(p.max_ns),
                if name == "round_trip" { late_half.to_string() } else { String::new() },
                if name == "round_trip" { format!("{:.1e}", late_half as f64 / steps as f64) } else { String::new() },
                if name == "round_trip" { misses.to_string() } else { String::new() },
                if name == "round_trip" { warm.to_string() } else { String::new() },
                if name == "round_trip" { format!("{:.0} % / {:.0} %", o.controller_cpu_pct, o.plant_cpu_pct) } else { String::new() },
            );
        }
        if let Some(f) = &o.floor {
            let h = &f.lateness;
            let _ = writeln!(
                md,
                "| {:?} | {} | {} | floor (wake-up lateness) | {} | {} | {} | {} | {} | {} | | {} late wake-ups ({} on either core) | {:.1e} | | |",
                o.ts_wall,
                o.placement.as_str(),
                o.wait,
                us(h.value_at_quantile(0.5)),
                us(h.value_at_quantile(0.9)),
                us(h.value_at_quantile(0.99)),
                us(h.value_at_quantile(0.999)),
                us(h.value_at_quantile(0.9999)),
                us(h.max()),
                f.late_wakeups,
                f.late_cycles_either,
                f.late_wakeups as f64 / h.len().max(1) as f64,
            );
        }
        json.push(serde_json::json!({
            "ts_wall_ns": o.ts_wall.as_nanos() as u64,
            "wait": o.wait.as_str(),
            "placement": o.placement.as_str(),
            "controller_cpu": o.placement.cpus().0,
            "plant_cpu": o.placement.cpus().1,
            "steps": steps,
            "answers_later_than_half_ts_wall": late_half,
            "deadline_misses": late_half,
            "controller_cpu_pct": o.controller_cpu_pct,
            "plant_cpu_pct": o.plant_cpu_pct,
            "floor": o.floor.as_ref().map(|f| f.to_json()),
            "latency": o.summary.latency.to_json(),
        }));
    }
    for &(ts_wall, placement, wait) in &skipped {
        let why = skip_reason(placement, wait).unwrap_or_default();
        let _ = writeln!(md, "| {ts_wall:?} | {} | {wait} | skipped: {why} | | | | | | | | | | | |", placement.as_str());
        json.push(serde_json::json!({
            "ts_wall_ns": ts_wall.as_nanos() as u64,
            "wait": wait.as_str(),
            "placement": placement.as_str(),
            "controller_cpu": placement.cpus().0,
            "plant_cpu": placement.cpus().1,
            "skipped": why,
        }));
    }
    let _ = writeln!(md, "\n{}", segments_table(&outcomes));
    std::fs::write(out.join("summary.md"), &md)?;
    if let Some(j) = &args.json {
        std::fs::write(j, serde_json::to_string_pretty(&json)? + "\n")?;
    }
    // Percentile plot: one panel per Ts_wall, one line per placement and wake-up strategy
    // (answer latency as the controller sees it, and the compute time), colours as listed in the
    // summary.
    let mut panels = Vec::new();
    for &ts_wall in &args.ts_wall {
        let mut lines = Vec::new();
        let mut names = Vec::new();
        for (i, o) in outcomes.iter().filter(|o| o.ts_wall == ts_wall).enumerate() {
            lines.push((2 * i, &o.summary.histograms.answer));
            names.push(format!("{} {} answer", o.placement.as_str(), o.wait));
            lines.push((2 * i + 1, &o.summary.histograms.compute));
            names.push(format!("{} {} compute", o.placement.as_str(), o.wait));
        }
        panels.push(super::plot::Panel { title: format!("Ts_wall = {ts_wall:?}"), lines, names });
    }
    super::plot::write_percentile_plot(&out.join("percentiles.png"), &panels, panels.len())?;
    let mut legend = String::from("\nPlot `percentiles.png` (one panel per Ts_wall; latency against percentile, log scales):");
    let per_panel = configurations.iter().filter(|c| Some(&c.0) == args.ts_wall.first());
    for (i, (_, p, w)) in per_panel.enumerate() {
        let c = |k: usize| super::plot::COLOURS[k % super::plot::COLOURS.len()].1;
        let _ = write!(legend, " {} {w}: {} = answer latency, {} = compute;", p.as_str(), c(2 * i), c(2 * i + 1));
    }
    legend.push('\n');
    std::fs::write(out.join("summary.md"), md.clone() + &legend)?;
    print!("{md}{legend}");
    println!("wrote {}", out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: LoopArgs,
    }

    #[test]
    fn the_wait_and_placement_lists_parse_and_default_to_every_configuration() {
        let c = Cli::try_parse_from(["bench", "--wait", "hybrid,spin", "--placement", "same"]).unwrap();
        assert_eq!(c.args.wait, vec![WaitStrategy::Hybrid, WaitStrategy::Spin]);
        assert_eq!(c.args.placement, vec![Placement::Same]);
        let d = Cli::try_parse_from(["bench"]).unwrap();
        assert_eq!(d.args.wait, vec![WaitStrategy::Spin, WaitStrategy::Event, WaitStrategy::Hybrid]);
        assert_eq!(d.args.placement, vec![Placement::Separate, Placement::Same]);
        assert!(Cli::try_parse_from(["bench", "--placement", "separate,nowhere"]).is_err());
        assert!(Cli::try_parse_from(["bench", "--wait", "spin,sleep"]).is_err());
        assert_eq!(Placement::Separate.cpus(), (1, 0));
        assert_eq!(Placement::Same.cpus(), (1, 1));
    }

    #[test]
    fn only_busy_polling_runs_sched_other_while_the_kernel_throttles_real_time_tasks() {
        assert_eq!(fifo_of(WaitStrategy::Hybrid, 50, true), Some(50));
        assert_eq!(fifo_of(WaitStrategy::Event, 50, true), Some(50));
        assert_eq!(fifo_of(WaitStrategy::Spin, 50, true), None);
        assert_eq!(fifo_of(WaitStrategy::Spin, 50, false), Some(50));
        assert_eq!(fifo_of(WaitStrategy::Hybrid, 0, true), None);
    }

    #[test]
    fn busy_polling_on_one_core_is_skipped_with_its_reason_and_nothing_else_is() {
        let why = skip_reason(Placement::Same, WaitStrategy::Spin).expect("spin on one core is skipped");
        assert!(why.contains("starve") && why.contains("CPU 1"), "{why}");
        for (p, w) in [
            (Placement::Separate, WaitStrategy::Spin),
            (Placement::Same, WaitStrategy::Event),
            (Placement::Same, WaitStrategy::Hybrid),
            (Placement::Separate, WaitStrategy::Hybrid),
        ] {
            assert_eq!(skip_reason(p, w), None, "{p:?} {w}");
        }
    }
}
