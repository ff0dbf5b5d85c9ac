//! Connections under the limits a reverse proxy would put on them, so careless or hostile
//! clients cannot exhaust file descriptors, memory or the drain.
//!
//! - `Incoming`: each listener holds at most `--max-connections` connections. One over the
//!   cap is accepted and closed at once (REST first gets a bare 503 with `Retry-After`), so
//!   file descriptors stay bounded and the other listener keeps answering.
//! - `serve_http1`: the REST accept loop; each connection is served by hyper's HTTP/1.1
//!   under a watchdog. hyper's own header timeout restarts whenever it waits for a head, so it
//!   would also cut kept-alive connections at the header timeout; instead the watchdog knows
//!   each connection's `Phase` from its IO and its requests: a head must be complete
//!   `--header-timeout-s` after the connection opened (or after its first byte), a
//!   connection between requests or with an answer its client stops reading is closed after
//!   `--idle-timeout-s`, and a request being handled is left to the body deadline
//!   ([`super::body`]) and the job deadline.
//! - `GrpcIo`: what tonic reads gRPC connections through. tonic has no handshake timeout:
//!   a connection that has not sent the HTTP/2 preface `--grpc-handshake-timeout-s` after it
//!   opened fails its reads, and so does one from which nothing at all is read for
//!   `--idle-timeout-s` (the server's keep-alive pings make a live client's PING ACKs count;
//!   an answer such a client does not read is dropped by its own watchdog, [`super::body`]).
//!
//! On the drain both close the idle and incomplete connections at once, let those with a
//! request in flight finish, and close whatever is left when the drain expires.

use std::convert::Infallible;
use std::future::Future as _;
use std::io;
use std::net::SocketAddr;
use std::pin::{pin, Pin};
use std::sync::{Arc, Mutex, MutexGuard};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::Body;
use axum::Router;
use bytes::Bytes;
use http_body::{Frame, SizeHint};
use hyper::server::conn::http1;
use hyper_util::rt::TokioIo;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{Notify, OwnedSemaphorePermit, Semaphore};
use tokio::task::JoinSet;
use tokio::time::{Instant, Sleep};
use tokio_stream::{Stream, StreamExt};
use tonic::transport::server::{Connected, TcpConnectInfo};
use tower::ServiceExt;

use super::body::{BodyLimits, Charge, Taking};
use super::config::ServeConfig;
use super::service::AppState;
use super::shutdown::{Drain, Signal};

/// How long to wait before accepting again after an error that is not one connection's own
/// (out of file descriptors or memory): retrying at once would spin on the same error.
const ACCEPT_ERROR_BACKOFF: Duration = Duration::from_millis(100);

/// The HTTP/2 client preface, `PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n`: a gRPC connection has
/// shaken hands once this many bytes have arrived.
const H2_PREFACE_LEN: usize = 24;

/// Why the server closed a connection (the `reason` label of
/// `raceline_connections_closed_total`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum CloseReason {
    HeaderTimeout,
    IdleTimeout,
    HandshakeTimeout,
    /// Idle or incomplete when the drain started.
    Drain,
    /// Still open when the drain expired.
    DrainTimeout,
    /// REST: a request head over [`ServeConfig::MAX_HEAD_BYTES`] or hyper's 100 header
    /// fields (hyper answered 431).
    HeadTooLarge,
    /// REST: a request head that is not HTTP/1.1 (hyper answered 400).
    MalformedHead,
    /// REST: a client took its answer more slowly than `--min-answer-rate-kib-s`.
    SlowAnswer,
}

