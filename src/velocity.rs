//! The quasi-steady-state velocity profile (FORMULATION.md §7).
use crate::vehicle::Vehicle;

/// A velocity profile on the stations of a closed line.
#[derive(Debug, Clone, PartialEq)]
pub struct Profile {
    /// Speed at each station, m/s.
    pub vx_mps: Vec<f64>,
    /// Longitudinal acceleration from station j to j+1 (wrapping), m/s².
    pub ax_mps2: Vec<f64>,
    /// Lap time, s.
    pub lap_time_s: f64,
}

/// QSS profile on a closed line: stations `s_m` (increasing, `s_m[0] = 0`), curvature at each,
/// and the lap length (the segment from the last station back to the first is
/// `length_m - s_m[last]`).
pub fn closed_profile(
    s_m: &[f64],
    kappa_radpm: &[f64],
    length_m: f64,
    vehicle: &Vehicle,
) -> Profile {
    let _ = (s_m, kappa_radpm, length_m, vehicle);
    todo!()
}
