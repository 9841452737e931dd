//! `madrpc bench step`: the controller's `step` alone.
//!
//! For every scenario the closed loop is run once (`sim::run`, active-set backend) and its
//! inputs `(y_k, r_k, u_{k-1})` are recorded. The recorded sequence is then replayed through
//! fresh controllers, one per configuration (a new controller for every pass when the sequence
//! is repeated, so every pass starts from the scenario's initial state), and each `step` is
//! timed with [`Instant`] into an [`Histogram`]:
//!
//! * `clarabel`, `active_set`: `Madrpc::step` with that QP backend (observer, vectors, warm
//!   point, solve, guard: the whole step);
//! * `unconstrained`: the lower bound, the unconstrained optimum `-H^{-1} q` of the nominal QP
//!   (one dense matrix-vector product) on the `q` of the same replayed steps.
//!
//! The configurations are interleaved pass by pass ([`measure_interleaved`]), so the ratios of
//! one run compare them under the same machine conditions.
//!
//! The timed region contains no allocation, printing or locking (the step is allocation-free,
//! the histograms have fixed bounds).

use super::{machine_line, plot};
use hdrhistogram::Histogram;
use madrpc::config::{BackendKind, MadrpcConfig};
use madrpc::control::{Controller, StepInput, StepPath};
use madrpc::factory::{loop_setup, tuning, ControllerKind};
use madrpc::madrpc::Madrpc;
use madrpc::sim::DETERMINISTIC_BUDGET;
use shared_types::Scenario;
use std::error::Error;
use std::fmt::Write as _;
use std::hint::black_box;
use std::path::PathBuf;
use std::time::Instant;

/// Arguments of `madrpc bench step`.
#[derive(Debug, Clone, clap::Args)]
pub struct StepArgs {
    /// Also write one JSON record per scenario and configuration to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Output folder for summary.md, the .hgrm files and step.png (default: a fresh folder
    /// under ./runs/).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Timed steps per scenario for `active_set` and `unconstrained` (the recorded sequence is
    /// repeated as needed).
    #[arg(long, default_value_t = 20_000)]
    pub steps: usize,
    /// Timed steps per scenario for `clarabel` (1–6 ms each); default `min(steps, 3000)`.
    #[arg(long)]
    pub clarabel_steps: Option<usize>,
    /// Only this scenario (repeatable; built-in name, file, or one of the constrained sequences
    /// of [`CONSTRAINED`]). Default: every built-in scenario, then every constrained sequence.
    #[arg(long = "scenario")]
    pub scenarios: Vec<String>,
}

/// Benchmark sequences in which constraints are active in a large share of the steps (in the
/// built-in `gr` sequence no limit is ever active, so the active set only confirms its warm
/// start): a built-in loop changed in one respect. Name, base scenario, what is changed.
pub const CONSTRAINED: [(&str, &str, &str); 4] = [
    ("gr-rate", "gr", "rate limit |du| <= 0.01 instead of 1 (the rate rows bind through the transient and the disturbance)"),
    ("dcmotor-steps", "dcmotor", "setpoint 0 -> 30 -> 5 -> 35 -> ... every second (the rate limit binds after every step)"),
    ("gf-ymax", "gf", "y_max = 1.02 just above the setpoint (the soft output rows bind around the overshoot)"),
    ("cstr-rate", "cstr", "rate limit |dq| <= 0.05 instead of 1 (the coolant rate saturates on every CA step; the terminal equality is often out of reach: slack fallbacks)"),
];

