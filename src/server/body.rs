//! Request bodies under the limits both wires share, enforced as the bytes arrive:
//!
//! - the body deadline (`--body-timeout-s`, counted from the request head, not per read, so a
//!   body trickled a byte at a time cannot hold a connection either): past it,
//!   [`ServiceError::BodyTimeout`] (408 / `DEADLINE_EXCEEDED`);
//! - the buffered-bytes budget (`--max-buffered-mb` over all requests at once, one semaphore
//!   permit per byte, taken with `try_acquire` as each chunk arrives and given back when the
//!   request is done): exhausted, [`ServiceError::BufferFull`] (503 + `Retry-After` /
//!   `RESOURCE_EXHAUSTED`), so a few hundred unfinished uploads cannot exhaust memory. A REST
//!   chunk is charged its bytes; a gRPC call is charged its own state
//!   ([`ServeConfig::GRPC_CALL_STATE_BYTES`]) before its route runs, and each message the
//!   length its prefix declares as soon as the prefix is in (`Charging`), which is what
//!   tonic's decoder reserves for it;
//! - the drain: a body still arriving when it starts is [`ServiceError::ShuttingDown`] at
//!   once (its request could not start a job any more).
//!
//! `BodyLimits::wrap` (`wrap_grpc` for a gRPC call) puts an incoming body under them; REST's `read_body` and gRPC's
//! decoder see a refusal as an error of the body (`BodyError`).
//!
//! gRPC answers go the other way under one more: the answer budget (`--max-answer-mb`). Each
//! `Raceline` answer is charged its encoded size and its call's state
//! ([`AppState::charge_answer`]; any other answer with a body, its call's state) and its body
//! holds the charge until the connection has taken the whole answer, a chunk at a time as the
//! client reads (`GrpcBodyLimitsLayer`), and every gRPC answer the connection takes nothing of
//! for `--idle-timeout-s` is dropped with its charge (`Watched`).

use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::task::{ready, Context, Poll};
use std::time::Duration;

use bytes::Bytes;
use http_body::{Body, Frame, SizeHint};
use http_body_util::BodyExt as _;
use tokio::sync::Semaphore;
use tokio::time::{Instant, Sleep};

use super::errors::{ServiceError, RETRY_AFTER_S};
use super::service::{AnswerCharge, AppState};
use super::shutdown::{Drain, Signal};
use super::ServeConfig;

type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// Why a body could not be read: refused by a limit, or the transport failed (the client
/// went away, a protocol error).
#[derive(Debug, thiserror::Error)]
pub(crate) enum BodyError {
    /// Refused by the body deadline, the budget or the drain.
    #[error(transparent)]
    Refused(ServiceError),
    /// The connection failed.
    #[error(transparent)]
    Transport(BoxError),
}

/// The shared limits, built once per server from the [`AppState`].
#[derive(Debug, Clone)]
pub(crate) struct BodyLimits {
    timeout_s: u64,
    /// Bytes past this are dropped by the reader, not buffered, so they are not charged.
    max_body_bytes: usize,
    budget: Arc<Semaphore>,
    budget_bytes: usize,
    drain: Drain,
    /// How long a gRPC answer may wait for the connection to take some of it
    /// (`--idle-timeout-s`, [`Watched`]).
    answer_stall: Duration,
    /// The slowest average rate at which a connection may take a gRPC answer while the answer
    /// waits on it (`--min-answer-rate-kib-s`), bytes a second ([`Watched`]).
    answer_min_rate: f64,
    /// Where a gRPC answer without a charge of its own (health, reflection) is charged its
    /// call's state.
    state: AppState,
}

