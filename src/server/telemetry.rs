//! Logging and metrics. One `tracing` line per request (REST: the middleware in
//! [`super::rest`]; gRPC: each RPC), text or JSON. Metrics go to one process-wide Prometheus
//! recorder rendered at `GET /metrics`:
//!
//! | metric | kind | labels |
//! | --- | --- | --- |
//! | `raceline_requests_total` | counter | `api` (rest/grpc), `route`, `status` |
//! | `raceline_request_duration_seconds` | histogram | `api`, `route` |
//! | `raceline_cache_lookups_total` | counter | `result` (hit/miss/joined) |
//! | `raceline_stage_lookups_total` | counter | `stage` (line), `result` (hit/miss/joined) |
//! | `raceline_line_runs_total` | counter | `kind` (`curvature`, `lap_time_start`, `refinement`) |
//! | `raceline_sweep_variants_total` | counter | |
//! | `raceline_cache_entries`, `raceline_cache_bytes` | gauge | |
//! | `raceline_queue_depth`, `raceline_jobs_running` | gauge | |
//! | `raceline_jobs_rejected_total` | counter | |
//! | `raceline_solver_duration_seconds` | histogram | |
//! | `raceline_connections_open` | gauge | `api` |
//! | `raceline_connections_refused_total` | counter | `api` (over `--max-connections`) |
//! | `raceline_connections_closed_total` | counter | `api`, `reason` (`header_timeout`, `idle_timeout`, `handshake_timeout`, `drain`, `drain_timeout`; REST: `head_too_large`, `malformed_head`, a head hyper refused; `slow_answer`, an answer taken more slowly than `--min-answer-rate-kib-s`) |
//! | `raceline_grpc_answers_stalled_total`, `raceline_grpc_answers_slow_total` | counter | |
//! | `raceline_grpc_calls_refused_total` | counter | `budget` (`buffered`: no room for a call's state; `answers`: none for a health or reflection answer's) |
//! | `raceline_request_bytes_buffered` | gauge | |
//! | `raceline_answer_bytes_held` | gauge | |
//! | `raceline_sweeps_running` | gauge | |
//! | `raceline_log_lines_lost_total` | counter | |
//! | `raceline_build_info` | gauge (1) | `version` (the crate's), `algorithm` (the cache keys' algorithm version) |
//!
//! After them come the standard `process_*` series of Prometheus' client libraries (resident
//! and virtual memory, CPU seconds, open and maximum file descriptors, threads, start time),
//! sampled from `/proc` at each scrape (`process.rs`; Linux only).

use std::sync::OnceLock;

use metrics_exporter_prometheus::{PrometheusBuilder, PrometheusHandle};

use super::service::AppState;

/// Histogram buckets, s: from a cache hit (sub-millisecond) to a long solve.
const BUCKETS_S: &[f64] = &[
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
    60.0,
];

/// The levels `-v` steps through: the command line's logs start at `warn`, `serve`'s at
/// `info` ([`log_filter`]).
const LOG_LEVELS: [&str; 4] = ["warn", "info", "debug", "trace"];

/// The log filter of both front ends: a non-empty `RUST_LOG` (an empty one would filter
/// out every line), else the level `verbosity` steps above `LOG_LEVELS[from]`.
pub fn log_filter(from: usize, verbosity: u8) -> tracing_subscriber::EnvFilter {
    let level = LOG_LEVELS[(from + usize::from(verbosity)).min(LOG_LEVELS.len() - 1)];
    std::env::var("RUST_LOG")
        .ok()
        .filter(|v| !v.trim().is_empty())
        .and_then(|v| tracing_subscriber::EnvFilter::try_new(v).ok())
        .unwrap_or_else(|| tracing_subscriber::EnvFilter::new(level))
}

/// Where the service's log lines go: stdout, but a line stdout cannot take (its reader gone,
/// a full disk) is counted in `raceline_log_lines_lost_total` and dropped. Reporting the
/// failure is what tracing-subscriber would do, with `eprintln!`, which panics when stderr
/// is gone too: every task that logged (each request's, the drain's) then died, and after
/// SIGTERM the server never exited.
struct LogOut;

impl std::io::Write for LogOut {
    fn write(&mut self, line: &[u8]) -> std::io::Result<usize> {
        if std::io::stdout().lock().write_all(line).is_err() {
            metrics::counter!("raceline_log_lines_lost_total").increment(1);
        }
        Ok(line.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        let _ = std::io::stdout().flush();
        Ok(())
    }
}

/// Install the global `tracing` subscriber on stdout ([`log_filter`] from `info`, [`LogOut`]),
/// coloured only on a terminal. Does nothing if one is already installed.
pub fn init_tracing(json: bool, verbosity: u8) {
    use std::io::IsTerminal;
    let builder = tracing_subscriber::fmt()
        .with_env_filter(log_filter(1, verbosity))
        .with_ansi(std::io::stdout().is_terminal())
        .with_writer(|| LogOut)
        .log_internal_errors(false)
        .with_target(false);
    let _ = if json {
        builder.json().try_init()
    } else {
        builder.try_init()
    };
}

/// The process-wide Prometheus handle; the first call installs the recorder.
pub fn metrics_handle() -> &'static PrometheusHandle {
    static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();
    HANDLE.get_or_init(|| {
        let builder = PrometheusBuilder::new();
        let builder = builder
            .set_buckets(BUCKETS_S)
            .unwrap_or_else(|_| PrometheusBuilder::new());
        let recorder = builder.build_recorder();
        let handle = recorder.handle();
        // Fails only if another recorder was installed first; then this one renders nothing.
        let _ = metrics::set_global_recorder(recorder);
        describe();
        handle
    })
}

