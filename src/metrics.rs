//! Lap metrics (FORMULATION.md §7).
//!
//! With closed-loop segment lengths `Δs_j = s_{j+1} − s_j` (the last one `L − s_last`):
//! average speed `L / T`, max lateral acceleration `max_j |v_j² κ_j|`, max acceleration
//! `max_j a_x,j`, max brake `max(0, −min_j a_x,j)`, `∫κ² ds ≈ Σ_j κ_j² Δs_j`, max `|κ_j|`.
use serde::{Deserialize, Serialize};

use crate::velocity::Profile;

/// Metrics of one line under one vehicle.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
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
///
/// `s_m`, `kappa_radpm` and `profile.vx_mps` are per station of a line of `length_m`: closed
/// (the last station's segment runs to `length_m`), or open with its last station at
/// `length_m`.
/// Maxima over no entries are 0 (as is the minimum speed of an empty line), the average speed
/// is 0 for a zero lap time, and `max_accel_mps2` / `max_brake_mps2` are never negative.
///
/// # Panics
/// If `s_m`, `kappa_radpm` and `profile.vx_mps` differ in length (a caller bug).
pub fn compute(s_m: &[f64], kappa_radpm: &[f64], length_m: f64, profile: &Profile) -> Metrics {
    assert_eq!(s_m.len(), kappa_radpm.len(), "one curvature per station");
    assert_eq!(s_m.len(), profile.vx_mps.len(), "one speed per station");
    let n = s_m.len();
    let ds = |j: usize| {
        if j + 1 < n {
            s_m[j + 1] - s_m[j]
        } else {
            length_m - s_m[j]
        }
    };
    let max = |values: &mut dyn Iterator<Item = f64>| values.fold(0.0, f64::max);
    let v = &profile.vx_mps;
    let min_speed = v.iter().copied().reduce(f64::min).unwrap_or(0.0);
    let min_ax = profile.ax_mps2.iter().copied().fold(0.0, f64::min);
    Metrics {
        lap_time_s: profile.lap_time_s,
        length_m,
        avg_speed_mps: if profile.lap_time_s > 0.0 {
            length_m / profile.lap_time_s
        } else {
            0.0
        },
        max_speed_mps: max(&mut v.iter().copied()),
        min_speed_mps: min_speed,
        max_lat_accel_mps2: max(&mut v.iter().zip(kappa_radpm).map(|(v, k)| (v * v * k).abs())),
        max_accel_mps2: max(&mut profile.ax_mps2.iter().copied()),
        max_brake_mps2: if min_ax < 0.0 { -min_ax } else { 0.0 },
        kappa_sq_integral: kappa_radpm
            .iter()
            .enumerate()
            .map(|(j, k)| k * k * ds(j))
            .sum(),
        max_abs_kappa_radpm: max(&mut kappa_radpm.iter().map(|k| k.abs())),
    }
}

#[cfg(test)]
mod tests {
    use std::f64::consts::TAU;

    use super::*;
    use crate::vehicle::Vehicle;
    use crate::velocity::closed_profile;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-12 * b.abs().max(1.0)
    }

    #[test]
    fn circle_oracle() {
        let r = 100.0;
        let n = 360;
        let length = TAU * r;
        let s: Vec<f64> = (0..n).map(|j| j as f64 * length / n as f64).collect();
        let k = vec![-1.0 / r; n];
        let profile = closed_profile(&s, &k, length, &Vehicle::default());
        let m = compute(&s, &k, length, &profile);
        let v = (15.0f64 * r).sqrt();
        assert!(close(m.lap_time_s, length / v));
        assert!(
            close(m.avg_speed_mps, v) && close(m.max_speed_mps, v) && close(m.min_speed_mps, v)
        );
        assert!(close(m.max_lat_accel_mps2, 15.0));
        assert_eq!((m.max_accel_mps2, m.max_brake_mps2), (0.0, 0.0));
        // ∫κ² ds = 2π / r on a circle.
        assert!(close(m.kappa_sq_integral, TAU / r));
        assert!(close(m.max_abs_kappa_radpm, 0.01));
    }

    #[test]
    fn hand_made_profile() {
        let s = [0.0, 10.0, 30.0];
        let k = [0.0, -0.02, 0.01];
        let profile = Profile {
            vx_mps: vec![20.0, 10.0, 15.0],
            ax_mps2: vec![-15.0, 3.125, 2.0],
            lap_time_s: 4.0,
        };
        let m = compute(&s, &k, 50.0, &profile);
        assert_eq!(m.avg_speed_mps, 12.5);
        assert_eq!((m.max_speed_mps, m.min_speed_mps), (20.0, 10.0));
        assert!(close(m.max_lat_accel_mps2, 2.25));
        assert_eq!((m.max_accel_mps2, m.max_brake_mps2), (3.125, 15.0));
        // 0 · 10 + 4e-4 · 20 + 1e-4 · (50 − 30)
        assert!(close(m.kappa_sq_integral, 0.01));
        assert_eq!(m.max_abs_kappa_radpm, 0.02);
    }

    #[test]
    fn no_braking_means_zero_brake_and_empty_is_zero() {
        let profile = Profile {
            vx_mps: vec![5.0, 6.0],
            ax_mps2: vec![1.0, 2.0],
            lap_time_s: 1.0,
        };
        let m = compute(&[0.0, 1.0], &[0.0, 0.0], 2.0, &profile);
        assert_eq!(m.max_brake_mps2, 0.0);
        let empty = Profile {
            vx_mps: vec![],
            ax_mps2: vec![],
            lap_time_s: 0.0,
        };
        let m = compute(&[], &[], 0.0, &empty);
        assert_eq!(
            (m.avg_speed_mps, m.min_speed_mps, m.kappa_sq_integral),
            (0.0, 0.0, 0.0)
        );
    }
}
