//! [`ServiceError`]: the core's [`Error`] plus what can go wrong around it. Each adapter maps
//! it to its own status codes with one exhaustive `match` ([`super::rest`], [`super::grpc`]).

use crate::error::Error;

/// The wait, s, that every busy refusal suggests (its `retry_after_s`, the REST
/// `Retry-After` header): what it lacks (a worker, room in a budget, a connection or sweep
/// slot) comes back as requests in flight end, within a pipeline time or so.
pub const RETRY_AFTER_S: u64 = 1;

/// A failed request, as both adapters see it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ServiceError {
    /// The core refused the input or failed (bad input, infeasible, solver, deadline).
    #[error(transparent)]
    Core(#[from] Error),
    /// Every worker is busy and the queue is full.
    #[error("server busy: all {workers} workers are busy and the queue of {queue} is full; retry after {retry_after_s} s")]
    Overloaded {
        /// Worker count.
        workers: usize,
        /// Queue bound.
        queue: usize,
        /// Suggested wait before retrying, s.
        retry_after_s: u64,
    },
    /// The server is draining and takes no new work.
    #[error("server is shutting down; retry on another replica")]
    ShuttingDown,
    /// The request body is larger than `--max-body-mb`.
    #[error("request body larger than the limit of {limit_bytes} bytes; send a smaller track or raise --max-body-mb")]
    PayloadTooLarge {
        /// The limit, bytes.
        limit_bytes: usize,
    },
    /// The request body did not arrive within `--body-timeout-s` of its head.
    #[error("request body not received within {timeout_s} s; send it at once, or raise --body-timeout-s")]
    BodyTimeout {
        /// The body timeout, s.
        timeout_s: u64,
    },
    /// The request bodies being received already fill `--max-buffered-mb`.
    #[error("server busy: {budget_bytes} bytes of request bodies are being received already; retry after {retry_after_s} s")]
    BufferFull {
        /// The budget, bytes.
        budget_bytes: usize,
        /// Suggested wait before retrying, s.
        retry_after_s: u64,
    },
    /// The listener already holds `--max-connections` connections (answered before the
    /// connection is closed at once).
    #[error("server busy: {limit} connections are open already; retry after {retry_after_s} s")]
    TooManyConnections {
        /// The cap per listener.
        limit: usize,
        /// Suggested wait before retrying, s.
        retry_after_s: u64,
    },
    /// `--max-sweeps` sweeps are running already.
    #[error("server busy: {limit} sweeps are running already (--max-sweeps); retry after {retry_after_s} s")]
    TooManySweeps {
        /// The cap.
        limit: usize,
        /// Suggested wait before retrying, s.
        retry_after_s: u64,
    },
    /// Answers being sent (both wires, sweeps included) fill `--max-answer-mb` already.
    #[error("server busy: answers of {budget_bytes} bytes are being sent already (--max-answer-mb); retry after {retry_after_s} s, or ask for fewer parts")]
    AnswerBudgetFull {
        /// The budget, bytes.
        budget_bytes: usize,
        /// Suggested wait before retrying, s.
        retry_after_s: u64,
    },
    /// A content type the endpoint does not read (or a charset other than UTF-8).
    #[error("unsupported content type {content_type:?}; send {accepted} (in UTF-8)")]
    UnsupportedMediaType {
        /// What was sent.
        content_type: String,
        /// What the endpoint reads (`application/json or text/csv`).
        accepted: String,
    },
    /// `track.hash` names no track this server holds (never sent here, or evicted).
    #[error("no track with hash {hash} on this server (never sent here, or evicted); send track.points (or track.csv) again")]
    UnknownTrack {
        /// The hash asked for.
        hash: String,
    },
    /// A sweep ran past `--sweep-timeout-s`: the answer for the first variant it left out,
    /// after which its stream ends.
    #[error("the sweep ran past its deadline of {timeout_s} s (--sweep-timeout-s): this variant and the ones after it were not computed; send them as a sweep of their own")]
    SweepTimeout {
        /// The sweep deadline, s.
        timeout_s: u64,
    },
    /// A bug (a job panicked). Deliberately without details: they stay in the server's log.
    #[error("internal error; the request was not completed")]
    Internal,
}

