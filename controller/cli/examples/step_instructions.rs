//! Instructions of every single `Madrpc::step` (and of the unconstrained bound of `madrpc bench
//! step` on the same step), counted by callgrind: each step is collected alone and dumped, so the
//! distribution (p50, p90, max) is known, not only the mean of `count_step`. Run it as
//!
//! ```text
//! valgrind --tool=callgrind --collect-atstart=no --callgrind-out-file=/tmp/si/cg.out \
//!     target/release/examples/step_instructions dcmotor
//! step_instructions --summarise /tmp/si/cg.out dcmotor
//! ```
//!
//! (SCENARIO: a built-in scenario or a constrained sequence of `madrpc bench step`.) The first
//! run writes one dump per region: `step` and `bound` alternate, one pair per recorded input.
//! The second reads the dumps' totals and prints the percentiles. Outside valgrind the client
//! requests are no-ops (the magic instruction sequence leaves every register as it was).
use madrpc::config::BackendKind;
use madrpc::control::Controller;
use madrpc_cli::bench::step::{controller, record, sequence, UnconstrainedOptimum};

/// Callgrind's client requests (valgrind/callgrind.h: `VG_USERREQ_TOOL_BASE('C','T')` + n).
const DUMP_STATS: u64 = 0x4354_0000;
const TOGGLE_COLLECT: u64 = 0x4354_0002;

/// A valgrind client request (the amd64 sequence of valgrind.h); returns 0 outside valgrind.
#[cfg(target_arch = "x86_64")]
fn client_request(request: u64) -> u64 {
    let args: [u64; 6] = [request, 0, 0, 0, 0, 0];
    let mut result: u64 = 0;
    // SAFETY: the rotations add up to 128 bits (rdi is unchanged) and `xchg rbx, rbx` is a no-op;
    // valgrind reads the argument block through rax and writes the result to rdx.
    unsafe {
        std::arch::asm!(
            "rol rdi, 3", "rol rdi, 13", "rol rdi, 61", "rol rdi, 51", "xchg rbx, rbx",
            inout("rdx") result, in("rax") args.as_ptr(), inout("rdi") 0u64 => _,
            options(nostack)
        );
    }
    std::hint::black_box(&args);
    result
}

#[cfg(not(target_arch = "x86_64"))]
fn client_request(_request: u64) -> u64 {
    0
}

/// Collect `f` alone and dump its counts.
fn region<T>(f: impl FnOnce() -> T) -> T {
    client_request(TOGGLE_COLLECT);
    let out = f();
    client_request(TOGGLE_COLLECT);
    client_request(DUMP_STATS);
    out
}

fn percentile(sorted: &[u64], q: f64) -> u64 {
    sorted[((sorted.len() as f64 - 1.0) * q).round() as usize]
}

fn summarise(base: &str, name: &str) {
    // callgrind names the dumps BASE.1, BASE.2, ...; the totals line is `totals: N` (Ir).
    let mut counts = Vec::new();
    for i in 1.. {
        let Ok(text) = std::fs::read_to_string(format!("{base}.{i}")) else { break };
        let total = text.lines().find_map(|l| l.strip_prefix("totals:")).map(|v| v.trim().parse::<u64>().unwrap()).unwrap_or(0);
        counts.push(total);
    }
    let (mut step, mut bound): (Vec<u64>, Vec<u64>) = (Vec::new(), Vec::new());
    for pair in counts.chunks_exact(2) {
        step.push(pair[0]);
        bound.push(pair[1]);
    }
    let ratios: Vec<f64> = step.iter().zip(&bound).map(|(s, b)| *s as f64 / *b as f64).collect();
    step.sort_unstable();
    bound.sort_unstable();
    let mean = |v: &[u64]| v.iter().sum::<u64>() as f64 / v.len().max(1) as f64;
    println!(
        "{name}: {} steps; instructions per step p50 {} p90 {} p99 {} max {} mean {:.0}; bound p50 {} max {}; p50 ratio {:.2}",
        step.len(),
        percentile(&step, 0.5),
        percentile(&step, 0.9),
        percentile(&step, 0.99),
        step[step.len() - 1],
        mean(&step),
        percentile(&bound, 0.5),
        bound[bound.len() - 1],
        percentile(&step, 0.5) as f64 / percentile(&bound, 0.5) as f64
    );
    let _ = ratios;
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.first().map(String::as_str) == Some("--summarise") {
        summarise(&args[1], args.get(2).map_or("?", String::as_str));
        return;
    }
    let name = args.first().cloned().unwrap_or_else(|| "dcmotor".into());
    let rec = record(&sequence(&name).unwrap()).unwrap();
    let mut ctl = controller(&rec, BackendKind::ActiveSet).unwrap();
    let mut bound = UnconstrainedOptimum::new(&ctl.nominal_qp().structure.h).unwrap();
    for input in &rec.inputs {
        // As `madrpc bench step` times them: the step with its timer reads, the bound on its q.
        let out = region(|| {
            let t0 = std::time::Instant::now();
            let out = ctl.step(std::hint::black_box(input));
            std::hint::black_box(t0.elapsed());
            out
        });
        std::hint::black_box(out);
        let q = ctl.last_nominal_vectors().0;
        region(|| {
            let t0 = std::time::Instant::now();
            std::hint::black_box(bound.solve(std::hint::black_box(q)));
            std::hint::black_box(t0.elapsed());
        });
    }
    println!("{} steps", rec.inputs.len());
}
