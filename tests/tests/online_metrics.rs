//! The online metrics accumulator (`madrpc::metrics::OnlineMetrics`, used by `madrpc run` so a
//! run of any length keeps no trace in memory) gives exactly the metrics of the batch
//! computation (`madrpc::metrics::compute`, docs/method.md §8) on every built-in scenario with
//! every controller it runs, on the whole run, on runs cut short at any boundary, and on traces
//! with rejected (NaN) samples.

use madrpc::metrics::{compute, Metrics, OnlineMetrics};
use madrpc::trace::Trace;
use madrpc::ControllerKind;

/// Bit-exact comparison (NaN equal to NaN): the Debug text prints every f64 in full.
fn same(a: &Metrics, b: &Metrics) -> bool {
    format!("{a:?}") == format!("{b:?}")
}

fn online(s: &shared_types::Scenario, name: &str, trace: &Trace) -> Metrics {
    let mut m = OnlineMetrics::new(s, name);
    for row in &trace.rows {
        m.push(row);
    }
    assert_eq!(m.rows(), trace.rows.len());
    m.finish()
}

#[test]
fn online_metrics_equal_the_batch_metrics_on_every_builtin_scenario() {
    let mut checked = 0;
    for &name in plant_process::scenarios::builtin_names() {
        let sc = madrpc_cli::loops::builtin(name).unwrap();
        for k in ControllerKind::ALL {
            if !sc.controller.contains_key(k.as_str()) {
                continue;
            }
            let (trace, _) = madrpc_cli::loops::simulate(&sc, k).unwrap();
            let batch = compute(&sc, k.as_str(), &trace);
            assert!(!batch.segments.is_empty(), "{name}/{}", k.as_str());
            let on = online(&sc, k.as_str(), &trace);
            assert!(same(&batch, &on), "{name}/{}:\nbatch  {batch:?}\nonline {on:?}", k.as_str());
            // cut short (a run stopped by a signal): before, at and after every boundary
            let n = trace.rows.len();
            let mut cuts: Vec<usize> = vec![1, 2, n / 3, n - 1];
            for s in sc.setpoints.iter().map(|s| sc.sample_of(s.t)).chain(sc.events.iter().map(|e| sc.sample_of(e.t))) {
                cuts.extend([s.saturating_sub(1).max(1), s.max(1), s + 1, s + 2]);
            }
            for cut in cuts.into_iter().filter(|c| *c >= 1 && *c <= n) {
                let part = Trace { rows: trace.rows[..cut].to_vec() };
                let (b, o) = (compute(&sc, "x", &part), online(&sc, "x", &part));
                assert!(same(&b, &o), "{name}/{} cut at {cut}:\nbatch  {b:?}\nonline {o:?}", k.as_str());
            }
            // rejected samples (no y) in the middle of segments
            let mut holed = trace.clone();
            for i in (3..n).step_by(37) {
                holed.rows[i].y = f64::NAN;
            }
            let (b, o) = (compute(&sc, "x", &holed), online(&sc, "x", &holed));
            assert!(same(&b, &o), "{name}/{} with NaN rows:\nbatch  {b:?}\nonline {o:?}", k.as_str());
            checked += 1;
        }
    }
    assert!(checked >= 20, "{checked}");
}

/// A run that took over a running plant at sample `k0` (docs/protocol.md §5a): `start_at(k0)`
/// then the rows from `k0` give the batch metrics of the trace padded with `k0` unknown rows
/// (NaN output and input, the hold path) — before, at and after every boundary.
#[test]
fn online_metrics_started_at_a_take_over_sample_equal_the_padded_batch_metrics() {
    let mut checked = 0;
    for &name in plant_process::scenarios::builtin_names() {
        let sc = madrpc_cli::loops::builtin(name).unwrap();
        let (trace, _) = madrpc_cli::loops::simulate(&sc, ControllerKind::Madrpc).unwrap();
        let n = trace.rows.len();
        let y0 = trace.rows[0].y;
        let mut starts: Vec<usize> = vec![1, n / 2, n - 1];
        for s in sc.setpoints.iter().map(|s| sc.sample_of(s.t)).chain(sc.events.iter().map(|e| sc.sample_of(e.t))) {
            starts.extend([s.saturating_sub(1).max(1), s, s + 1]);
        }
        for k0 in starts.into_iter().filter(|k| *k >= 1 && *k < n) {
            let mut padded = trace.clone();
            for row in &mut padded.rows[..k0] {
                row.y = f64::NAN;
                row.r = sc.reference_at(row.k, y0);
                row.step = madrpc::control::StepOutput::law(f64::NAN, madrpc::control::StepPath::Hold, [f64::NAN; 3]);
            }
            let batch = compute(&sc, "x", &padded);
            let mut m = OnlineMetrics::new(&sc, "x");
            m.start_at(k0, y0);
            for row in &trace.rows[k0..] {
                m.push(row);
            }
            assert_eq!(m.rows(), n);
            let on = m.finish();
            assert!(same(&batch, &on), "{name} from {k0}:\nbatch  {batch:?}\nonline {on:?}");
            checked += 1;
        }
    }
    assert!(checked >= 30, "{checked}");
}
