//! The constraint-only warm point of docs/method.md §5a, step 3: the previous plan's applied inputs,
//! shifted by one (last repeated) and clamped forward so that every hard magnitude and rate row
//! holds. A clamp, not a projection; O(c); never fails.

use shared_types::Limits;

/// Clamp `v` forward in place, starting from `v_{-1} = u_applied_prev`:
/// `v_i := min(max(v_i, max(u_min, v_{i-1} + du_min)), min(u_max, v_{i-1} + du_max))`.
///
/// When `u_applied_prev` itself is outside the magnitude limits the rate window cannot meet
/// the magnitude window on the first move; the magnitude limits then win (they are the
/// actuator's hard limits).
pub fn clamp_forward(v: &mut [f64], u_applied_prev: f64, limits: &Limits) {
    let b = limits.bounds();
    let mut prev = u_applied_prev;
    for vi in v.iter_mut() {
        let (lo, hi) = interval(prev, &b);
        *vi = vi.clamp(lo, hi);
        prev = *vi;
    }
}

/// The interval of inputs allowed after `prev` by the magnitude and rate limits.
pub fn admissible_interval(prev: f64, limits: &Limits) -> (f64, f64) {
    interval(prev, &limits.bounds())
}

#[inline]
fn interval(prev: f64, b: &shared_types::Bounds) -> (f64, f64) {
    let (u_min, u_max) = (b.u_min, b.u_max);
    let lo = u_min.max(prev + b.du_min);
    let hi = u_max.min(prev + b.du_max);
    if lo <= hi {
        (lo, hi)
    } else if prev > u_max {
        (u_min, u_max.max(u_min))
    } else {
        (u_min.min(u_max), u_max)
    }
}

/// Shift a plan by one sample, repeating the last entry.
pub fn shift(plan: &mut [f64]) {
    if plan.len() > 1 {
        plan.copy_within(1.., 0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig { failure_persistence: None, .. ProptestConfig::default() })]
        #[test]
        fn clamped_plan_satisfies_every_hard_row(
            u_min in -10.0f64..0.0, width in 0.1f64..20.0, du in 0.01f64..3.0,
            frac in 0.0f64..1.0, plan in prop::collection::vec(-30.0f64..30.0, 1..25),
        ) {
            let limits = Limits { u_min: Some(u_min), u_max: Some(u_min + width), du_min: Some(-du), du_max: Some(du), ..Default::default() };
            let prev = u_min + frac * width;
            let mut v = plan.clone();
            clamp_forward(&mut v, prev, &limits);
            let mut last = prev;
            for &vi in &v {
                prop_assert!(vi >= u_min - 1e-12 && vi <= u_min + width + 1e-12);
                prop_assert!(vi - last <= du + 1e-12 && vi - last >= -du - 1e-12);
                last = vi;
            }
        }
    }

    #[test]
    fn out_of_limit_previous_input_is_brought_back_inside_the_magnitude_limits() {
        let limits = Limits { u_min: Some(-1.0), u_max: Some(1.0), du_min: Some(-0.1), du_max: Some(0.1), ..Default::default() };
        let mut v = [5.0, 5.0];
        clamp_forward(&mut v, 3.0, &limits);
        assert!(v.iter().all(|x| (-1.0..=1.0).contains(x)));
    }
}
