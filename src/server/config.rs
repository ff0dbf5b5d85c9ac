//! [`ServeConfig`]: everything `raceline serve` takes, free of any CLI parser so the CLI
//! (clap, with these env vars) and tests build it alike. Each limit has its default, its env
//! var and its doc here and nowhere else: the CLI's defaults are these constants.

use std::time::Duration;

use crate::pipeline::DEFAULT_MAX_STATIONS;

/// Configuration of the service. Each field has a CLI flag and an environment variable
/// (the constants below name them); [`Default`] gives the documented defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct ServeConfig {
    /// HTTP listen address, `--http` / `RACELINE_HTTP` (default [`Self::DEFAULT_HTTP`]).
    pub http: String,
    /// gRPC listen address, `--grpc` / `RACELINE_GRPC` (default [`Self::DEFAULT_GRPC`]).
    pub grpc: String,
    /// Worker threads running jobs, `--workers` / `RACELINE_WORKERS` (default: available cores).
    pub workers: usize,
    /// Jobs that may wait for a worker, `--queue` / `RACELINE_QUEUE` (default 2 × workers);
    /// beyond it a new request is refused with 503 / `RESOURCE_EXHAUSTED`. A request whose
    /// first job was admitted is not refused later: its next jobs pass the bound and wait
    /// ahead of new ones (`WorkerPool::submit_next`).
    pub queue: usize,
    /// Deadline of a request's computation once its first job runs, ms, `--job-timeout-ms` /
    /// `RACELINE_JOB_TIMEOUT_MS` (default [`Self::DEFAULT_JOB_TIMEOUT_MS`]): every job of the
    /// request (a lap-time request's curvature lines, starts, choice and speed stage) ends by
    /// then (`RequestJobs`); past it the answer is 504 / `DEADLINE_EXCEEDED`. Must be
    /// below the drain timeout, so that a request started just before SIGTERM still finishes
    /// ([`Self::check`]).
    pub job_timeout_ms: u64,
    /// Result cache budget, MiB, `--cache-mb` / `RACELINE_CACHE_MB` (default
    /// [`Self::DEFAULT_CACHE_MB`]; 0 disables).
    pub cache_mb: usize,
    /// Largest request body, MiB, `--max-body-mb` / `RACELINE_MAX_BODY_MB` (default
    /// [`Self::DEFAULT_MAX_BODY_MB`]); larger is 413 (gRPC: `OUT_OF_RANGE` from the
    /// message-size limit).
    pub max_body_mb: usize,
    /// The most stations (line length / step) of one job, `--max-stations` /
    /// `RACELINE_MAX_STATIONS` (default [`DEFAULT_MAX_STATIONS`]); a request beyond it is a
    /// 400 naming `options.step_m`, refused before it is queued.
    pub max_stations: usize,
    /// The most variants of one sweep, `--max-sweep-variants` / `RACELINE_MAX_SWEEP_VARIANTS`
    /// (default [`crate::sweep::DEFAULT_MAX_VARIANTS`], within
    /// [`crate::sweep::MAX_VARIANTS_RANGE`]); a sweep beyond it is a 400 naming `vary` or
    /// `variants`, refused before any work.
    pub max_sweep_variants: usize,
    /// Deadline of one sweep, s, from its request: past it the sweep answers its next variant
    /// with a `deadline_exceeded` error and ends its stream (a line stage in flight finishes
    /// first, within `job_timeout_ms`). `--sweep-timeout-s` / `RACELINE_SWEEP_TIMEOUT_S`
    /// (default [`Self::DEFAULT_SWEEP_TIMEOUT_S`]).
    pub sweep_timeout_s: u64,
    /// Sweeps running at once, `--max-sweeps` / `RACELINE_MAX_SWEEPS` (default
    /// [`Self::DEFAULT_MAX_SWEEPS`]); beyond it a sweep is refused with 503 + `Retry-After` /
    /// `RESOURCE_EXHAUSTED` before its variants are made (a sweep holds each of its variants,
    /// 64 bytes apiece, until it ends: 6.4 MB for a 100 000-variant grid of a few hundred
    /// bytes).
    pub max_sweeps: usize,
    /// Answers being sent at once, MiB, over all requests of both wires: a gRPC answer is
    /// charged its encoded message, a REST answer the bytes of the parts it sends (the
    /// answers sending one part share its charge, as they share its bytes), a picture its
    /// SVG, a sweep's chunk its answers until the connection has taken them. An answer that
    /// would pass it is refused with 503 / `RESOURCE_EXHAUSTED` + `Retry-After`; a sweep's
    /// chunk after the first waits for room up to a job timeout, then the sweep ends with
    /// that error as its last line.
    /// An answer holds its bytes until the client has read it (tonic's encoding; a result the
    /// cache has evicted), so without it clients that read nothing could hold gigabytes.
    /// `--max-answer-mb` / `RACELINE_MAX_ANSWER_MB` (default [`Self::DEFAULT_MAX_ANSWER_MB`]).
    pub max_answer_mb: usize,
    /// One JSON object per log line instead of text, `--log-json` / `RACELINE_LOG_JSON`
    /// (default off). The lines go to stdout, coloured only on a terminal.
    pub json_logs: bool,
    /// More log detail than `info`: 1 `debug`, 2 or more `trace` (`-v`, `-vv`). A
    /// non-empty `RUST_LOG` is the filter instead.
    pub log_verbosity: u8,
    /// REST: a request head must be complete this many seconds after the connection opened,
    /// or after its first byte on a kept-alive connection; else the connection is closed.
    /// `--header-timeout-s` / `RACELINE_HEADER_TIMEOUT_S` (default
    /// [`Self::DEFAULT_HEADER_TIMEOUT_S`]).
    pub header_timeout_s: u64,
    /// A request body (REST and gRPC) must have arrived this many seconds after its head;
    /// else 408 / `DEADLINE_EXCEEDED`. `--body-timeout-s` / `RACELINE_BODY_TIMEOUT_S`
    /// (default [`Self::DEFAULT_BODY_TIMEOUT_S`]).
    pub body_timeout_s: u64,
    /// REST: a kept-alive connection between requests, or one whose client stops reading its
    /// answer, is closed after this many seconds; gRPC: a connection from which nothing at
    /// all is read for this long (a live client answers the keep-alive pings), and an answer
    /// of which its connection takes nothing for this long is dropped (its stream reset).
    /// `--idle-timeout-s` / `RACELINE_IDLE_TIMEOUT_S` (default [`Self::DEFAULT_IDLE_TIMEOUT_S`]).
    pub idle_timeout_s: u64,
    /// The slowest average rate, KiB/s, at which a client may take an answer while the
    /// answer waits on it: past `idle_timeout_s` of such waiting plus the time this rate
    /// would have taken for what the client did take, the connection is closed (REST) or the
    /// answer dropped and its stream reset (gRPC), giving back its share of
    /// `max_answer_mb`. A client reading a little now and then never lets the idle timeout
    /// fire, and would hold that share for as long as it likes. Time an answer waits for its
    /// own next part (a sweep's next line) does not count.
    /// `--min-answer-rate-kib-s` / `RACELINE_MIN_ANSWER_RATE_KIB_S` (default
    /// [`Self::DEFAULT_MIN_ANSWER_RATE_KIB_S`]).
    pub min_answer_rate_kib_s: u64,
    /// Open connections per listener (REST and gRPC each); beyond it a new connection is
    /// closed at once (REST first gets a bare 503 with `Retry-After`), so file descriptors
    /// stay bounded. `--max-connections` / `RACELINE_MAX_CONNECTIONS` (default
    /// [`Self::DEFAULT_MAX_CONNECTIONS`]).
    pub max_connections: usize,
    /// Request body bytes being received at once, MiB, over all requests of both wires;
    /// beyond it a request is refused with 503 + `Retry-After` / `RESOURCE_EXHAUSTED`.
    /// `--max-buffered-mb` / `RACELINE_MAX_BUFFERED_MB` (default
    /// [`Self::DEFAULT_MAX_BUFFERED_MB`]); at least `max_body_mb`.
    pub max_buffered_mb: usize,
    /// gRPC: a connection that has not sent the HTTP/2 preface this many seconds after it
    /// opened is closed. `--grpc-handshake-timeout-s` / `RACELINE_GRPC_HANDSHAKE_TIMEOUT_S`
    /// (default [`Self::DEFAULT_GRPC_HANDSHAKE_TIMEOUT_S`]).
    pub grpc_handshake_timeout_s: u64,
    /// gRPC: concurrent streams (calls) per connection, `--grpc-max-streams` /
    /// `RACELINE_GRPC_MAX_STREAMS` (default [`Self::DEFAULT_GRPC_MAX_STREAMS`]).
    pub grpc_max_streams: u32,
    /// gRPC: seconds between HTTP/2 keep-alive pings, `--grpc-keepalive-interval-s` /
    /// `RACELINE_GRPC_KEEPALIVE_INTERVAL_S` (default [`Self::DEFAULT_GRPC_KEEPALIVE_INTERVAL_S`]);
    /// below `idle_timeout_s`, so that a quiet but live client's answers keep it open.
    pub grpc_keepalive_interval_s: u64,
    /// gRPC: a ping not acknowledged within this many seconds closes the connection,
    /// `--grpc-keepalive-timeout-s` / `RACELINE_GRPC_KEEPALIVE_TIMEOUT_S` (default
    /// [`Self::DEFAULT_GRPC_KEEPALIVE_TIMEOUT_S`]).
    pub grpc_keepalive_timeout_s: u64,
    /// After SIGTERM, seconds to finish the jobs in flight before every connection is closed
    /// and the process exits, whatever clients do. `--drain-timeout-s` /
    /// `RACELINE_DRAIN_TIMEOUT_S` (default [`Self::DEFAULT_DRAIN_TIMEOUT_S`], below
    /// Kubernetes' 30 s grace period).
    pub drain_timeout_s: u64,
}