impl CloseReason {
    fn as_str(self) -> &'static str {
        match self {
            CloseReason::HeaderTimeout => "header_timeout",
            CloseReason::IdleTimeout => "idle_timeout",
            CloseReason::HandshakeTimeout => "handshake_timeout",
            CloseReason::Drain => "drain",
            CloseReason::DrainTimeout => "drain_timeout",
            CloseReason::HeadTooLarge => "head_too_large",
            CloseReason::MalformedHead => "malformed_head",
            CloseReason::SlowAnswer => "slow_answer",
        }
    }

    /// The reason a REST connection ended with `error`, where it is the client's request head
    /// that hyper refused: such a request never reaches the router, so it has no request id
    /// and no request line of the log, and this is where it is counted and logged.
    fn of_refused_head(error: &hyper::Error) -> Option<CloseReason> {
        if error.is_parse_too_large() {
            Some(CloseReason::HeadTooLarge)
        } else if error.is_parse() {
            Some(CloseReason::MalformedHead)
        } else {
            None
        }
    }

    /// The info line of a REST connection cut for `self`, a client's doing, with its `peer`
    /// (an operator's only handle on it: such a connection may have no request id).
    fn log_cut(self, peer: SocketAddr, message: &str, error: Option<&hyper::Error>) {
        let error = error.map(|e| e.to_string());
        tracing::info!(
            api = "rest",
            reason = self.as_str(),
            %peer,
            error = error.as_deref().unwrap_or("-"),
            "{message}"
        );
    }

    fn record(self, api: &'static str, count: usize) {
        metrics::counter!("raceline_connections_closed_total", "api" => api, "reason" => self.as_str())
            .increment(count as u64);
        tracing::debug!(api, reason = self.as_str(), count, "connection closed");
    }
}

// ---- accepting under the cap --------------------------------------------------------------

/// A listener that holds at most a fixed number of connections at once.
pub(crate) struct Incoming {
    listener: TcpListener,
    slots: Arc<Semaphore>,
    api: &'static str,
    /// Written (without blocking) to a connection over the cap before it is closed.
    refusal: Option<Bytes>,
    backoff: Option<Pin<Box<Sleep>>>,
}

/// An accepted connection and its place under the cap, given back when dropped.
pub(crate) struct Accepted {
    tcp: TcpStream,
    /// The client's address, as the accept gave it (the log lines of a cut connection).
    peer: SocketAddr,
    slot: Slot,
}

struct Slot {
    _permit: OwnedSemaphorePermit,
    api: &'static str,
}

impl Drop for Slot {
    fn drop(&mut self) {
        metrics::gauge!("raceline_connections_open", "api" => self.api).decrement(1.0);
    }
}

impl Incoming {
    /// `listener` capped at `max_connections`; `api` labels the metrics.
    pub(crate) fn new(
        listener: TcpListener,
        max_connections: usize,
        api: &'static str,
        refusal: Option<Bytes>,
    ) -> Incoming {
        Incoming {
            listener,
            slots: Arc::new(Semaphore::new(max_connections.min(Semaphore::MAX_PERMITS))),
            api,
            refusal,
            backoff: None,
        }
    }

    /// The next connection under the cap; those over it are closed here.
    pub(crate) async fn accept(&mut self) -> Accepted {
        std::future::poll_fn(|cx| self.poll_accept(cx)).await
    }

    fn poll_accept(&mut self, cx: &mut Context<'_>) -> Poll<Accepted> {
        loop {
            if let Some(backoff) = &mut self.backoff {
                if backoff.as_mut().poll(cx).is_pending() {
                    return Poll::Pending;
                }
                self.backoff = None;
            }
            // tokio's cooperative budget makes this return Pending now and then, so a flood
            // of refused connections cannot starve the other tasks of this worker.
            let (tcp, peer) = match self.listener.poll_accept(cx) {
                Poll::Pending => return Poll::Pending,
                Poll::Ready(Ok(accepted)) => accepted,
                Poll::Ready(Err(e)) if is_connection_error(&e) => continue,
                Poll::Ready(Err(e)) => {
                    tracing::warn!(api = self.api, error = %e, "accept failed; retrying shortly");
                    self.backoff = Some(Box::pin(tokio::time::sleep(ACCEPT_ERROR_BACKOFF)));
                    continue;
                }
            };
            let _ = tcp.set_nodelay(true);
            match Arc::clone(&self.slots).try_acquire_owned() {
                Ok(permit) => {
                    metrics::gauge!("raceline_connections_open", "api" => self.api).increment(1.0);
                    let slot = Slot {
                        _permit: permit,
                        api: self.api,
                    };
                    return Poll::Ready(Accepted { tcp, peer, slot });
                }
                Err(_) => {
                    if let Some(refusal) = &self.refusal {
                        // A fresh socket's send buffer is empty: this does not block.
                        let _ = tcp.try_write(refusal);
                    }
                    metrics::counter!("raceline_connections_refused_total", "api" => self.api)
                        .increment(1);
                }
            }
        }
    }
}

