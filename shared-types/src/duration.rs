//! Human durations on the command line: `1ms`, `100us`, `0.05s`, `2s`, `500ns`, `1.5min`.

use core::time::Duration;

/// Parse a duration with a mandatory unit (`ns`, `us`/`µs`, `ms`, `s`, `min`). The number may
/// have a fraction; the result is rounded to the nanosecond and must be > 0.
pub fn parse_duration(s: &str) -> Result<Duration, String> {
    let t = s.trim();
    let split = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .ok_or_else(|| format!("duration {s:?} needs a unit (ns, us, ms, s, min), e.g. `1ms`"))?;
    let (num, unit) = t.split_at(split);
    let value: f64 = num.parse().map_err(|_| format!("duration {s:?}: {num:?} is not a number"))?;
    let scale = match unit.trim() {
        "ns" => 1e-9,
        "us" | "µs" => 1e-6,
        "ms" => 1e-3,
        "s" => 1.0,
        "min" => 60.0,
        u => return Err(format!("duration {s:?}: unknown unit {u:?} (ns, us, ms, s, min)")),
    };
    let secs = value * scale;
    if !secs.is_finite() || secs <= 0.0 {
        return Err(format!("duration {s:?} must be > 0"));
    }
    if secs > 1e9 {
        return Err(format!("duration {s:?} is too long"));
    }
    let nanos = (secs * 1e9).round() as u64;
    if nanos == 0 {
        return Err(format!("duration {s:?} is shorter than 1 ns"));
    }
    Ok(Duration::from_nanos(nanos))
}

/// Format a duration in ns with a readable unit (for messages).
pub fn fmt_ns(ns: u64) -> String {
    if ns >= 1_000_000_000 {
        format!("{:.3} s", ns as f64 * 1e-9)
    } else if ns >= 1_000_000 {
        format!("{:.3} ms", ns as f64 * 1e-6)
    } else if ns >= 1_000 {
        format!("{:.1} us", ns as f64 * 1e-3)
    } else {
        format!("{ns} ns")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_documented_forms() {
        assert_eq!(parse_duration("1ms"), Ok(Duration::from_millis(1)));
        assert_eq!(parse_duration("100us"), Ok(Duration::from_micros(100)));
        assert_eq!(parse_duration("100µs"), Ok(Duration::from_micros(100)));
        assert_eq!(parse_duration("0.05s"), Ok(Duration::from_millis(50)));
        assert_eq!(parse_duration("2s"), Ok(Duration::from_secs(2)));
        assert_eq!(parse_duration("500ns"), Ok(Duration::from_nanos(500)));
        assert_eq!(parse_duration("1.5min"), Ok(Duration::from_secs(90)));
        assert_eq!(parse_duration(" 10 ms "), Ok(Duration::from_millis(10)));
    }

    #[test]
    fn refuses_bad_input() {
        for bad in ["", "1", "ms", "1h", "-1ms", "0s", "0.1ns", "1..2ms", "nan s", "1 m"] {
            let e = parse_duration(bad).unwrap_err();
            assert!(e.contains("duration"), "{bad}: {e}");
        }
    }

    #[test]
    fn formats() {
        assert_eq!(fmt_ns(12), "12 ns");
        assert_eq!(fmt_ns(12_345), "12.3 us");
        assert_eq!(fmt_ns(2_500_000), "2.500 ms");
    }
}