/// A configuration that cannot work, found by [`ServeConfig::check`]: the flag at fault and
/// what is wrong with its value.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid {flag}: {message}")]
pub struct ConfigError {
    /// The CLI flag of the field at fault, e.g. `--job-timeout-ms`.
    pub flag: &'static str,
    /// What is wrong, with the value and the fix.
    pub message: String,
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
    /// Env var of [`ServeConfig::max_sweep_variants`].
    pub const ENV_MAX_SWEEP_VARIANTS: &'static str = "RACELINE_MAX_SWEEP_VARIANTS";
    /// Env var of [`ServeConfig::sweep_timeout_s`].
    pub const ENV_SWEEP_TIMEOUT_S: &'static str = "RACELINE_SWEEP_TIMEOUT_S";
    /// Env var of [`ServeConfig::max_sweeps`].
    pub const ENV_MAX_SWEEPS: &'static str = "RACELINE_MAX_SWEEPS";
    /// Env var of [`ServeConfig::max_answer_mb`].
    pub const ENV_MAX_ANSWER_MB: &'static str = "RACELINE_MAX_ANSWER_MB";
    /// Env var of [`ServeConfig::json_logs`].
    pub const ENV_LOG_JSON: &'static str = "RACELINE_LOG_JSON";
    /// Env var of [`ServeConfig::header_timeout_s`].
    pub const ENV_HEADER_TIMEOUT_S: &'static str = "RACELINE_HEADER_TIMEOUT_S";
    /// Env var of [`ServeConfig::body_timeout_s`].
    pub const ENV_BODY_TIMEOUT_S: &'static str = "RACELINE_BODY_TIMEOUT_S";
    /// Env var of [`ServeConfig::idle_timeout_s`].
    pub const ENV_IDLE_TIMEOUT_S: &'static str = "RACELINE_IDLE_TIMEOUT_S";
    /// Env var of [`ServeConfig::min_answer_rate_kib_s`].
    pub const ENV_MIN_ANSWER_RATE_KIB_S: &'static str = "RACELINE_MIN_ANSWER_RATE_KIB_S";
    /// Env var of [`ServeConfig::max_connections`].
    pub const ENV_MAX_CONNECTIONS: &'static str = "RACELINE_MAX_CONNECTIONS";
    /// Env var of [`ServeConfig::max_buffered_mb`].
    pub const ENV_MAX_BUFFERED_MB: &'static str = "RACELINE_MAX_BUFFERED_MB";
    /// Env var of [`ServeConfig::grpc_handshake_timeout_s`].
    pub const ENV_GRPC_HANDSHAKE_TIMEOUT_S: &'static str = "RACELINE_GRPC_HANDSHAKE_TIMEOUT_S";
    /// Env var of [`ServeConfig::grpc_max_streams`].
    pub const ENV_GRPC_MAX_STREAMS: &'static str = "RACELINE_GRPC_MAX_STREAMS";
    /// Env var of [`ServeConfig::grpc_keepalive_interval_s`].
    pub const ENV_GRPC_KEEPALIVE_INTERVAL_S: &'static str = "RACELINE_GRPC_KEEPALIVE_INTERVAL_S";
    /// Env var of [`ServeConfig::grpc_keepalive_timeout_s`].
    pub const ENV_GRPC_KEEPALIVE_TIMEOUT_S: &'static str = "RACELINE_GRPC_KEEPALIVE_TIMEOUT_S";
    /// Env var of [`ServeConfig::drain_timeout_s`].
    pub const ENV_DRAIN_TIMEOUT_S: &'static str = "RACELINE_DRAIN_TIMEOUT_S";