impl Stream for Incoming {
    type Item = Accepted;

    fn poll_next(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Accepted>> {
        self.get_mut().poll_accept(cx).map(Some)
    }
}

/// Errors of one connection, not of the listener: accept the next one at once.
fn is_connection_error(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionRefused
            | io::ErrorKind::ConnectionAborted
            | io::ErrorKind::ConnectionReset
    )
}

// ---- REST: HTTP/1.1 under a watchdog ------------------------------------------------------

/// The timeouts the REST watchdog applies.
#[derive(Debug, Clone, Copy)]
struct Http1Timeouts {
    header: Duration,
    idle: Duration,
    /// `--min-answer-rate-kib-s`, bytes a second.
    min_answer_rate: f64,
}

/// Serve `app` over HTTP/1.1 on `listener` under `state`'s connection limits until `drain`
/// starts; then stop accepting, let the requests in flight finish, and return when the last
/// connection has closed or the drain has expired (closing the rest).
pub(crate) async fn serve_http1(
    listener: TcpListener,
    app: Router,
    state: &AppState,
    drain: Drain,
    refusal: Bytes,
) {
    let config = state.config();
    let timeouts = Http1Timeouts {
        header: config.header_timeout(),
        idle: config.idle_timeout(),
        min_answer_rate: config.min_answer_rate_bytes_per_s(),
    };
    let body_limits = BodyLimits::new(state, drain.clone());
    let mut incoming = Incoming::new(listener, config.max_connections, "rest", Some(refusal));
    let mut connections = JoinSet::new();
    {
        let mut started = pin!(drain.signal());
        loop {
            tokio::select! {
                () = &mut started => break,
                accepted = incoming.accept() => {
                    let connection = http1_connection(
                        accepted,
                        app.clone(),
                        timeouts,
                        body_limits.clone(),
                        drain.clone(),
                    );
                    connections.spawn(connection);
                }
                Some(_) = connections.join_next(), if !connections.is_empty() => {}
            }
        }
    }
    // Stop accepting: from here the kernel refuses new connections.
    drop(incoming);
    let mut expired = pin!(drain.expired());
    loop {
        tokio::select! {
            joined = connections.join_next() => if joined.is_none() {
                return;
            },
            () = &mut expired => {
                CloseReason::DrainTimeout.record("rest", connections.len());
                connections.abort_all();
                return;
            }
        }
    }
}

/// Where a REST connection is, as its IO and its requests tell the watchdog.
#[derive(Debug, Clone, Copy)]
enum Phase {
    /// Waiting for a request head (since the connection opened, or since the first byte
    /// after an idle spell): closed `header` after `since`.
    Head { since: Instant },
    /// A request is being handled: bounded by the body and job deadlines, not here.
    Handling,
    /// The answer is being written: closed `idle` after the last byte written, or once the
    /// time the answer has waited on the client (the socket full; waiting for the answer's own
    /// next part, a sweep's next line, does not count) exceeds `idle` plus what the minimum
    /// answer rate allows for the bytes written ([`Taking`]).
    Responding { since: Instant, sending: Taking },
    /// Between requests: closed `idle` after `since`.
    Idle { since: Instant },
}

#[derive(Debug)]
struct Activity {
    phase: Mutex<Phase>,
    /// Wakes the watchdog when the phase changes.
    changed: Notify,
}

impl Activity {
    fn new() -> Activity {
        Activity {
            phase: Mutex::new(Phase::Head {
                since: Instant::now(),
            }),
            changed: Notify::new(),
        }
    }

    fn phase(&self) -> MutexGuard<'_, Phase> {
        // Nothing panics while holding it; recover anyway rather than take a connection down.
        self.phase.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn set(&self, phase: Phase) {
        *self.phase() = phase;
        self.changed.notify_one();
    }

    /// Bytes arrived: after an idle spell they start the next head.
    fn on_read(&self) {
        let mut phase = self.phase();
        if let Phase::Idle { .. } = *phase {
            *phase = Phase::Head {
                since: Instant::now(),
            };
            drop(phase);
            self.changed.notify_one();
        }
    }