impl BodyLimits {
    /// The limits of `state`'s configuration, refusing bodies once `drain` starts.
    pub(crate) fn new(state: &AppState, drain: Drain) -> BodyLimits {
        let config = state.config();
        BodyLimits {
            timeout_s: config.body_timeout_s,
            max_body_bytes: config.max_body_bytes(),
            budget: Arc::clone(state.body_budget()),
            budget_bytes: config.max_buffered_bytes(),
            drain,
            answer_stall: config.idle_timeout(),
            answer_min_rate: config.min_answer_rate_bytes_per_s(),
            state: state.clone(),
        }
    }

    /// `body` under the limits, its deadline starting now, and the request's [`Charge`]: the
    /// budget taken by the bytes received, given back when both the body and the charge are
    /// dropped (the caller holds it until the request is done).
    pub(crate) fn wrap<B>(&self, body: B) -> (LimitedBody<B>, Arc<Charge>) {
        self.wrap_as(body, Charging::Received)
    }

    /// [`Self::wrap`] for a gRPC call's body: each message is charged the length its prefix
    /// declares once the prefix has arrived ([`Charging::Declared`]).
    pub(crate) fn wrap_grpc<B>(&self, body: B) -> (LimitedBody<B>, Arc<Charge>) {
        self.wrap_as(body, Charging::Declared(Frames::default()))
    }

    fn wrap_as<B>(&self, body: B, charging: Charging) -> (LimitedBody<B>, Arc<Charge>) {
        let charge = Arc::new(Charge {
            budget: Arc::clone(&self.budget),
            held: AtomicUsize::new(0),
        });
        let limited = LimitedBody {
            inner: body,
            deadline: Box::pin(tokio::time::sleep(std::time::Duration::from_secs(
                self.timeout_s,
            ))),
            timeout_s: self.timeout_s,
            draining: self.drain.started_signal(),
            charge: Arc::clone(&charge),
            chargeable: self.max_body_bytes,
            max_message_bytes: self.max_body_bytes,
            charging,
            budget_bytes: self.budget_bytes,
        };
        (limited, charge)
    }
}

/// The budget one request holds; released on drop.
#[derive(Debug)]
pub(crate) struct Charge {
    budget: Arc<Semaphore>,
    held: AtomicUsize,
}

impl Charge {
    /// Take `n` more bytes of the budget, or `false` if it is exhausted.
    fn take(&self, n: usize) -> bool {
        let Ok(n32) = u32::try_from(n) else {
            return false;
        };
        match self.budget.try_acquire_many(n32) {
            Ok(permit) => {
                permit.forget();
                self.held.fetch_add(n, Ordering::Relaxed);
                true
            }
            Err(_) => false,
        }
    }
}

impl Drop for Charge {
    fn drop(&mut self) {
        let held = *self.held.get_mut();
        if held > 0 {
            self.budget.add_permits(held);
        }
    }
}

/// A request body under [`BodyLimits`].
pub(crate) struct LimitedBody<B> {
    inner: B,
    deadline: Pin<Box<Sleep>>,
    timeout_s: u64,
    draining: Signal,
    charge: Arc<Charge>,
    /// What is left of the request's charge, at most the largest body.
    chargeable: usize,
    /// The largest gRPC message the decoder accepts (the largest body): a longer declared
    /// length is refused by the decoder itself (`OUT_OF_RANGE`), so it is not charged.
    max_message_bytes: usize,
    charging: Charging,
    budget_bytes: usize,
}

/// What a body's chunk is charged.
#[derive(Debug)]
enum Charging {
    /// Its bytes as they arrive (REST: `read_body` keeps what it receives, no more).
    Received,
    /// gRPC: the message lengths the chunk's 5-byte prefixes declare. tonic's decoder
    /// reserves a message's declared length as soon as its prefix has arrived, before the
    /// message does; charged only what had arrived, 4 784 calls that each declared 8 MB and
    /// sent 10 kB of it had 35.7 GB reserved under a 64 MiB budget.
    Declared(Frames),
}