    /// Default of [`ServeConfig::http`].
    pub const DEFAULT_HTTP: &'static str = "127.0.0.1:8080";
    /// Default of [`ServeConfig::grpc`].
    pub const DEFAULT_GRPC: &'static str = "127.0.0.1:50051";
    /// Default of [`ServeConfig::cache_mb`].
    pub const DEFAULT_CACHE_MB: usize = 256;
    /// Default of [`ServeConfig::max_body_mb`]: a full-size track is ~100 KB.
    pub const DEFAULT_MAX_BODY_MB: usize = 8;
    /// Default of [`ServeConfig::job_timeout_ms`]: 20 s, so it ends before the drain does.
    pub const DEFAULT_JOB_TIMEOUT_MS: u64 = 20_000;
    /// Default of [`ServeConfig::sweep_timeout_s`]: 5 min, some 7 500 lap-time lines of Monza
    /// on two workers (each variant its own line; 26 a second measured), while variants that
    /// share a line run thousands a second.
    pub const DEFAULT_SWEEP_TIMEOUT_S: u64 = 300;
    /// Default of [`ServeConfig::max_sweeps`]: sweeps share the workers anyway (at most one
    /// chunk per worker and one more over all of them), so more would only wait.
    pub const DEFAULT_MAX_SWEEPS: usize = 8;
    /// Default of [`ServeConfig::max_answer_mb`]: the result cache's default budget.
    pub const DEFAULT_MAX_ANSWER_MB: usize = Self::DEFAULT_CACHE_MB;
    /// Default of [`ServeConfig::header_timeout_s`] (a reverse proxy's usual 10 s).
    pub const DEFAULT_HEADER_TIMEOUT_S: u64 = 10;
    /// Default of [`ServeConfig::body_timeout_s`]: a body of the default largest size
    /// ([`Self::DEFAULT_MAX_BODY_MB`], 8 MiB) at ≥ 280 kB/s.
    pub const DEFAULT_BODY_TIMEOUT_S: u64 = 30;
    /// Default of [`ServeConfig::idle_timeout_s`].
    pub const DEFAULT_IDLE_TIMEOUT_S: u64 = 60;
    /// Default of [`ServeConfig::min_answer_rate_kib_s`]: 1 Mbit/s, so a 55 MB answer may
    /// take 7 minutes beyond the idle timeout.
    pub const DEFAULT_MIN_ANSWER_RATE_KIB_S: u64 = 128;
    /// Default of [`ServeConfig::max_connections`], per listener.
    pub const DEFAULT_MAX_CONNECTIONS: usize = 1024;
    /// Default of [`ServeConfig::max_buffered_mb`]: eight bodies of the default largest size.
    pub const DEFAULT_MAX_BUFFERED_MB: usize = 8 * Self::DEFAULT_MAX_BODY_MB;
    /// The largest REST request head (request line and header fields), bytes; a larger one
    /// is answered 431 (a long request line too) and its connection closed. Real heads
    /// are a few hundred bytes, a query of the most custom limits a few KiB; hyper's own
    /// bound, ~400 KiB, let 1 000 connections hold 416 MiB of unfinished heads outside every
    /// budget. hyper also refuses more than 100 header fields with 431.
    pub const MAX_HEAD_BYTES: usize = 64 << 10;
    /// The bound of one gRPC call's header list (its metadata), bytes, as HTTP/2 counts it
    /// (each field's name and value plus 32): a list must be smaller; one of this size or more
    /// is answered 431, its stream refused and the rest of it not decoded. hyper's default,
    /// made ours so that it is documented.
    pub const MAX_GRPC_METADATA_BYTES: u32 = 16 << 10;
    /// What one gRPC call in progress holds besides its message, bytes: its HTTP/2 stream,
    /// its tasks and futures, its headers and the decoder's buffer (8 KiB of it). Charged to
    /// `--max-buffered-mb` from its first frame until its answer's head, then to
    /// `--max-answer-mb` until the answer has been taken (health and reflection too). Measured:
    /// 64 000 calls that each sent 55 bytes and then stalled held 662 MB (10.3 kB a call) under
    /// a budget of 64 MiB; `--max-connections` × `--grpc-max-streams` allows 65 536 of them.
    pub const GRPC_CALL_STATE_BYTES: usize = 16 << 10;
    /// gRPC: the HTTP/2 flow-control window the server grants each connection, and each
    /// call within it, bytes: what a client may send that no call has read yet. Such bytes
    /// sit in the connection's buffers outside every budget until a call reads them; at
    /// hyper's 1 MiB, 1 000 connections each pushing calls as fast as their windows allowed
    /// held 233 MB resident under a 64 MiB body budget. At this size an upload runs at up to
    /// 128 KiB per round trip (6.5 MB/s at 20 ms: a 100 kB track in one round trip).
    pub const GRPC_WINDOW_BYTES: u32 = 128 << 10;
    /// gRPC: the calls a client may open and reset before the server has taken them up, per
    /// connection; one more and the connection is closed (GOAWAY `ENHANCE_YOUR_CALM`). This
    /// is HTTP/2's "rapid reset" attack (CVE-2023-44487): without a bound, each such call costs
    /// the server its headers' decoding and a task while the client spends two frames. h2's
    /// default, made ours so that it is documented: 8 clients resetting 78 000–137 000 calls
    /// a second and reconnecting ~1 200 times a second held the server at 0.7–0.9 of a core,
    /// while `/healthz` and gRPC health answered in 0.5–10 ms; with the bound lifted neither
    /// answered within 2 s.
    pub const GRPC_MAX_PENDING_RESETS: usize = 20;
    /// gRPC: the calls per connection the server may reset because their client broke the
    /// protocol on them (a forbidden frame on a call); one more and the connection is closed
    /// (GOAWAY `ENHANCE_YOUR_CALM`). This is "MadeYouReset" (CVE-2025-8671), rapid reset
    /// through the server's own resets. hyper's own default, which tonic's builder replaced
    /// with none: without this setting, a client whose 2 048 calls were each reset this way
    /// kept its connection.
    pub const GRPC_MAX_LOCAL_RESETS: usize = 1024;
    /// Default of [`ServeConfig::grpc_handshake_timeout_s`] (as the header timeout).
    pub const DEFAULT_GRPC_HANDSHAKE_TIMEOUT_S: u64 = 10;
    /// Default of [`ServeConfig::grpc_max_streams`].
    pub const DEFAULT_GRPC_MAX_STREAMS: u32 = 64;
    /// Default of [`ServeConfig::grpc_keepalive_interval_s`].
    pub const DEFAULT_GRPC_KEEPALIVE_INTERVAL_S: u64 = 20;
    /// Default of [`ServeConfig::grpc_keepalive_timeout_s`].
    pub const DEFAULT_GRPC_KEEPALIVE_TIMEOUT_S: u64 = 10;
    /// Default of [`ServeConfig::drain_timeout_s`]: below Kubernetes' default 30 s grace.
    pub const DEFAULT_DRAIN_TIMEOUT_S: u64 = 25;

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

