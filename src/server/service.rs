//! [`AppState`]: the one path every request takes, whichever adapter it came through —
//! cache lookup (single flight) → worker pool (bounded, with a deadline) → the core's
//! line stage (from a stage cache; under the lap-time objective a [`start_line_stage`] job per
//! start and a [`chosen_start`]) and [`speed_stage_of`], or [`evaluate_within`] (with the
//! configured budget) → a [`Computed`], the result encoded once for both wires by
//! [`super::convert`]. This layer knows no wire type.
//!
//! Adapters turn their requests into checked core types through [`super::input`], call
//! [`AppState::optimize`] or [`AppState::evaluate`], and answer with the [`Computed`]'s
//! encoding (or the [`ServiceError`]).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::Semaphore;

use super::config::ServeConfig;
use super::convert::Computed;
use super::errors::{ServiceError, RETRY_AFTER_S};
use crate::cache::{self, Cache, Digest, HashedTrack, Lookup, Weighted};
use crate::error::{Error, Result};
use crate::options::Options;
use crate::pipeline::{
    check_evaluation, chosen_start, curvature_problem, evaluate_within, line_stage, speed_stage_of,
    start_left_out, start_line_stage, start_problems, Budget, Detail, Evaluand, LineStage, Problem,
    REUSED_LINE,
};
use crate::pool::{JobPanicked, SubmitError, WorkerPool};
use crate::solution::{Evaluation, Solution};
use crate::sweep::LineGroups;
use crate::track::Track;
use crate::vehicle::Vehicle;

/// Top-level parts of an optimize result document (besides `track_hash`, always present).
pub const OPTIMIZE_PARTS: &[&str] = &[
    "max_custom_limit_violation_m",
    "max_track_limit_violation_m",
    "metrics",
    "min_edge_distance_m",
    "path",
    "reference",
    "reference_path",
    "solver",
    "spline",
    "timings_ms",
    "track",
    "track_limit_excursions",
];

/// Top-level parts of an evaluate result document (besides `track_hash`).
pub const EVALUATE_PARTS: &[&str] = &[
    "max_track_limit_violation_m",
    "metrics",
    "min_edge_distance_m",
    "path",
    "timings_ms",
    "track_limit_excursions",
];

/// Parts returned only when `include` names them (they double a document's size): the
/// reference line's path and the checked track (points and edges), for drawing both lines.
pub const ON_REQUEST_PARTS: &[&str] = &["reference_path", "track"];

/// The track store's budget is the result cache's divided by this.
pub const TRACK_STORE_SHARE: usize = 8;

/// The line-stage cache's budget is the result cache's divided by this.
pub const LINE_STAGE_SHARE: usize = 4;

/// The budget of the answers by request bytes ([`AppState::answered`]) is the result cache's
/// divided by this (an entry is ~100 bytes: 256 MiB of results keep ~40 000 requests).
pub const REQUEST_ALIAS_SHARE: usize = 64;

/// Variants per pool job of a sweep: small enough that a single request queued behind a
/// sweep waits for at most a few of them (each a speed stage, ~0.2 ms on Monza), large
/// enough that the job's overhead is amortized.
pub const SWEEP_CHUNK: usize = 32;

/// Bytes of answers a sweep's chunk may make: a sweep's first chunk is one variant, and its
/// answer's size sets how many variants the next ones take (at most [`SWEEP_CHUNK`], at least
/// one). A sweep holds at most its chunks in flight, one chunk in its channel and the one its
/// connection is taking, so its memory stays near five times this (or five answers, for
/// answers larger than this): a sweep that asked for the path at 0.1 m on Monza (8 MB an
/// answer) and read nothing held 1.4 GiB in chunks of 32. Those answers are charged against
/// `--max-answer-mb` too ([`AppState::sweep`]), so all sweeps together hold at most that
/// budget of answers and the chunks being computed.
pub const SWEEP_CHUNK_BYTES: usize = 4 << 20;

/// How often a sweep's chunk waiting for room in `--max-answer-mb` tries again
/// ([`AppState::answer_room`]).
const ANSWER_ROOM_RETRY: Duration = Duration::from_millis(20);

/// A chunk of a sweep's answers and their charge against `--max-answer-mb` (none for an
/// error line alone).
type SweepChunk<T> = (Vec<T>, Option<AnswerCharge>);

/// A sweep's answers as its connection takes them: the chunks of its channel, one after
/// another ([`AppState::sweep`]). A chunk's charge goes when the connection asks for the
/// answer after its last.
pub struct SweepLines<T> {
    chunks: tokio::sync::mpsc::Receiver<SweepChunk<T>>,
    chunk: std::vec::IntoIter<T>,
    charge: Option<AnswerCharge>,
}

// its answers are moved out whole, never pinned
impl<T> Unpin for SweepLines<T> {}

impl<T> tokio_stream::Stream for SweepLines<T> {
    type Item = T;

    fn poll_next(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<T>> {
        let this = self.get_mut();
        loop {
            if let Some(line) = this.chunk.next() {
                return std::task::Poll::Ready(Some(line));
            }
            // the connection has taken the chunk's every answer
            this.charge = None;
            match std::task::ready!(this.chunks.poll_recv(cx)) {
                Some((chunk, charge)) => {
                    this.chunk = chunk.into_iter();
                    this.charge = charge;
                }
                None => return std::task::Poll::Ready(None),
            }
        }
    }
}

/// Pool jobs all sweeps together may have submitted at once ([`AppState::sweep`]): one per
/// worker and one waiting, so that a worker that finishes a chunk finds the next one queued.
fn sweep_slots(workers: usize) -> usize {
    workers.max(1) + 1
}

/// A sweep's admission under `--max-sweeps` ([`AppState::admit_sweep`]): [`AppState::sweep`]
/// takes it and holds it until the sweep ends.
#[derive(Debug)]
pub struct SweepPermit {
    /// Released when the sweep ends (dropped).
    _held: tokio::sync::OwnedSemaphorePermit,
}

/// The jobs of one request, which share its computation deadline: `--job-timeout-ms` from
/// when its first job starts running ([`AppState::run_job_for`]). A lap-time request is
/// several jobs (each start's curvature line and line, the choice, the speed stage); each once
/// had a deadline of its own, so one request could compute for several job timeouts (three
/// starts on two workers: 238–273 ms against a 100 ms timeout), past the drain's bound.
///
/// Once one of its jobs is admitted, the request's later jobs pass a full queue, ahead of new
/// work ([`WorkerPool::submit_next`](crate::pool::WorkerPool::submit_next)): an overload
/// refuses a request at its first job or not at all. Before, a burst of 40 lap-time requests
/// on Monza against 2 workers and no queue was answered 0 times, and the requests refused at
/// a later job had thrown 6 line runs away.
#[derive(Debug, Clone, Default)]
pub(crate) struct RequestJobs(Arc<RequestJobsState>);

#[derive(Debug, Default)]
struct RequestJobsState {
    /// When the request's first job started.
    started: std::sync::OnceLock<Instant>,
    /// Whether one of the request's jobs was admitted to the pool.
    admitted: AtomicBool,
    /// Whether the jobs run in capacity their caller reserved and bounds itself (a sweep's
    /// chunk and the lines it computes, under the sweep slots): never refused for a full
    /// queue ([`WorkerPool::submit_reserved`](crate::pool::WorkerPool::submit_reserved)).
    reserved: bool,
}

impl RequestJobs {
    /// The jobs of work in capacity the caller reserved and bounds itself: a sweep's chunk,
    /// and the line stages it computes, under the sweep slots. A sweep once ended half-way
    /// with `overloaded` when single requests filled the queue as it submitted a chunk (one
    /// 10 010-variant Monza sweep of three, with 40 distinct optimizes sent meanwhile, after
    /// 8 898 lines); its chunks are bounded by the slots, not by the queue.
    fn reserved() -> RequestJobs {
        RequestJobs(Arc::new(RequestJobsState {
            reserved: true,
            ..RequestJobsState::default()
        }))
    }

    /// When the request's first job started: `now`, if none has yet.
    fn started(&self, now: Instant) -> Instant {
        *self.0.started.get_or_init(|| now)
    }

    /// Whether the request's deadline (`timeout` from its first job's start) has passed; not
    /// before its first job has started.
    fn passed(&self, timeout: Duration) -> bool {
        self.0
            .started
            .get()
            .is_some_and(|start| start.elapsed() >= timeout)
    }

