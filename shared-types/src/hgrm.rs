//! HdrHistogram's percentile-distribution text format (`.hgrm`), as written by the Java
//! library's `outputPercentileDistribution` and read by its plotter: one line per percentile
//! step (value, percentile, total count, `1/(1-percentile)`), then a footer with mean, standard
//! deviation, max, count and the bucket layout.

use hdrhistogram::Histogram;
use std::fmt::Write as _;

/// The histogram every latency of the project is recorded in: 1 ns to 1 h, 3 significant
/// figures (0.1 % resolution at every magnitude).
pub fn latency_histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 3_600_000_000_000, 3).expect("valid histogram bounds")
}

/// Write the percentile distribution of `h` (5 ticks per half distance, the Java default) with
/// values divided by `scale` (1000: ns recorded, µs printed).
pub fn write_hgrm<W: std::io::Write>(w: &mut W, h: &Histogram<u64>, scale: f64) -> std::io::Result<()> {
    w.write_all(percentile_distribution(h, scale, 5).as_bytes())
}

/// `report.json` → `report.hgrm`; `report` → `report.hgrm`.
pub fn hgrm_path(path: &std::path::Path) -> std::path::PathBuf {
    path.with_extension("hgrm")
}

/// Sub-buckets per bucket of a histogram with `sigfig` significant figures (the crate does not
/// expose it): the next power of two above `2 * 10^sigfig`.
fn sub_buckets(sigfig: u8) -> u64 {
    let single_unit = 2 * 10u64.pow(sigfig as u32);
    single_unit.next_power_of_two()
}

/// The percentile distribution of `h` with values divided by `scale` (e.g. 1000 to print
/// microseconds from nanoseconds), `ticks` percentile steps per half distance (the Java default
/// is 5).
pub fn percentile_distribution(h: &Histogram<u64>, scale: f64, ticks: u32) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "{:>12} {:>14} {:>10} {:>14}\n", "Value", "Percentile", "TotalCount", "1/(1-Percentile)");
    let mut total = 0u64;
    for v in h.iter_quantiles(ticks).take_while(|_| !h.is_empty()) {
        total += v.count_since_last_iteration();
        let value = h.highest_equivalent(v.value_iterated_to()) as f64 / scale;
        let q = v.quantile_iterated_to();
        if q < 1.0 {
            let _ = writeln!(out, "{value:12.3} {q:2.12} {total:10} {:14.2}", 1.0 / (1.0 - q));
        } else {
            let _ = writeln!(out, "{value:12.3} {q:2.12} {total:10}");
        }
    }
    let (mean, sd, max) = if h.is_empty() { (0.0, 0.0, 0.0) } else { (h.mean() / scale, h.stdev() / scale, h.max() as f64 / scale) };
    let _ = writeln!(out, "#[Mean    = {mean:12.3}, StdDeviation   = {sd:12.3}]");
    let _ = writeln!(out, "#[Max     = {max:12.3}, Total count    = {:12}]", h.len());
    let _ = writeln!(out, "#[Buckets = {:12}, SubBuckets     = {:12}]", h.buckets(), sub_buckets(h.sigfig()));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn format_has_the_header_rising_percentiles_and_the_footer() {
        let mut h = Histogram::<u64>::new_with_bounds(1, 1_000_000, 3).unwrap();
        for v in 1..=1000u64 {
            h.record(v * 10).unwrap();
        }
        let text = percentile_distribution(&h, 1000.0, 5);
        let mut lines = text.lines();
        assert!(lines.next().unwrap().contains("1/(1-Percentile)"));
        assert_eq!(lines.next().unwrap(), "");
        let rows: Vec<Vec<f64>> = text
            .lines()
            .skip(2)
            .take_while(|l| !l.starts_with('#'))
            .map(|l| l.split_whitespace().map(|x| x.parse().unwrap()).collect())
            .collect();
        assert!(rows.len() > 10);
        assert!(rows.windows(2).all(|w| w[0][1] <= w[1][1] && w[0][0] <= w[1][0] && w[0][2] <= w[1][2]));
        let last = rows.last().unwrap();
        assert_eq!(last.len(), 3);
        assert_eq!(last[1], 1.0);
        assert_eq!(last[2], 1000.0);
        assert!((last[0] - 10.0).abs() < 0.02, "{last:?}");
        // Values are reported as the highest equivalent value of their bucket (as in Java).
        assert!(text.contains("#[Max     =       10.007, Total count    =         1000]"), "{text}");
        assert!(text.contains("SubBuckets     =         2048]"));
    }

    #[test]
    fn an_empty_histogram_has_the_header_and_a_zero_footer() {
        let text = percentile_distribution(&latency_histogram(), 1000.0, 5);
        assert!(text.starts_with("       Value     Percentile TotalCount 1/(1-Percentile)\n\n"), "{text}");
        assert!(text.contains("Total count    =            0]"), "{text}");
    }
}
