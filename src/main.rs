//! `raceline`: the command-line front end. Thin by design: parse the flags, start tracing on
//! stderr, hand over to [`cli::run`]. `cli.rs` holds the adapter, `demo.rs` the built-in
//! demo circuit.

use std::process::ExitCode;

use clap::Parser;

mod cli;

fn main() -> ExitCode {
    let args = cli::Cli::parse();
    if matches!(args.command, cli::Command::Serve(_)) {
        // the service starts its own subscriber (text or JSON, one line per request)
        return cli::run(args);
    }
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_env_filter(raceline::server::log_filter(0, args.verbose))
        // a log line stderr cannot take (its reader gone) is dropped: reporting the failure
        // would `eprintln!` to that same stderr, and panic
        .log_internal_errors(false)
        .init();
    cli::run(args)
}
