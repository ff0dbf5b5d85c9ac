//! # raceline: spline-based minimum-curvature racing lines
//!
//! An implementation of Xue, Yue & Dolan, *Spline-Based Minimum-Curvature Trajectory
//! Optimization for Autonomous Racing*, with the corrections of `FORMULATION.md`: fit a
//! periodic cubic B-spline to the track's centre line, solve a sparse QP over its control
//! points (hundreds of variables instead of TUM's thousands) to minimize `∫κ² ds` inside the
//! track limits, iterate Gauss–Newton on the full curvature Jacobian, and run a
//! quasi-steady-state velocity profile under a traction ellipse for lap time and metrics.
//!
//! ## The pipeline ([`pipeline::optimize`])
//! 1. [`track::Track`]: checked input (TUM CSV or JSON).
//! 2. [`reference`](mod@reference): centre-line fit with curvature-adaptive knots ([`spline::fit`]) and
//!    stations at constant arc length ([`spline::arclength`]).
//! 3. [`limits`]: edge-matched half-plane rows from the raw edges ([`geometry`]), and the dense
//!    check that adds cuts wherever the spline comes closer than the clearance.
//! 4. [`qp`]: `formulate` (pure: residuals, Jacobian, sparse P, q and rows) and `solve` (the
//!    only Clarabel user), inside the Gauss–Newton loop with constraint screening.
//! 5. [`velocity`] and [`metrics`]: QSS profile and lap metrics, for the optimized and the
//!    reference line; [`solution`] is the result document.
//!
//! ## Module map
//! | module | concept |
//! |---|---|
//! | [`track`], [`vehicle`], [`options`] | raw input validated once into checked types |
//! | `error` | [`Error`], the one error enum; adapters map it exhaustively |
//! | [`spline`] | periodic cubic B-spline: basis, evaluation, power form, fit, arc length |
//! | [`reference`](mod@reference) | the fitted centre line and its stations |
//! | [`geometry`] | raw track edges, nearest points, ray casts |
//! | [`limits`] | limit rows and the dense check |
//! | [`qp`] | the QP: formulate / solve |
//! | `iterate` | the Gauss–Newton loop: screening, step acceptance, dense-check cuts |
//! | [`pipeline`] | `optimize`, `evaluate`: the core entry points |
//! | [`velocity`], [`metrics`] | QSS profile, lap metrics |
//! | [`solution`] | the result document (CLI `--json`, REST, gRPC) |
//! | [`clock`] | the deadline every stage checks |
//! | [`demo`] | the built-in demo circuit |
//! | [`render`] (feature `render`) | SVG pictures: track map coloured by speed, speed/curvature profiles |
//! | [`server`] (feature `service`) | `raceline serve`: REST and gRPC adapters, shutdown, telemetry |
//! | `pool`, `cache` (feature `service`) | the service's bounded worker pool and single-flight result cache |
//!
//! `error`, `iterate`, `pool` and `cache` are private: [`Error`] and [`Result`] are
//! re-exported here, and the rest is the crate's own machinery. The other modules are public
//! because the CLI, the integration tests, the examples and the benchmarks reach into them
//! (the stages one by one, the input bounds, the option enums).
//!
//! ## Features
//! | feature | adds | needs |
//! |---|---|---|
//! | (none) | the numerical core above: `cargo test --no-default-features --lib` | serde, serde_json, thiserror, nalgebra, clarabel, tracing |
//! | `render` | [`render`] | plotters (SVG backend only) |
//! | `cli` (default) | the `raceline` binary's parser, with `render` | clap, tracing-subscriber |
//! | `service` (default) | [`server`], `pool`, `cache`, the proto codegen in `build.rs` | tokio, axum, tonic, hyper, prost, tower, blake3, metrics, … |
//!
//! The `raceline` binary needs `cli` and `service`; the load generator is an example
//! (`cargo run --release --example loadgen -- --quick`).
//!
//! ## Conventions
//! Metres, seconds, radians; TUM's unit-suffixed names (`kappa_radpm`, `vx_mps`). Left and
//! right are relative to the driving direction; curvature and lateral offsets are positive to
//! the left; `psi_rad` is TUM's heading (0 = north). Spline parameters are metres of the
//! centre line's chord length, so `|T'| ≈ 1`.
//!
//! ## The dependency rule
//! The numerical modules never use tokio, axum, tonic or wire types; adapters (the CLI, and
//! the service) convert, call the core, and convert back. The build enforces it: those crates
//! are optional dependencies of the `cli` and `service` features, so a core module that used
//! one would not compile without them, and CI (`.ci/run`) builds, lints and tests the core
//! with `--no-default-features` and fails if `cargo tree` shows any of them among its
//! dependencies.
#![warn(missing_docs)]
// The module map links `render` and `server`, which a build without their features lacks.
#![cfg_attr(
    not(all(feature = "render", feature = "service")),
    allow(rustdoc::broken_intra_doc_links)
)]
// Index loops mirror the formulas (basis index r, station j, control point i) they implement.
#![allow(clippy::needless_range_loop)]

#[cfg(feature = "service")]
mod cache;
pub mod clock;
pub mod demo;
mod error;
pub mod geometry;
mod iterate;
pub mod laptime;
pub mod limits;
pub mod metrics;
pub mod options;
pub mod pipeline;
#[cfg(feature = "service")]
mod pool;
pub mod qp;
pub mod reference;
#[cfg(feature = "render")]
pub mod render;
pub mod schema;
#[cfg(feature = "service")]
pub mod server;
pub mod solution;
pub mod spline;
pub mod sweep;
pub mod track;
pub mod vehicle;
pub mod velocity;

pub use error::{Error, Result};
pub use options::{Options, OptionsParams};
pub use pipeline::{
    evaluate, evaluate_any, evaluate_spline, optimize, optimize_until, Evaluand, Problem,
};
pub use solution::{Evaluation, Solution};
pub use track::{Line, Track, TrackPoint};
pub use vehicle::{Vehicle, VehicleParams};
