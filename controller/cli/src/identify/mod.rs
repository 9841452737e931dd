//! `madrpc identify`: a safe open-loop test of the plant over the sample protocol (or a
//! recorded CSV), the fit, the tuning, an optional closed-loop check on the real plant, and
//! `DIR/identification.json`, `DIR/identification.png`, `DIR/tuned.toml` (docs/method.md §10).

pub mod figure;
pub mod progress;
pub mod tuned_file;

use crate::runtime::{self, CustomController, RunOptions};
use madrpc::config::LoopSetup;
use madrpc::control::{Controller, StepInput};
use madrpc::identify::{self, Experiment, ExperimentConfig, Fit, Record, Signal, Stage, StageFit, TestEnd, TuneOptions, Tuning};
use madrpc::metrics::{Metrics, Segment};
use madrpc::ControllerKind;
use serde_json::json;
use shared_types::{LoopName, Mode, Scenario, WaitStrategy};
use std::path::PathBuf;
use std::time::Duration;

/// Everything `madrpc identify` is told.
#[derive(Debug, Clone)]
pub struct IdentifyOptions {
    /// Built-in scenario name or path of the loop file.
    pub scenario_arg: String,
    pub external_plant: bool,
    pub loop_name: LoopName,
    pub out: PathBuf,
    pub mode: Mode,
    pub ts_wall: Option<Duration>,
    pub wait: WaitStrategy,
    pub signal: Signal,
    /// No signal was asked for: after a step test whose closed-loop check departs from its
    /// prediction ([`departs_from_prediction`]), identify again with a staircase.
    pub staircase_if_needed: bool,
    /// Test amplitude (default: 10 % of the input range).
    pub du: Option<f64>,
    /// Output guard (default: the loop file's `y_min`, `y_max`).
    pub y_guard: (Option<f64>, Option<f64>),
    /// Longest test (default: the loop file's `duration`).
    pub max_duration: Option<f64>,
    /// Target closed-loop settling time.
    pub settle: Option<f64>,
    /// Run the tuned loop on the real plant afterwards.
    pub verify: bool,
    /// Fit a recorded experiment instead (`u`, `y` columns) at this sample time.
    pub from_csv: Option<(PathBuf, f64)>,
    pub connect_timeout: Duration,
    /// iceoryx2 or Zenoh (`--transport`, docs/protocol.md §12).
    pub transport: shared_types::transport::TransportKind,
}

/// What `madrpc identify` found.
pub struct IdentifySummary {
    pub out: PathBuf,
    pub fit: Fit,
    pub tuning: Tuning,
    pub predicted: Metrics,
    /// The predicted `(t_start, t98, overshoot %)` of every servo segment: from [`Self::predicted`],
    /// or with several operating points per step (`madrpc::identify::tune::predict_points`).
    pub predicted_servo: Vec<(f64, Option<f64>, f64)>,
    pub measured: Option<Metrics>,
    pub test_end: Option<TestEnd>,
    /// The staircase's stages, each fitted (empty for the other signals).
    pub stages: Vec<StageFit>,
    /// Start times of the setpoint segments of the check run that did not end settled
    /// (`madrpc::identify::tune::segments_not_settled_at_end`; `None` without a check run).
    pub unsettled_segments: Option<Vec<f64>>,
}

type DynError = Box<dyn std::error::Error>;

fn loop_text(arg: &str) -> Result<(String, String), DynError> {
    if let Some(t) = plant_process::scenarios::builtin_source(arg) {
        return Ok((t.to_owned(), format!("builtin `{arg}`")));
    }
    Ok((std::fs::read_to_string(arg).map_err(|e| format!("--scenario {arg}: {e}"))?, format!("`{arg}`")))
}

/// The loop file of the experiment: the loop's plant, limits and `Ts`, no setpoints or events,
/// long enough for the baseline, the test and the ramp back.
fn experiment_file(text: &str, samples: usize, ts: f64) -> Result<String, DynError> {
    let mut t: toml::Table = text.parse()?;
    t.insert("duration".into(), toml::Value::Float(samples as f64 * ts));
    t.remove("setpoints");
    t.remove("events");
    if let Some(toml::Value::String(n)) = t.get("name").cloned() {
        t.insert("name".into(), toml::Value::String(format!("{n}-identify")));
    }
    Ok(toml::to_string(&t)?)
}