    /// `n` bytes were written: the answer (or its tail) is moving.
    fn on_write(&self, n: usize) {
        let now = Instant::now();
        match &mut *self.phase() {
            Phase::Responding { since, sending } => {
                *since = now;
                sending.took(n, now);
            }
            Phase::Idle { since } => *since = now,
            Phase::Head { .. } | Phase::Handling => {}
        }
    }

    /// What a write to the socket returned.
    fn on_polled_write(&self, polled: &Poll<io::Result<usize>>) {
        match polled {
            Poll::Ready(Ok(n)) if *n > 0 => self.on_write(*n),
            Poll::Pending => self.on_full(),
            Poll::Ready(_) => {}
        }
    }

    /// A write found the socket full: the answer waits on its client.
    fn on_full(&self) {
        let mut phase = self.phase();
        if let Phase::Responding { sending, .. } = &mut *phase {
            if sending.wait(Instant::now()) {
                drop(phase);
                // the watchdog has a new deadline to keep
                self.changed.notify_one();
            }
        }
    }

    /// When the watchdog must look again (`None`: only when the phase changes), or why the
    /// connection must close now.
    fn deadline(
        &self,
        now: Instant,
        timeouts: Http1Timeouts,
        draining: bool,
    ) -> Result<Option<Instant>, CloseReason> {
        let (due, reason) = match *self.phase() {
            Phase::Head { .. } if draining => return Err(CloseReason::Drain),
            Phase::Head { since } => (since + timeouts.header, CloseReason::HeaderTimeout),
            Phase::Handling => return Ok(None),
            // Draining, hyper closes an idle connection itself once its answer is flushed.
            Phase::Responding { since, sending } => {
                let idle = (since + timeouts.idle, CloseReason::IdleTimeout);
                match sending.due(timeouts.idle, timeouts.min_answer_rate) {
                    Some(slow) if slow < idle.0 => (slow, CloseReason::SlowAnswer),
                    _ => idle,
                }
            }
            Phase::Idle { since } => (since + timeouts.idle, CloseReason::IdleTimeout),
        };
        if now >= due {
            Err(reason)
        } else {
            Ok(Some(due))
        }
    }
}

/// One request on a REST connection: `Handling`, then `Responding`, then `Idle` when the
/// answer's body is dropped (written or abandoned).
struct Exchange {
    activity: Arc<Activity>,
}

impl Exchange {
    fn start(activity: Arc<Activity>) -> Exchange {
        activity.set(Phase::Handling);
        Exchange { activity }
    }

    fn responding(&self) {
        self.activity.set(Phase::Responding {
            since: Instant::now(),
            sending: Taking::default(),
        });
    }
}

impl Drop for Exchange {
    fn drop(&mut self) {
        self.activity.set(Phase::Idle {
            since: Instant::now(),
        });
    }
}

/// An answer's body, holding its request's [`Exchange`] and budget [`Charge`] until it has
/// been written.
struct Answer {
    body: Body,
    _exchange: Exchange,
    _charge: Arc<Charge>,
}

impl http_body::Body for Answer {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, axum::Error>>> {
        Pin::new(&mut self.body).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.body.size_hint()
    }
}

/// A REST connection's socket, reporting reads and writes to its [`Activity`].
struct Tracked {
    tcp: TcpStream,
    activity: Arc<Activity>,
}

impl AsyncRead for Tracked {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        let before = buf.filled().len();
        let polled = Pin::new(&mut this.tcp).poll_read(cx, buf);
        if matches!(polled, Poll::Ready(Ok(()))) && buf.filled().len() > before {
            this.activity.on_read();
        }
        polled
    }
}

impl AsyncWrite for Tracked {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        let polled = Pin::new(&mut this.tcp).poll_write(cx, buf);
        this.activity.on_polled_write(&polled);
        polled
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        let polled = Pin::new(&mut this.tcp).poll_write_vectored(cx, bufs);
        this.activity.on_polled_write(&polled);
        polled
    }

    fn is_write_vectored(&self) -> bool {
        self.tcp.is_write_vectored()
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().tcp).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().tcp).poll_shutdown(cx)
    }
}