    /// gRPC answer bytes that may be in flight at once, bytes.
    pub fn max_answer_bytes(&self) -> usize {
        self.max_answer_mb.saturating_mul(1 << 20)
    }

    /// Request body bytes that may be buffered at once, bytes.
    pub fn max_buffered_bytes(&self) -> usize {
        self.max_buffered_mb.saturating_mul(1 << 20)
    }

    /// [`ServeConfig::header_timeout_s`] as a duration.
    pub fn header_timeout(&self) -> Duration {
        Duration::from_secs(self.header_timeout_s)
    }

    /// [`ServeConfig::body_timeout_s`] as a duration.
    pub fn body_timeout(&self) -> Duration {
        Duration::from_secs(self.body_timeout_s)
    }

    /// [`ServeConfig::min_answer_rate_kib_s`], bytes a second.
    pub fn min_answer_rate_bytes_per_s(&self) -> f64 {
        self.min_answer_rate_kib_s as f64 * 1024.0
    }

    /// [`ServeConfig::idle_timeout_s`] as a duration.
    pub fn idle_timeout(&self) -> Duration {
        Duration::from_secs(self.idle_timeout_s)
    }

    /// [`ServeConfig::grpc_handshake_timeout_s`] as a duration.
    pub fn grpc_handshake_timeout(&self) -> Duration {
        Duration::from_secs(self.grpc_handshake_timeout_s)
    }

