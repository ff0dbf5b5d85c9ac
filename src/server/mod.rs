//! `raceline serve`: REST (axum) and gRPC (tonic) over the one core, a bounded worker pool and
//! a result cache (issue 3).
//!
//! | file | concept |
//! | --- | --- |
//! | [`config`] | [`ServeConfig`]: addresses, pool, cache and body limits, with their env vars |
//! | [`service`] | [`AppState`]: the shared core-facing logic both adapters call (cache → pool → core) |
//! | [`errors`] | [`ServiceError`]: what can go wrong around the core (queue full, panic, …) |
//! | [`rest`] | the REST adapter: JSON/CSV in, result document out, one error mapping |
//! | [`grpc`] | the gRPC adapter: `raceline.v1.Raceline`, health and reflection, one error mapping |
//! | [`shutdown`] | SIGTERM/Ctrl-C and the drain |
//! | [`telemetry`] | tracing (one line per request) and the Prometheus recorder |
//! | [`proto`] | the generated `raceline.v1` messages, client and server |
//!
//! [`run`] takes already-bound listeners and a shutdown future (mini-redis's
//! `server::run(listener, shutdown)`), so tests bind `127.0.0.1:0`; [`serve_main`] is the
//! blocking entry point of the CLI's `serve` subcommand.

pub mod config;
pub mod errors;
pub mod grpc;
pub mod rest;
pub mod service;
pub mod shutdown;
pub mod telemetry;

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

pub use config::ServeConfig;
pub use errors::ServiceError;
pub use service::AppState;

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
/// let in-flight requests (and their jobs) finish, and return.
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
    let trigger = drain.clone();
    let drain_state = state.clone();
    tokio::spawn(async move {
        shutdown.await;
        tracing::info!("shutdown requested: draining in-flight requests");
        drain_state.set_draining();
        trigger.start();
    });

    let rest = rest::serve(state.clone(), http, drain.signal());
    let grpc = grpc::serve(state.clone(), grpc, drain.signal());
    let (rest, grpc) = tokio::join!(rest, grpc);
    state.set_draining();
    let pool_state = state.clone();
    // Every request has been answered, so the queue is empty: this only joins idle threads.
    let _ = tokio::task::spawn_blocking(move || pool_state.pool().join()).await;
    tracing::info!("drained; bye");
    rest?;
    grpc?;
    Ok(())
}

/// The CLI's `raceline serve`: start logging, bind both listeners, serve until SIGTERM or
/// Ctrl-C, drain, return. Blocks the calling thread (it builds its own tokio runtime).
pub fn serve_main(config: ServeConfig) -> Result<(), ServeError> {
    telemetry::init_tracing(config.json_logs);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(ServeError::Runtime)?;
    runtime.block_on(async move {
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
            "raceline serving"
        );
        run(http, grpc, config, shutdown::terminate_signal()).await
    })
}