/// Replay the record through a fresh experiment to learn how the test ended and its stages
/// (the experiment itself ran inside the loop; it is deterministic given its inputs).
fn replay(cfg: ExperimentConfig, rec: &Record) -> (Option<TestEnd>, Vec<Stage>) {
    let mut e = Experiment::new(cfg);
    let mut u_prev = cfg.u_ss;
    for (k, y) in rec.y.iter().enumerate() {
        e.step(&StepInput {
            y: y.is_finite().then_some(*y),
            r: f64::NAN,
            u_applied_prev: u_prev,
            budget: madrpc::sim::DETERMINISTIC_BUDGET,
        });
        u_prev = rec.u[k];
    }
    (e.end(), e.stages().to_vec())
}

fn servo(m: &Metrics) -> Vec<(f64, Option<f64>, f64)> {
    m.segments
        .iter()
        .filter_map(|s| match s {
            Segment::Servo { t_start, t98, os_pct, .. } => Some((*t_start, *t98, *os_pct)),
            _ => None,
        })
        .collect()
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map_or("never".into(), |v| format!("{v:.3}"))
}

/// Run `madrpc identify`.
pub fn run(opts: &IdentifyOptions) -> Result<IdentifySummary, DynError> {
    let (text, origin) = loop_text(&opts.scenario_arg)?;
    let scenario: Scenario = crate::loops::from_toml_str(&text, &origin)?;
    std::fs::create_dir_all(&opts.out)?;
    let ts = scenario.ts;
    let limits = scenario.limits;
    let du = opts.du.unwrap_or_else(|| ExperimentConfig::default_du(scenario.u_ss, &limits));
    if !(du.is_finite() && du != 0.0) {
        return Err(format!("--du = {du}: must be a finite number != 0").into());
    }
    let max_duration = opts.max_duration.unwrap_or(scenario.duration);
    if !(max_duration > 0.0) {
        return Err(format!("--max-duration = {max_duration}: must be > 0").into());
    }
    let max_samples = (max_duration / ts).round().max(10.0) as usize;
    let y_min = opts.y_guard.0.or(limits.y_min);
    let y_max = opts.y_guard.1.or(limits.y_max);
    // A staircase covers the loop file's setpoint range (docs/method.md §10.1).
    let span = scenario.setpoints.iter().map(|s| s.r).fold(None, |a: Option<(f64, f64)>, r| match a {
        Some((lo, hi)) => Some((lo.min(r), hi.max(r))),
        None => Some((r, r)),
    });
    let span = span.filter(|(lo, hi)| hi > lo);
    let exp_cfg = ExperimentConfig {
        ts,
        u_ss: scenario.u_ss,
        limits,
        signal: opts.signal,
        du,
        y_min,
        y_max,
        baseline_samples: 20,
        max_samples,
        prbs_hold: 5,
        span: if opts.signal == Signal::Staircase { span } else { None },
    };

    // 1. The experiment (or the recorded one).
    let (record, test_end, stages) = match &opts.from_csv {
        Some((path, csv_ts)) => {
            let t = std::fs::read_to_string(path).map_err(|e| format!("--from-csv {}: {e}", path.display()))?;
            (Record::from_csv(&t, *csv_ts, Some(scenario.u_ss))?, None, Vec::new())
        }
        None => {
            let rate = limits.du_max.unwrap_or(f64::INFINITY).min(-limits.du_min.unwrap_or(f64::NEG_INFINITY));
            // The return ramp: from u_ss + du (a staircase: from anywhere in the input range).
            let swing = match (opts.signal, limits.u_min, limits.u_max) {
                (Signal::Staircase, Some(lo), Some(hi)) => (hi - lo).max(2.0 * du.abs()),
                _ => 2.0 * du.abs(),
            };
            let ramp = if rate.is_finite() && rate > 0.0 { (swing / rate).ceil() as usize } else { 1 };
            let samples = exp_cfg.baseline_samples + max_samples * if opts.signal == Signal::Doublet { 2 } else { 1 } + 2 * ramp + 16;
            let file = opts.out.join("experiment.toml");
            std::fs::write(&file, experiment_file(&text, samples, ts)?)?;
            eprintln!(
                "identify: {} test of amplitude du = {du} from u_ss = {} on loop `{}` ({}), output guard [{}, {}], at most {max_duration} {}",
                match opts.signal {
                    Signal::Step => "step",
                    Signal::Doublet => "doublet",
                    Signal::Prbs => "PRBS",
                    Signal::Staircase => "staircase",
                },
                scenario.u_ss,
                opts.loop_name,
                opts.mode.as_str(),
                y_min.map_or("-inf".into(), |v| v.to_string()),
                y_max.map_or("+inf".into(), |v| v.to_string()),
                scenario.time_unit
            );
            if let (Signal::Staircase, Some((lo, hi))) = (opts.signal, exp_cfg.span) {
                eprintln!(
                    "identify: staircase across the setpoint range [{lo}, {hi}] (the output guard widens it by a quarter on each side)"
                );
            }
            let run_opts = run_options(opts, &file, "experiment");
            let shared = std::sync::Arc::new(progress::Shared::new(samples + 1));
            let mut build = |_: &shared_types::PlantHello| -> Box<dyn Controller> {
                Box::new(progress::Reporting::new(Experiment::new(exp_cfg), shared.clone()))
            };
            let printer = progress::Printer::start(shared.clone(), ts, scenario.time_unit.clone());
            let s = runtime::run_with(
                &run_opts,
                Some(CustomController { name: "identify", build: &mut build, any_length: opts.external_plant }),
            );
            drop(printer);
            let s = s?;
            if s.trace.rows.is_empty() {
                return Err(format!("the experiment recorded no sample (end: {})", s.end).into());
            }
            let rec = Record {
                ts,
                u_ss: scenario.u_ss,
                // The input over [k, k+1) is the one the plant reports at sample k+1 (its echo,
                // docs/protocol.md): a late answer leaves the plant on the previous input, which
                // the fit must see. The last sample has no echo: its command.
                u: s.trace.rows.iter().map(|r| shared.applied_before(r.k + 1).unwrap_or(r.step.u)).collect(),
                y: s.trace.rows.iter().map(|r| r.y).collect(),
            };
            let (end, stages) = replay(exp_cfg, &rec);
            eprintln!(
                "identify: test ended ({}) after {} samples: {}",
                s.end,
                rec.y.len(),
                match end {
                    Some(TestEnd::Settled { k }) => format!("response settled at t = {:.4}", k as f64 * ts),
                    Some(TestEnd::MaxDuration { k }) => format!("maximum duration reached at t = {:.4}", k as f64 * ts),
                    Some(TestEnd::GuardAbort { k, y }) =>
                        format!("ABORTED by the output guard at t = {:.4} (y = {y}); input ramped back to u_ss", k as f64 * ts),
                    None => "before its end (the plant stopped)".into(),
                }
            );
            (rec, end, stages)
        }
    };

    // 2. The fit (a staircase: every settled stage on its own; the first one is the fit at the
    // loop's initial operating point).
    let stage_fits: Vec<StageFit> = identify::fit_stages(&record, &stages)
        .into_iter()
        .zip(&stages)
        .filter_map(|(f, st)| match f {
            Ok(f) if st.settled => Some(f),
            Ok(_) => {
                eprintln!("identify: stage from sample {} did not settle: not used", st.start);
                None
            }
            Err(e) => {
                eprintln!("identify: stage from sample {}: {e}: not used", st.start);
                None
            }
        })
        .collect();
    for (i, f) in stage_fits.iter().enumerate() {
        eprintln!(
            "identify: stage {i}: u {} -> {}, y {:.6} -> {:.6}: b0 = {:.6}, tau = {:.6}, model {} (lag {:.4})",
            f.stage.u_from,
            f.stage.u_to,
            f.fit.y0,
            f.y_end,
            f.fit.modified.b0,
            f.fit.modified.tau,
            f.fit.model.model.name(),
            f.fit.model.model.lag()
        );
    }
    let fit = match stage_fits.first() {
        Some(f) => f.fit.clone(),
        None => identify::fit(&record)?,
    };
    eprintln!(
        "identify: {} plant; modified plant b0 = {:.6}, tau = {:.6} (early-response fit, RMS {:.3e}); model {:?}, dead time {}, noise std {:.3e}",
        if fit.integrating { "integrating" } else { "self-regulating" },
        fit.modified.b0,
        fit.modified.tau,
        fit.modified.rms_residual,
        fit.model.model,
        fit.dead_time,
        fit.noise_std
    );

    // 3. The tuning, and its prediction on the loop file's own schedule.
    let setup = LoopSetup { ts, limits, u_ss: scenario.u_ss, y0: fit.y0 };
    let first_step = scenario.setpoints.iter().map(|s| s.r - fit.y0).find(|d| d.abs() > 0.0);
    let tune_opts = TuneOptions { settle: opts.settle, step: first_step, ..Default::default() };
    eprintln!("identify: tuning ({} operating point(s))", stage_fits.len().max(1));
    let tuning = if stage_fits.len() > 1 {
        identify::tune_points(&identify::tune::operating_points(&stage_fits, ts, limits), &tune_opts)
    } else {
        identify::tune(&fit, &setup, &tune_opts)
    };
    let t98 = tuning.predicted.t98.unwrap_or(tuning.settle_target);
    let note = format!(
        "Tuned by `madrpc identify` from {}: b0 = {:.4} x the early-response fit, target t98 {:.4} {};\npredicted on a step of {:.4} against the fitted {} model: t98 {}, overshoot {:.2} %.",
        if opts.from_csv.is_some() { "a recorded experiment" } else { "an open-loop test" },
        tuning.b0_factor,
        tuning.settle_target,
        scenario.time_unit,
        tuning.step,
        fit.model.model.name(),
        fmt_opt(tuning.predicted.t98),
        tuning.predicted.os_pct
    );
    let tuned_text = tuned_file::write(&text, &tuning.madrpc, 5.8 / t98, &note);
    let tuned_sc = crate::loops::from_toml_str(&tuned_text, "tuned.toml")?;
    let tuned_path = opts.out.join("tuned.toml");
    std::fs::write(&tuned_path, &tuned_text)?;
    let predicted = identify::tune::predict(&fit, &tuned_sc, &tuning.madrpc)?;
    // Several operating points: each step predicted against the model of the stage at its
    // middle (docs/method.md §10.4); one: the schedule against the one fitted model.
    let predicted_servo: Vec<(f64, Option<f64>, f64)> = if stage_fits.len() > 1 {
        let whole = servo(&predicted);
        identify::tune::predict_points(&identify::tune::operating_points(&stage_fits, ts, limits), &tuned_sc, &tuning.madrpc)
            .iter()
            .enumerate()
            .map(|(i, p)| (whole.get(i).map_or(p.t_start, |w| w.0), p.t98, p.os_pct))
            .collect()
    } else {
        servo(&predicted)
    };

    // 4. The figure.
    figure::draw(&opts.out.join("identification.png"), &scenario, &record, &fit)?;

    // 5. The check on the real plant.
    let mut measured = None;
    let mut unsettled = None;
    if opts.verify && opts.from_csv.is_some() && scenario.is_external() {
        eprintln!(
            "identify: no closed-loop check: the loop's plant is external (run `madrpc run --external-plant --scenario {}`)",
            tuned_path.display()
        );
    } else if opts.verify {
        if opts.external_plant {
            eprintln!("identify: closed-loop check with {}: start the plant again on loop `{}`", tuned_path.display(), opts.loop_name);
        }
        eprintln!("identify: closed-loop check of {} on the plant", tuned_path.display());
        let run_opts = run_options(opts, &tuned_path, "verify");
        let s = runtime::run(&run_opts)?;
        unsettled = Some(identify::tune::segments_not_settled_at_end(&tuned_sc, &s.trace));
        measured = Some(s.metrics);
    }

    let compare: Vec<serde_json::Value> = {
        let p = &predicted_servo;
        let m = measured.as_ref().map(servo);
        p.iter()
            .enumerate()
            .map(|(i, (t0, t98, os))| {
                let mm = m.as_ref().and_then(|m| m.get(i));
                json!({ "t_start": t0, "predicted_t98": t98, "predicted_os_pct": os,
                        "measured_t98": mm.map(|x| x.1), "measured_os_pct": mm.map(|x| x.2) })
            })
            .collect()
    };
    let j = json!({
        "loop": scenario.name,
        "source": if opts.from_csv.is_some() { "csv" } else if opts.external_plant { "external_plant" } else { "spawned_plant" },
        "experiment": {
            "config": exp_cfg,
            "end": test_end,
            "samples": record.y.len(),
            "stages": stage_fits,
        },
        "fit": fit,
        "tuning": {
            "madrpc": tuning.madrpc,
            "b0_factor": tuning.b0_factor,
            "settle_target": tuning.settle_target,
            "settle_source": tuning.settle_source,
            "check_step": tuning.step,
            "predicted_check": tuning.predicted,
            "input_jitter": tuning.input_jitter,
            "jitter_limit": tuning.jitter_limit,
            "rules": tuning.rules,
            "candidates_tried": tuning.tried.len(),
            "tried": tuning.tried,
            "primary_point": tuning.primary_point,
            "points": tuning.points,
        },
        "prediction": predicted,
        "verification": measured,
        "verification_unsettled_segments": unsettled,
        "servo_predicted_vs_measured": compare,
    });
    std::fs::write(opts.out.join("identification.json"), serde_json::to_string_pretty(&j)? + "\n")?;
    Ok(IdentifySummary {
        out: opts.out.clone(),
        fit,
        tuning,
        predicted,
        predicted_servo,
        measured,
        test_end,
        stages: stage_fits,
        unsettled_segments: unsettled,
    })
}