/// Serve one REST connection until it ends, its watchdog closes it, or the drain does.
async fn http1_connection(
    accepted: Accepted,
    app: Router,
    timeouts: Http1Timeouts,
    body_limits: BodyLimits,
    drain: Drain,
) {
    let Accepted {
        tcp,
        peer,
        slot: _slot,
    } = accepted;
    let activity = Arc::new(Activity::new());
    let io = TokioIo::new(Tracked {
        tcp,
        activity: Arc::clone(&activity),
    });
    let service = {
        let activity = Arc::clone(&activity);
        hyper::service::service_fn(move |request: hyper::Request<hyper::body::Incoming>| {
            let exchange = Exchange::start(Arc::clone(&activity));
            let (parts, body) = request.into_parts();
            let (body, charge) = body_limits.wrap(body);
            let request = hyper::Request::from_parts(parts, Body::new(body));
            let app = app.clone();
            async move {
                let response = match app.oneshot(request).await {
                    Ok(response) => response,
                    Err(never) => match never {},
                };
                exchange.responding();
                Ok::<_, Infallible>(response.map(|body| Answer {
                    body,
                    _exchange: exchange,
                    _charge: charge,
                }))
            }
        })
    };
    // The watchdog below replaces hyper's header timeout (see the module docs).
    // A head is refused past its bound, and the read buffer grows no larger while it waits
    // for one (hyper's own bound is ~400 KiB).
    let connection = http1::Builder::new()
        .header_read_timeout(None)
        .max_header_size(ServeConfig::MAX_HEAD_BYTES)
        .max_buf_size(ServeConfig::MAX_HEAD_BYTES)
        .serve_connection(io, service);
    let mut connection = pin!(connection);
    let mut drain_started = pin!(drain.signal());
    let mut draining = false;
    loop {
        let deadline = match activity.deadline(Instant::now(), timeouts, draining) {
            Ok(deadline) => deadline,
            Err(reason) => {
                reason.record("rest", 1);
                if reason == CloseReason::SlowAnswer {
                    reason.log_cut(
                        peer,
                        "answer cut: its client took it more slowly than --min-answer-rate-kib-s",
                        None,
                    );
                }
                return;
            }
        };
        let watchdog = async {
            match deadline {
                Some(deadline) => tokio::time::sleep_until(deadline).await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            result = connection.as_mut() => {
                if let Err(e) = result {
                    match CloseReason::of_refused_head(&e) {
                        Some(reason) => {
                            reason.record("rest", 1);
                            reason.log_cut(peer, "request head refused", Some(&e));
                        }
                        None => tracing::debug!(error = %e, "REST connection ended with an error"),
                    }
                }
                return;
            }
            () = watchdog => {}
            () = activity.changed.notified() => {}
            () = &mut drain_started, if !draining => {
                draining = true;
                // Idle connections close now, those with a request after its answer.
                connection.as_mut().graceful_shutdown();
            }
        }
    }
}

// ---- gRPC: the IO tonic reads through -----------------------------------------------------

/// The gRPC listener's connections, as tonic's `serve_with_incoming_shutdown` takes them.
pub(crate) fn grpc_incoming(
    listener: TcpListener,
    state: &AppState,
    drain: &Drain,
) -> impl Stream<Item = io::Result<GrpcIo>> + Send + 'static {
    let config = state.config();
    let (handshake, idle) = (config.grpc_handshake_timeout(), config.idle_timeout());
    let drain = drain.clone();
    Incoming::new(listener, config.max_connections, "grpc", None)
        .map(move |accepted| Ok(GrpcIo::new(accepted, handshake, idle, &drain)))
}

/// A gRPC connection's socket: its reads fail once the handshake or idle timeout passes, at
/// the drain's start while it has not shaken hands, and at the drain's expiry in any case;
/// hyper then closes the connection. Holds the connection's place under the cap.
pub(crate) struct GrpcIo {
    tcp: TcpStream,
    _slot: Slot,
    opened: Instant,
    last_read: Instant,
    received: usize,
    handshake_timeout: Duration,
    idle_timeout: Duration,
    /// Sleeps until [`GrpcIo::due`] (moved lazily: reads do not reset it).
    timer: Pin<Box<Sleep>>,
    drain_started: Signal,
    drain_expired: Signal,
    closed: Option<CloseReason>,
}