/// Where a gRPC request body's framing stands: the prefix bytes of the next message seen so
/// far, or the bytes of the current message still to come.
#[derive(Debug, Default)]
struct Frames {
    prefix: [u8; 5],
    prefix_seen: usize,
    message_left: usize,
}

impl Frames {
    /// What `data`, the body's next chunk, is charged: the lengths (plus prefix) of the
    /// messages whose prefixes complete in it, but for those longer than `max_message`.
    fn charge(&mut self, mut data: &[u8], max_message: usize) -> usize {
        let mut charge = 0;
        while !data.is_empty() {
            if self.message_left > 0 {
                let n = self.message_left.min(data.len());
                self.message_left -= n;
                data = &data[n..];
                continue;
            }
            let n = (self.prefix.len() - self.prefix_seen).min(data.len());
            self.prefix[self.prefix_seen..self.prefix_seen + n].copy_from_slice(&data[..n]);
            self.prefix_seen += n;
            data = &data[n..];
            if self.prefix_seen == self.prefix.len() {
                let [_, a, b, c, d] = self.prefix;
                let length = u32::from_be_bytes([a, b, c, d]) as usize;
                self.prefix_seen = 0;
                self.message_left = length;
                if length <= max_message {
                    charge += self.prefix.len() + length;
                }
            }
        }
        charge
    }
}

/// The refusal of a request for which `--max-buffered-mb` (`budget_bytes`) has no room: its
/// bytes or, on gRPC, its call's state (room comes back as requests end: [`RETRY_AFTER_S`]).
fn buffer_full(budget_bytes: usize) -> ServiceError {
    ServiceError::BufferFull {
        budget_bytes,
        retry_after_s: RETRY_AFTER_S,
    }
}

impl<B> LimitedBody<B> {
    /// The bytes of the budget `data` takes ([`Charging`]), before the request's cap.
    fn wanted(&mut self, data: &[u8]) -> usize {
        match &mut self.charging {
            Charging::Received => data.len(),
            Charging::Declared(frames) => frames.charge(data, self.max_message_bytes),
        }
    }

    fn refuse(error: ServiceError) -> Poll<Option<Result<Frame<Bytes>, BodyError>>> {
        Poll::Ready(Some(Err(BodyError::Refused(error))))
    }
}