/// Largest relative departure of a measured settling time from its prediction that a
/// single-point model is trusted with (the issue's ±25 %, docs/method.md §10.4).
pub const PREDICTION_TOLERANCE: f64 = 0.25;

/// Why a step test's tuning does not describe the plant over its setpoint range: the check
/// run's settling time of some segment departs from the prediction by more than
/// [`PREDICTION_TOLERANCE`], or a segment does not end settled. `None` without a check run.
pub fn departs_from_prediction(s: &IdentifySummary) -> Option<String> {
    let m = servo(s.measured.as_ref()?);
    if let Some(u) = s.unsettled_segments.as_ref().filter(|u| !u.is_empty()) {
        return Some(format!("the setpoint segments starting at {u:?} do not end settled"));
    }
    for ((t0, p, _), (_, mm, _)) in s.predicted_servo.iter().zip(&m) {
        match (p, mm) {
            (Some(p), Some(mm)) if (mm - p).abs() > PREDICTION_TOLERANCE * p => {
                return Some(format!("the segment at t = {t0} settles in {mm:.4} against a predicted {p:.4}"));
            }
            (Some(_), None) => return Some(format!("the segment at t = {t0} does not settle")),
            _ => {}
        }
    }
    None
}

/// The terminal side: run and print the result.
pub fn main(opts: IdentifyOptions) -> Result<(), DynError> {
    let mut s = run(&opts)?;
    let span = opts.staircase_if_needed && opts.signal == Signal::Step && opts.from_csv.is_none();
    if let Some(why) = departs_from_prediction(&s).filter(|_| span) {
        if opts.external_plant {
            println!(
                "warning: the closed-loop check departs from the step test's prediction ({why}): the plant changes over its setpoint range; identify again with --signal staircase"
            );
        } else {
            eprintln!(
                "identify: the closed-loop check departs from the step test's prediction ({why}): the plant changes over its setpoint range; identifying again with a staircase across it"
            );
            let first = s.out.join("step-test");
            let _ = std::fs::remove_dir_all(&first);
            std::fs::create_dir_all(&first)?;
            for f in ["tuned.toml", "identification.json", "identification.png", "experiment", "verify"] {
                if s.out.join(f).exists() {
                    std::fs::rename(s.out.join(f), first.join(f))?;
                }
            }
            println!("identify: the step test's result is kept in {} ({why})", first.display());
            s = run(&IdentifyOptions { signal: Signal::Staircase, staircase_if_needed: false, ..opts.clone() })?;
        }
    }
    let c = &s.tuning.madrpc;
    println!(
        "identified: {} plant, b0 = {:.6}, tau = {:.6} (fit), model {} (dead time {}), noise std {:.3e}",
        if s.fit.integrating { "integrating" } else { "self-regulating" },
        s.fit.modified.b0,
        s.fit.modified.tau,
        s.fit.model.model.name(),
        s.fit.dead_time,
        s.fit.noise_std
    );
    let of = match s.tuning.points.get(s.tuning.primary_point) {
        Some(pc) if s.stages.len() > 1 => {
            let stage = s.stages.iter().position(|f| f.stage.u_from == pc.u_ss && f.fit.y0 == pc.y0);
            format!("the fit of stage {}", stage.map_or("?".into(), |i| i.to_string()))
        }
        _ => "fit".to_owned(),
    };
    println!(
        "tuning: tau {:.6}, b0 {:.6} ({:.2} x {of}), wo {:.4}, p {}, c {}, gamma {}, lambda {:.4e}",
        c.tau, c.b0, s.tuning.b0_factor, c.wo, c.p, c.c, c.gamma, c.lambda
    );
    if let Some(TestEnd::GuardAbort { y, .. }) = s.test_end {
        println!(
            "warning: the test was aborted by the output guard (y = {y}): the fit uses the partial response; repeat with a smaller --du"
        );
    }
    if !s.tuning.predicted.admissible {
        println!("warning: no candidate met every rule; the best one found is written (see identification.json, tuning.tried)");
    }
    println!("servo segment   predicted t98   OS %   measured t98   OS %");
    let p = &s.predicted_servo;
    let m = s.measured.as_ref().map(servo);
    for (i, (t0, t98, os)) in p.iter().enumerate() {
        let mm = m.as_ref().and_then(|m| m.get(i));
        println!(
            "{t0:>13.3}   {:>13}   {os:>4.2}   {:>12}   {}",
            fmt_opt(*t98),
            mm.map_or("-".into(), |x| fmt_opt(x.1)),
            mm.map_or("-".into(), |x| format!("{:.2}", x.2))
        );
    }
    if let Some(u) = &s.unsettled_segments {
        if u.is_empty() {
            println!("check run: every setpoint segment ends settled (its last quarter within 2 % of its step)");
        } else {
            println!("warning: check run: the setpoint segments starting at {u:?} do not end settled (oscillation or drift in their last quarter)");
        }
    }
    if let Some(m) = &s.measured {
        let a = &m.audit;
        println!(
            "measured audit: u violation {:.2e}, du violation {:.2e}, guard clamps {}, slack fallbacks {}, warm points {}",
            a.u_violation_max, a.du_violation_max, a.guard_clamps, a.slack_fallbacks, a.warm_point_uses
        );
    }
    println!("wrote {}/{{tuned.toml, identification.json, identification.png}}", s.out.display());
    Ok(())
}

/// The `madrpc run` options of an identification run (the experiment, the closed-loop check):
/// the command's loop, mode and timing, no real-time set-up, no restarts.
fn run_options(opts: &IdentifyOptions, loop_file: &std::path::Path, sub: &str) -> RunOptions {
    RunOptions {
        scenario_arg: loop_file.display().to_string(),
        controller: ControllerKind::Madrpc,
        mode: opts.mode,
        ts_wall: opts.ts_wall,
        wait: opts.wait,
        out: opts.out.join(sub),
        external_plant: opts.external_plant,
        take_over: false,
        fresh_run_only: true,
        loop_name: opts.loop_name.clone(),
        settings: Default::default(),
        connect_timeout: opts.connect_timeout,
        max_restarts: 0,
        plant_args: Vec::new(),
        cpu: None,
        plant_cpu: None,
        fifo: None,
        mlock: false,
        plot: false,
        unbounded: false,
        stream: crate::runtime::stream::StreamOptions { keep_rows: true, ..Default::default() },
        transport: opts.transport.clone(),
        plant_connect: None,
    }
}