    /// [`ServeConfig::sweep_timeout_s`] as a duration.
    pub fn sweep_timeout(&self) -> Duration {
        Duration::from_secs(self.sweep_timeout_s)
    }

    /// [`ServeConfig::drain_timeout_s`] as a duration.
    pub fn drain_timeout(&self) -> Duration {
        Duration::from_secs(self.drain_timeout_s)
    }

    /// Refuse a configuration that cannot work: a zero timeout or cap, a job deadline that
    /// outlasts the drain, keep-alive pings too rare to keep a quiet gRPC connection from
    /// its idle timeout, or a buffer budget smaller than one largest body.
    pub fn check(&self) -> Result<(), ConfigError> {
        let positive: [(&'static str, u64); 13] = [
            ("--sweep-timeout-s", self.sweep_timeout_s),
            ("--min-answer-rate-kib-s", self.min_answer_rate_kib_s),
            ("--header-timeout-s", self.header_timeout_s),
            ("--body-timeout-s", self.body_timeout_s),
            ("--idle-timeout-s", self.idle_timeout_s),
            ("--grpc-handshake-timeout-s", self.grpc_handshake_timeout_s),
            (
                "--grpc-keepalive-interval-s",
                self.grpc_keepalive_interval_s,
            ),
            ("--grpc-keepalive-timeout-s", self.grpc_keepalive_timeout_s),
            ("--drain-timeout-s", self.drain_timeout_s),
            ("--max-connections", self.max_connections as u64),
            ("--max-sweeps", self.max_sweeps as u64),
            ("--max-answer-mb", self.max_answer_mb as u64),
            ("--grpc-max-streams", u64::from(self.grpc_max_streams)),
        ];
        let refuse = |flag, message| Err(ConfigError { flag, message });
        if let Some((flag, _)) = positive.iter().find(|(_, v)| *v == 0) {
            return refuse(flag, "must be at least 1, got 0".into());
        }
        if self.job_timeout_ms >= self.drain_timeout_s.saturating_mul(1000) {
            return refuse(
                "--job-timeout-ms",
                format!(
                    "{} must be below --drain-timeout-s ({} s) so that a request whose jobs \
                     started just before SIGTERM can finish; lower it, or raise the drain timeout (and the \
                     pod's terminationGracePeriodSeconds with it)",
                    self.job_timeout_ms, self.drain_timeout_s
                ),
            );
        }
        if self.grpc_keepalive_interval_s >= self.idle_timeout_s {
            return refuse(
                "--grpc-keepalive-interval-s",
                format!(
                    "{} must be below --idle-timeout-s ({}): the answers to the pings are what \
                     keeps a quiet but live gRPC connection open",
                    self.grpc_keepalive_interval_s, self.idle_timeout_s
                ),
            );
        }
        let sweeps = crate::sweep::MAX_VARIANTS_RANGE;
        if !sweeps.contains(&self.max_sweep_variants) {
            return refuse(
                "--max-sweep-variants",
                format!(
                    "must be between {} and {}, got {}",
                    sweeps.start(),
                    sweeps.end(),
                    self.max_sweep_variants
                ),
            );
        }
        if self.max_buffered_mb < self.max_body_mb {
            return refuse(
                "--max-buffered-mb",
                format!(
                    "{} is below --max-body-mb ({}): a body of the largest size could never be \
                     received; raise it to at least {}",
                    self.max_buffered_mb, self.max_body_mb, self.max_body_mb
                ),
            );
        }
        Ok(())
    }

    /// Open files the process holds besides its connections: the two listeners, stdio, the
    /// runtime's poller and wakers, the `/proc` and cgroup files it reads, with room to spare.
    pub const FILES_RESERVE: u64 = 64;

    /// The open files the connection caps need: `--max-connections` on each listener, plus
    /// [`Self::FILES_RESERVE`]. Under a lower limit, a flood of one listener takes the files
    /// the other needs to accept (it fails with "too many open files" until the flood's
    /// connections time out), so `serve` raises its soft limit to this where it can.
    pub fn open_files_needed(&self) -> u64 {
        (self.max_connections as u64)
            .saturating_mul(2)
            .saturating_add(Self::FILES_RESERVE)
    }

    /// A warning when `limit`, the process's open-files limit once raised as far as its hard
    /// limit allows (`None`: no limit), is below [`Self::open_files_needed`].
    pub fn open_files_warning(&self, limit: Option<u64>) -> Option<String> {
        let limit = limit?;
        let needed = self.open_files_needed();
        (limit < needed).then(|| {
            format!(
                "the open-files limit of {limit} is below the {needed} the connection caps need \
                 (2 listeners × --max-connections {} + {}), and the hard limit allows no more: a \
                 flood of one listener can keep the other from accepting; raise the hard limit \
                 (ulimit -Hn, systemd's LimitNOFILE) or lower --max-connections",
                self.max_connections,
                Self::FILES_RESERVE
            )
        })
    }

    /// REST request heads that may be held at once, bytes: a head of at most
    /// [`Self::MAX_HEAD_BYTES`] on each of `--max-connections` connections.
    pub fn max_head_bytes(&self) -> usize {
        self.max_connections.saturating_mul(Self::MAX_HEAD_BYTES)
    }

    /// gRPC request bytes that may wait unread in the connections' windows, bytes:
    /// [`Self::GRPC_WINDOW_BYTES`] on each of `--max-connections` connections.
    pub fn max_grpc_window_bytes(&self) -> usize {
        self.max_connections
            .saturating_mul(Self::GRPC_WINDOW_BYTES as usize)
    }

    /// The memory the budgets may hold at once, bytes: the cache, the answers being sent,
    /// the request bodies being received, the REST request heads being received and the
    /// gRPC bytes not yet read (the jobs' working memory comes on top).
    pub fn memory_budget_bytes(&self) -> u64 {
        [
            self.cache_bytes(),
            self.max_answer_bytes(),
            self.max_buffered_bytes(),
            self.max_head_bytes(),
            self.max_grpc_window_bytes(),
        ]
        .iter()
        .map(|&b| b as u64)
        .sum()
    }

    /// A warning when the memory budgets together exceed `limit_bytes`, the container's
    /// memory limit (`None`: no limit): full, they would have the process killed for memory.
    /// A warning, not a refusal: the budgets are ceilings that hostile or heavy traffic
    /// reaches, not what the process holds at rest.
    pub fn memory_warning(&self, limit_bytes: Option<u64>) -> Option<String> {
        let limit = limit_bytes?;
        let budget = self.memory_budget_bytes();
        (budget > limit).then(|| {
            format!(
                "the memory budgets, --cache-mb {} + --max-answer-mb {} + --max-buffered-mb {} \
                 + request heads and gRPC windows of {} MiB (--max-connections {} × ({} + {}) \
                 KiB) = {} MiB, exceed the container's memory limit of {} MiB: full, they would \
                 have the process killed; lower them (deploy/k8s/configmap.yaml sizes them for a \
                 1 GiB limit)",
                self.cache_mb,
                self.max_answer_mb,
                self.max_buffered_mb,
                (self.max_head_bytes() + self.max_grpc_window_bytes()) >> 20,
                self.max_connections,
                Self::MAX_HEAD_BYTES >> 10,
                Self::GRPC_WINDOW_BYTES >> 10,
                budget >> 20,
                limit >> 20
            )
        })
    }
}

impl Default for ServeConfig {
    fn default() -> Self {
        let workers = ServeConfig::available_cores();
        ServeConfig {
            http: ServeConfig::DEFAULT_HTTP.into(),
            grpc: ServeConfig::DEFAULT_GRPC.into(),
            workers,
            queue: 2 * workers,
            job_timeout_ms: ServeConfig::DEFAULT_JOB_TIMEOUT_MS,
            cache_mb: ServeConfig::DEFAULT_CACHE_MB,
            max_body_mb: ServeConfig::DEFAULT_MAX_BODY_MB,
            max_stations: DEFAULT_MAX_STATIONS,
            max_sweep_variants: crate::sweep::DEFAULT_MAX_VARIANTS,
            sweep_timeout_s: ServeConfig::DEFAULT_SWEEP_TIMEOUT_S,
            max_sweeps: ServeConfig::DEFAULT_MAX_SWEEPS,
            max_answer_mb: ServeConfig::DEFAULT_MAX_ANSWER_MB,
            json_logs: false,
            log_verbosity: 0,
            header_timeout_s: ServeConfig::DEFAULT_HEADER_TIMEOUT_S,
            body_timeout_s: ServeConfig::DEFAULT_BODY_TIMEOUT_S,
            idle_timeout_s: ServeConfig::DEFAULT_IDLE_TIMEOUT_S,
            min_answer_rate_kib_s: ServeConfig::DEFAULT_MIN_ANSWER_RATE_KIB_S,
            max_connections: ServeConfig::DEFAULT_MAX_CONNECTIONS,
            max_buffered_mb: ServeConfig::DEFAULT_MAX_BUFFERED_MB,
            grpc_handshake_timeout_s: ServeConfig::DEFAULT_GRPC_HANDSHAKE_TIMEOUT_S,
            grpc_max_streams: ServeConfig::DEFAULT_GRPC_MAX_STREAMS,
            grpc_keepalive_interval_s: ServeConfig::DEFAULT_GRPC_KEEPALIVE_INTERVAL_S,
            grpc_keepalive_timeout_s: ServeConfig::DEFAULT_GRPC_KEEPALIVE_TIMEOUT_S,
            drain_timeout_s: ServeConfig::DEFAULT_DRAIN_TIMEOUT_S,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_pass_their_own_check() {
        assert_eq!(ServeConfig::default().check(), Ok(()));
    }

    #[test]
    fn budgets_beyond_the_container_memory_limit_are_warned_of_with_each_flag() {
        let defaults = ServeConfig::default();
        let budget = defaults.memory_budget_bytes();
        assert_eq!(
            budget,
            (defaults.cache_mb + defaults.max_answer_mb + defaults.max_buffered_mb) as u64
                * (1 << 20)
                + (defaults.max_connections
                    * (ServeConfig::MAX_HEAD_BYTES + ServeConfig::GRPC_WINDOW_BYTES as usize))
                    as u64
        );
        assert_eq!(defaults.memory_warning(None), None, "no limit");
        assert_eq!(defaults.memory_warning(Some(budget)), None, "exactly at it");
        let warning = defaults.memory_warning(Some(512 << 20)).unwrap();
        for part in [
            "--cache-mb 256",
            "--max-answer-mb 256",
            "--max-buffered-mb 64",
            "request heads and gRPC windows of 192 MiB (--max-connections 1024 × (64 + 128) KiB)",
            "= 768 MiB",
            "limit of 512 MiB",
        ] {
            assert!(warning.contains(part), "{part}: {warning}");
        }
    }

    #[test]
    fn an_open_files_limit_below_the_connection_caps_is_warned_of_with_the_flag() {
        let config = ServeConfig {
            max_connections: 100,
            ..ServeConfig::default()
        };
        assert_eq!(config.open_files_needed(), 264);
        assert_eq!(config.open_files_warning(None), None, "no limit");
        assert_eq!(config.open_files_warning(Some(264)), None, "exactly at it");
        let warning = config.open_files_warning(Some(263)).unwrap();
        for part in ["limit of 263", "the 264", "--max-connections 100 + 64"] {
            assert!(warning.contains(part), "{part}: {warning}");
        }
    }

    #[test]
    fn a_job_deadline_past_the_drain_is_refused_with_the_fix() {
        let config = ServeConfig {
            job_timeout_ms: 30_000,
            ..ServeConfig::default()
        };
        let message = config.check().unwrap_err().to_string();
        assert!(
            message.starts_with(
                "invalid --job-timeout-ms: 30000 must be below --drain-timeout-s (25 s)"
            ),
            "{message}"
        );
    }

    #[test]
    fn zero_limits_rare_pings_and_a_budget_below_one_body_are_refused() {
        let zero = ServeConfig {
            header_timeout_s: 0,
            ..ServeConfig::default()
        };
        assert!(zero
            .check()
            .unwrap_err()
            .to_string()
            .contains("--header-timeout-s"));
        let small = ServeConfig {
            max_buffered_mb: 4,
            ..ServeConfig::default()
        };
        assert!(small
            .check()
            .unwrap_err()
            .to_string()
            .contains("at least 8"));
        let rare_pings = ServeConfig {
            grpc_keepalive_interval_s: 60,
            ..ServeConfig::default()
        };
        let message = rare_pings.check().unwrap_err().to_string();
        assert!(message.contains("below --idle-timeout-s (60)"), "{message}");
    }
}