    /// `e` as the request's outcome: a deadline error counts from the request's first job
    /// against the whole timeout, not from the stage that noticed it against what was left.
    fn restated(&self, e: Error, timeout: Duration) -> Error {
        match (e, self.0.started.get()) {
            (Error::DeadlineExceeded { .. }, Some(start)) => Error::DeadlineExceeded {
                elapsed_ms: start.elapsed().as_secs_f64() * 1e3,
                limit_ms: timeout.as_secs_f64() * 1e3,
            },
            (e, _) => e,
        }
    }
}

/// Requests up to this size are decoded and checked on the async thread that read them
/// ([`AppState::decode`]): a full-size circuit's body (Monza's is 100 KB) takes about a
/// millisecond, less than a hop to another thread and back.
pub const DECODE_INLINE_BYTES: usize = 256 << 10;

/// An answer's charge against `--max-answer-mb` ([`AppState::charge_answer`]): held by the
/// response (a gRPC answer's extensions, then its body; a REST answer's body) until the
/// answer has been sent or dropped. The REST answers sending one part of a result share one
/// ([`AppState::answer_json`]), as they share its bytes.
#[derive(Debug, Clone)]
pub struct AnswerCharge(Arc<tokio::sync::OwnedSemaphorePermit>);

impl AnswerCharge {
    /// What [`AnswerCharge::upgrade`] takes back while some answer still holds the charge.
    pub(crate) fn downgrade(&self) -> std::sync::Weak<tokio::sync::OwnedSemaphorePermit> {
        Arc::downgrade(&self.0)
    }

    /// The charge `weak` came from, while some answer still holds it.
    pub(crate) fn upgrade(
        weak: &std::sync::Weak<tokio::sync::OwnedSemaphorePermit>,
    ) -> Option<AnswerCharge> {
        weak.upgrade().map(AnswerCharge)
    }
}

/// The parts a sweep's answers may include: an optimization's, but the track (the same for
/// every variant). The default is `metrics` alone.
pub fn sweep_parts() -> Vec<&'static str> {
    OPTIMIZE_PARTS
        .iter()
        .copied()
        .filter(|p| *p != "track")
        .collect()
}

/// How an adapter encodes a sweep's variant for its wire, on the worker: from the variant's
/// index, vehicle, the track's hash and its solution or error.
pub trait SweepEncoder<T>:
    Fn(usize, &Vehicle, &str, std::result::Result<crate::solution::Solution, &ServiceError>) -> T
    + Send
    + Sync
    + 'static
{
}

impl<T, F> SweepEncoder<T> for F where
    F: Fn(
            usize,
            &Vehicle,
            &str,
            std::result::Result<crate::solution::Solution, &ServiceError>,
        ) -> T
        + Send
        + Sync
        + 'static
{
}

/// Count a lookup of the result cache (`raceline_cache_lookups_total`).
fn count_lookup(lookup: Lookup) {
    metrics::counter!("raceline_cache_lookups_total", "result" => lookup.as_str()).increment(1);
}

/// A checked track and, when the track store gave it, the digest it is held under (its
/// `track_hash`): a request by hash does not hash the points again (20–30 µs of a Monza
/// speed-stage-only request).
#[derive(Debug, Clone)]
pub struct KnownTrack {
    track: Track,
    hash: Option<Digest>,
}

impl KnownTrack {
    /// The checked track.
    pub fn track(&self) -> &Track {
        &self.track
    }

    /// The checked track, its digest dropped.
    pub fn into_track(self) -> Track {
        self.track
    }
}

impl From<Track> for KnownTrack {
    /// A track from a request's points: hashed when its keys are made.
    fn from(track: Track) -> KnownTrack {
        KnownTrack { track, hash: None }
    }
}

/// Where a request's track comes from: its points (or CSV), or the hash of one the server
/// holds.
#[derive(Debug, Clone, PartialEq)]
pub enum TrackInput {
    /// The checked track.
    Given(Track),
    /// `track.hash`: a track this server checked before ([`AppState::track`]).
    Hash(String),
}

/// Which top-level parts of the document to return: every part but [`ON_REQUEST_PARTS`],
/// or a chosen set. Not part of the cache key, but the [`Detail`] it needs is ([`Include::detail`]).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Include(Option<Vec<String>>);

impl Include {
    /// Every part but [`ON_REQUEST_PARTS`].
    pub fn all() -> Include {
        Include(None)
    }

    /// Check `names` (each may itself be a comma-separated list) against `allowed`; no names
    /// means every part but [`ON_REQUEST_PARTS`].
    pub fn parse<S: AsRef<str>>(
        names: impl IntoIterator<Item = S>,
        allowed: &[&str],
    ) -> Result<Include> {
        let mut chosen = Vec::new();
        for name in names {
            for part in name
                .as_ref()
                .split(',')
                .map(str::trim)
                .filter(|p| !p.is_empty())
            {
                if !allowed.contains(&part) {
                    return Err(Error::invalid(
                        "options.include",
                        format!("unknown part {part:?}; use any of {}", allowed.join(", ")),
                    ));
                }
                chosen.push(part.to_string());
            }
        }
        chosen.sort();
        chosen.dedup();
        Ok(Include(if chosen.is_empty() {
            None
        } else {
            Some(chosen)
        }))
    }

    /// Whether `part` is returned.
    pub fn wants(&self, part: &str) -> bool {
        match &self.0 {
            None => !ON_REQUEST_PARTS.contains(&part),
            Some(chosen) => chosen.iter().any(|c| c == part),
        }
    }

    /// Which of a solution's larger members a speed stage must fill for these parts: for a
    /// chosen set, what it names; for the default document, every member (so the pictures,
    /// the CSV and any later choice of parts are answered by that one result).
    pub fn detail(&self) -> Detail {
        match self.0 {
            None => Detail::ALL,
            Some(_) => Detail {
                path: self.wants("path"),
                reference: self.wants("reference"),
                reference_path: self.wants("reference_path"),
                spline: self.wants("spline"),
            },
        }
    }
}

/// An optimize request answered before ([`AppState::answered`]): the result's cache key and
/// the parts the answer included.
#[derive(Debug)]
struct Answer {
    key: Digest,
    include: Include,
}

impl cache::Weighted for Answer {
    fn weight_bytes(&self) -> usize {
        let names = self
            .include
            .0
            .as_ref()
            .map_or(0, |n| n.iter().map(|p| p.len() + 24).sum::<usize>());
        // the key, the value and the slot's map entry
        std::mem::size_of::<Answer>() + 32 + 64 + names
    }
}

/// What was computed, as a core value.
#[derive(Debug, Clone, PartialEq)]
pub enum Output {
    /// The result of `optimize`.
    Optimize(Box<Solution>),
    /// The result of `evaluate`.
    Evaluate(Box<Evaluation>),
}

/// What a line run computed: the `kind` label of `raceline_line_runs_total`, so that a
/// dashboard shows where the line work goes (a cold lap-time request is three of each).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LineRun {
    /// A minimum-curvature line: a curvature request's, or a lap-time start's first stage.
    Curvature,
    /// A lap-time start's loop ([`start_line_stage`]), from its curvature line.
    LapTimeStart,
    /// A lap-time start's refinement at twice its control points, in the start's job.
    Refinement,
}

impl LineRun {
    /// The label value.
    pub fn as_str(self) -> &'static str {
        match self {
            LineRun::Curvature => "curvature",
            LineRun::LapTimeStart => "lap_time_start",
            LineRun::Refinement => "refinement",
        }
    }
}

/// The state shared by both servers: pool, cache, limits and counters. Cheap to clone.
#[derive(Debug, Clone)]
pub struct AppState {
    inner: Arc<Inner>,
}

#[derive(Debug)]
struct Inner {
    pool: WorkerPool,
    cache: Cache<Computed, ServiceError>,
    /// Checked tracks by hash, so a request may name one (`track.hash`) instead of resending
    /// its points: an eighth of the result cache's budget.
    tracks: Cache<Track, ServiceError>,
    /// The line stage of optimizations ([`LineStage`]), keyed by [`cache::line_key`]: a
    /// request that differs from an earlier one only in what the line does not depend on
    /// (acceleration limits, top speed, traction model under the curvature objective) runs
    /// only the speed stage. A quarter of the result cache's budget.
    lines: Cache<LineStage, ServiceError>,
    /// Optimize requests answered before, by [`cache::request_key`]: the result's key and
    /// the parts it included, so the same bytes again are answered without decoding them.
    answers: Cache<Answer, ServiceError>,
    /// Requests answered from `answers`.
    answered: AtomicU64,
    line_runs: AtomicU64,
    /// Variants of sweeps computed (each a speed stage).
    sweep_variants: AtomicU64,
    /// Pool jobs all sweeps together may have submitted at once (running or queued): a
    /// sweep's chunk holds one from its first pool job to its last. One per worker and one
    /// more, so that any number of sweeps leaves the pool's queue to single requests.
    sweep_slots: Arc<Semaphore>,
    /// One permit per sweep that may run at once (`--max-sweeps`), held from before its
    /// variants are made until it ends ([`SweepPermit`]).
    sweeps: Arc<Semaphore>,
    /// One permit per byte of gRPC answers being sent at once (`--max-answer-mb`).
    answer_budget: Arc<Semaphore>,
    job_timeout: Duration,
    budget: Budget,
    max_body_bytes: usize,
    draining: AtomicBool,
    pipeline_runs: AtomicU64,
    /// One permit per request body byte that may be buffered at once (`--max-buffered-mb`),
    /// shared by both wires ([`super::body`]).
    body_budget: Arc<Semaphore>,
    config: ServeConfig,
}

