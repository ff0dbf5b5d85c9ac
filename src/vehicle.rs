//! The vehicle: a four-parameter traction limit (FORMULATION.md §7), its top speed and its
//! width. [`VehicleParams`] is the raw, defaulted input; [`Vehicle`] is the checked type that
//! the rest of the core takes.

use serde::{Deserialize, Serialize};

use crate::error::{in_range, Error, Result};

/// Shape of the combined longitudinal/lateral limit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Traction {
    /// `a_x,avail = a_x,lim · sqrt(1 − (a_y / a_y,lim)²)`.
    #[default]
    Ellipse,
    /// `a_x,avail = a_x,lim · (1 − |a_y| / a_y,lim)`.
    Diamond,
}

impl std::str::FromStr for Traction {
    type Err = Error;
    fn from_str(s: &str) -> Result<Traction> {
        match s {
            "ellipse" => Ok(Traction::Ellipse),
            "diamond" => Ok(Traction::Diamond),
            other => Err(Error::invalid(
                "vehicle.traction",
                format!("unknown traction model {other:?}; use \"ellipse\" or \"diamond\""),
            )),
        }
    }
}

/// Raw vehicle parameters with the paper's defaults. Every field is optional on input.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VehicleParams {
    /// Longitudinal acceleration limit, m/s² (default 10).
    pub accel_mps2: f64,
    /// Braking limit as a positive magnitude, m/s² (default 20).
    pub brake_mps2: f64,
    /// Lateral limit in left turns (κ > 0), m/s² (default 15).
    pub lat_left_mps2: f64,
    /// Lateral limit in right turns (κ < 0), m/s² (default 15).
    pub lat_right_mps2: f64,
    /// Top speed, m/s (default 100).
    pub v_max_mps: f64,
    /// Vehicle width, m (default 2.0); the car's centre keeps half of it from each edge.
    pub vehicle_width_m: f64,
    /// Extra clearance to each edge on top of half the width, m (default 0).
    pub margin_m: f64,
    /// Traction model (default ellipse).
    pub traction: Traction,
}

impl Default for VehicleParams {
    fn default() -> Self {
        VehicleParams {
            accel_mps2: 10.0,
            brake_mps2: 20.0,
            lat_left_mps2: 15.0,
            lat_right_mps2: 15.0,
            v_max_mps: 100.0,
            vehicle_width_m: 2.0,
            margin_m: 0.0,
            traction: Traction::Ellipse,
        }
    }
}

/// The accepted range of every acceleration limit (`accel_mps2`, `brake_mps2`,
/// `lat_left_mps2`, `lat_right_mps2`), m/s².
pub const ACCEL_RANGE_MPS2: std::ops::RangeInclusive<f64> = 0.01..=1000.0;
/// The accepted range of the top speed, m/s.
pub const SPEED_RANGE_MPS: std::ops::RangeInclusive<f64> = 0.1..=1000.0;
/// The accepted range of the vehicle width, m.
pub const WIDTH_RANGE_M: std::ops::RangeInclusive<f64> = 0.01..=100.0;
/// The accepted range of the margin, m.
pub const MARGIN_RANGE_M: std::ops::RangeInclusive<f64> = 0.0..=100.0;

/// A checked vehicle: every limit, the top speed and the width in their ranges
/// ([`ACCEL_RANGE_MPS2`], [`SPEED_RANGE_MPS`], [`WIDTH_RANGE_M`], [`MARGIN_RANGE_M`]), so
/// that every lap time and metric of a result is a finite number.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Vehicle {
    params: VehicleParams,
}

impl Vehicle {
    /// Check `params`; the only way to get a [`Vehicle`].
    pub fn new(params: VehicleParams) -> Result<Vehicle> {
        let p = &params;
        for (name, value) in [
            ("accel_mps2", p.accel_mps2),
            ("brake_mps2", p.brake_mps2),
            ("lat_left_mps2", p.lat_left_mps2),
            ("lat_right_mps2", p.lat_right_mps2),
        ] {
            in_range(&format!("vehicle.{name}"), value, &ACCEL_RANGE_MPS2, "m/s²")?;
        }
        in_range("vehicle.v_max_mps", p.v_max_mps, &SPEED_RANGE_MPS, "m/s")?;
        in_range(
            "vehicle.vehicle_width_m",
            p.vehicle_width_m,
            &WIDTH_RANGE_M,
            "m",
        )?;
        in_range("vehicle.margin_m", p.margin_m, &MARGIN_RANGE_M, "m")?;
        Ok(Vehicle { params })
    }

    /// The checked parameters.
    pub fn params(&self) -> &VehicleParams {
        &self.params
    }

    /// Clearance the car's centre must keep from each edge: half the width plus the margin.
    pub fn clearance_m(&self) -> f64 {
        0.5 * self.params.vehicle_width_m + self.params.margin_m
    }

    /// Lateral limit for a signed curvature (left turn, κ > 0, uses the left limit).
    pub fn lat_limit_mps2(&self, kappa_radpm: f64) -> f64 {
        if kappa_radpm >= 0.0 {
            self.params.lat_left_mps2
        } else {
            self.params.lat_right_mps2
        }
    }
}
