//! The vehicle: a four-parameter traction limit (FORMULATION.md §7), its top speed and its
//! width. [`VehicleParams`] is the raw, defaulted input; [`Vehicle`] is the checked type that
//! the rest of the core takes.

use std::ops::RangeInclusive;

use crate::error::Result;
use crate::schema::{params, wire_enum, Kind, Params};

wire_enum! {
    /// Shape of the combined longitudinal/lateral limit.
    pub enum Traction {
        /// `a_x,avail = a_x,lim · sqrt(1 − (a_y / a_y,lim)²)`.
        Ellipse = "ellipse",
        /// `a_x,avail = a_x,lim · (1 − |a_y| / a_y,lim)`.
        Diamond = "diamond",
    } default Ellipse
}

/// The accepted range of every acceleration limit (`accel_mps2`, `brake_mps2`,
/// `lat_left_mps2`, `lat_right_mps2`), m/s².
pub const ACCEL_RANGE_MPS2: RangeInclusive<f64> = 0.01..=1000.0;
/// The accepted range of the top speed, m/s.
pub const SPEED_RANGE_MPS: RangeInclusive<f64> = 0.1..=1000.0;
/// The accepted range of the vehicle width, m.
pub const WIDTH_RANGE_M: RangeInclusive<f64> = 0.01..=100.0;
/// The accepted range of the margin, m.
pub const MARGIN_RANGE_M: RangeInclusive<f64> = 0.0..=100.0;

const fn accel() -> Kind {
    Kind::Number {
        unit: "m/s²",
        range: Some(ACCEL_RANGE_MPS2),
    }
}

params! {
    /// Raw vehicle parameters with the paper's defaults. Every field is optional on input.
    pub struct VehicleParams in "vehicle" {
        /// Longitudinal acceleration limit, m/s².
        accel_mps2: f64 = 10.0, accel();
        /// Braking limit as a positive magnitude, m/s².
        brake_mps2: f64 = 20.0, accel();
        /// Lateral limit in left turns (κ > 0), m/s².
        lat_left_mps2: f64 = 15.0, accel();
        /// Lateral limit in right turns (κ < 0), m/s².
        lat_right_mps2: f64 = 15.0, accel();
        /// Top speed, m/s.
        v_max_mps: f64 = 100.0, Kind::Number { unit: "m/s", range: Some(SPEED_RANGE_MPS) };
        /// Vehicle width, m; the car's centre keeps half of it from each edge.
        vehicle_width_m: f64 = 2.0, Kind::Number { unit: "m", range: Some(WIDTH_RANGE_M) };
        /// Extra clearance to each edge on top of half the width, m.
        margin_m: f64 = 0.0, Kind::Number { unit: "m", range: Some(MARGIN_RANGE_M) };
        /// Traction model: the shape of the combined longitudinal/lateral limit.
        traction: Traction = Traction::Ellipse, Kind::Choice(Traction::NAMES);
    }
}

/// A checked vehicle: every limit, the top speed and the width in their ranges
/// ([`ACCEL_RANGE_MPS2`], [`SPEED_RANGE_MPS`], [`WIDTH_RANGE_M`], [`MARGIN_RANGE_M`]), so
/// that every lap time and metric of a result is a finite number.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Vehicle {
    params: VehicleParams,
}

/// A test's car: the defaults, changed by `f` (valid, or the test fails).
#[cfg(test)]
impl Vehicle {
    pub(crate) fn with(f: impl FnOnce(&mut VehicleParams)) -> Vehicle {
        let mut p = VehicleParams::default();
        f(&mut p);
        Vehicle::new(p).unwrap()
    }
}

impl Vehicle {
    /// Check `params`; the only way to get a [`Vehicle`].
    pub fn new(params: VehicleParams) -> Result<Vehicle> {
        params.check_bounds()?;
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