/// A built-in scenario, or a constrained sequence of [`CONSTRAINED`] derived from one.
pub fn sequence(name: &str) -> Result<Scenario, Box<dyn Error>> {
    let Some(&(_, base, _)) = CONSTRAINED.iter().find(|(n, _, _)| *n == name) else {
        return Ok(crate::loops::load(name)?);
    };
    let mut s = crate::loops::builtin(base)?;
    s.name = name.to_owned();
    match name {
        "gr-rate" => (s.limits.du_min, s.limits.du_max) = (Some(-0.01), Some(0.01)),
        "dcmotor-steps" => {
            let levels = [30.0, 5.0, 35.0, 0.0, 25.0, 10.0, 40.0, 15.0, 30.0, 0.0, 20.0, 35.0, 5.0, 25.0, 15.0];
            s.setpoints = levels.iter().enumerate().map(|(i, &r)| shared_types::SetpointStep { t: i as f64, r }).collect();
        }
        "gf-ymax" => s.limits.y_max = Some(1.02),
        "cstr-rate" => (s.limits.du_min, s.limits.du_max) = (Some(-0.05), Some(0.05)),
        _ => unreachable!("every constrained sequence is built"),
    }
    s.validate()?;
    madrpc::factory::validate_tunings(&s)?;
    Ok(s)
}

/// How often the recorded steps have inequality constraints active at the optimum of the
/// nominal QP, decided exactly for each step: the optimum of the QP with its equality rows
/// only (a KKT solve) is feasible for every inequality row iff no inequality is active (a
/// convex QP), so a violated row at that point means constraints bind.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Activity {
    /// Steps examined (those that solved the nominal QP).
    pub steps: u64,
    /// Steps with at least one inequality row active at the optimum.
    pub constrained: u64,
    /// Mean and largest QP iterations of the active-set backend over the steps.
    pub mean_iterations: f64,
    pub max_iterations: u32,
}

impl Activity {
    /// Share of the steps with active constraints.
    pub fn share(&self) -> f64 {
        if self.steps == 0 {
            0.0
        } else {
            self.constrained as f64 / self.steps as f64
        }
    }
}

/// Replay the recording once (active-set backend, untimed) and classify every step.
pub fn activity(rec: &Recording) -> Result<Activity, Box<dyn Error>> {
    let mut ctl = controller(rec, BackendKind::ActiveSet)?;
    let s = &ctl.nominal_qp().structure;
    let (n, me) = (s.n(), s.m_eq());
    // KKT matrix of the equality-constrained QP, factorised once.
    let mut kkt = nalgebra::DMatrix::zeros(n + me, n + me);
    kkt.view_mut((0, 0), (n, n)).copy_from(&s.h);
    kkt.view_mut((0, n), (n, me)).copy_from(&s.a_eq.transpose());
    kkt.view_mut((n, 0), (me, n)).copy_from(&s.a_eq);
    let lu = kkt.lu();
    let a_ineq = s.a_ineq.clone();
    let mut act = Activity::default();
    let mut iterations = 0u64;
    for input in &rec.inputs {
        let out = ctl.step(input);
        act.max_iterations = act.max_iterations.max(out.qp_iterations);
        iterations += u64::from(out.qp_iterations);
        if out.path != StepPath::Optimal {
            continue;
        }
        let (q, b_ineq, b_eq) = ctl.last_nominal_vectors();
        let mut rhs = nalgebra::DVector::zeros(n + me);
        for i in 0..n {
            rhs[i] = -q[i];
        }
        for e in 0..me {
            rhs[n + e] = b_eq[e];
        }
        let Some(sol) = lu.solve(&rhs) else { continue };
        let z = sol.rows(0, n);
        let viol = (0..a_ineq.nrows()).any(|i| {
            let lhs = a_ineq.row(i).dot(&z.transpose());
            lhs > b_ineq[i] + 1e-9 * (1.0 + b_ineq[i].abs())
        });
        act.steps += 1;
        act.constrained += u64::from(viol);
    }
    act.mean_iterations = iterations as f64 / rec.inputs.len().max(1) as f64;
    Ok(act)
}

/// What is measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Config {
    Backend(BackendKind),
    /// The unconstrained optimum of the nominal QP (lower bound).
    Unconstrained,
}