/// The most bytes of an error's message that an answer carries, and of its field's name: a
/// longer one is cut at a character boundary and ends in `...`. Messages quote the offending
/// input (a CSV line, an unknown key, a choice's value), and a hostile one may be megabytes:
/// its answer was a multiple of the request's size, outside every memory budget, and gRPC
/// clients refuse metadata of more than 8–16 KiB.
pub const MAX_MESSAGE_BYTES: usize = 1024;

/// See [`MAX_MESSAGE_BYTES`].
pub const MAX_FIELD_BYTES: usize = 256;

/// `text` cut to at most `max` bytes, ending in `...` where it was cut.
fn clipped(text: &str, max: usize) -> String {
    if text.len() <= max {
        return text.to_string();
    }
    let mut end = max.saturating_sub(3);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}...", &text[..end])
}

impl ServiceError {
    /// What an answer says of the error: its text, at most [`MAX_MESSAGE_BYTES`].
    pub fn message(&self) -> String {
        clipped(&self.to_string(), MAX_MESSAGE_BYTES)
    }

    /// The field an answer names, at most [`MAX_FIELD_BYTES`].
    pub fn field_shown(&self) -> Option<String> {
        self.field().map(|f| clipped(f, MAX_FIELD_BYTES))
    }

    /// Seconds a client should wait before retrying (`Retry-After`), for the errors that
    /// pass with time.
    pub fn retry_after_s(&self) -> Option<u64> {
        match self {
            ServiceError::Overloaded { retry_after_s, .. }
            | ServiceError::BufferFull { retry_after_s, .. }
            | ServiceError::TooManyConnections { retry_after_s, .. }
            | ServiceError::TooManySweeps { retry_after_s, .. }
            | ServiceError::AnswerBudgetFull { retry_after_s, .. } => Some(*retry_after_s),
            ServiceError::ShuttingDown => Some(1),
            ServiceError::Core(_)
            | ServiceError::PayloadTooLarge { .. }
            | ServiceError::BodyTimeout { .. }
            | ServiceError::UnsupportedMediaType { .. }
            | ServiceError::UnknownTrack { .. }
            | ServiceError::SweepTimeout { .. }
            | ServiceError::Internal => None,
        }
    }

    /// Whether the connection should be closed after this answer: the request body was not
    /// read to its end, so the connection cannot carry another request.
    pub fn closes_connection(&self) -> bool {
        matches!(
            self,
            ServiceError::BodyTimeout { .. }
                | ServiceError::BufferFull { .. }
                | ServiceError::TooManyConnections { .. }
        )
    }

    /// A stable machine-readable code for the `{error: {code}}` body.
    pub fn code(&self) -> &'static str {
        match self {
            ServiceError::Core(e) => e.code(),
            ServiceError::Overloaded { .. } => "overloaded",
            ServiceError::ShuttingDown => "shutting_down",
            ServiceError::PayloadTooLarge { .. } => "payload_too_large",
            ServiceError::BodyTimeout { .. } => "body_timeout",
            ServiceError::BufferFull { .. } => "buffer_full",
            ServiceError::TooManyConnections { .. } => "too_many_connections",
            ServiceError::TooManySweeps { .. } => "too_many_sweeps",
            ServiceError::AnswerBudgetFull { .. } => "answer_budget_full",
            ServiceError::UnsupportedMediaType { .. } => "unsupported_media_type",
            ServiceError::UnknownTrack { .. } => "unknown_track",
            ServiceError::SweepTimeout { .. } => "deadline_exceeded",
            ServiceError::Internal => "internal",
        }
    }

    /// The offending input field, if any.
    pub fn field(&self) -> Option<&str> {
        match self {
            ServiceError::Core(e) => e.field(),
            ServiceError::Overloaded { .. }
            | ServiceError::ShuttingDown
            | ServiceError::PayloadTooLarge { .. }
            | ServiceError::BodyTimeout { .. }
            | ServiceError::BufferFull { .. }
            | ServiceError::TooManyConnections { .. }
            | ServiceError::TooManySweeps { .. }
            | ServiceError::AnswerBudgetFull { .. }
            | ServiceError::UnsupportedMediaType { .. }
            | ServiceError::SweepTimeout { .. }
            | ServiceError::Internal => None,
            ServiceError::UnknownTrack { .. } => Some("track.hash"),
        }
    }
}