impl GrpcIo {
    fn new(accepted: Accepted, handshake: Duration, idle: Duration, drain: &Drain) -> GrpcIo {
        let opened = Instant::now();
        GrpcIo {
            tcp: accepted.tcp,
            _slot: accepted.slot,
            opened,
            last_read: opened,
            received: 0,
            handshake_timeout: handshake,
            idle_timeout: idle,
            timer: Box::pin(tokio::time::sleep_until(opened + handshake)),
            drain_started: drain.started_signal(),
            drain_expired: drain.expired_signal(),
            closed: None,
        }
    }

    fn shook_hands(&self) -> bool {
        self.received >= H2_PREFACE_LEN
    }

    /// When the connection times out unless more arrives.
    fn due(&self) -> Instant {
        if self.shook_hands() {
            self.last_read + self.idle_timeout
        } else {
            self.opened + self.handshake_timeout
        }
    }

    /// Close for `reason`, once (later polls see the same error).
    fn close(&mut self, reason: CloseReason) -> io::Error {
        if self.closed.is_none() {
            reason.record("grpc", 1);
            self.closed = Some(reason);
        }
        let kind = match reason {
            CloseReason::HeaderTimeout
            | CloseReason::IdleTimeout
            | CloseReason::HandshakeTimeout => io::ErrorKind::TimedOut,
            CloseReason::Drain | CloseReason::DrainTimeout => io::ErrorKind::ConnectionAborted,
            // REST's own (hyper parses no gRPC head)
            CloseReason::HeadTooLarge | CloseReason::MalformedHead | CloseReason::SlowAnswer => {
                io::ErrorKind::InvalidData
            }
        };
        io::Error::new(kind, format!("connection closed: {}", reason.as_str()))
    }

    /// The drain's verdict on this connection, registering `cx` for its next phase.
    fn check_drain(&mut self, cx: &mut Context<'_>) -> io::Result<()> {
        if let Some(reason) = self.closed {
            return Err(self.close(reason));
        }
        if self.drain_expired.poll_fired(cx) {
            return Err(self.close(CloseReason::DrainTimeout));
        }
        if self.drain_started.poll_fired(cx) && !self.shook_hands() {
            return Err(self.close(CloseReason::Drain));
        }
        Ok(())
    }

    /// Whether the timeout has passed, registering `cx` for the next due time if not.
    fn check_timer(&mut self, cx: &mut Context<'_>) -> io::Result<()> {
        while self.timer.as_mut().poll(cx).is_ready() {
            let due = self.due();
            if Instant::now() >= due {
                let reason = if self.shook_hands() {
                    CloseReason::IdleTimeout
                } else {
                    CloseReason::HandshakeTimeout
                };
                return Err(self.close(reason));
            }
            self.timer.as_mut().reset(due);
        }
        Ok(())
    }
}

impl AsyncRead for GrpcIo {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        if let Err(e) = this.check_drain(cx) {
            return Poll::Ready(Err(e));
        }
        let before = buf.filled().len();
        match Pin::new(&mut this.tcp).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                let n = buf.filled().len() - before;
                if n > 0 {
                    this.received = this.received.saturating_add(n);
                    this.last_read = Instant::now();
                }
                Poll::Ready(Ok(()))
            }
            Poll::Pending => match this.check_timer(cx) {
                Ok(()) => Poll::Pending,
                Err(e) => Poll::Ready(Err(e)),
            },
            failed => failed,
        }
    }
}

impl AsyncWrite for GrpcIo {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        if let Err(e) = this.check_drain(cx) {
            return Poll::Ready(Err(e));
        }
        Pin::new(&mut this.tcp).poll_write(cx, buf)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        if let Err(e) = this.check_drain(cx) {
            return Poll::Ready(Err(e));
        }
        Pin::new(&mut this.tcp).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.tcp.is_write_vectored()
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().tcp).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().tcp).poll_shutdown(cx)
    }
}

impl Connected for GrpcIo {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> TcpConnectInfo {
        self.tcp.connect_info()
    }
}