impl Config {
    /// Report order: the baseline first.
    pub const ALL: [Config; 3] = [Config::Backend(BackendKind::Clarabel), Config::Backend(BackendKind::ActiveSet), Config::Unconstrained];

    pub fn name(self) -> &'static str {
        match self {
            Config::Backend(b) => b.as_str(),
            Config::Unconstrained => "unconstrained",
        }
    }
}

/// A recorded closed-loop input sequence of one scenario.
#[derive(Debug, Clone)]
pub struct Recording {
    pub scenario: Scenario,
    /// The plant's output at the first sample (the controller's `y0`).
    pub y0: f64,
    pub inputs: Vec<StepInput>,
}

/// Run the scenario's closed loop once (active-set backend) and record the controller's inputs.
pub fn record(scenario: &Scenario) -> Result<Recording, Box<dyn Error>> {
    let mut s = scenario.clone();
    if !BackendKind::ActiveSet.apply_to(&mut s) {
        return Err(format!("scenario `{}` has no [controller.madrpc] table", s.name).into());
    }
    let (trace, _) = crate::loops::simulate(&s, ControllerKind::Madrpc)?;
    let mut u_prev = scenario.u_ss;
    let mut inputs = Vec::with_capacity(trace.rows.len());
    for row in &trace.rows {
        inputs.push(StepInput { y: Some(row.y), r: row.r, u_applied_prev: u_prev, budget: DETERMINISTIC_BUDGET });
        u_prev = row.step.u;
    }
    let y0 = trace.rows.first().map_or(0.0, |r| r.y);
    Ok(Recording { scenario: scenario.clone(), y0, inputs })
}

/// A fresh MADRPC controller of the recording's scenario with the given backend.
pub fn controller(rec: &Recording, backend: BackendKind) -> Result<Madrpc, Box<dyn Error>> {
    let mut cfg = MadrpcConfig::from_table(tuning(&rec.scenario, "madrpc")?)?;
    cfg.backend = backend;
    Ok(Madrpc::new(cfg, loop_setup(&rec.scenario, rec.y0))?)
}

/// `z = -H^{-1} q` with `H^{-1}` precomputed (row-major).
pub struct UnconstrainedOptimum {
    n: usize,
    h_inv: Vec<f64>,
    z: Vec<f64>,
}

impl UnconstrainedOptimum {
    pub fn new(h: &nalgebra::DMatrix<f64>) -> Result<Self, Box<dyn Error>> {
        let n = h.nrows();
        let inv = h.clone().cholesky().ok_or("H is not positive definite")?.inverse();
        let h_inv = (0..n * n).map(|k| -inv[(k / n, k % n)]).collect();
        Ok(UnconstrainedOptimum { n, h_inv, z: vec![0.0; n] })
    }

    /// Solve for `q`; allocation-free.
    #[inline]
    pub fn solve(&mut self, q: &[f64]) -> &[f64] {
        for (zi, row) in self.z.iter_mut().zip(self.h_inv.chunks_exact(self.n)) {
            *zi = row.iter().zip(q).map(|(a, b)| a * b).sum();
        }
        &self.z
    }
}

/// Result of timing one configuration on one scenario.
pub struct Measured {
    pub config: Config,
    /// Step latencies in nanoseconds.
    pub hist: Histogram<u64>,
    /// Steps per [`StepPath`] (by discriminant) of the timed controller.
    pub paths: [u64; StepPath::ALL.len()],
}

fn new_histogram() -> Histogram<u64> {
    // 1 ns .. 100 s, 3 significant digits: fixed size, recording never allocates.
    Histogram::new_with_bounds(1, 100_000_000_000, 3).expect("valid histogram bounds")
}

/// Time `steps` steps of one configuration, replaying the recording (repeated as needed, a
/// fresh controller per pass).
pub fn measure(rec: &Recording, config: Config, steps: usize) -> Result<Measured, Box<dyn Error>> {
    Ok(measure_interleaved(rec, &[(config, steps)])?.remove(0))
}

