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

#[cfg(test)]
mod tests {
    use super::readable;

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