fn describe() {
    metrics::describe_counter!(
        "raceline_requests_total",
        "Requests answered, by api, route and status."
    );
    metrics::describe_histogram!(
        "raceline_request_duration_seconds",
        metrics::Unit::Seconds,
        "Request latency."
    );
    metrics::describe_counter!(
        "raceline_cache_lookups_total",
        "Cache lookups by result: hit, miss, joined (single flight)."
    );
    metrics::describe_counter!(
        "raceline_stage_lookups_total",
        "Stage-cache lookups by stage and result: hit, miss, joined (single flight)."
    );
    metrics::describe_counter!(
        "raceline_sweep_variants_total",
        "Variants of sweeps computed (each a speed stage)."
    );
    metrics::describe_gauge!("raceline_cache_entries", "Results stored in the cache.");
    metrics::describe_gauge!(
        "raceline_store_bytes",
        metrics::Unit::Bytes,
        "Bytes charged to each store of --cache-mb: results, tracks, lines, requests."
    );
    metrics::describe_gauge!(
        "raceline_cache_bytes",
        metrics::Unit::Bytes,
        "Bytes charged to the cache."
    );
    metrics::describe_gauge!("raceline_queue_depth", "Jobs waiting for a worker.");
    metrics::describe_gauge!("raceline_jobs_running", "Jobs running on the workers.");
    metrics::describe_counter!(
        "raceline_jobs_rejected_total",
        "Jobs refused because the queue was full."
    );
    metrics::describe_gauge!(
        "raceline_connections_open",
        "Open connections, by api (each listener holds at most --max-connections)."
    );
    metrics::describe_counter!(
        "raceline_connections_refused_total",
        "Connections closed at once because their listener was at --max-connections."
    );
    metrics::describe_counter!(
        "raceline_connections_closed_total",
        "Connections the server closed, by api and reason (a timeout, the drain, a refused request head)."
    );
    metrics::describe_counter!(
        "raceline_grpc_answers_stalled_total",
        "gRPC answers dropped because their client read none of them for --idle-timeout-s."
    );
    metrics::describe_counter!(
        "raceline_grpc_answers_slow_total",
        "gRPC answers dropped because their client took them more slowly than --min-answer-rate-kib-s."
    );
    metrics::describe_counter!(
        super::body::CALLS_REFUSED,
        "gRPC calls refused before their route ran or answered, by the budget without room for their state (they have no request log line)."
    );
    metrics::describe_gauge!(
        "raceline_request_bytes_buffered",
        metrics::Unit::Bytes,
        "Request body bytes being buffered now (at most --max-buffered-mb)."
    );
    metrics::describe_gauge!(
        "raceline_answer_bytes_held",
        metrics::Unit::Bytes,
        "Bytes of answers being sent now, both wires and sweeps (at most --max-answer-mb)."
    );
    metrics::describe_gauge!(
        "raceline_sweeps_running",
        "Sweeps running now (at most --max-sweeps)."
    );
    metrics::describe_histogram!(
        "raceline_solver_duration_seconds",
        metrics::Unit::Seconds,
        "Time of one core computation on a worker."
    );
    metrics::describe_counter!(
        "raceline_log_lines_lost_total",
        "Log lines stdout could not take (its reader gone, a full disk), dropped."
    );
    metrics::describe_gauge!(
        "raceline_build_info",
        "1, labelled with the crate version and the algorithm version in every cache key: \
         replicas of different algorithms give different lines for one request."
    );
    metrics::gauge!(
        "raceline_build_info",
        "version" => env!("CARGO_PKG_VERSION"),
        "algorithm" => crate::cache::ALGORITHM_VERSION
    )
    .set(1.0);
}

/// Record one answered request.
pub fn record_request(api: &'static str, route: String, status: String, seconds: f64) {
    metrics::histogram!("raceline_request_duration_seconds", "api" => api, "route" => route.clone()).record(seconds);
    metrics::counter!("raceline_requests_total", "api" => api, "route" => route, "status" => status).increment(1);
}

/// The Prometheus text exposition, with the gauges sampled now.
pub fn render(state: &AppState) -> String {
    let handle = metrics_handle();
    let (entries, bytes) = state.cache().usage();
    metrics::gauge!("raceline_cache_entries").set(entries as f64);
    metrics::gauge!("raceline_cache_bytes").set(bytes as f64);
    for (store, bytes) in state.store_bytes() {
        metrics::gauge!("raceline_store_bytes", "store" => store).set(bytes as f64);
    }
    metrics::gauge!("raceline_queue_depth").set(state.pool().queued() as f64);
    metrics::gauge!("raceline_jobs_running").set(state.pool().running() as f64);
    metrics::gauge!("raceline_request_bytes_buffered").set(state.buffered_bytes() as f64);
    metrics::gauge!("raceline_sweeps_running").set(state.sweeps_running() as f64);
    metrics::gauge!("raceline_answer_bytes_held").set(state.answer_bytes_held() as f64);
    handle.run_upkeep();
    let mut text = handle.render();
    super::process::Sample::now().render_into(&mut text);
    text
}
