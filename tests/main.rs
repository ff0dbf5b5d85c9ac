//! The integration tests: one binary, modules by concern.
//!
//! - `fixtures`: synthetic tracks of our own making (circle, annulus, transforms), and the
//!   shared real-track data when it is there.
//! - `data_dirs`: where that data lives (`RACELINE_TRACKS`, `RACELINE_PEER`, their defaults,
//!   the F1TENTH copies' folder); the examples and benchmarks include the same file.
//! - `oracles`: FORMULATION.md §8: circle, annulus, rigid motion, cyclic shift, reversal.
//! - `real_tracks`: every circuit of the developer set stays inside its limits and beats its
//!   centre line; against TUM's iterative line (the peer) within 1% on lap time and ∫κ² ds.
//! - `features`: section optimization, custom limits, the spline round trip (issue 4).
//! - `scale`: scaled-down tracks (a 1:10 demo, the F1TENTH copies) and inside edges that fold.
//! - `loop_dense_check`: the dense check against a naive reference that evaluates every
//!   sample, on random splines around an annulus and real tracks.
//! - `loop_outcomes`: each solver outcome reached by a constructed case, and what it means.
//! - `cli`: the command line end to end (demo circuit, JSON, CSV output, errors).
//! - `bounds`: hostile and careless requests (issue 8): unbounded work, out-of-range numbers,
//!   duplicate keys, deadlines in every stage, edge distances on small circles.
//! - `fuzz`: property tests over hostile input: bytes and structured requests through the
//!   parsers, the REST conversion and the core (fixed seed and case counts).
//! - `harness`: a `raceline serve` under test on 127.0.0.1:0 and its small clients (shared by
//!   `service`, `bounds` and `hostile`).
//! - `service`: `raceline serve` on real listeners: REST = gRPC = CLI, cache bytes, single
//!   flight, a full queue, the drain, every error class, health and reflection.
//! - `hostile`: careless or hostile clients: partial heads, stalled bodies, idle and
//!   half-open connections, the connection cap, the buffered-bytes budget, a missing HTTP/2
//!   preface, and a drain that ends while they hold on.
//! - `contract`: one schema on every wire: the same first error over REST and gRPC, the
//!   proto messages have the schema's fields, every field is a query parameter.
//! - `openapi`: the served OpenAPI document against the router and the schema's tables, real
//!   answers against its response schemas, the offline `/docs` page.
//! - `workbench`: what the browser workbench needs from the service: the page under its
//!   policy, the parts sent on request, excursions, CSV text in JSON, `format=csv` (the page
//!   itself is tested in Chromium by `tests/browser/workbench.py`).
//! - `sweep`: `POST /v1/sweep` and the gRPC `Sweep` stream: order, equality with single
//!   optimizations, the variant bound, a disconnect cancelling the rest, single requests
//!   served during a long sweep.

// The modules marked `cfg` need the service (`raceline serve` in process, its wire types) or
// the `raceline` binary; `cargo test --no-default-features` builds and runs the rest against
// the numerical core alone.
mod it {
    #[cfg(feature = "service")]
    pub mod bounds;
    #[cfg(all(feature = "cli", feature = "service"))]
    pub mod cli;
    #[cfg(feature = "service")]
    pub mod contract;
    pub mod curves;
    pub mod data_dirs;
    pub mod features;
    pub mod fidelity;
    pub mod fixtures;
    #[cfg(feature = "service")]
    pub mod fuzz;
    #[cfg(feature = "service")]
    pub mod harness;
    #[cfg(all(feature = "cli", feature = "service"))]
    pub mod hostile;
    pub mod lap_time;
    pub mod loop_dense_check;
    pub mod loop_outcomes;
    #[cfg(feature = "service")]
    pub mod openapi;
    pub mod oracles;
    pub mod real_tracks;
    pub mod scale;
    #[cfg(all(feature = "cli", feature = "service"))]
    pub mod service;
    #[cfg(feature = "service")]
    pub mod sweep;
    #[cfg(feature = "service")]
    pub mod workbench;
}
