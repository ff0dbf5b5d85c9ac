//! [`ServeConfig`]: everything `raceline serve` takes, free of any CLI parser so the CLI
//! (clap, with these env vars) and tests build it alike.

use crate::pipeline::DEFAULT_MAX_STATIONS;

/// Configuration of the service. Each field has a CLI flag and an environment variable
/// (the constants below name them); [`Default`] gives the documented defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct ServeConfig {
    /// HTTP listen address, `--http` / `RACELINE_HTTP` (default `127.0.0.1:8080`).
    pub http: String,
    /// gRPC listen address, `--grpc` / `RACELINE_GRPC` (default `127.0.0.1:50051`).
    pub grpc: String,
    /// Worker threads running jobs, `--workers` / `RACELINE_WORKERS` (default: available cores).
    pub workers: usize,
    /// Jobs that may wait for a worker, `--queue` / `RACELINE_QUEUE` (default 2 × workers);
    /// beyond it requests are refused with 503 / `RESOURCE_EXHAUSTED`.
    pub queue: usize,
    /// Deadline of one job once it runs, ms, `--job-timeout-ms` / `RACELINE_JOB_TIMEOUT_MS`
    /// (default 30000); past it the answer is 504 / `DEADLINE_EXCEEDED`.
    pub job_timeout_ms: u64,
    /// Result cache budget, MiB, `--cache-mb` / `RACELINE_CACHE_MB` (default 256; 0 disables).
    pub cache_mb: usize,
    /// Largest request body, MiB, `--max-body-mb` / `RACELINE_MAX_BODY_MB` (default 8); larger
    /// is 413 (gRPC: `OUT_OF_RANGE` from the message-size limit).
    pub max_body_mb: usize,
    /// The most stations (line length / step) of one job, `--max-stations` /
    /// `RACELINE_MAX_STATIONS` (default [`DEFAULT_MAX_STATIONS`]); a request beyond it is a
    /// 400 naming `options.step_m`, refused before it is queued.
    pub max_stations: usize,
    /// One JSON object per log line instead of text, `--log-json` / `RACELINE_LOG_JSON`
    /// (default off). The level filter is `RUST_LOG` (default `info`).
    pub json_logs: bool,
}

impl ServeConfig {
    /// Env var of [`ServeConfig::http`].
    pub const ENV_HTTP: &'static str = "RACELINE_HTTP";
    /// Env var of [`ServeConfig::grpc`].
    pub const ENV_GRPC: &'static str = "RACELINE_GRPC";
    /// Env var of [`ServeConfig::workers`].
    pub const ENV_WORKERS: &'static str = "RACELINE_WORKERS";
    /// Env var of [`ServeConfig::queue`].
    pub const ENV_QUEUE: &'static str = "RACELINE_QUEUE";
    /// Env var of [`ServeConfig::job_timeout_ms`].
    pub const ENV_JOB_TIMEOUT_MS: &'static str = "RACELINE_JOB_TIMEOUT_MS";
    /// Env var of [`ServeConfig::cache_mb`].
    pub const ENV_CACHE_MB: &'static str = "RACELINE_CACHE_MB";
    /// Env var of [`ServeConfig::max_body_mb`].
    pub const ENV_MAX_BODY_MB: &'static str = "RACELINE_MAX_BODY_MB";
    /// Env var of [`ServeConfig::max_stations`].
    pub const ENV_MAX_STATIONS: &'static str = "RACELINE_MAX_STATIONS";
    /// Env var of [`ServeConfig::json_logs`].
    pub const ENV_LOG_JSON: &'static str = "RACELINE_LOG_JSON";

    /// The number of available cores (at least 1): the default worker count.
    pub fn available_cores() -> usize {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    }

    /// Largest request body, bytes.
    pub fn max_body_bytes(&self) -> usize {
        self.max_body_mb.saturating_mul(1 << 20)
    }

    /// Cache budget, bytes.
    pub fn cache_bytes(&self) -> usize {
        self.cache_mb.saturating_mul(1 << 20)
    }
}

impl Default for ServeConfig {
    fn default() -> Self {
        let workers = ServeConfig::available_cores();
        ServeConfig {
            http: "127.0.0.1:8080".into(),
            grpc: "127.0.0.1:50051".into(),
            workers,
            queue: 2 * workers,
            job_timeout_ms: 30_000,
            cache_mb: 256,
            max_body_mb: 8,
            max_stations: DEFAULT_MAX_STATIONS,
            json_logs: false,
        }
    }
}