impl AppState {
    /// Start the worker pool and an empty cache as `config` says.
    pub fn new(config: &ServeConfig) -> AppState {
        super::telemetry::metrics_handle();
        AppState {
            inner: Arc::new(Inner {
                pool: WorkerPool::new(config.workers, config.queue),
                cache: Cache::new(config.cache_bytes()),
                tracks: Cache::new(config.cache_bytes() / TRACK_STORE_SHARE),
                lines: Cache::new(config.cache_bytes() / LINE_STAGE_SHARE),
                answers: Cache::new(config.cache_bytes() / REQUEST_ALIAS_SHARE),
                answered: AtomicU64::new(0),
                line_runs: AtomicU64::new(0),
                sweep_variants: AtomicU64::new(0),
                sweep_slots: Arc::new(Semaphore::new(sweep_slots(config.workers))),
                sweeps: Arc::new(Semaphore::new(config.max_sweeps)),
                answer_budget: Arc::new(Semaphore::new(
                    config.max_answer_bytes().min(Semaphore::MAX_PERMITS),
                )),
                job_timeout: Duration::from_millis(config.job_timeout_ms),
                budget: Budget {
                    max_stations: config.max_stations,
                },
                max_body_bytes: config.max_body_bytes(),
                draining: AtomicBool::new(false),
                pipeline_runs: AtomicU64::new(0),
                body_budget: Arc::new(Semaphore::new(
                    config.max_buffered_bytes().min(Semaphore::MAX_PERMITS),
                )),
                config: config.clone(),
            }),
        }
    }

    /// The configuration the state was built with (the servers read their connection limits
    /// and timeouts from it).
    pub fn config(&self) -> &ServeConfig {
        &self.inner.config
    }

    /// The buffered-bytes budget: one permit per byte.
    pub(crate) fn body_budget(&self) -> &Arc<Semaphore> {
        &self.inner.body_budget
    }

    /// Request body bytes being buffered now, over all requests.
    pub fn buffered_bytes(&self) -> usize {
        let budget = self
            .inner
            .config
            .max_buffered_bytes()
            .min(Semaphore::MAX_PERMITS);
        budget.saturating_sub(self.inner.body_budget.available_permits())
    }

    /// Bytes of answers being sent now, both wires and sweeps (at most `--max-answer-mb`): what
    /// their charges hold ([`AppState::charge_answer`], [`AppState::answer_room`]).
    pub fn answer_bytes_held(&self) -> usize {
        self.answer_budget_bytes()
            .saturating_sub(self.inner.answer_budget.available_permits())
    }

    /// `--max-answer-mb` in bytes, as the semaphore holds it.
    fn answer_budget_bytes(&self) -> usize {
        self.inner
            .config
            .max_answer_bytes()
            .min(Semaphore::MAX_PERMITS)
    }

    /// The worker pool (tests occupy it to provoke a full queue).
    pub fn pool(&self) -> &WorkerPool {
        &self.inner.pool
    }

    /// The result cache.
    pub fn cache(&self) -> &Cache<Computed, ServiceError> {
        &self.inner.cache
    }

