//! `raceline serve`: REST (axum) and gRPC (tonic) over the one core, a bounded worker pool and
//! a result cache (issue 3).
//!
//! | file | concept |
//! | --- | --- |
//! | `config` | [`ServeConfig`]: addresses, pool, cache, body and connection limits, timeouts, with their env vars |
//! | [`service`] | [`AppState`]: the shared core-facing logic both adapters call (cache → pool → core) |
//! | `errors` | [`ServiceError`]: what can go wrong around the core (queue full, panic, …) |
//! | [`rest`] | the REST adapter: JSON/CSV in, result document out, one error mapping |
//! | [`openapi`] | the OpenAPI 3.1 document (`/openapi.json`) from the schema's tables, and `/docs` |
//! | [`workbench`] | the browser workbench at `/`: embedded page and ES modules |
//! | [`grpc`] | the gRPC adapter: `raceline.v1.Raceline`, health and reflection, one error mapping |
//! | [`conn`] | connections under a cap and timeouts: REST's accept loop and watchdog, gRPC's IO |
//! | [`body`] | request bodies under the body deadline and the buffered-bytes budget |
//! | [`shutdown`] | SIGTERM/Ctrl-C and the drain, bounded by `--drain-timeout-s` |
//! | `telemetry` | tracing (one line per request) and the Prometheus recorder |
//! | `process` | the standard `process_*` series (memory, CPU, file descriptors) from `/proc` |
//! | [`request_id`] | `x-request-id` on every answer and in its log line, on both listeners |
//! | [`proto`] | the generated `raceline.v1` messages, client and server |
//!
//! [`run`] takes already-bound listeners and a shutdown future (mini-redis's
//! `server::run(listener, shutdown)`), so tests bind `127.0.0.1:0`; [`serve_main`] is the
//! blocking entry point of the CLI's `serve` subcommand.

pub mod body;
mod config;
pub mod conn;
pub mod convert;
mod errors;
pub mod grpc;
pub mod input;
pub mod openapi;
mod process;
pub mod request_id;
pub mod rest;
pub mod service;
pub mod shutdown;
mod telemetry;
pub mod workbench;

/// The generated `raceline.v1` protobuf types, client and server (`proto/raceline/v1`).
#[allow(missing_docs, clippy::all, clippy::pedantic)]
pub mod proto {
    tonic::include_proto!("raceline.v1");

    /// The encoded `FileDescriptorSet` of `raceline.proto` and its imports, for reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/raceline_descriptor.bin"));
}

use std::future::Future;

use tokio::net::TcpListener;
use tokio::time::Instant;

pub use config::{ConfigError, ServeConfig};
pub use errors::{ServiceError, MAX_FIELD_BYTES, MAX_MESSAGE_BYTES};
pub use service::AppState;
pub use telemetry::log_filter;

/// Why the service could not start or stopped abnormally.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// A listener could not be bound.
    #[error("cannot listen on {addr}: {source}; pick another address with --http/--grpc")]
    Bind {
        /// The address asked for.
        addr: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The configuration cannot work.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The async runtime could not start.
    #[error("cannot start the async runtime: {0}")]
    Runtime(std::io::Error),
    /// A server failed while running.
    #[error("{server} server failed: {message}")]
    Server {
        /// `http` or `grpc`.
        server: &'static str,
        /// What happened.
        message: String,
    },
}

/// Serve REST on `http` and gRPC on `grpc` until `shutdown` resolves, then stop accepting,
/// let in-flight requests (and their jobs) finish, and return: within the drain timeout
/// whatever clients do.
pub async fn run(
    http: TcpListener,
    grpc: TcpListener,
    config: ServeConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    serve(AppState::new(&config), http, grpc, shutdown).await
}

/// [`run`] with a state built by the caller (tests keep a clone to read its counters).
pub async fn serve(
    state: AppState,
    http: TcpListener,
    grpc: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    let drain = shutdown::Drain::new();
    let drain_timeout = state.config().drain_timeout();
    let clock = {
        let (drain, state) = (drain.clone(), state.clone());
        tokio::spawn(async move {
            shutdown.await;
            tracing::info!(
                drain_timeout_s = drain_timeout.as_secs(),
                "shutdown requested: draining in-flight requests"
            );
            state.set_draining();
            drain.start(drain_timeout);
            tokio::time::sleep(drain_timeout).await;
            tracing::warn!("drain timeout: closing the connections still open");
            drain.expire();
        })
    };

    let rest = rest::serve(state.clone(), http, drain.clone());
    let grpc = grpc::serve(state.clone(), grpc, drain.clone());
    let servers = async { tokio::join!(rest, grpc) };
    // Each server closes its own connections when the drain expires; this is the backstop.
    let (rest, grpc) = tokio::select! {
        results = servers => results,
        () = drain.expired() => (Ok(()), Ok(())),
    };
    clock.abort();
    state.set_draining();
    // Every request has been answered, so only the jobs of clients that went away can still
    // be running: wait for them for what is left of the drain, not longer.
    let left = drain.deadline().map_or(drain_timeout, |d| {
        d.saturating_duration_since(Instant::now())
    });
    let pool_state = state.clone();
    let joined = tokio::task::spawn_blocking(move || pool_state.pool().join_within(left)).await;
    if !matches!(joined, Ok(true)) {
        tracing::warn!(
            running = state.pool().running(),
            "drain timeout: leaving the jobs still running"
        );
    }
    tracing::info!("drained; bye");
    rest?;
    grpc?;
    Ok(())
}

/// The CLI's `raceline serve`: start logging, bind both listeners, serve until SIGTERM or
/// Ctrl-C, drain, return. Blocks the calling thread (it builds its own tokio runtime).
pub fn serve_main(config: ServeConfig) -> Result<(), ServeError> {
    config.check()?;
    telemetry::init_tracing(config.json_logs, config.log_verbosity);
    let memory_limit = process::container_memory_limit_bytes();
    if let Some(warning) = config.memory_warning(memory_limit) {
        tracing::warn!(memory_limit_bytes = memory_limit, "{warning}");
    }
    let files = process::raise_open_files_limit(config.open_files_needed());
    if files.after != files.before {
        tracing::info!(
            from = files.before,
            to = files.after,
            "raised the open-files limit to what the connection caps need"
        );
    }
    if let Some(warning) = config.open_files_warning(files.after) {
        tracing::warn!(open_files_limit = files.after, "{warning}");
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(ServeError::Runtime)?;
    let served = runtime.block_on(async move {
        let http = TcpListener::bind(&config.http)
            .await
            .map_err(|source| ServeError::Bind {
                addr: config.http.clone(),
                source,
            })?;
        let grpc = TcpListener::bind(&config.grpc)
            .await
            .map_err(|source| ServeError::Bind {
                addr: config.grpc.clone(),
                source,
            })?;
        tracing::info!(
            http = %http.local_addr().map(|a| a.to_string()).unwrap_or_default(),
            grpc = %grpc.local_addr().map(|a| a.to_string()).unwrap_or_default(),
            workers = config.workers,
            queue = config.queue,
            algorithm = crate::cache::ALGORITHM_VERSION,
            "raceline serving"
        );
        run(http, grpc, config, shutdown::terminate_signal()).await
    });
    // The drain is over or its deadline has passed: do not wait for any task left behind.
    runtime.shutdown_background();
    served
}