/// Time several configurations, interleaved pass by pass (one replay of the recorded sequence
/// per configuration in turn, until each has its number of steps), so that a change of the
/// machine's state during the run (other load, frequency) affects them alike and the ratios
/// stay meaningful.
pub fn measure_interleaved(rec: &Recording, configs: &[(Config, usize)]) -> Result<Vec<Measured>, Box<dyn Error>> {
    let mut out: Vec<Measured> =
        configs.iter().map(|&(config, _)| Measured { config, hist: new_histogram(), paths: [0; StepPath::ALL.len()] }).collect();
    if rec.inputs.is_empty() {
        return Ok(out);
    }
    let mut left: Vec<usize> = configs.iter().map(|&(_, n)| n).collect();
    while left.iter().any(|&n| n > 0) {
        for (m, n) in out.iter_mut().zip(left.iter_mut()) {
            if *n > 0 {
                let take = (*n).min(rec.inputs.len());
                pass(rec, take, m)?;
                *n -= take;
            }
        }
    }
    Ok(out)
}

/// One replay of the first `take` recorded inputs through a fresh controller, timed into `m`.
fn pass(rec: &Recording, take: usize, m: &mut Measured) -> Result<(), Box<dyn Error>> {
    let backend = match m.config {
        Config::Backend(b) => b,
        Config::Unconstrained => BackendKind::ActiveSet,
    };
    let mut ctl = controller(rec, backend)?;
    let mut unc = match m.config {
        Config::Unconstrained => Some(UnconstrainedOptimum::new(&ctl.nominal_qp().structure.h)?),
        Config::Backend(_) => None,
    };
    let (hist, paths) = (&mut m.hist, &mut m.paths);
    for input in &rec.inputs[..take] {
        match unc.as_mut() {
            None => {
                let t0 = Instant::now();
                let out = ctl.step(black_box(input));
                let dt = t0.elapsed();
                black_box(&out);
                hist.saturating_record(dt.as_nanos() as u64);
                paths[out.path as usize] += 1;
            }
            Some(u) => {
                let out = ctl.step(input);
                paths[out.path as usize] += 1;
                let q = ctl.last_nominal_vectors().0;
                let t0 = Instant::now();
                let z = u.solve(black_box(q));
                black_box(z);
                let dt = t0.elapsed();
                hist.saturating_record(dt.as_nanos() as u64);
            }
        }
    }
    Ok(())
}

/// Latency of an empty timed region (`Instant::now` twice), for the summary.
pub fn timer_overhead(samples: usize) -> Histogram<u64> {
    let mut h = new_histogram();
    for _ in 0..samples {
        let t0 = Instant::now();
        let dt = black_box(t0).elapsed();
        h.saturating_record(dt.as_nanos() as u64);
    }
    h
}

/// One scenario's results.
pub struct ScenarioResult {
    pub scenario: String,
    pub p: usize,
    pub c: usize,
    pub measured: Vec<Measured>,
    /// How often constraints bind in the sequence.
    pub activity: Activity,
}

/// A JSON record of the summary (`--json`).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct StepRecord {
    pub scenario: String,
    pub backend: String,
    /// Share of the sequence's steps with inequality constraints active at the optimum.
    pub active_share: f64,
    /// Mean and largest active-set iterations per step over the sequence.
    pub mean_iterations: f64,
    pub max_iterations: u32,
    pub p50_ns: u64,
    pub p99_ns: u64,
    pub p999_ns: u64,
    pub max_ns: u64,
    pub count: u64,
}