impl<B> Body for LimitedBody<B>
where
    B: Body<Data = Bytes> + Unpin,
    B::Error: Into<BoxError>,
{
    type Data = Bytes;
    type Error = BodyError;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, BodyError>>> {
        let this = &mut *self;
        if this.draining.poll_fired(cx) {
            return Self::refuse(ServiceError::ShuttingDown);
        }
        // Checked before every read, so a steady trickle cannot outlast it either.
        if this.deadline.as_mut().poll(cx).is_ready() {
            return Self::refuse(ServiceError::BodyTimeout {
                timeout_s: this.timeout_s,
            });
        }
        let frame = match ready!(Pin::new(&mut this.inner).poll_frame(cx)) {
            None => return Poll::Ready(None),
            Some(Err(e)) => return Poll::Ready(Some(Err(BodyError::Transport(e.into())))),
            Some(Ok(frame)) => frame,
        };
        if let Some(data) = frame.data_ref() {
            let n = this.wanted(data).min(this.chargeable);
            if n > 0 {
                if !this.charge.take(n) {
                    return Self::refuse(buffer_full(this.budget_bytes));
                }
                this.chargeable -= n;
            }
        }
        Poll::Ready(Some(Ok(frame)))
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

impl BodyError {
    /// The gRPC status a failed read ends the call with: the limit's own status, or what
    /// tonic makes of a transport error.
    fn into_status(self) -> tonic::Status {
        match self {
            BodyError::Refused(e) => super::grpc::status_of(&e),
            BodyError::Transport(e) => tonic::Status::from_error(e),
        }
    }
}

/// [`BodyLimits`] for gRPC: a tower layer over tonic's routes that puts each call's request
/// body under the limits and holds its [`Charge`] until the call has its response.
#[derive(Debug, Clone)]
pub(crate) struct GrpcBodyLimitsLayer(pub(crate) BodyLimits);

impl<S> tower::Layer<S> for GrpcBodyLimitsLayer {
    type Service = GrpcBodyLimits<S>;

    fn layer(&self, inner: S) -> GrpcBodyLimits<S> {
        GrpcBodyLimits {
            inner,
            limits: self.0.clone(),
        }
    }
}

/// The counter of the calls [`GrpcBodyLimits`] refuses before their routes run or answer:
/// no room for a call's state in `--max-buffered-mb` (`budget="buffered"`), or for a health
/// or reflection answer's in `--max-answer-mb` (`budget="answers"`). Such a call has no
/// request log line.
pub(crate) const CALLS_REFUSED: &str = "raceline_grpc_calls_refused_total";

/// The service of [`GrpcBodyLimitsLayer`].
#[derive(Debug, Clone)]
pub(crate) struct GrpcBodyLimits<S> {
    inner: S,
    limits: BodyLimits,
}

type GrpcRequest = axum::http::Request<tonic::body::Body>;

/// Bytes of an answer handed to the connection at a time ([`Watched`]): HTTP/2's default
/// frame size.
const ANSWER_CHUNK: usize = 16 * 1024;

/// A gRPC answer's body under the stall rule and, for a `Raceline` answer, holding its
/// [`AnswerCharge`] until the connection has taken all of it.
///
/// - tonic encodes a message into one buffer and yields it whole, and the connection queues
///   a frame whole whatever the client's flow-control window: the answer would leave its body
///   (and its charge) at once while its bytes wait in the queue. So the body hands over copies
///   of [`ANSWER_CHUNK`] bytes, each only when the connection has room (the connection polls
///   a body only then): the encoding stays here, charged, until the client has read all but
///   the last chunk.
/// - A client that answers the server's pings but reads nothing keeps its connection alive
///   (`GrpcIo` counts the pings' answers as reads) and would hold its answers, and their
///   charges, for as long as it stays. So an answer that has something for the connection
///   and of which the connection takes nothing for `--idle-timeout-s` is dropped by its
///   watchdog (a task of its own: a connection with no room does not poll the body): its
///   bytes and its charge go, and the stream is reset when next polled. An answer waiting
///   for its own next frame (a sweep's next line, a health watch's next change) is not
///   stalled.
struct Watched {
    watch: Arc<std::sync::Mutex<Watch>>,
    /// Dropped with the body: ends its watchdog.
    _watchdog: tokio::sync::oneshot::Sender<()>,
}

/// What a [`Watched`] body shares with its watchdog.
struct Watch {
    /// The answer, or `None` once the watchdog has dropped it.
    answer: Option<Answer>,
    /// Why the watchdog dropped it.
    dropped: Option<Dropped>,
    /// How the connection is taking the answer. A spell of waiting runs while the answer has
    /// something for the connection that it has not taken; none runs while the answer waits
    /// for its own next frame.
    taking: Taking,
    /// The connection's task as of its last poll, woken when the answer is dropped.
    waker: Option<std::task::Waker>,
}

/// How a client is taking an answer, for the minimum answer rate (`--min-answer-rate-kib-s`,
/// both wires: REST's socket, gRPC's stream): the bytes taken, the time the answer waited on
/// the client over the spells of waiting that ended, and since when it waits now, if it does.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Taking {
    taken: u64,
    waited: Duration,
    waiting_since: Option<Instant>,
}

impl Taking {
    /// Waiting on the client from `now`.
    fn waiting_from(now: Instant) -> Taking {
        Taking {
            waiting_since: Some(now),
            ..Taking::default()
        }
    }

    /// The client took `n` bytes `now`: the spell of waiting, if one runs, ends.
    pub(crate) fn took(&mut self, n: usize, now: Instant) {
        if let Some(since) = self.waiting_since.take() {
            self.waited += now - since;
        }
        self.taken += n as u64;
    }

    /// The answer waits on its client from `now`, unless a spell already runs; whether one
    /// started.
    pub(crate) fn wait(&mut self, now: Instant) -> bool {
        let started = self.waiting_since.is_none();
        if started {
            self.waiting_since = Some(now);
        }
        started
    }

    /// The answer waits for its own next part: the spell ends, not counted.
    fn pause(&mut self) {
        self.waiting_since = None;
    }

    /// Since when the answer waits on its client, if it does.
    fn waiting_since(&self) -> Option<Instant> {
        self.waiting_since
    }

    /// When the waiting will have exceeded `idle` plus what `rate` (bytes a second) allows
    /// for the bytes taken (`None`: no spell runs).
    pub(crate) fn due(&self, idle: Duration, rate: f64) -> Option<Instant> {
        let for_taken =
            Duration::try_from_secs_f64(self.taken as f64 / rate).unwrap_or(Duration::MAX);
        let left = idle.saturating_add(for_taken).saturating_sub(self.waited);
        self.waiting_since?.checked_add(left)
    }
}

/// Why a watchdog dropped an answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Dropped {
    /// Nothing taken for the stall time.
    Stalled,
    /// Taken more slowly than the minimum answer rate.
    Slow,
}