    /// Each store's name and bytes charged: the results, the checked tracks, the line stages
    /// and the answers by request bytes, each within its share of `--cache-mb`.
    pub fn store_bytes(&self) -> [(&'static str, usize); 4] {
        let i = &self.inner;
        [
            ("results", i.cache.usage().1),
            ("tracks", i.tracks.usage().1),
            ("lines", i.lines.usage().1),
            ("requests", i.answers.usage().1),
        ]
    }

    /// How many core computations (optimize or evaluate) have started.
    pub fn pipeline_runs(&self) -> u64 {
        self.inner.pipeline_runs.load(Ordering::SeqCst)
    }

    /// How many optimizations computed their line stage (the others took it from the stage
    /// cache).
    pub fn line_runs(&self) -> u64 {
        self.inner.line_runs.load(Ordering::SeqCst)
    }

    /// How many optimize requests were answered by their bytes alone ([`AppState::answered`]).
    pub fn answered_by_bytes(&self) -> u64 {
        self.inner.answered.load(Ordering::SeqCst)
    }

    /// The result and the parts for an optimize request whose bytes (`request`: the blake3 of
    /// its route, query and body) were answered before, while that result is cached and its
    /// track is still held (the answer's `track_hash` promises that it names a track here):
    /// a hit that decodes and checks nothing. `None` sends the request the whole way.
    pub fn answered(&self, request: &Digest) -> Option<(Arc<Computed>, Include)> {
        if self.is_draining() {
            return None;
        }
        let answer = self.inner.answers.get(request)?;
        let computed = self.inner.cache.get(&answer.key)?;
        let track = Digest::from_hex(computed.track_hash())?;
        self.inner.tracks.get(&track)?;
        count_lookup(Lookup::Hit);
        self.inner.answered.fetch_add(1, Ordering::SeqCst);
        Some((computed, answer.include.clone()))
    }

    /// Keep that the request whose bytes are `request` was answered with `computed`'s
    /// `include` parts ([`AppState::answered`]).
    pub async fn remember_answer(&self, request: Digest, computed: &Computed, include: &Include) {
        let answer = Answer {
            key: computed.key(),
            include: include.clone(),
        };
        let _ = self
            .inner
            .answers
            .get_or_compute(request, || async move { Ok::<_, ServiceError>(answer) })
            .await;
    }

    /// How many sweep variants have been computed.
    pub fn sweep_variants(&self) -> u64 {
        self.inner.sweep_variants.load(Ordering::SeqCst)
    }

    /// Largest accepted request body, bytes.
    pub fn max_body_bytes(&self) -> usize {
        self.inner.max_body_bytes
    }

    /// Mark the service as draining: not ready, no new jobs.
    pub fn set_draining(&self) {
        self.inner.draining.store(true, Ordering::SeqCst);
    }

    /// Whether the service is draining.
    pub fn is_draining(&self) -> bool {
        self.inner.draining.load(Ordering::SeqCst)
    }

    /// Whether a new job would be accepted now (`/readyz`).
    pub fn is_ready(&self) -> bool {
        !self.is_draining() && self.inner.pool.has_room()
    }

    /// The track named by `hash` (a previous answer's `track_hash`), if this server holds it.
    pub fn track(&self, hash: &str) -> Result<KnownTrack, ServiceError> {
        let unknown = || ServiceError::UnknownTrack {
            hash: hash.chars().take(80).collect(),
        };
        let digest = Digest::from_hex(hash).ok_or_else(unknown)?;
        let track = self.inner.tracks.get(&digest).ok_or_else(unknown)?;
        Ok(KnownTrack {
            track: (*track).clone(),
            // the store's key is the track's hash
            hash: Some(digest),
        })
    }

    /// `input` as a checked track: given, or looked up by hash.
    pub fn resolve(&self, input: TrackInput) -> Result<KnownTrack, ServiceError> {
        match input {
            TrackInput::Given(track) => Ok(track.into()),
            TrackInput::Hash(hash) => self.track(&hash),
        }
    }

    /// Keep `track` under `hash` for requests that name it (a track held already is only
    /// marked as used: no copy).
    async fn remember(&self, hash: Digest, track: &Track) {
        if self.inner.tracks.get(&hash).is_some() {
            return;
        }
        let track = track.clone();
        let _ = self
            .inner
            .tracks
            .get_or_compute(hash, || async move { Ok::<_, ServiceError>(track) })
            .await;
    }

    /// Optimize `track` for `vehicle` under `options`, from the cache when possible.
    pub async fn optimize(
        &self,
        track: impl Into<KnownTrack>,
        vehicle: Vehicle,
        options: Options,
        detail: Detail,
    ) -> Result<(Arc<Computed>, Lookup), ServiceError> {
        let request = RequestJobs::default();
        self.optimize_for(&request, track, vehicle, options, detail)
            .await
    }

    /// [`AppState::optimize`] within `request`'s deadline, which the request's later jobs
    /// share (a map picture drawn from the result, [`AppState::run_job_for`]).
    pub(crate) async fn optimize_for(
        &self,
        request: &RequestJobs,
        track: impl Into<KnownTrack>,
        vehicle: Vehicle,
        options: Options,
        detail: Detail,
    ) -> Result<(Arc<Computed>, Lookup), ServiceError> {
        let KnownTrack { track, hash } = track.into();
        // every cross-field check and the work bound, before the job is queued
        let problem = Problem::with_budget(track, vehicle, options, &self.inner.budget)?;
        // one hash of the points (none for a track from the store) for the keys and the
        // answer's `track_hash`
        let hashed = HashedTrack::known(&problem.track, hash);
        let key_of =
            |d: Detail| cache::optimize_key(&hashed, &problem.vehicle, &problem.options, d);
        let key = key_of(detail);
        let line_key = cache::line_key(&hashed, &problem.vehicle, &problem.options);
        let digest = hashed.hash();
        self.remember(digest, &problem.track).await;
        // a result with every member (the default document's) answers these parts too
        if detail != Detail::ALL && !self.is_draining() {
            if let Some(held) = self.inner.cache.get(&key_of(Detail::ALL)) {
                count_lookup(Lookup::Hit);
                return Ok((held, Lookup::Hit));
            }
        }
        let track_hash = digest.to_hex();
        let problem = Arc::new(problem);
        self.compute_with(key, request, || async move {
            // the line stage from its cache (single flight), each stage a job of its own, all
            // within the request's deadline; an optimization counts as a run once its first
            // job starts
            let (line, reused) = self
                .line(line_key, digest, Arc::clone(&problem), true, request)
                .await?;
            let runs = self.clone();
            let line_reused = reused.iter().any(|r| r == REUSED_LINE);
            self.run_core_job(request, move |deadline| {
                if line_reused {
                    runs.inner.pipeline_runs.fetch_add(1, Ordering::SeqCst);
                }
                drop(runs);
                let mut solution =
                    speed_stage_of(&problem, &problem.vehicle, &line, Some(deadline), detail)?;
                solution.solver.reused = reused;
                let track = line.track_view(&problem.track);
                Ok(Computed::new(
                    key,
                    track_hash,
                    Output::Optimize(Box::new(solution)),
                    Some(track),
                ))
            })
            .await
        })
        .await
    }

    /// The line stage of `problem` (whose [`cache::line_key`] is `key`, and whose track's
    /// [`cache::track_hash`] is `track`: the starts' curvature keys read it) from its cache
    /// (single flight), else computed within `request`'s deadline, and what `solver.reused`
    /// lists for it ([`LineStage::reused`]). Under the curvature objective the stage is one
    /// job. Under the lap-time objective each start ([`start_problems`]) is a job of its own
    /// ([`AppState::start_line`]), continued from its curvature line, and a last job chooses
    /// ([`chosen_start`]): the same line as [`crate::pipeline::line_stage_from`] gives. With
    /// `side_by_side` (a single request, or a sweep's first line), and two workers or more
    /// idle when the stage starts, the starts run at once; otherwise (a sweep's chunk, which
    /// holds one slot of the pool, or a busy pool) one after another. A computation joined
    /// in flight that ran out of the time of the request that led it is run again
    /// ([`AppState::not_this_requests`]).
    async fn line(
        &self,
        key: Digest,
        track: Digest,
        problem: Arc<Problem>,
        side_by_side: bool,
        request: &RequestJobs,
    ) -> Result<(Arc<LineStage>, Vec<String>), ServiceError> {
        let start_hit = Arc::new(AtomicBool::new(false));
        let hit = Arc::clone(&start_hit);
        let (line, lookup) = self
            .inner
            .lines
            .get_or_compute_unless(
                key,
                || self.compute_line(track, problem, side_by_side, request, hit),
                |e| self.not_this_requests(e, request),
            )
            .await;
        metrics::counter!("raceline_stage_lookups_total", "stage" => "line", "result" => lookup.as_str()).increment(1);
        let line = line?;
        let reused = line.reused(lookup != Lookup::Miss, start_hit.load(Ordering::SeqCst));
        Ok((line, reused))
    }

    /// [`AppState::line`]'s computation of `problem`'s line stage, within `request`'s
    /// deadline; `hit` is set when the first start's curvature line was reused.
    async fn compute_line(
        &self,
        track: Digest,
        problem: Arc<Problem>,
        side_by_side: bool,
        request: &RequestJobs,
        hit: Arc<AtomicBool>,
    ) -> Result<LineStage, ServiceError> {
        let budget = self.inner.budget;
        let mut starts = start_problems(&problem).into_iter();
        let Some(own) = starts.next() else {
            // the curvature objective: the whole stage, one job
            let runs = self.clone();
            return self
                .run_core_job(request, move |deadline| {
                    runs.count_line_run(LineRun::Curvature);
                    line_stage(&problem, Some(deadline), &budget)
                })
                .await;
        };
        // side by side only with a free worker beside the one the first start takes: on a
        // busy pool more jobs at once would only queue, ahead of other requests' new work
        // (the request's later jobs pass a full queue)
        let (first, further) = if side_by_side && self.inner.pool.idle() >= 2 {
            let further =
                futures_util::future::join_all(starts.map(|s| self.start_line(track, s, request)));
            let (first, further) = tokio::join!(self.start_line(track, own, request), further);
            let further = further.into_iter().collect::<Result<Vec<_>, _>>()?;
            (first?, further)
        } else {
            // an error that is not a start's to leave out ends the line before the starts
            // after it run
            let first = self.start_line(track, own, request).await?;
            let mut further = Vec::new();
            if !matches!(&first.0, Err(e) if !start_left_out(e)) {
                for start in starts {
                    let line = self.start_line(track, start, request).await?;
                    let ends = matches!(&line.0, Err(e) if !start_left_out(e));
                    further.push(line);
                    if ends {
                        break;
                    }
                }
            }
            (first, further)
        };
        // `curvature_line` is reused when the first start's, the request's own, was
        hit.store(first.1, Ordering::SeqCst);
        let first = first.0;
        let further: Vec<Result<LineStage>> = further.into_iter().map(|l| l.0).collect();
        // the choice (a speed stage of each start's line), a job of its own
        self.run_core_job(request, move |deadline| {
            chosen_start(&problem, first, further, Some(deadline))
        })
        .await
    }

    /// One lap-time start's line ([`start_line_stage`] of `start`, one of
    /// [`start_problems`]) as a job of its own within `request`'s deadline, counted as a line
    /// run (and a second once the start's refinement ran, in the same job), continued from
    /// the start's curvature line, which comes from the stage cache or is computed (and
    /// cached) first; with whether that curvature line was reused. The job's own outcome is
    /// inside (a start may be left out: [`start_left_out`]); the pool's refusals outside.
    async fn start_line(
        &self,
        track: Digest,
        start: Problem,
        request: &RequestJobs,
    ) -> Result<(Result<LineStage>, bool), ServiceError> {
        let curvature = match curvature_problem(&start) {
            Some(c) => {
                // the start's track is the request's: its hash is known
                let hashed = HashedTrack::known(&c.track, Some(track));
                let key = cache::line_key(&hashed, &c.vehicle, &c.options);
                match Box::pin(self.line(key, track, Arc::new(c), false, request)).await {
                    Ok(line) => Some(line),
                    // the start's own outcome (its checks, or no line at its count), which
                    // a start may be left out for, as in the one-job path
                    Err(ServiceError::Core(e)) => return Ok((Err(e), false)),
                    Err(e) => return Err(e),
                }
            }
            None => None,
        };
        let reused = curvature.as_ref().is_some_and(|(_, r)| !r.is_empty());
        let budget = self.inner.budget;
        let runs = self.clone();
        let line = self
            .run_job_for(request, move |deadline| {
                runs.count_line_run(LineRun::LapTimeStart);
                let curvature = curvature.as_ref().map(|(c, _)| c.as_ref());
                let line = start_line_stage(&start, curvature, Some(deadline), &budget);
                // the start's refinement ran in this job too: a second line run
                if line.as_ref().is_ok_and(LineStage::refinement_ran) {
                    runs.count_line_run(LineRun::Refinement);
                }
                line
            })
            .await?;
        let line = line.map_err(|e| request.restated(e, self.inner.job_timeout));
        Ok((line, reused))
    }

    /// A job that computes a line (a curvature stage, or one lap-time start's line) has
    /// started, or a start's refinement has run: a core computation
    /// ([`AppState::pipeline_runs`]), a line run ([`AppState::line_runs`]), and one of
    /// `raceline_line_runs_total` of its `kind`.
    fn count_line_run(&self, kind: LineRun) {
        self.inner.pipeline_runs.fetch_add(1, Ordering::SeqCst);
        self.inner.line_runs.fetch_add(1, Ordering::SeqCst);
        metrics::counter!("raceline_line_runs_total", "kind" => kind.as_str()).increment(1);
    }

    /// Sweep `vehicles` on `track` under `options`: every variant's speed stage (filling what
    /// `detail` names) on its line stage (one per line group, [`crate::sweep::LineGroups`], from
    /// the stage cache), `encode`d on the worker with the track's hash, in order on the
    /// returned channel, which comes with that hash.
    ///
    /// The checks of the problem and the first variant's line stage come first, so their
    /// errors are this call's; a later variant's failure is its own answer
    /// (`encode(…, Err)`), and the sweep goes on. Variants run up to [`SWEEP_CHUNK`] to a
    /// pool job (a chunk also ends before a variant that needs a new line stage), with at
    /// most one chunk (or first line) per worker and one more at a time, over all sweeps
    /// together, so single requests queue behind a few jobs at most however many sweeps run,
    /// and the line stages of a lap-time sweep run side by side. A chunk's jobs run in that
    /// reserved capacity (`RequestJobs::reserved`): single requests that fill the queue do
    /// not end a sweep. Dropping the receiver (a client gone) cancels the rest, as do a
    /// receiver that takes nothing for a job timeout (a client that stopped reading) and the
    /// start of a drain. A chunk's answers are charged against `--max-answer-mb` until the
    /// receiver has taken them ([`AppState::answer_room`]: room for a chunk after the first
    /// is taken before it computes, without a slot; the first answer is charged or refused
    /// at once). Past `--sweep-timeout-s`, or when the answer budget has no room for a chunk,
    /// the sweep's last answer is that error ([`ServiceError::SweepTimeout`],
    /// [`ServiceError::AnswerBudgetFull`]) on the first variant left out.
    pub async fn sweep<T, E>(
        &self,
        permit: SweepPermit,
        track: impl Into<KnownTrack>,
        options: Options,
        vehicles: Vec<Vehicle>,
        detail: Detail,
        encode: E,
    ) -> Result<(String, SweepLines<T>), ServiceError>
    where
        T: Weighted + Send + 'static,
        E: SweepEncoder<T>,
    {
        if self.is_draining() {
            return Err(ServiceError::ShuttingDown);
        }
        let deadline = Instant::now() + self.inner.config.sweep_timeout();
        let Some(first) = vehicles.first().cloned() else {
            return Err(ServiceError::Core(crate::sweep::no_variants("vary")));
        };
        let KnownTrack { track, hash } = track.into();
        let base = Problem::with_budget(track, first, options, &self.inner.budget)?;
        let hashed = HashedTrack::known(&base.track, hash);
        let digest = hashed.hash();
        let first_key = cache::line_key(&hashed, &base.vehicle, &base.options);
        self.remember(digest, &base.track).await;
        let base = Arc::new(base);
        // the first variant's line: its errors are the whole sweep's. It holds a sweep slot
        // like the chunks do, so sweeps that start together do not fill the pool's queue
        // with their first lines (the semaphore is never closed). Nothing else of the sweep
        // runs meanwhile, so its lap-time starts run side by side as a single request's do
        // (while two workers or more are idle)
        let first_line = {
            let _slot = Arc::clone(&self.inner.sweep_slots).acquire_owned().await;
            self.line(
                first_key,
                digest,
                Arc::clone(&base),
                true,
                &RequestJobs::default(),
            )
            .await?
        };
        // one chunk waits in the channel while the connection takes the one before
        let (tx, rx) = tokio::sync::mpsc::channel(1);
        let state = self.clone();
        let hash: Arc<str> = digest.to_hex().into();
        let encode = Arc::new(encode);
        let line_hash = Arc::clone(&hash);
        tokio::spawn(async move {
            // the sweep counts against --max-sweeps until it ends
            let _permit = permit;
            let first = (first_key, first_line);
            state
                .run_sweep(
                    base,
                    vehicles,
                    first,
                    detail,
                    (encode, line_hash, digest),
                    (tx, deadline),
                )
                .await;
        });
        Ok((
            hash.to_string(),
            SweepLines {
                chunks: rx,
                chunk: Vec::new().into_iter(),
                charge: None,
            },
        ))
    }

    async fn run_sweep<T, E>(
        &self,
        base: Arc<Problem>,
        vehicles: Vec<Vehicle>,
        first: (Digest, (Arc<LineStage>, Vec<String>)),
        detail: Detail,
        // how an answer is encoded, and the track's hash (as text, and as the digest)
        (encode, hash, digest): (Arc<E>, Arc<str>, Digest),
        // where the answers go, and until when
        (tx, deadline): (tokio::sync::mpsc::Sender<SweepChunk<T>>, Instant),
    ) where
        T: Weighted + Send + 'static,
        E: SweepEncoder<T>,
    {
        type Line = Result<(Arc<LineStage>, Vec<String>), ServiceError>;
        /// A group of variants that read the line alike: its problem, its key, its line stage
        /// (made once, by the first chunk that needs it), whether a variant used it already.
        struct Group {
            problem: Arc<Problem>,
            key: Digest,
            line: Arc<tokio::sync::OnceCell<Line>>,
            used: bool,
        }
        let cancelled = Arc::new(AtomicBool::new(false));
        let vehicles = Arc::new(vehicles);
        // by their numbers ([`LineGroups`]: the first variant's is 0), so a key is hashed only
        // for a new group; kept for the sweep (the stage cache may evict)
        let mut groups = vec![Group {
            problem: Arc::clone(&base),
            key: first.0,
            line: Arc::new(tokio::sync::OnceCell::new_with(Some(Ok(first.1)))),
            used: false,
        }];
        let mut grouping = LineGroups::default();
        // the track and its hash, for the keys of new groups
        let hashed = HashedTrack::known(&base.track, Some(digest));
        let mut in_flight = std::collections::VecDeque::new();
        // one chunk per worker and one waiting, so a worker that finishes a chunk finds the
        // next in the queue while this task forwards the answers
        let in_flight_max = sweep_slots(self.inner.pool.workers());
        let timeout_s = self.inner.config.sweep_timeout_s;
        let send_timeout = self.inner.job_timeout;
        let mut start = 0;
        let mut stop = false;
        // the largest answer of the first chunk (one variant): how many variants the next
        // chunks take, and the room they take for their answers
        let mut answer_bytes = None;
        while !stop && (start < vehicles.len() || !in_flight.is_empty()) {
            // a drain stops a sweep at its next chunk: the stream ends short (the client sees
            // fewer lines than `x-raceline-variants`), so a long sweep does not hold it up
            if self.is_draining() {
                stop = true;
                continue;
            }
            let sized = answer_bytes.is_some() || in_flight.is_empty();
            if start < vehicles.len() && in_flight.len() < in_flight_max && sized && !tx.is_closed()
            {
                let variants = answer_bytes.map_or(1, |b: usize| {
                    (SWEEP_CHUNK_BYTES / b.max(1)).clamp(1, SWEEP_CHUNK)
                });
                let last = (start + variants).min(vehicles.len());
                let mut jobs = Vec::with_capacity(last - start);
                let mut end = start;
                for i in start..last {
                    let v = &vehicles[i];
                    let at = grouping.of(&vehicles, i, &base.options);
                    if at == groups.len() {
                        // a new line stage starts a chunk, so that chunks in flight compute
                        // theirs side by side (a lap-time sweep: one variant a chunk)
                        if i > start {
                            break;
                        }
                        groups.push(Group {
                            problem: Arc::new(Problem {
                                track: base.track.clone(),
                                vehicle: v.clone(),
                                options: base.options.clone(),
                            }),
                            key: cache::line_key(&hashed, v, &base.options),
                            line: Arc::new(tokio::sync::OnceCell::new()),
                            used: false,
                        });
                    }
                    let g = &mut groups[at];
                    jobs.push((
                        i,
                        Arc::clone(&g.problem),
                        g.key,
                        Arc::clone(&g.line),
                        g.used,
                    ));
                    g.used = true;
                    end = i + 1;
                }
                start = end;
                let (state, vehicles, encode, hash, cancelled) = (
                    self.clone(),
                    Arc::clone(&vehicles),
                    Arc::clone(&encode),
                    Arc::clone(&hash),
                    Arc::clone(&cancelled),
                );
                // the room the chunk's answers take before they are made, by the first chunk's
                // answer and an eighth more (answers vary a little in size), and how long
                // they may wait for what they lack once made: the first chunk's answer is
                // charged as a single answer is, or refused at once
                let (expected, wait) = match answer_bytes {
                    Some(b) => (
                        b.saturating_add(b / 8).saturating_mul(jobs.len()),
                        send_timeout,
                    ),
                    None => (0, Duration::ZERO),
                };
                in_flight.push_back(tokio::spawn(async move {
                    let first = jobs.first().map_or(0, |job| job.0);
                    // the sweep's last line: the error it ended with at variant `i`
                    let last_line = |i: usize, e: &ServiceError| {
                        tracing::warn!(error = %e, variant = i, "a sweep ended early");
                        encode(i, &vehicles[i], &hash, Err(e))
                    };
                    // room in `--max-answer-mb` for the answers expected (a chunk after the
                    // first), taken before a slot: a sweep waits for its answers' room
                    // without holding up the other sweeps' chunks
                    let reserved = match state.answer_room(None, expected, send_timeout).await {
                        Ok(reserved) => reserved,
                        Err(e) => return (vec![last_line(first, &e)], None, true),
                    };
                    // a slot from the chunk's first pool job to its answers' charge: all
                    // sweeps together leave the pool's queue to single requests, and the
                    // answers no charge covers are those of the chunks holding one (the
                    // semaphore is never closed)
                    let _slot = Arc::clone(&state.inner.sweep_slots).acquire_owned().await;
                    // the line stages this chunk needs (under the lap-time objective each
                    // variant's own), computed as jobs of their own: chunks in flight run
                    // them side by side
                    let mut ready = Vec::with_capacity(jobs.len());
                    // the first variant the sweep's deadline left out
                    let mut late = None;
                    for (i, problem, key, cell, used) in jobs {
                        if cancelled.load(Ordering::Relaxed) {
                            break;
                        }
                        if Instant::now() >= deadline {
                            late = Some(i);
                            break;
                        }
                        let line = cell
                            .get_or_init(|| async {
                                // the group's line stage, within a deadline of its own, in
                                // the chunk's slot
                                let request = RequestJobs::reserved();
                                state
                                    .line(key, digest, Arc::clone(&problem), false, &request)
                                    .await
                            })
                            .await
                            .clone()
                            // a later variant of the group reuses the stage the first made
                            .map(|(l, reused)| {
                                let reused = if used { l.reused(true, false) } else { reused };
                                (l, reused)
                            });
                        ready.push((i, problem, line));
                    }
                    let runs = state.clone();
                    let job_encode = Arc::clone(&encode);
                    let job_hash = Arc::clone(&hash);
                    let job_vehicles = Arc::clone(&vehicles);
                    let chunk = if ready.is_empty() {
                        Ok((Vec::new(), late))
                    } else {
                        // in the chunk's slot: not refused for a queue single requests fill
                        state
                            .run_job_for(&RequestJobs::reserved(), move |job_deadline| {
                                let mut out = Vec::with_capacity(ready.len());
                                let mut late = late;
                                for (i, problem, line) in ready {
                                    if cancelled.load(Ordering::Relaxed) {
                                        break;
                                    }
                                    if Instant::now() >= deadline {
                                        late = Some(i);
                                        break;
                                    }
                                    let v = &job_vehicles[i];
                                    let result = line.and_then(|(line, reused)| {
                                        let mut s = speed_stage_of(
                                            &problem,
                                            v,
                                            &line,
                                            Some(job_deadline),
                                            detail,
                                        )
                                        .map_err(ServiceError::Core)?;
                                        s.solver.reused = reused;
                                        Ok(s)
                                    });
                                    runs.inner.sweep_variants.fetch_add(1, Ordering::SeqCst);
                                    out.push(match result {
                                        Ok(s) => job_encode(i, v, &job_hash, Ok(s)),
                                        Err(e) => job_encode(i, v, &job_hash, Err(&e)),
                                    });
                                }
                                metrics::counter!("raceline_sweep_variants_total")
                                    .increment(out.len() as u64);
                                (out, late)
                            })
                            .await
                    };
                    // a refused chunk (the pool shutting down) ends the sweep with that error
                    // on its first variant
                    let (mut out, mut ended) = match chunk {
                        Ok((out, None)) => (out, None),
                        Ok((out, Some(i))) => {
                            (out, Some((i, ServiceError::SweepTimeout { timeout_s })))
                        }
                        Err(e) => (Vec::new(), Some((first, e))),
                    };
                    // the room taken is made the answers' weight; without room for what they
                    // lack within `wait` they go, and the sweep ends with that error on the
                    // chunk's first variant
                    let bytes = out.iter().map(Weighted::weight_bytes).sum();
                    let charge = match state.answer_room(Some(reserved), bytes, wait).await {
                        Ok(held) => Some(AnswerCharge(Arc::new(held))),
                        Err(e) => {
                            out.clear();
                            ended = Some((first, e));
                            None
                        }
                    };
                    if let Some((i, e)) = &ended {
                        out.push(last_line(*i, e));
                    }
                    (out, charge, ended.is_some())
                }));
                continue;
            }
            let Some(mut next) = in_flight.pop_front() else {
                break;
            };
            // a client gone while the chunk waits for room in the budget ends the sweep
            let done = tokio::select! {
                done = &mut next => done,
                () = tx.closed() => {
                    next.abort();
                    break;
                }
            };
            let (items, charge) = match done {
                Ok((items, charge, ended)) => {
                    // the line of the variant the sweep ended at is the last one sent
                    stop = ended;
                    (items, charge)
                }
                // the chunk's task panicked (a job's panic is its `Internal` line): the stream
                // ends early, which the client sees as fewer lines than variants
                Err(_) => break,
            };
            if answer_bytes.is_none() {
                answer_bytes = Some(items.iter().map(Weighted::weight_bytes).max().unwrap_or(0));
            }
            if !matches!(
                tokio::time::timeout(send_timeout, tx.send((items, charge))).await,
                Ok(Ok(()))
            ) {
                stop = true;
            }
        }
        cancelled.store(true, Ordering::Relaxed);
        // the chunks left waiting for a slot or for room in the budget go now, not after
        // their waits: their jobs see `cancelled`
        for chunk in in_flight {
            chunk.abort();
        }
    }

    /// Evaluate a line or a spline (optionally against `track`) for `vehicle` at `step_m`,
    /// from the cache when possible.
    pub async fn evaluate(
        &self,
        what: Evaluand,
        track: Option<Track>,
        vehicle: Vehicle,
        step_m: f64,
    ) -> Result<(Arc<Computed>, Lookup), ServiceError> {
        check_evaluation(&what, step_m, &self.inner.budget)?;
        let key = cache::evaluate_key(&what, track.as_ref(), &vehicle, step_m);
        let track_hash = match &track {
            Some(t) => {
                let digest = cache::track_hash(t);
                self.remember(digest, t).await;
                digest
            }
            None => cache::evaluand_hash(&what),
        }
        .to_hex();
        let budget = self.inner.budget;
        self.compute(key, move |deadline| {
            let evaluation = evaluate_within(
                &what,
                track.as_ref(),
                &vehicle,
                step_m,
                Some(deadline),
                &budget,
            )?;
            Ok(Computed::new(
                key,
                track_hash,
                Output::Evaluate(Box::new(evaluation)),
                None,
            ))
        })
        .await
    }

    async fn compute<F>(&self, key: Digest, job: F) -> Result<(Arc<Computed>, Lookup), ServiceError>
    where
        F: FnOnce(Instant) -> Result<Computed> + Send + 'static,
    {
        let request = RequestJobs::default();
        self.compute_with(key, &request, || async {
            let runs = self.clone();
            self.run_core_job(&request, move |deadline| {
                runs.inner.pipeline_runs.fetch_add(1, Ordering::SeqCst);
                drop(runs);
                job(deadline)
            })
            .await
        })
        .await
    }

    /// The result for `key` from the cache (single flight), else `compute()`'s (within
    /// `request`'s deadline: a joined computation's deadline error is not taken while that
    /// lasts, [`AppState::not_this_requests`]).
    async fn compute_with<F, Fut>(
        &self,
        key: Digest,
        request: &RequestJobs,
        compute: F,
    ) -> Result<(Arc<Computed>, Lookup), ServiceError>
    where
        F: FnOnce() -> Fut,
        Fut: std::future::Future<Output = Result<Computed, ServiceError>>,
    {
        if self.is_draining() {
            return Err(ServiceError::ShuttingDown);
        }
        let (result, lookup) = self
            .inner
            .cache
            .get_or_compute_unless(key, compute, |e| self.not_this_requests(e, request))
            .await;
        count_lookup(lookup);
        result.map(|c| (c, lookup))
    }

    /// Charge a gRPC answer of `bytes` against `--max-answer-mb`, or
    /// [`ServiceError::AnswerBudgetFull`] when the answers being sent leave no room for it (an
    /// answer larger than the whole budget is charged the whole budget: it goes when no other
    /// is in flight).
    pub fn charge_answer(&self, bytes: usize) -> Result<AnswerCharge, ServiceError> {
        let (permits, full) = self.answer_permits(bytes);
        Arc::clone(&self.inner.answer_budget)
            .try_acquire_many_owned(permits)
            .map(|held| AnswerCharge(Arc::new(held)))
            .map_err(|_| full)
    }

    /// The permits of an answer of `bytes` (at most the whole budget) and the error of a
    /// budget with no room for them.
    fn answer_permits(&self, bytes: usize) -> (u32, ServiceError) {
        let budget = self.answer_budget_bytes();
        let permits = u32::try_from(bytes.min(budget)).unwrap_or(u32::MAX);
        let full = ServiceError::AnswerBudgetFull {
            budget_bytes: budget,
            retry_after_s: RETRY_AFTER_S,
        };
        (permits, full)
    }

    /// `held` made room for `bytes` of answers in `--max-answer-mb` (at most the whole
    /// budget, as [`AppState::charge_answer`]): what it holds beyond them goes back, and what
    /// it lacks is waited for up to `wait` (a sweep's chunk: its answers wait for their
    /// connection like any other, and a sweep waits while it can rather than fail), else
    /// [`ServiceError::AnswerBudgetFull`]. A wait takes no room from answers that fit in
    /// what is left meanwhile.
    pub async fn answer_room(
        &self,
        held: Option<tokio::sync::OwnedSemaphorePermit>,
        bytes: usize,
        wait: Duration,
    ) -> Result<tokio::sync::OwnedSemaphorePermit, ServiceError> {
        let (permits, full) = self.answer_permits(bytes);
        let budget = &self.inner.answer_budget;
        let mut held = match held {
            Some(held) => held,
            // the semaphore is never closed
            None => Arc::clone(budget)
                .try_acquire_many_owned(0)
                .map_err(|_| full.clone())?,
        };
        let (want, have) = (permits as usize, held.num_permits());
        if want <= have {
            drop(held.split(have - want));
            return Ok(held);
        }
        // tried again and again rather than queued for: a queued wait would be handed each
        // permit freed, and the answers that fit meanwhile would be refused
        let until = Instant::now() + wait;
        loop {
            if let Ok(more) = Arc::clone(budget).try_acquire_many_owned((want - have) as u32) {
                held.merge(more);
                return Ok(held);
            }
            let now = Instant::now();
            if now >= until {
                return Err(full);
            }
            tokio::time::sleep(ANSWER_ROOM_RETRY.min(until - now)).await;
        }
    }

    /// A REST answer of `computed`'s `include`d parts, with its charges: each part is charged
    /// its bytes once, shared by the answers sending it now (as they share the bytes), as
    /// [`AppState::charge_answer`]. The bytes stay in memory while any answer holds them, in
    /// the cache or not, so a part of a result evicted from the cache is charged here all the
    /// same; the parts an answer leaves out are not.
    pub fn answer_json(
        &self,
        computed: &Computed,
        include: &Include,
    ) -> Result<(Vec<bytes::Bytes>, Vec<AnswerCharge>), ServiceError> {
        computed.json_answer(include, &|bytes| self.charge_answer(bytes))
    }

    /// A REST answer of `computed`'s line as TUM CSV, charged as [`AppState::answer_json`]'s
    /// parts; `None` when it cannot be written.
    pub fn answer_csv(
        &self,
        computed: &Computed,
    ) -> Result<Option<(Vec<bytes::Bytes>, AnswerCharge)>, ServiceError> {
        computed.csv_answer(&|bytes| self.charge_answer(bytes))
    }

    /// Sweeps running now (at most `--max-sweeps`).
    pub fn sweeps_running(&self) -> usize {
        self.inner
            .config
            .max_sweeps
            .saturating_sub(self.inner.sweeps.available_permits())
    }

    /// A sweep's admission, or [`ServiceError::TooManySweeps`] when `--max-sweeps` run
    /// already: taken before a sweep's variants are made, so that the memory they hold is
    /// bounded by the cap.
    pub fn admit_sweep(&self) -> Result<SweepPermit, ServiceError> {
        Arc::clone(&self.inner.sweeps)
            .try_acquire_owned()
            .map(|held| SweepPermit { _held: held })
            .map_err(|_| ServiceError::TooManySweeps {
                limit: self.inner.config.max_sweeps,
                retry_after_s: RETRY_AFTER_S,
            })
    }

    /// Decode and check a request of `bytes` with `work`: inline when it is small, else on
    /// tokio's blocking threads, so that the two async threads keep answering (`/healthz`
    /// above all) while large bodies are decoded: eight 8 MiB bodies decoded on them held
    /// `/healthz` for up to 1.5 s, past a liveness probe's default timeout. The bodies being
    /// received are bounded by `--max-buffered-mb`, so are these decodes.
    pub async fn decode<T, F>(&self, bytes: usize, work: F) -> Result<T, ServiceError>
    where
        T: Send + 'static,
        F: FnOnce() -> Result<T, ServiceError> + Send + 'static,
    {
        if bytes < DECODE_INLINE_BYTES {
            return work();
        }
        tokio::task::spawn_blocking(work).await.unwrap_or_else(|_| {
            tracing::error!("decoding a request panicked; answering with an internal error");
            Err(ServiceError::Internal)
        })
    }

    /// Whether `e`, the outcome of a computation `request` joined in flight, is another
    /// request's to keep: a deadline error while `request`'s own time lasts (its first job
    /// not started, or started less than a job timeout ago). The deadline is one per request
    /// ([`RequestJobs`]), so a computation led late in another request's time could
    /// otherwise hand a fresh request that request's timeout; the call computes again
    /// ([`Cache::get_or_compute_unless`]).
    fn not_this_requests(&self, e: &ServiceError, request: &RequestJobs) -> bool {
        matches!(e, ServiceError::Core(Error::DeadlineExceeded { .. }))
            && !request.passed(self.inner.job_timeout)
    }

    /// Run `job` on the worker pool with the job deadline (`--job-timeout-ms` from when it
    /// starts), as every computation runs: refused at once with [`ServiceError::Overloaded`]
    /// when the queue is full, and a panic becomes [`ServiceError::Internal`] (logged here,
    /// never shown to the client).
    pub async fn run_job<T, F>(&self, job: F) -> Result<T, ServiceError>
    where
        T: Send + 'static,
        F: FnOnce(Instant) -> T + Send + 'static,
    {
        self.run_job_for(&RequestJobs::default(), job).await
    }

    /// [`AppState::run_job`] as one of `request`'s jobs: its deadline is the request's
    /// (`--job-timeout-ms` from when the request's first job started), not one of its own.
    pub(crate) async fn run_job_for<T, F>(
        &self,
        request: &RequestJobs,
        job: F,
    ) -> Result<T, ServiceError>
    where
        T: Send + 'static,
        F: FnOnce(Instant) -> T + Send + 'static,
    {
        let pool = &self.inner.pool;
        let timeout = self.inner.job_timeout;
        let jobs = request.clone();
        let job = move || {
            let t0 = Instant::now();
            let result = job(jobs.started(t0) + timeout);
            metrics::histogram!("raceline_solver_duration_seconds")
                .record(t0.elapsed().as_secs_f64());
            result
        };
        // a later job of the request passes a full queue; its first is admitted or refused,
        // unless it runs in capacity reserved for it
        let admitted = if request.0.admitted.load(Ordering::SeqCst) {
            pool.submit_next(job)
        } else if request.0.reserved {
            pool.submit_reserved(job)
        } else {
            pool.submit(job)
        };
        let handle = admitted.map_err(|e| match e {
            SubmitError::Full => {
                metrics::counter!("raceline_jobs_rejected_total").increment(1);
                ServiceError::Overloaded {
                    workers: pool.workers(),
                    queue: pool.capacity(),
                    retry_after_s: RETRY_AFTER_S,
                }
            }
            SubmitError::ShutDown => ServiceError::ShuttingDown,
        })?;
        request.0.admitted.store(true, Ordering::SeqCst);
        handle.await.map_err(|JobPanicked| {
            tracing::error!("a job panicked; answering with an internal error");
            ServiceError::Internal
        })
    }

    /// A core computation as one of `request`'s jobs ([`AppState::run_job_for`]), its error
    /// the request's ([`RequestJobs::restated`]).
    async fn run_core_job<T, F>(&self, request: &RequestJobs, job: F) -> Result<T, ServiceError>
    where
        T: Send + 'static,
        F: FnOnce(Instant) -> Result<T> + Send + 'static,
    {
        self.run_job_for(request, job)
            .await?
            .map_err(|e| ServiceError::Core(request.restated(e, self.inner.job_timeout)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A large request is decoded off the async threads, a small one on the thread that
    /// read it; a panic while decoding is an internal error, not a crash of the handler.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_large_request_is_decoded_off_the_async_threads() {
        let state = AppState::new(&ServeConfig::default());
        let here = std::thread::current().id();
        let on_this_thread = move || Ok::<_, ServiceError>(std::thread::current().id() == here);
        assert!(state
            .decode(DECODE_INLINE_BYTES - 1, on_this_thread)
            .await
            .unwrap());
        assert!(!state
            .decode(DECODE_INLINE_BYTES, on_this_thread)
            .await
            .unwrap());
        let panics = || -> Result<(), ServiceError> { panic!("a decoder's bug") };
        assert_eq!(
            state.decode(DECODE_INLINE_BYTES, panics).await,
            Err(ServiceError::Internal)
        );
    }

    /// A request's bytes answer it only while its track is still held (its `track_hash`
    /// must name a track here) and its result still cached; otherwise it goes the whole way.
    #[tokio::test]
    async fn an_answer_by_bytes_needs_its_track_and_its_result_still_held() {
        let state = AppState::new(&ServeConfig::default());
        let track = crate::demo::demo_track();
        let options = Options::new(crate::options::OptionsParams {
            step_m: Some(5.0),
            control_points: Some(40),
            ..Default::default()
        })
        .unwrap();
        let (computed, _) = state
            .optimize(track.clone(), Vehicle::default(), options, Detail::ALL)
            .await
            .unwrap();
        let request = cache::request_key("optimize", &[], b"the request's bytes");
        state
            .remember_answer(request, &computed, &Include::all())
            .await;
        assert!(state.answered(&request).is_some());

        state.inner.tracks.evict(&cache::track_hash(&track));
        assert!(state.answered(&request).is_none(), "its track is gone");
        state.remember(cache::track_hash(&track), &track).await;
        assert!(state.answered(&request).is_some());

        state.cache().evict(&computed.key());
        assert_eq!(state.cache().usage(), (0, 0), "evicted with its bytes");
        assert!(state.answered(&request).is_none(), "its result is gone");
        assert_eq!(state.answered_by_bytes(), 2);
    }

    /// `state`'s one worker held by a job until the sender sends (or is dropped); the job's
    /// task, once it runs.
    async fn hold_the_worker(
        state: &AppState,
    ) -> (
        std::sync::mpsc::Sender<()>,
        tokio::task::JoinHandle<Result<Result<(), std::sync::mpsc::RecvError>, ServiceError>>,
    ) {
        let (release, held) = std::sync::mpsc::channel::<()>();
        let busy = {
            let state = state.clone();
            tokio::spawn(async move { state.run_job(move |_| held.recv()).await })
        };
        while state.inner.pool.running() == 0 {
            tokio::task::yield_now().await;
        }
        (release, busy)
    }

    /// A service with one worker (the deadline tests' jobs run one after another) and the
    /// default job timeout.
    fn one_worker() -> AppState {
        AppState::new(&ServeConfig {
            workers: 1,
            ..ServeConfig::default()
        })
    }

    /// A request's jobs share the deadline its first job set (`--job-timeout-ms` from that
    /// start), where a job alone has one of its own: a lap-time request's starts, choice and
    /// speed stage once each had a fresh one, so the request could compute for several job
    /// timeouts. A deadline error is the request's: from its first job, against the timeout.
    #[tokio::test]
    async fn a_requests_jobs_share_the_deadline_its_first_job_set() {
        let state = one_worker();
        let request = RequestJobs::default();
        let first = state.run_job_for(&request, |d| d).await.unwrap();
        std::thread::sleep(Duration::from_millis(2));
        let second = state.run_job_for(&request, |d| d).await.unwrap();
        assert_eq!(first, second);
        let alone = state.run_job(|d| d).await.unwrap();
        assert!(alone > first);
        // a stage that noticed the deadline late says what was left to it; the answer says
        // the request's time against the whole timeout
        let timeout = state.inner.job_timeout;
        let late = Error::DeadlineExceeded {
            elapsed_ms: 0.5,
            limit_ms: 0.25,
        };
        let Error::DeadlineExceeded {
            elapsed_ms,
            limit_ms,
        } = request.restated(late, timeout)
        else {
            panic!("a deadline error stays one")
        };
        assert_eq!(limit_ms, timeout.as_secs_f64() * 1e3);
        assert!(elapsed_ms >= 2.0, "{elapsed_ms}");
        let other = Error::invalid("options", "x");
        assert_eq!(request.restated(other.clone(), timeout), other);
    }

    /// A request's later job passes a full queue once one of its jobs was admitted, where
    /// a new request's first job is refused: an overload sheds a request before its work
    /// starts, not half-way (a lap-time burst once threw away the line runs of every request
    /// it refused).
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_requests_later_job_passes_a_full_queue_where_a_new_request_is_refused() {
        let state = AppState::new(&ServeConfig {
            workers: 1,
            queue: 0,
            ..ServeConfig::default()
        });
        let request = RequestJobs::default();
        state.run_job_for(&request, |_| ()).await.unwrap();
        // the one worker busy until told: the pool is full
        let (release, busy) = hold_the_worker(&state).await;
        let refused = state.run_job(|_| ()).await;
        assert!(
            matches!(refused, Err(ServiceError::Overloaded { .. })),
            "{refused:?}"
        );
        let later = {
            let state = state.clone();
            tokio::spawn(async move { state.run_job_for(&request, |_| 7).await })
        };
        // queued behind the held worker, or (refused) already done: bounded either way
        let queued = tokio::time::timeout(Duration::from_secs(60), async {
            while state.inner.pool.queued() == 0 && !later.is_finished() {
                tokio::task::yield_now().await;
            }
        });
        queued
            .await
            .expect("the later job neither queued nor answered");
        release.send(()).unwrap();
        busy.await.unwrap().unwrap().unwrap();
        assert_eq!(later.await.unwrap(), Ok(7));
    }

    /// An optimization runs within the deadline its caller holds, and a later job of the same
    /// request (a map picture drawn from the result) ends by it too.
    #[tokio::test]
    async fn a_job_after_an_optimization_of_the_request_shares_its_deadline() {
        let state = one_worker();
        let request = RequestJobs::default();
        state
            .optimize_for(
                &request,
                crate::demo::demo_track(),
                Vehicle::default(),
                Options::default(),
                Detail::ALL,
            )
            .await
            .unwrap();
        let started = request
            .0
            .started
            .get()
            .copied()
            .expect("the optimization's jobs started it");
        let picture = state.run_job_for(&request, |d| d).await.unwrap();
        assert_eq!(picture, started + state.inner.job_timeout);
    }

    /// A line stage joined in flight that ran out of the other request's time is computed
    /// again for this request, within its own: a request whose first job started long ago
    /// leads the computation (queued behind a busy worker), a fresh one joins it, and only
    /// the first gets the deadline error.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_line_joined_in_flight_past_the_other_requests_deadline_is_computed_again() {
        let state = one_worker();
        let problem = Arc::new(Problem {
            track: crate::demo::demo_track(),
            vehicle: Vehicle::default(),
            options: Options::default(),
        });
        let hashed = HashedTrack::known(&problem.track, None);
        let (key, track) = (
            cache::line_key(&hashed, &problem.vehicle, &problem.options),
            hashed.hash(),
        );
        // the one worker busy until told
        let (release, busy) = hold_the_worker(&state).await;
        // a request whose time ran out before its line's job starts
        let old = RequestJobs::default();
        let long_ago = Instant::now()
            .checked_sub(2 * state.inner.job_timeout)
            .unwrap_or_else(Instant::now);
        old.started(long_ago);
        let leader = {
            let (state, problem) = (state.clone(), Arc::clone(&problem));
            tokio::spawn(async move { state.line(key, track, problem, false, &old).await })
        };
        while state.inner.pool.queued() == 0 {
            tokio::task::yield_now().await;
        }
        let joiner = {
            let (state, problem) = (state.clone(), Arc::clone(&problem));
            tokio::spawn(async move {
                let fresh = RequestJobs::default();
                state.line(key, track, problem, false, &fresh).await
            })
        };
        // time for the joiner to find the computation in flight
        tokio::time::sleep(Duration::from_millis(100)).await;
        release.send(()).unwrap();
        busy.await.unwrap().unwrap().unwrap();
        let led = leader.await.unwrap();
        assert!(
            matches!(led, Err(ServiceError::Core(Error::DeadlineExceeded { .. }))),
            "{led:?}"
        );
        let joined = joiner.await.unwrap();
        assert!(joined.is_ok(), "{joined:?}");
    }

    /// The room a sweep's chunk took before it computed is made its answers' weight once they
    /// are made: what it took beyond them goes back to the budget.
    #[tokio::test]
    async fn the_room_a_sweep_chunk_took_is_made_its_answers_weight() {
        let state = AppState::new(&ServeConfig {
            max_answer_mb: 1,
            ..ServeConfig::default()
        });
        let free = || state.inner.answer_budget.available_permits();
        let reserved = state.answer_room(None, 300_000, Duration::ZERO).await;
        let reserved = reserved.unwrap();
        assert_eq!(free(), (1 << 20) - 300_000);
        let charge = state
            .answer_room(Some(reserved), 100_000, Duration::ZERO)
            .await;
        assert_eq!(charge.unwrap().num_permits(), 100_000);
        assert_eq!(free(), 1 << 20, "the charge dropped, all of it back");
    }

    /// A wait for room ends with `answer_budget_full` when none is freed within it, and takes
    /// the room once it is freed.
    #[tokio::test]
    async fn a_wait_for_room_in_the_answer_budget_ends_full_or_takes_the_room_freed() {
        let state = AppState::new(&ServeConfig {
            max_answer_mb: 1,
            ..ServeConfig::default()
        });
        let held = state.charge_answer(900_000).unwrap();
        let wait = Duration::from_millis(100);
        let refused = state.answer_room(None, 200_000, wait).await.unwrap_err();
        assert!(
            matches!(refused, ServiceError::AnswerBudgetFull { .. }),
            "{refused}"
        );
        let waiting = {
            let state = state.clone();
            tokio::spawn(async move {
                state
                    .answer_room(None, 200_000, Duration::from_secs(60))
                    .await
            })
        };
        tokio::time::sleep(wait).await;
        drop(held);
        let taken = tokio::time::timeout(Duration::from_secs(60), waiting).await;
        assert_eq!(taken.unwrap().unwrap().unwrap().num_permits(), 200_000);
    }

    #[test]
    fn include_checks_names_and_splits_commas() {
        let inc = Include::parse(["metrics,solver", "metrics"], OPTIMIZE_PARTS).unwrap();
        assert!(inc.wants("metrics") && inc.wants("solver") && !inc.wants("path"));
        assert_eq!(
            Include::parse(Vec::<String>::new(), OPTIMIZE_PARTS).unwrap(),
            Include::all()
        );
        let err = Include::parse(["lap"], OPTIMIZE_PARTS).unwrap_err();
        assert_eq!(err.field(), Some("options.include"));
        assert!(err.to_string().contains("\"lap\""), "{err}");
    }
}