/// The JSON records of a run.
pub fn records(results: &[ScenarioResult]) -> Vec<StepRecord> {
    let mut out = Vec::new();
    for r in results {
        for m in &r.measured {
            out.push(StepRecord {
                scenario: r.scenario.clone(),
                backend: m.config.name().to_owned(),
                active_share: r.activity.share(),
                mean_iterations: r.activity.mean_iterations,
                max_iterations: r.activity.max_iterations,
                p50_ns: m.hist.value_at_quantile(0.5),
                p99_ns: m.hist.value_at_quantile(0.99),
                p999_ns: m.hist.value_at_quantile(0.999),
                max_ns: m.hist.max(),
                count: m.hist.len(),
            });
        }
    }
    out
}

const QUANTILES: [(f64, &str); 5] = [(0.5, "p50"), (0.9, "p90"), (0.99, "p99"), (0.999, "p99.9"), (0.9999, "p99.99")];

fn us(ns: u64) -> String {
    let v = ns as f64 / 1000.0;
    if v < 10.0 {
        format!("{v:.2}")
    } else if v < 1000.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.0}")
    }
}

fn ratio(a: u64, b: u64) -> String {
    if b == 0 {
        "–".to_owned()
    } else {
        let r = a as f64 / b as f64;
        if r >= 100.0 {
            format!("{r:.0}")
        } else if r >= 10.0 {
            format!("{r:.1}")
        } else {
            format!("{r:.2}")
        }
    }
}

/// The markdown table of a run.
pub fn table(results: &[ScenarioResult]) -> String {
    let mut t = String::new();
    let _ = write!(t, "| scenario | p | c | constrained steps | iterations mean / max | backend | steps |");
    for (_, name) in QUANTILES {
        let _ = write!(t, " {name} µs |");
    }
    let _ = writeln!(t, " max µs | clarabel/this p50 | clarabel/this p99.9 | this/unconstrained p50 | fallback QPs |");
    let _ = writeln!(t, "|---|---:|---:|---:|---:|---|---:|{}---:|---:|---:|---:|---:|", "---:|".repeat(QUANTILES.len()));
    for r in results {
        let find = |c: Config| r.measured.iter().find(|m| m.config == c);
        let clarabel = find(Config::Backend(BackendKind::Clarabel));
        let unc = find(Config::Unconstrained);
        for m in &r.measured {
            let h = &m.hist;
            let a = &r.activity;
            let _ = write!(
                t,
                "| {} | {} | {} | {:.1} % | {:.1} / {} | {} | {} |",
                r.scenario,
                r.p,
                r.c,
                100.0 * a.share(),
                a.mean_iterations,
                a.max_iterations,
                m.config.name(),
                h.len()
            );
            for (q, _) in QUANTILES {
                let _ = write!(t, " {} |", us(h.value_at_quantile(q)));
            }
            let vs = |other: Option<&Measured>, q: f64, inverse: bool| match other {
                Some(o) if !o.hist.is_empty() && !h.is_empty() => {
                    let (a, b) = (o.hist.value_at_quantile(q), h.value_at_quantile(q));
                    if inverse {
                        ratio(b, a)
                    } else {
                        ratio(a, b)
                    }
                }
                _ => "–".to_owned(),
            };
            let fallbacks = match m.config {
                Config::Unconstrained => "–".to_owned(),
                Config::Backend(_) => m.paths[StepPath::SlackFallback as usize].to_string(),
            };
            let _ = writeln!(
                t,
                " {} | {} | {} | {} | {fallbacks} |",
                us(h.max()),
                vs(clarabel, 0.5, false),
                vs(clarabel, 0.999, false),
                vs(unc, 0.5, true)
            );
        }
    }
    t
}

