//! OF-MPC design variants on `G_F` and `G_R` (docs/method.md §6): the choices the paper leaves
//! open that move the disturbance rejection — where `d` enters, the observer form, the pole
//! pattern and its mapping to discrete time, how `d` is held over the horizon, the terminal
//! slack — each run on the nominal and the uncertain plants with the same tuning.

use madrpc::metrics::{self, Metrics, Segment};
use madrpc::ControllerKind;
use shared_types::Scenario;

/// One variant: the keys it sets in `[controller.ofmpc]` (on top of the scenario's table).
#[derive(Debug, Clone, Copy)]
pub struct Variant {
    pub name: &'static str,
    pub keys: &'static [(&'static str, &'static str)],
    pub note: &'static str,
}

/// The default of `[controller.ofmpc]` (the one `reproduce` reports as OF-MPC) comes first.
pub const VARIANTS: &[Variant] = &[
    Variant {
        name: "default (the paper's)",
        keys: &[],
        note: "input disturbance, current observer, [54] poles mapped by exp(s Ts) [55], d held over the horizon, one terminal slack shared by the n rows [52]",
    },
    Variant {
        name: "per-row terminal slack",
        keys: &[("terminal_slack", "auto")],
        note: "one slack per terminal row for n >= 3 (`auto`, the default before this version)",
    },
    Variant { name: "prediction observer", keys: &[("observer", "prediction")], note: "estimate x(k|k-1): y_k is used one sample later" },
    Variant { name: "output disturbance", keys: &[("disturbance", "output")], note: "y = C x + d instead of x+ = A x + B (u + d)" },
    Variant { name: "Tustin pole map", keys: &[("pole_map", "tustin")], note: "z = (1 + s Ts/2)/(1 - s Ts/2) instead of exp(s Ts)" },
    Variant { name: "repeated poles", keys: &[("poles", "repeated")], note: "all n + 1 poles at s = -wo instead of [54]" },
    Variant { name: "d not in prediction", keys: &[("disturbance_hold", "none")], note: "d corrects the state estimate only" },
    Variant {
        name: "2 terminal samples",
        keys: &[("terminal_samples", "2")],
        note: "terminal equality on y(k+p+1), y(k+p+2) only (MADRPC's count)",
    },
    Variant { name: "clarabel backend", keys: &[("backend", "clarabel")], note: "the same QPs solved by the interior-point reference" },
    Variant {
        name: "per-row slack, Tustin",
        keys: &[("terminal_slack", "auto"), ("pole_map", "tustin")],
        note: "the robust slack with the faster pole map",
    },
];

/// The scenarios the variants run on.
pub const SCENARIOS: &[&str] = &["gf", "gf-uncertain", "gr", "gr-uncertain"];

/// The DC motor with full state access: which disturbance estimate.
pub const DC_VARIANTS: &[Variant] = &[
    Variant { name: "default", keys: &[], note: "the defaults (full_state_disturbance = observer)" },
    Variant {
        name: "observer d",
        keys: &[("full_state_disturbance", "observer")],
        note: "the augmented observer's d (same observer as without state access)",
    },
    Variant {
        name: "residual d",
        keys: &[("full_state_disturbance", "residual")],
        note: "one-pole filter of the one-step state residual, pole exp(-wo Ts)",
    },
];

/// The DC motor scenarios of [`DC_VARIANTS`].
pub const DC_SCENARIOS: &[&str] = &["dcmotor", "dcmotor-uncertain"];

/// One variant on one scenario.
pub struct VariantRun {
    pub variant: Variant,
    pub scenario: String,
    /// `Err` when the variant is refused at start (e.g. not observable).
    pub metrics: Result<Metrics, String>,
}

/// The scenario with the variant's keys set in its `[controller.ofmpc]` table.
pub fn apply(sc: &Scenario, v: &Variant) -> Scenario {
    let mut s = sc.clone();
    if let Some(t) = s.controller.get_mut("ofmpc") {
        for (k, val) in v.keys {
            let value = match val.parse::<i64>() {
                Ok(i) => toml::Value::Integer(i),
                Err(_) => toml::Value::String((*val).to_owned()),
            };
            t.insert((*k).to_owned(), value);
        }
    }
    s
}

/// Run every variant on every scenario of [`SCENARIOS`].
pub fn run_all() -> Result<Vec<VariantRun>, Box<dyn std::error::Error>> {
    let mut out = Vec::new();
    let sets = SCENARIOS.iter().map(|n| (*n, VARIANTS)).chain(DC_SCENARIOS.iter().map(|n| (*n, DC_VARIANTS)));
    for (name, variants) in sets {
        let sc = crate::loops::builtin(name)?;
        for v in variants {
            let s = apply(&sc, v);
            let metrics = crate::loops::simulate(&s, ControllerKind::Ofmpc)
                .map(|(trace, _)| metrics::compute(&s, "ofmpc", &trace))
                .map_err(|e| e.to_string());
            out.push(VariantRun { variant: *v, scenario: name.to_owned(), metrics });
        }
    }
    Ok(out)
}

/// First servo segment `(t98, os, tv)` and first regulatory window `(md, itae, tv)`.
pub fn summary(m: &Metrics) -> (Option<f64>, f64, f64, f64, f64, f64) {
    let mut servo = (None, f64::NAN, f64::NAN);
    let mut reg = (f64::NAN, f64::NAN, f64::NAN);
    for s in &m.segments {
        match s {
            Segment::Servo { t98, os_pct, tv, .. } if servo.1.is_nan() => servo = (*t98, *os_pct, *tv),
            Segment::Regulatory { md_pct, itae, tv, .. } if reg.0.is_nan() => reg = (*md_pct, *itae, *tv),
            _ => {}
        }
    }
    (servo.0, servo.1, servo.2, reg.0, reg.1, reg.2)
}
