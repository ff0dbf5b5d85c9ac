//! `raceline`: the command-line front end. Thin by design: parse the flags, start tracing on
//! stderr, hand over to [`cli::run`]. `cli.rs` holds the adapter, `demo.rs` the built-in
//! demo circuit.

use std::process::ExitCode;

use clap::Parser;
use tracing_subscriber::EnvFilter;

mod cli;

fn main() -> ExitCode {
    let args = cli::Cli::parse();
    if matches!(args.command, cli::Command::Serve(_)) {
        // the service starts its own subscriber (text or JSON, one line per request)
        return cli::run(args);
    }
    let level = match args.verbose {
        0 => "warn",
        1 => "info",
        2 => "debug",
        _ => "trace",
    };
    // an empty RUST_LOG (`RUST_LOG=`) would filter out every line
    let filter = std::env::var("RUST_LOG")
        .ok()
        .filter(|v| !v.trim().is_empty())
        .and_then(|v| EnvFilter::try_new(v).ok())
        .unwrap_or_else(|| EnvFilter::new(level));
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_env_filter(filter)
        .init();
    cli::run(args)
}
