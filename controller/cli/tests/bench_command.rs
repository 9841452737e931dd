//! `madrpc bench step` and `madrpc bench loop` as a user runs them, on tiny workloads: the files
//! and JSON records they promise. Nothing here looks at a timing value (speed is measured by the
//! benchmarks, never asserted in a test).

mod common;

fn tmpdir(tag: &str) -> std::path::PathBuf {
    common::tmpdir("bench", tag)
}

#[test]
fn bench_step_writes_summary_histograms_plot_and_json_records() {
    let dir = tmpdir("step");
    let records = common::bench_records(
        &["step", "--steps", "300", "--clarabel-steps", "30", "--scenario", "gf", "--scenario", "dcmotor-steps"],
        &dir,
        "step.json",
    );
    for scenario in ["gf", "dcmotor-steps"] {
        for backend in ["clarabel", "active_set", "unconstrained"] {
            let r = records.iter().find(|r| r["scenario"] == scenario && r["backend"] == backend);
            let r = r.unwrap_or_else(|| panic!("no record for {scenario}/{backend}"));
            for k in ["p50_ns", "p99_ns", "p999_ns", "max_ns", "count", "max_iterations"] {
                assert!(r[k].is_u64(), "{scenario}/{backend} lacks {k}");
            }
        }
    }
    // The constrained sequence is what its name says: the rate limit binds after every one of
    // its setpoint steps, in most of its samples; the share is counted exactly (KKT of the
    // equality-constrained optimum), not estimated from timings.
    let share = |s: &str| records.iter().find(|r| r["scenario"] == s).unwrap()["active_share"].as_f64().unwrap();
    assert!(share("dcmotor-steps") > 0.5, "dcmotor-steps: {}", share("dcmotor-steps"));
    assert!(share("gf") < share("dcmotor-steps"));
    assert!(records.iter().find(|r| r["scenario"] == "dcmotor-steps").unwrap()["mean_iterations"].as_f64().unwrap() > 2.0);
    let summary = std::fs::read_to_string(dir.join("out/summary.md")).unwrap();
    assert!(summary.contains("p99.9") && summary.contains("clarabel/this") && summary.contains("constrained steps"), "{summary}");
    assert!(dir.join("out/step.png").is_file());
    let hgrms =
        std::fs::read_dir(dir.join("out")).unwrap().filter(|e| e.as_ref().unwrap().path().extension().is_some_and(|x| x == "hgrm")).count();
    assert!(hgrms >= 6, "one .hgrm per scenario and configuration, found {hgrms}");
}

#[test]
fn bench_loop_runs_both_wake_up_strategies_over_iceoryx2_and_reports_them() {
    // Two busy processes: serialised with the other real-process tests.
    let lock = shared_types::testing::process_test_lock();
    let dir = tmpdir("loop");
    let records = common::bench_records(
        &["loop", "--steps", "300", "--ts-wall", "2ms", "--wait", "spin,event", "--placement", "separate", "--fifo", "0"],
        &dir,
        "loop.json",
    );
    assert_eq!(records.len(), 2);
    for (r, wait) in records.iter().zip(["spin", "event"]) {
        assert_eq!(r["wait"], wait);
        assert_eq!(r["ts_wall_ns"], 2_000_000);
        let lat = &r["latency"];
        assert!(lat["deadline_misses"].is_u64());
        for h in ["round_trip", "compute", "qp", "observer"] {
            for k in ["p50_ns", "p90_ns", "p99_ns", "p999_ns", "p9999_ns", "max_ns", "count"] {
                assert!(lat["histograms"][h][k].is_u64(), "{wait}: {h}.{k}");
            }
        }
        assert_eq!(lat["faults"]["end"], "completed");
        // The floor of the same window: as many timed sleeps as steps, its figures and count of
        // late wake-ups; the CPU shares of both processes.
        let f = &r["floor"];
        assert_eq!(f["cycles"], 300, "{f}");
        for k in ["p50_ns", "p99_ns", "p999_ns", "max_ns", "late_wakeups"] {
            assert!(f[k].is_u64(), "{wait}: floor.{k}");
        }
        assert!(r["deadline_misses"].is_u64());
        for k in ["controller_cpu_pct", "plant_cpu_pct"] {
            let v = r[k].as_f64().unwrap();
            assert!(v > 0.0 && v.is_finite(), "{wait}: {k} = {v}");
        }
    }
    // Busy-polling burns its core; the event wait sleeps between samples.
    let cpu = |i: usize| records[i]["controller_cpu_pct"].as_f64().unwrap();
    assert!(cpu(0) > cpu(1), "spin {} % vs event {} %", cpu(0), cpu(1));
    let summary = std::fs::read_to_string(dir.join("out/summary.md")).unwrap();
    assert!(summary.contains("round_trip") && summary.contains("vs spin") && summary.contains("floor"), "{summary}");
    assert!(dir.join("out/percentiles.png").is_file());
    drop(lock);
}

#[test]
fn bench_loop_records_the_placement_and_runs_hybrid_on_both() {
    let lock = shared_types::testing::process_test_lock();
    let dir = tmpdir("placement");
    let records = common::bench_records(
        &["loop", "--steps", "200", "--ts-wall", "2ms", "--wait", "hybrid", "--placement", "separate,same"],
        &dir,
        "loop.json",
    );
    assert_eq!(records.len(), 2);
    for (r, (placement, cpus)) in records.iter().zip([("separate", [1, 0]), ("same", [1, 1])]) {
        assert_eq!(r["wait"], "hybrid");
        assert_eq!(r["placement"], placement);
        assert_eq!([r["controller_cpu"].as_u64().unwrap(), r["plant_cpu"].as_u64().unwrap()], cpus);
        // The floor on the same cores as the loop.
        assert_eq!(r["floor"]["cpus"], serde_json::json!(cpus), "{placement}");
        assert!(r["floor"]["late_wakeups"].is_u64() && r["floor"]["companion_late_wakeups"].is_u64());
        assert_eq!(r["latency"]["faults"]["end"], "completed", "{placement}");
        assert!(r["latency"]["faults"]["controller_hybrid"]["polled"].is_u64(), "{placement}");
        assert!(r["deadline_misses"].is_u64());
    }
    let summary = std::fs::read_to_string(dir.join("out/summary.md")).unwrap();
    assert!(summary.contains("| separate | hybrid |") && summary.contains("| same | hybrid |"), "{summary}");
    drop(lock);
}
