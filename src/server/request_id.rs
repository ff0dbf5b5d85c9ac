//! The request id: every answer of either listener carries one in `x-request-id` (gRPC: in
//! its initial metadata, errors included), and the request's log line names it. It is the
//! client's own when the client sends a usable one ([`REQUEST_ID_MAX_CHARS`] characters at
//! most, of letters, digits and [`REQUEST_ID_PUNCTUATION`]), so a client, a proxy in front
//! (`deploy/nginx` passes one on) and this service's logs name the same request; otherwise,
//! an unusable one included, a new one made here: 32 hex digits, unique to this process and,
//! through a random prefix drawn at start, to this replica. An unusable id is replaced, never
//! refused: the id is for tracing a request, not part of it.
//!
//! One tower layer ([`RequestIdLayer`]) serves both listeners: the REST router and the gRPC
//! server wrap their services in it, and their log lines read the id it leaves in the
//! request's extensions ([`RequestId::of`]).

use std::future::Future;
use std::hash::{BuildHasher, Hasher};
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;
use std::task::{Context, Poll};

use axum::http::{Extensions, HeaderMap, HeaderName, HeaderValue, Request, Response};

/// The header (gRPC: the metadata key) of the request id.
pub const REQUEST_ID_HEADER: &str = "x-request-id";

/// The longest request id a client may send; a longer one is replaced.
pub const REQUEST_ID_MAX_CHARS: usize = 128;

/// The characters a client's request id may have besides ASCII letters and digits: none
/// that a header or a log line would have to quote.
pub const REQUEST_ID_PUNCTUATION: &str = "-_.:/+=";

/// A request's id, as its answer and its log line carry it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RequestId(HeaderValue);

impl RequestId {
    /// The client's id in `headers` where it is usable, else a new one.
    pub fn from_headers(headers: &HeaderMap) -> RequestId {
        headers
            .get(REQUEST_ID_HEADER)
            .filter(|v| usable(v.as_bytes()))
            .map_or_else(RequestId::fresh, |v| RequestId(v.clone()))
    }

    /// The id [`RequestIdLayer`] gave the request whose extensions are `extensions`; `-`
    /// for a request that did not pass through it (a test calling a handler directly).
    pub fn of(extensions: &Extensions) -> &str {
        extensions.get::<RequestId>().map_or("-", RequestId::as_str)
    }

    /// The id as text.
    pub fn as_str(&self) -> &str {
        // a usable client id and a made one are both ASCII
        self.0.to_str().unwrap_or("-")
    }

    /// A new id: this process's random prefix and a count.
    fn fresh() -> RequestId {
        static PREFIX: OnceLock<u64> = OnceLock::new();
        static COUNT: AtomicU64 = AtomicU64::new(0);
        // std's hasher keys are drawn from the operating system's randomness
        let prefix = *PREFIX.get_or_init(|| {
            let mut h = std::collections::hash_map::RandomState::new().build_hasher();
            h.write_u32(std::process::id());
            h.finish()
        });
        let count = COUNT.fetch_add(1, Ordering::Relaxed);
        let text = format!("{prefix:016x}{count:016x}");
        // hex digits are always a header value
        RequestId(HeaderValue::from_str(&text).unwrap_or(HeaderValue::from_static("-")))
    }
}

/// Whether a client's id is usable: 1 to [`REQUEST_ID_MAX_CHARS`] ASCII letters, digits or
/// [`REQUEST_ID_PUNCTUATION`].
fn usable(id: &[u8]) -> bool {
    (1..=REQUEST_ID_MAX_CHARS).contains(&id.len())
        && id
            .iter()
            .all(|&b| b.is_ascii_alphanumeric() || REQUEST_ID_PUNCTUATION.as_bytes().contains(&b))
}

/// Gives every request its [`RequestId`] (in its extensions) and its answer the header.
#[derive(Debug, Clone, Copy, Default)]
pub struct RequestIdLayer;

impl<S> tower::Layer<S> for RequestIdLayer {
    type Service = WithRequestId<S>;

    fn layer(&self, inner: S) -> WithRequestId<S> {
        WithRequestId { inner }
    }
}

/// The service of [`RequestIdLayer`].
#[derive(Debug, Clone)]
pub struct WithRequestId<S> {
    inner: S,
}

impl<S, B, A> tower::Service<Request<B>> for WithRequestId<S>
where
    S: tower::Service<Request<B>, Response = Response<A>>,
    S::Future: Send + 'static,
    A: 'static,
    S::Error: 'static,
{
    type Response = Response<A>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Response<A>, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: Request<B>) -> Self::Future {
        let id = RequestId::from_headers(request.headers());
        request.extensions_mut().insert(id.clone());
        let answer = self.inner.call(request);
        Box::pin(async move {
            let mut response = answer.await?;
            response
                .headers_mut()
                .insert(HeaderName::from_static(REQUEST_ID_HEADER), id.0);
            Ok(response)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with(id: &[u8]) -> HeaderMap {
        let mut headers = HeaderMap::new();
        headers.insert(REQUEST_ID_HEADER, HeaderValue::from_bytes(id).unwrap());
        headers
    }

    #[test]
    fn a_usable_client_id_is_kept_and_an_unusable_one_replaced() {
        let longest = "a".repeat(REQUEST_ID_MAX_CHARS);
        for kept in ["abc-123", "trace:7f/span=2+x_y.z", longest.as_str()] {
            assert_eq!(
                RequestId::from_headers(&with(kept.as_bytes())).as_str(),
                kept
            );
        }
        let too_long = "a".repeat(REQUEST_ID_MAX_CHARS + 1);
        for replaced in [
            too_long.as_bytes(),
            b"two words",
            b"quote\"d",
            b"semi;colon",
            b"caf\xc3\xa9",
        ] {
            let id = RequestId::from_headers(&with(replaced));
            assert_ne!(id.as_str().as_bytes(), replaced);
            assert!(usable(id.as_str().as_bytes()), "{}", id.as_str());
        }
    }

    #[test]
    fn made_ids_are_32_hex_digits_and_differ() {
        let (a, b) = (
            RequestId::from_headers(&HeaderMap::new()),
            RequestId::from_headers(&HeaderMap::new()),
        );
        for id in [&a, &b] {
            assert_eq!(id.as_str().len(), 32);
            assert!(id.as_str().bytes().all(|c| c.is_ascii_hexdigit()));
        }
        assert_ne!(a, b);
        assert_eq!(a.as_str()[..16], b.as_str()[..16], "one prefix a process");
    }
}