impl Dropped {
    fn status(self) -> tonic::Status {
        match self {
            Dropped::Stalled => tonic::Status::deadline_exceeded(
                "the client read nothing of this answer for --idle-timeout-s; it was dropped",
            ),
            Dropped::Slow => tonic::Status::deadline_exceeded(
                "the client read this answer more slowly than --min-answer-rate-kib-s; it was dropped",
            ),
        }
    }
}

impl Watch {
    /// When the answer must go, and why, if it waits on the connection: `stall` after the
    /// last take, or once its waiting in all exceeds `stall` plus what `min_rate` allows for
    /// the bytes taken.
    fn due(&self, stall: Duration, min_rate: f64) -> Option<(Instant, Dropped)> {
        let stalled = self.taking.waiting_since()? + stall;
        Some(match self.taking.due(stall, min_rate) {
            Some(slow) if slow < stalled => (slow, Dropped::Slow),
            _ => (stalled, Dropped::Stalled),
        })
    }
}

struct Answer {
    body: tonic::body::Body,
    /// What the connection has not taken yet of the last data frame.
    pending: Bytes,
    _charge: Option<AnswerCharge>,
}

impl Watched {
    /// `body` (with `charge`, if any) under a watchdog that drops it once the connection
    /// has taken nothing of it for `stall`, or has taken it more slowly than `min_rate`
    /// (bytes a second; [`Watch::due`]).
    fn new(
        body: tonic::body::Body,
        charge: Option<AnswerCharge>,
        stall: Duration,
        min_rate: f64,
    ) -> Watched {
        let watch = Arc::new(std::sync::Mutex::new(Watch {
            answer: Some(Answer {
                body,
                pending: Bytes::new(),
                _charge: charge,
            }),
            dropped: None,
            taking: Taking::waiting_from(Instant::now()),
            waker: None,
        }));
        let (stop, mut stopped) = tokio::sync::oneshot::channel::<()>();
        let watched = Arc::clone(&watch);
        tokio::spawn(async move {
            let mut due = Instant::now() + stall;
            loop {
                tokio::select! {
                    _ = &mut stopped => return,
                    () = tokio::time::sleep_until(due) => {}
                }
                let mut watch = lock(&watched);
                let now = Instant::now();
                match watch.due(stall, min_rate) {
                    Some((at, why)) if at <= now => {
                        watch.answer = None;
                        watch.dropped = Some(why);
                        if let Some(waker) = watch.waker.take() {
                            waker.wake();
                        }
                        match why {
                            Dropped::Stalled => {
                                metrics::counter!("raceline_grpc_answers_stalled_total")
                                    .increment(1)
                            }
                            Dropped::Slow => {
                                metrics::counter!("raceline_grpc_answers_slow_total").increment(1)
                            }
                        }
                        return;
                    }
                    Some((at, _)) => due = at,
                    None => due = now + stall,
                }
            }
        });
        Watched {
            watch,
            _watchdog: stop,
        }
    }
}

