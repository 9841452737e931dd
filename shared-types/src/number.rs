//! Numbers in messages: the shortest form that reads back to the same `f64`, switching to
//! exponent notation for very large or very small magnitudes (`1e-300`, not 300 digits).

/// `v` as a person reads it: `0.05`, `24`, `1e-300`, `1.5e20`, `NaN`, `inf`.
pub fn readable(v: f64) -> String {
    let a = v.abs();
    if v == 0.0 || !v.is_finite() || (1e-4..1e15).contains(&a) {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
}

/// A memory size: a whole number of bytes with an optional unit `K`, `M`, `G`, `KiB`, `MiB`,
/// `GiB` (powers of 1024) or `B` (`512M`, `4GiB`, `1000000`).
pub fn parse_bytes(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let split = t.find(|c: char| !c.is_ascii_digit()).unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let n: u64 = num.parse().map_err(|_| format!("{s:?}: expected a whole number of bytes with an optional unit (512M, 4GiB)"))?;
    let mult: u64 = match unit.trim() {
        "" | "B" => 1,
        "K" | "KiB" | "k" => 1 << 10,
        "M" | "MiB" => 1 << 20,
        "G" | "GiB" => 1 << 30,
        u => return Err(format!("{s:?}: unknown unit {u:?} (B, K, M, G, KiB, MiB, GiB)")),
    };
    n.checked_mul(mult).ok_or_else(|| format!("{s:?}: too large"))
}

#[cfg(test)]
mod tests {
    use super::{parse_bytes, readable};

    #[test]
    fn memory_sizes_parse_with_units() {
        assert_eq!(parse_bytes("512M"), Ok(512 << 20));
        assert_eq!(parse_bytes("4GiB"), Ok(4 << 30));
        assert_eq!(parse_bytes("1000"), Ok(1000));
        assert!(parse_bytes("1.5G").is_err());
        assert!(parse_bytes("99999999999999G").is_err());
    }

    #[test]
    fn short_forms_that_read_back() {
        assert_eq!(readable(0.05), "0.05");
        assert_eq!(readable(24.0), "24");
        assert_eq!(readable(1e-300), "1e-300");
        assert_eq!(readable(-1.5e20), "-1.5e20");
        assert_eq!(readable(f64::NAN), "NaN");
        assert_eq!(readable(f64::NEG_INFINITY), "-inf");
        for v in [1e-300, 3.3e-7, 0.1, 123456.789, 9.87e18] {
            assert_eq!(readable(v).parse::<f64>().unwrap(), v);
        }
    }
}
