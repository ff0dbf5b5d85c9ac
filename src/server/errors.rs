//! [`ServiceError`]: the core's [`Error`] plus what can go wrong around it. Each adapter maps
//! it to its own status codes with one exhaustive `match` ([`super::rest`], [`super::grpc`]).

use crate::error::Error;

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
    /// A content type the endpoint does not read.
    #[error("unsupported content type {content_type:?}; send application/json or text/csv")]
    UnsupportedMediaType {
        /// What was sent.
        content_type: String,
    },
    /// A bug (a job panicked). Deliberately without details: they stay in the server's log.
    #[error("internal error; the request was not completed")]
    Internal,
}

impl ServiceError {
    /// A stable machine-readable code for the `{error: {code}}` body.
    pub fn code(&self) -> &'static str {
        match self {
            ServiceError::Core(e) => e.code(),
            ServiceError::Overloaded { .. } => "overloaded",
            ServiceError::ShuttingDown => "shutting_down",
            ServiceError::PayloadTooLarge { .. } => "payload_too_large",
            ServiceError::UnsupportedMediaType { .. } => "unsupported_media_type",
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
            | ServiceError::UnsupportedMediaType { .. }
            | ServiceError::Internal => None,
        }
    }
}
