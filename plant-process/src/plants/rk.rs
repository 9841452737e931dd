//! Adaptive Dormand–Prince 5(4) integrator on fixed-size arrays (no heap allocation), for
//! autonomous systems `x' = f(x)` (the input is held constant over the interval).

/// Counters of one or more integrations.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RkStats {
    pub accepted: u64,
    pub rejected: u64,
    /// Steps accepted at the minimum step size although the error test failed.
    pub forced: u64,
    /// Integrations abandoned (step budget exhausted or non-finite state); the state is then NaN.
    pub failed: u64,
}

/// Dormand–Prince 5(4) with the standard step-size controller; the last accepted step size is
/// reused by the next call.
#[derive(Debug, Clone, Copy)]
pub struct Dopri5 {
    pub rtol: f64,
    pub atol: f64,
    /// Step budget of one call to [`Dopri5::integrate`].
    pub max_steps: u64,
    h: f64,
    pub stats: RkStats,
}

// Tableau of Dormand & Prince (1980); the nodes c_i are not needed (autonomous system).
const A21: f64 = 1.0 / 5.0;
const A31: f64 = 3.0 / 40.0;
const A32: f64 = 9.0 / 40.0;
const A41: f64 = 44.0 / 45.0;
const A42: f64 = -56.0 / 15.0;
const A43: f64 = 32.0 / 9.0;
const A51: f64 = 19372.0 / 6561.0;
const A52: f64 = -25360.0 / 2187.0;
const A53: f64 = 64448.0 / 6561.0;
const A54: f64 = -212.0 / 729.0;
const A61: f64 = 9017.0 / 3168.0;
const A62: f64 = -355.0 / 33.0;
const A63: f64 = 46732.0 / 5247.0;
const A64: f64 = 49.0 / 176.0;
const A65: f64 = -5103.0 / 18656.0;
const A71: f64 = 35.0 / 384.0;
const A73: f64 = 500.0 / 1113.0;
const A74: f64 = 125.0 / 192.0;
const A75: f64 = -2187.0 / 6784.0;
const A76: f64 = 11.0 / 84.0;
// Error coefficients: 5th-order minus embedded 4th-order weights.
const E1: f64 = 71.0 / 57600.0;
const E3: f64 = -71.0 / 16695.0;
const E4: f64 = 71.0 / 1920.0;
const E5: f64 = -17253.0 / 339200.0;
const E6: f64 = 22.0 / 525.0;
const E7: f64 = -1.0 / 40.0;

#[inline]
fn lin<const N: usize>(x: &[f64; N], h: f64, terms: &[(f64, &[f64; N])]) -> [f64; N] {
    let mut out = *x;
    for (coef, k) in terms {
        for i in 0..N {
            out[i] += h * coef * k[i];
        }
    }
    out
}

impl Dopri5 {
    pub fn new(rtol: f64, atol: f64) -> Self {
        Self { rtol, atol, max_steps: 1_000_000, h: 0.0, stats: RkStats::default() }
    }

    /// Integrate `x' = f(x)` over `span > 0` in place.
    pub fn integrate<const N: usize, F: FnMut(&[f64; N]) -> [f64; N]>(&mut self, mut f: F, x: &mut [f64; N], span: f64) {
        if span.is_nan() || span <= 0.0 {
            return;
        }
        let h_min = span * 1e-12;
        // Proposed step: the controller's last proposal (not shortened by the end of an interval).
        let mut h_prop = if self.h > 0.0 { self.h } else { span };
        let mut t = 0.0;
        let mut k1 = f(x);
        let mut steps = 0u64;
        while t < span {
            steps += 1;
            if steps > self.max_steps || !x.iter().all(|v| v.is_finite()) {
                self.stats.failed += 1;
                *x = [f64::NAN; N];
                return;
            }
            let remaining = span - t;
            let last = h_prop >= remaining * (1.0 - 1e-12);
            let h = if last { remaining } else { h_prop };
            let k2 = f(&lin(x, h, &[(A21, &k1)]));
            let k3 = f(&lin(x, h, &[(A31, &k1), (A32, &k2)]));
            let k4 = f(&lin(x, h, &[(A41, &k1), (A42, &k2), (A43, &k3)]));
            let k5 = f(&lin(x, h, &[(A51, &k1), (A52, &k2), (A53, &k3), (A54, &k4)]));
            let k6 = f(&lin(x, h, &[(A61, &k1), (A62, &k2), (A63, &k3), (A64, &k4), (A65, &k5)]));
            let xn = lin(x, h, &[(A71, &k1), (A73, &k3), (A74, &k4), (A75, &k5), (A76, &k6)]);
            let k7 = f(&xn);
            let mut err2 = 0.0;
            for i in 0..N {
                let e = h * (E1 * k1[i] + E3 * k3[i] + E4 * k4[i] + E5 * k5[i] + E6 * k6[i] + E7 * k7[i]);
                let sc = self.atol + self.rtol * x[i].abs().max(xn[i].abs());
                err2 += (e / sc) * (e / sc);
            }
            let err = (err2 / N as f64).sqrt();
            if err <= 1.0 || h <= h_min {
                if err > 1.0 {
                    self.stats.forced += 1;
                }
                self.stats.accepted += 1;
                t = if last { span } else { t + h };
                *x = xn;
                k1 = k7; // first same as last
                let fac = if err == 0.0 { 5.0 } else { (0.9 * err.powf(-0.2)).clamp(0.2, 5.0) };
                h_prop = if last { h_prop.max(h * fac) } else { h * fac }.max(h_min);
            } else {
                self.stats.rejected += 1;
                let fac = if err.is_finite() { (0.9 * err.powf(-0.2)).clamp(0.2, 1.0) } else { 0.2 };
                h_prop = (h * fac).max(h_min);
            }
        }
        self.h = h_prop;
    }
}