fn lock(watch: &std::sync::Mutex<Watch>) -> std::sync::MutexGuard<'_, Watch> {
    // the state stays whole whatever panicked while it was held: take it as it is
    watch
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl Body for Watched {
    type Data = Bytes;
    type Error = tonic::Status;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, tonic::Status>>> {
        let mut watch = lock(&self.watch);
        let watch = &mut *watch;
        let Watch { answer, waker, .. } = watch;
        if !waker.as_ref().is_some_and(|w| w.will_wake(cx.waker())) {
            *waker = Some(cx.waker().clone());
        }
        let Some(answer) = answer else {
            let why = watch.dropped.unwrap_or(Dropped::Stalled);
            return Poll::Ready(Some(Err(why.status())));
        };
        loop {
            if !answer.pending.is_empty() {
                let n = answer.pending.len().min(ANSWER_CHUNK);
                let chunk = Bytes::copy_from_slice(&answer.pending[..n]);
                // an empty slice is `Bytes::new()`: the encoding is freed with its last chunk
                answer.pending = answer.pending.slice(n..);
                let now = Instant::now();
                // taking this chunk ends a spell of waiting on the connection, and the rest
                // of the frame starts the next
                watch.taking.took(n, now);
                watch.taking.wait(now);
                return Poll::Ready(Some(Ok(Frame::data(chunk))));
            }
            let Poll::Ready(frame) = Pin::new(&mut answer.body).poll_frame(cx) else {
                watch.taking.pause();
                return Poll::Pending;
            };
            // a new frame to offer: waiting starts afresh
            watch.taking.pause();
            watch.taking.wait(Instant::now());
            match frame {
                Some(Ok(frame)) => match frame.into_data() {
                    Ok(data) => answer.pending = data,
                    Err(frame) => return Poll::Ready(Some(Ok(frame))),
                },
                other => return Poll::Ready(other),
            }
        }
    }

    fn is_end_stream(&self) -> bool {
        lock(&self.watch)
            .answer
            .as_ref()
            .is_some_and(|a| a.pending.is_empty() && a.body.is_end_stream())
    }

    fn size_hint(&self) -> SizeHint {
        let watch = lock(&self.watch);
        let Some(answer) = &watch.answer else {
            return SizeHint::default();
        };
        let hint = answer.body.size_hint();
        let pending = answer.pending.len() as u64;
        let mut out = SizeHint::new();
        out.set_lower(hint.lower() + pending);
        if let Some(upper) = hint.upper() {
            out.set_upper(upper + pending);
        }
        out
    }
}

