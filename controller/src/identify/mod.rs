//! Identification and tuning (docs/method.md §10): an open-loop experiment that respects the
//! loop's limits and an output guard ([`experiment`]), a fit of the modified plant and of a
//! richer low-order model with dead time ([`mod@fit`]), and a MADRPC tuning chosen by stated rules
//! and checked in closed-loop simulation against the fitted model ([`mod@tune`]).
//!
//! Deterministic and transport-free: the experiment is a [`crate::Controller`], so the same
//! code runs in process ([`experiment::run_in_process`]) and over the sample protocol
//! (`madrpc identify`); a recorded experiment can be fitted from CSV ([`Record::from_csv`]).

pub mod experiment;
pub mod fit;
pub mod model;
pub mod tune;

pub use experiment::{Experiment, ExperimentConfig, Signal, Stage, TestEnd};
pub use fit::{fit, fit_stages, Fit, StageFit};
pub use model::{FittedModel, ModelKind, ModelPlant};
pub use tune::{tune, tune_points, Check, OperatingPoint, TuneOptions, Tuning};

/// Errors of the identification.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IdentifyError {
    /// The record is unusable: a bad sample time, `u` and `y` of different lengths, fewer than
    /// 10 samples or finite outputs, a non-finite input, or a CSV that cannot be read (the
    /// message says which).
    #[error("record: {0}")]
    Record(String),
    /// Every input equals `u_ss`: there is no test in the record, so no response to fit.
    #[error("the input never leaves u_ss: nothing to identify")]
    NoExcitation,
    /// The output never deviates from its value at rest `y0`: no response to fit (the plant
    /// is not connected, or the test amplitude `du` is too small to show).
    #[error("the output never moves: nothing to identify (is the plant connected, is du large enough?)")]
    NoResponse,
}

/// A recorded experiment: `u[k]` held over `[k Ts, (k+1) Ts)`, `y[k]` measured at `k Ts`
/// (NaN where a sample was missing); the plant at rest under `u_ss` before the first sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    /// Sample time `Ts` (the loop's time unit), finite and > 0.
    pub ts: f64,
    /// The steady input the plant rests under before the test (input units); the fit works in
    /// deviations `u - u_ss`, and the test starts at the first input that differs from it.
    pub u_ss: f64,
    /// The *applied* input of each sample (input units; after the limits, so rate-limited ramps
    /// and the return ramp are part of the record). Every value must be finite.
    pub u: Vec<f64>,
    /// The measured output of each sample (output units), as long as `u`; NaN where the sample
    /// was lost.
    pub y: Vec<f64>,
}

impl Record {
    /// Check that the record can be fitted: `ts` finite and > 0, as many outputs as inputs, at
    /// least 10 samples with at least 10 finite outputs, and every input finite.
    pub(crate) fn validate(&self) -> Result<(), IdentifyError> {
        if !(self.ts > 0.0 && self.ts.is_finite()) {
            return Err(IdentifyError::Record(format!("ts = {}: must be a finite number > 0", self.ts)));
        }
        if self.u.len() != self.y.len() {
            return Err(IdentifyError::Record(format!("{} inputs but {} outputs", self.u.len(), self.y.len())));
        }
        if self.u.len() < 10 {
            return Err(IdentifyError::Record(format!("{} samples: at least 10 are needed", self.u.len())));
        }
        if let Some(k) = self.u.iter().position(|v| !v.is_finite()) {
            return Err(IdentifyError::Record(format!("u at sample {k} is not finite")));
        }
        if self.y.iter().filter(|v| v.is_finite()).count() < 10 {
            return Err(IdentifyError::Record("fewer than 10 finite outputs".into()));
        }
        Ok(())
    }

    /// Parse a CSV with a header row naming the columns `u` and `y` (others, e.g. the columns
    /// of `trace.csv`, are ignored), one row per sample at `ts`. `u_ss` is the first row's `u`
    /// unless given.
    pub fn from_csv(text: &str, ts: f64, u_ss: Option<f64>) -> Result<Record, IdentifyError> {
        let mut lines = text.lines().filter(|l| !l.trim().is_empty() && !l.trim_start().starts_with('#'));
        let header = lines.next().ok_or_else(|| IdentifyError::Record("empty CSV".into()))?;
        let cols: Vec<&str> = header.split(',').map(|c| c.trim()).collect();
        let find = |name: &str| {
            cols.iter()
                .position(|c| *c == name)
                .ok_or_else(|| IdentifyError::Record(format!("CSV header {header:?} has no `{name}` column")))
        };
        let (iu, iy) = (find("u")?, find("y")?);
        let (mut u, mut y) = (Vec::new(), Vec::new());
        for (i, line) in lines.enumerate() {
            let f: Vec<&str> = line.split(',').map(|c| c.trim()).collect();
            let get = |j: usize, name: &str| -> Result<f64, IdentifyError> {
                let s = f.get(j).copied().unwrap_or("");
                if s.is_empty() {
                    return Ok(f64::NAN);
                }
                s.parse::<f64>().map_err(|_| IdentifyError::Record(format!("row {}: `{name}` = {s:?} is not a number", i + 2)))
            };
            u.push(get(iu, "u")?);
            y.push(get(iy, "y")?);
        }
        let u_ss = match u_ss {
            Some(v) => v,
            None => *u.first().ok_or_else(|| IdentifyError::Record("no data rows".into()))?,
        };
        let r = Record { ts, u_ss, u, y };
        r.validate()?;
        Ok(r)
    }
}

#[cfg(test)]
mod tests;
