//! The arguments that start `raceline serve` for a measurement on this machine alone: both
//! listeners on `127.0.0.1:0` (the kernel picks the ports) and JSON logs, whose startup line
//! ("raceline serving") gives the addresses. One list for the examples' `served.rs` and the
//! integration tests' `serve_command`.

/// `raceline serve` on loopback with JSON logs; a caller's own arguments follow.
pub const SERVE_ON_LOOPBACK: [&str; 6] = [
    "serve",
    "--http",
    "127.0.0.1:0",
    "--grpc",
    "127.0.0.1:0",
    "--log-json",
];