impl<S> tower::Service<GrpcRequest> for GrpcBodyLimits<S>
where
    S: tower::Service<GrpcRequest, Response = axum::http::Response<tonic::body::Body>>,
    S::Future: Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<S::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: GrpcRequest) -> Self::Future {
        let (parts, body) = request.into_parts();
        let (limited, charge) = self.limits.wrap_grpc(body);
        // the call's own state comes first: without room for it the call is refused before
        // its route runs, so a flood of stalled calls holds no more than the budget
        if !charge.take(ServeConfig::GRPC_CALL_STATE_BYTES) {
            metrics::counter!(CALLS_REFUSED, "budget" => "buffered").increment(1);
            let refused = buffer_full(self.limits.budget_bytes);
            let response = super::grpc::status_of(&refused).into_http();
            return Box::pin(async move { Ok(response) });
        }
        let body = tonic::body::Body::new(limited.map_err(BodyError::into_status));
        let (stall, min_rate) = (self.limits.answer_stall, self.limits.answer_min_rate);
        let state = self.limits.state.clone();
        let response = self
            .inner
            .call(axum::http::Request::from_parts(parts, body));
        Box::pin(async move {
            let response = response.await;
            drop(charge);
            // an answer's charge (`--max-answer-mb`) goes with its body, under the stall rule:
            // a `Raceline` answer's own (its message and its call's state), else its call's
            // state, without room for which the answer is a refusal. A refusal (its status in
            // its head, its body empty) is sent at once and needs none
            response.map(|response| {
                let (mut parts, body) = response.into_parts();
                let charge = match parts.extensions.remove::<AnswerCharge>() {
                    Some(charge) => Some(charge),
                    None if parts.headers.contains_key("grpc-status") => None,
                    None => match state.charge_answer(ServeConfig::GRPC_CALL_STATE_BYTES) {
                        Ok(charge) => Some(charge),
                        Err(full) => {
                            metrics::counter!(CALLS_REFUSED, "budget" => "answers").increment(1);
                            return super::grpc::status_of(&full).into_http();
                        }
                    },
                };
                let body = tonic::body::Body::new(Watched::new(body, charge, stall, min_rate));
                axum::http::Response::from_parts(parts, body)
            })
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::server::ServeConfig;
    use http_body_util::{BodyExt, Full, StreamBody};

    fn limits(max_buffered_mb: usize) -> (AppState, BodyLimits) {
        let state = AppState::new(&ServeConfig {
            workers: 1,
            max_body_mb: 1,
            max_buffered_mb,
            body_timeout_s: 1,
            ..ServeConfig::default()
        });
        let limits = BodyLimits::new(&state, Drain::new());
        (state, limits)
    }

    #[tokio::test]
    async fn the_budget_is_held_until_the_charge_and_the_body_are_dropped() {
        let (state, limits) = limits(1);
        let (body, charge) = limits.wrap(Full::new(Bytes::from(vec![7u8; 1000])));
        let bytes = body.collect().await.unwrap().to_bytes();
        assert_eq!(bytes.len(), 1000);
        assert_eq!(state.buffered_bytes(), 1000);
        drop(charge);
        assert_eq!(state.buffered_bytes(), 0);
    }

    #[tokio::test]
    async fn an_exhausted_budget_refuses_the_chunk_that_does_not_fit() {
        let (_state, limits) = limits(1);
        let (first, _held) = limits.wrap(Full::new(Bytes::from(vec![0u8; (1 << 20) - 10])));
        first.collect().await.unwrap();
        let (second, _charge) = limits.wrap(Full::new(Bytes::from(vec![0u8; 11])));
        match second.collect().await {
            Err(BodyError::Refused(ServiceError::BufferFull { .. })) => {}
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_grpc_prefix_is_charged_its_declared_length_however_the_chunks_split_it() {
        let mut body = Vec::new();
        for length in [3u32, 0, 70_000, 2] {
            body.push(0u8);
            body.extend_from_slice(&length.to_be_bytes());
            body.extend(std::iter::repeat_n(9u8, length as usize));
        }
        let declared = 5 + 3 + 5 + 5 + 70_000 + 5 + 2;
        for chunk in [1, 2, 4, 5, 6, 7, 1000, body.len()] {
            let mut frames = Frames::default();
            let charged: usize = body.chunks(chunk).map(|c| frames.charge(c, 1 << 20)).sum();
            assert_eq!(charged, declared, "chunks of {chunk}");
            // the whole charge comes with the prefixes, before the messages' bytes
            let mut frames = Frames::default();
            assert_eq!(frames.charge(&body[..5], 1 << 20), 8, "chunks of {chunk}");
        }
        // a message longer than the decoder takes is the decoder's to refuse, uncharged
        let mut frames = Frames::default();
        assert_eq!(frames.charge(&body, 60_000), declared - 70_005);
    }

    #[tokio::test]
    async fn a_stalled_body_is_refused_at_the_deadline() {
        let (_state, limits) = limits(1);
        let stalled = StreamBody::new(tokio_stream::pending::<Result<Frame<Bytes>, BoxError>>());
        let (body, _charge) = limits.wrap(stalled);
        match body.collect().await {
            Err(BodyError::Refused(ServiceError::BodyTimeout { timeout_s })) => {
                assert_eq!(timeout_s, 1);
            }
            other => panic!("{other:?}"),
        }
    }

    /// A gRPC answer body that yields `frames` frames of `len` bytes, `wait` apart.
    fn slow_answer(frames: usize, len: usize, wait: Duration) -> tonic::body::Body {
        let stream = tokio_stream::StreamExt::throttle(
            tokio_stream::iter(
                (0..frames)
                    .map(move |_| Ok::<_, tonic::Status>(Frame::data(Bytes::from(vec![1u8; len])))),
            ),
            wait,
        );
        tonic::body::Body::new(StreamBody::new(stream))
    }

    /// A minimum answer rate no test's answer falls below: only the stall rule applies.
    const NO_RATE: f64 = 1.0;

    #[tokio::test]
    async fn an_answer_taken_a_chunk_at_a_time_more_slowly_than_the_minimum_rate_is_dropped() {
        // each chunk taken 60 ms after the last, under a stall rule of 200 ms: the stall rule
        // alone never fires. At a minimum rate of 20 chunks a second, k chunks may wait
        // 200 + 50 k ms in all and have waited 60 k ms (more on a slow machine), so the
        // answer goes at about the 20th of its 40 chunks
        let stall = Duration::from_millis(200);
        let mut body = Watched::new(
            slow_answer(1, 40 * ANSWER_CHUNK, Duration::ZERO),
            None,
            stall,
            (ANSWER_CHUNK * 20) as f64,
        );
        let mut taken = 0;
        let refused = loop {
            match body.frame().await {
                Some(Ok(frame)) => taken += frame.into_data().unwrap().len(),
                Some(Err(status)) => break status,
                None => panic!("the whole answer was taken: {taken} bytes"),
            }
            tokio::time::sleep(Duration::from_millis(60)).await;
        };
        assert_eq!(refused.code(), tonic::Code::DeadlineExceeded);
        assert!(
            refused.message().contains("--min-answer-rate-kib-s"),
            "{refused}"
        );
        assert!(taken < 40 * ANSWER_CHUNK, "{taken}");
    }

    #[tokio::test]
    async fn an_answer_waiting_for_its_own_next_frame_is_not_stalled() {
        // a sweep whose lines come 300 ms apart, under a stall rule of 100 ms
        let stall = Duration::from_millis(100);
        let body = Watched::new(
            slow_answer(4, 10, Duration::from_millis(300)),
            None,
            stall,
            NO_RATE,
        );
        let bytes = body.collect().await.unwrap().to_bytes();
        assert_eq!(bytes.len(), 40);
    }

    #[tokio::test]
    async fn an_answer_the_connection_takes_nothing_of_is_dropped_after_the_stall() {
        let stall = Duration::from_millis(100);
        let mut body = Watched::new(
            slow_answer(1, 3 * ANSWER_CHUNK, Duration::ZERO),
            None,
            stall,
            NO_RATE,
        );
        let first = body.frame().await.unwrap().unwrap();
        assert_eq!(first.into_data().unwrap().len(), ANSWER_CHUNK);
        // the connection has no room for the next chunk for longer than the stall
        tokio::time::sleep(4 * stall).await;
        assert!(lock(&body.watch).answer.is_none(), "the answer was kept");
        let refused = body.frame().await.unwrap();
        assert_eq!(refused.unwrap_err().code(), tonic::Code::DeadlineExceeded);
    }
}
