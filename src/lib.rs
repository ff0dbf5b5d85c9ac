//! raceline: spline-based minimum-curvature racing lines.
#![warn(missing_docs)]
// Index loops mirror the formulas (basis index r, station j, control point i) they implement.
#![allow(clippy::needless_range_loop)]

pub mod demo;
pub mod error;
pub mod metrics;
pub mod options;
pub mod pipeline;
pub mod solution;
pub mod track;
pub mod vehicle;
pub mod velocity;

pub use error::{Error, Result};
pub use options::{Options, OptionsParams};
pub use pipeline::{evaluate, optimize, optimize_until, Problem};
pub use solution::{Evaluation, Solution};
pub use track::{Line, Track, TrackPoint};
pub use vehicle::{Vehicle, VehicleParams};
pub mod geometry;
pub mod limits;
pub mod qp;
pub mod reference;
pub mod spline;

pub mod cache;
pub mod pool;
pub mod server;