/// `madrpc bench step`.
pub fn run(args: &StepArgs) -> Result<(), Box<dyn Error>> {
    let names: Vec<String> = if args.scenarios.is_empty() {
        plant_process::scenarios::builtin_names().iter().map(|s| s.to_string()).chain(CONSTRAINED.iter().map(|c| c.0.to_owned())).collect()
    } else {
        args.scenarios.clone()
    };
    let clarabel_steps = args.clarabel_steps.unwrap_or(args.steps.min(3000));
    let dir = match &args.out {
        Some(d) => {
            std::fs::create_dir_all(d)?;
            d.clone()
        }
        None => crate::report::fresh_run_dir("bench-step")?,
    };
    let load_before = machine_line();
    let timer = timer_overhead(100_000);
    let mut results = Vec::new();
    for name in &names {
        let scenario = sequence(name)?;
        eprintln!("bench step: {} (recording)", scenario.name);
        let rec = record(&scenario)?;
        let activity = activity(&rec)?;
        let cfg = MadrpcConfig::from_table(tuning(&scenario, "madrpc")?)?;
        let plan: Vec<(Config, usize)> = Config::ALL
            .iter()
            .map(|&c| (c, if c == Config::Backend(BackendKind::Clarabel) { clarabel_steps } else { args.steps }))
            .collect();
        eprintln!("bench step: {} ({} steps per configuration, clarabel {clarabel_steps}, interleaved)", scenario.name, args.steps);
        let measured = measure_interleaved(&rec, &plan)?;
        for m in &measured {
            std::fs::write(
                dir.join(format!("step-{}-{}.hgrm", scenario.name, m.config.name())),
                shared_types::hgrm::percentile_distribution(&m.hist, 1000.0, 5),
            )?;
        }
        results.push(ScenarioResult { scenario: scenario.name.clone(), p: cfg.p, c: cfg.c, measured, activity });
    }
    let panels: Vec<plot::Panel<'_>> = results
        .iter()
        .map(|r| plot::Panel {
            title: format!("{} (p = {}, c = {})", r.scenario, r.p, r.c),
            lines: r.measured.iter().enumerate().map(|(i, m)| (i, &m.hist)).collect(),
            names: r.measured.iter().map(|m| m.config.name().to_owned()).collect(),
        })
        .collect();
    plot::write_percentile_plot(&dir.join("step.png"), &panels, 4)?;

    let mut md = String::new();
    let _ = writeln!(md, "# madrpc bench step\n");
    let _ = writeln!(md, "Machine: {load_before} (at start); {} (at end).", machine_line());
    let _ = writeln!(
        md,
        "Timer overhead (two `Instant::now()`, empty region): p50 {} µs, p99.9 {} µs.\n",
        us(timer.value_at_quantile(0.5)),
        us(timer.value_at_quantile(0.999))
    );
    let _ = writeln!(
        md,
        "Whole `Madrpc::step` per backend on the recorded closed-loop inputs; `unconstrained` is `-H^-1 q` alone \
         (one matrix-vector product, the lower bound of the QP part). Ratios are of the percentile values.\n"
    );
    let _ = writeln!(
        md,
        "`constrained steps`: share of the sequence's steps with an inequality row active at the optimum of the nominal QP \
         (exact: the equality-constrained optimum violates a row); `iterations`: active-set iterations per step. \
         Constrained sequences: {}.\n",
        CONSTRAINED.iter().map(|(n, b, what)| format!("`{n}` = `{b}` with {what}")).collect::<Vec<_>>().join("; ")
    );
    md.push_str(&table(&results));
    let colours: Vec<String> = Config::ALL.iter().enumerate().map(|(i, c)| format!("{} = {}", plot::COLOURS[i].1, c.name())).collect();
    let _ = writeln!(
        md,
        "\n`step.png`: one panel per scenario, in table order, 4 per row; x: percentile as log10(1/(1-p)) \
         (gridlines at 90, 99, 99.9, 99.99 %), y: latency, log scale (gridlines at decades, the black one at 1 µs); {}.",
        colours.join(", ")
    );
    std::fs::write(dir.join("summary.md"), &md)?;
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&records(&results))? + "\n")?;
    }
    print!("{md}");
    println!("wrote {}", dir.display());
    Ok(())
}
