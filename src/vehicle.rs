//! The vehicle: a four-parameter traction limit (FORMULATION.md §7), its top speed and its
//! width. [`VehicleParams`] is the raw, defaulted input; [`Vehicle`] is the checked type that
//! the rest of the core takes.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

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

/// A checked vehicle: every limit finite and positive, width positive, margin non-negative.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Vehicle {
    params: VehicleParams,
}

fn positive(field: &str, value: f64) -> Result<()> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(Error::invalid(
            format!("vehicle.{field}"),
            format!("must be a finite number > 0, got {value}"),
        ))
    }
}

impl Vehicle {
    /// Check `params`; the only way to get a [`Vehicle`].
    pub fn new(params: VehicleParams) -> Result<Vehicle> {
        positive("accel_mps2", params.accel_mps2)?;
        positive("brake_mps2", params.brake_mps2)?;
        positive("lat_left_mps2", params.lat_left_mps2)?;
        positive("lat_right_mps2", params.lat_right_mps2)?;
        positive("v_max_mps", params.v_max_mps)?;
        positive("vehicle_width_m", params.vehicle_width_m)?;
        if !(params.margin_m.is_finite() && params.margin_m >= 0.0) {
            return Err(Error::invalid(
                "vehicle.margin_m",
                format!("must be a finite number >= 0, got {}", params.margin_m),
            ));
        }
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
