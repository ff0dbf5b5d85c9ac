//! Lap metrics (FORMULATION.md §7).
use serde::{Deserialize, Serialize};

use crate::velocity::Profile;

/// Metrics of one line under one vehicle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// Lap time, s.
    pub lap_time_s: f64,
    /// Line length, m.
    pub length_m: f64,
    /// length / lap time, m/s.
    pub avg_speed_mps: f64,
    /// Highest station speed, m/s.
    pub max_speed_mps: f64,
    /// Lowest station speed, m/s.
    pub min_speed_mps: f64,
    /// max |v² κ|, m/s².
    pub max_lat_accel_mps2: f64,
    /// Largest longitudinal acceleration, m/s².
    pub max_accel_mps2: f64,
    /// Largest deceleration as a positive magnitude, m/s².
    pub max_brake_mps2: f64,
    /// Σ κ_j² Δs_j over the stations, rad²/m.
    pub kappa_sq_integral: f64,
    /// max |κ|, rad/m.
    pub max_abs_kappa_radpm: f64,
}

/// Compute metrics from stations, curvature and a profile on them.
pub fn compute(s_m: &[f64], kappa_radpm: &[f64], length_m: f64, profile: &Profile) -> Metrics {
    let _ = (s_m, kappa_radpm, length_m, profile);
    todo!()
}
