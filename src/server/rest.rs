//! The REST adapter (axum): `POST /v1/optimize`, `GET /v1/optimize` (the demo circuit),
//! `POST /v1/evaluate`, `GET /healthz`, `GET /readyz`, `GET /metrics`, and the API's own
//! description, `GET /openapi.json` and `GET /docs` (see [`ROUTES`]).
//!
//! Bodies are JSON — `{track: {points: [...]}, vehicle: {...}, options: {...}}`, unknown
//! fields refused with a 400 that names them — or, for optimize, a raw TUM CSV
//! (`Content-Type: text/csv`) with vehicle and options as query parameters. The answer is the
//! result document (`raceline optimize --json` plus `track_hash`), the header
//! `x-raceline-cache: hit|miss`, and errors as `{error: {code, message, field}}` with the
//! status from [`status_of`], the adapter's one mapping.

use std::time::Instant;

use axum::body::Body;
use axum::extract::{DefaultBodyLimit, MatchedPath, Path as AxumPath, RawQuery, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post, MethodRouter};
use axum::Router;
use bytes::Bytes;
use http_body_util::BodyExt;
use serde::Deserialize;
use serde_json::{Map, Value};
use tokio::net::TcpListener;

use super::body::BodyError;
use super::conn;
use super::convert::Computed;
use super::errors::{ServiceError, RETRY_AFTER_S};
use super::input::{self, EvaluateInput, OptimizeInput};
use super::openapi;
use super::request_id::{RequestId, RequestIdLayer};
use super::service::{AnswerCharge, AppState, Output, RequestJobs};
use super::shutdown::Drain;
use super::workbench;
use super::{telemetry, ServeError};
use crate::cache::{self, Lookup};
use crate::clock::Clock;
use crate::error::Error;
use crate::geometry::TrackGeometry;
use crate::pipeline::{Detail, Problem};
use crate::render;
use crate::schema::decode_with;
use crate::solution::Solution;
use crate::track::Track;

/// The header that says whether the answer came from the cache.
pub const CACHE_HEADER: &str = "x-raceline-cache";
/// The header that repeats the document's `track_hash`, for a proxy that routes on it.
pub const TRACK_HASH_HEADER: &str = "x-raceline-track-hash";

/// A route the router serves: its path, its methods (upper case) and their handlers. The
/// router is built from [`ROUTES`] and the OpenAPI document ([`super::openapi`]) lists the
/// same table, so a route cannot be served without being documented.
pub struct Route {
    /// The path.
    pub path: &'static str,
    /// The methods served on it; any other answers 405 with the error document.
    pub methods: &'static [&'static str],
    handlers: fn() -> MethodRouter<AppState>,
}

/// Every route of the REST router.
pub const ROUTES: &[Route] = &[
    Route {
        path: "/v1/optimize",
        methods: &["GET", "POST"],
        handlers: || post(optimize).get(optimize_demo),
    },
    Route {
        path: "/v1/evaluate",
        methods: &["POST"],
        handlers: || post(evaluate_line),
    },
    Route {
        path: "/v1/sweep",
        methods: &["POST"],
        handlers: || post(sweep),
    },
    Route {
        path: "/healthz",
        methods: &["GET"],
        handlers: || get(healthz),
    },
    Route {
        path: "/readyz",
        methods: &["GET"],
        handlers: || get(readyz),
    },
    Route {
        path: "/metrics",
        methods: &["GET"],
        handlers: || get(metrics),
    },
    Route {
        path: "/openapi.json",
        methods: &["GET"],
        handlers: || get(openapi_document),
    },
    Route {
        path: "/docs",
        methods: &["GET"],
        handlers: || get(api_reference_page),
    },
    Route {
        path: "/",
        methods: &["GET"],
        handlers: || get(workbench_page),
    },
    Route {
        path: "/workbench/{asset}",
        methods: &["GET"],
        handlers: || get(workbench_asset),
    },
];

/// The REST router over `state`.
pub fn router(state: AppState) -> Router {
    let mut router = Router::new();
    for route in ROUTES {
        router = router.route(route.path, (route.handlers)().fallback(method_not_allowed));
    }
    router
        .fallback(not_found)
        .layer(middleware::from_fn(log_request))
        .layer(RequestIdLayer)
        // Bodies are read with our own limit so the 413 has the JSON error body.
        .layer(DefaultBodyLimit::disable())
        .with_state(state)
}

/// Serve the router on `listener` until the drain starts, then finish in-flight requests
/// until it expires. Connection limits and timeouts: [`super::conn`].
pub async fn serve(state: AppState, listener: TcpListener, drain: Drain) -> Result<(), ServeError> {
    let over_cap = ServiceError::TooManyConnections {
        limit: state.config().max_connections,
        retry_after_s: RETRY_AFTER_S,
    };
    let refusal = raw_error_response(&over_cap);
    conn::serve_http1(listener, router(state.clone()), &state, drain, refusal).await;
    Ok(())
}

/// `error`'s answer as bytes on the wire, for a connection that is closed before any request
/// is read (over `--max-connections`).
fn raw_error_response(error: &ServiceError) -> Bytes {
    let status = status_of(error);
    let body = error_body(error).to_string();
    let mut head = format!(
        "HTTP/1.1 {} {}\r\ncontent-type: application/json\r\ncontent-length: {}\r\n",
        status.as_u16(),
        status.canonical_reason().unwrap_or(""),
        body.len()
    );
    if let Some(retry_after_s) = error.retry_after_s() {
        head.push_str(&format!("retry-after: {retry_after_s}\r\n"));
    }
    head.push_str("connection: close\r\n\r\n");
    Bytes::from(head + &body)
}

/// The adapter's one mapping from errors to HTTP statuses.
pub fn status_of(error: &ServiceError) -> StatusCode {
    match error {
        ServiceError::Core(core) => match core {
            Error::InvalidInput { .. } => StatusCode::BAD_REQUEST,
            Error::Infeasible { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            // valid, bounded input the solver could not solve is our failure, not overload:
            // 503 would make clients and load balancers retry it
            Error::Solver { .. } => StatusCode::INTERNAL_SERVER_ERROR,
            Error::DeadlineExceeded { .. } => StatusCode::GATEWAY_TIMEOUT,
        },
        ServiceError::Overloaded { .. }
        | ServiceError::ShuttingDown
        | ServiceError::BufferFull { .. }
        | ServiceError::TooManyConnections { .. }
        | ServiceError::TooManySweeps { .. }
        | ServiceError::AnswerBudgetFull { .. } => StatusCode::SERVICE_UNAVAILABLE,
        ServiceError::PayloadTooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
        ServiceError::BodyTimeout { .. } => StatusCode::REQUEST_TIMEOUT,
        ServiceError::SweepTimeout { .. } => StatusCode::GATEWAY_TIMEOUT,
        ServiceError::UnsupportedMediaType { .. } => StatusCode::UNSUPPORTED_MEDIA_TYPE,
        ServiceError::UnknownTrack { .. } => StatusCode::NOT_FOUND,
        ServiceError::Internal => StatusCode::INTERNAL_SERVER_ERROR,
    }
}

/// `{error: {code, message, field}}` with the mapped status, `Retry-After` when waiting
/// helps, and `Connection: close` when the request body was left unread.
pub fn error_response(error: &ServiceError) -> Response {
    let mut response = (status_of(error), axum::Json(error_body(error))).into_response();
    if let Some(retry_after_s) = error.retry_after_s() {
        response
            .headers_mut()
            .insert(header::RETRY_AFTER, HeaderValue::from(retry_after_s));
    }
    if error.closes_connection() {
        response
            .headers_mut()
            .insert(header::CONNECTION, HeaderValue::from_static("close"));
    }
    response
}

/// `{error: {code, message, field}}`.
fn error_body(error: &ServiceError) -> Value {
    serde_json::json!({
        "error": { "code": error.code(), "message": error.message(), "field": error.field_shown() }
    })
}

/// A response body sent as `chunks`, its length known (so it goes with a `Content-Length`):
/// a result document's parts stay shared with the cache while the answer is in flight
/// ([`crate::server::convert::document_chunks`]). Before, each answer held its own copy: 100
/// clients of a 17 MB Monza document that read nothing held 1.7 GB.
///
/// It holds the answer's `--max-answer-mb` charges (of the parts it sends) until the
/// connection has taken its last chunk. The connection takes a chunk only when it has
/// written all but its buffer's worth (hyper's ~400 KB) of the chunks before, and a stored
/// part is made of segments of its own ([`crate::server::convert::segments`]), so once the
/// body ends the connection holds no more than that much of the result's memory.
struct Chunks {
    chunks: std::collections::VecDeque<Bytes>,
    remaining: u64,
    charges: Vec<AnswerCharge>,
}

impl Chunks {
    fn new(chunks: Vec<Bytes>, charges: Vec<AnswerCharge>) -> Chunks {
        Chunks {
            remaining: chunks.iter().map(|c| c.len() as u64).sum(),
            chunks: chunks.into_iter().filter(|c| !c.is_empty()).collect(),
            charges,
        }
    }
}

impl http_body::Body for Chunks {
    type Data = Bytes;
    type Error = std::convert::Infallible;

    fn poll_frame(
        self: std::pin::Pin<&mut Self>,
        _: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<Result<http_body::Frame<Bytes>, Self::Error>>> {
        let this = self.get_mut();
        let frame = this.chunks.pop_front().map(|chunk| {
            this.remaining -= chunk.len() as u64;
            Ok(http_body::Frame::data(chunk))
        });
        if this.chunks.is_empty() {
            // the connection has all of the answer now
            this.charges.clear();
        }
        std::task::Poll::Ready(frame)
    }

    fn is_end_stream(&self) -> bool {
        self.chunks.is_empty()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        http_body::SizeHint::with_exact(self.remaining)
    }
}

/// A document's chunks under `charges` ([`AppState::answer_json`]'s, or one of its own for a
/// picture).
fn document_response(
    (body, charges): (Vec<Bytes>, Vec<AnswerCharge>),
    lookup: Lookup,
    track_hash: &str,
) -> Response {
    let mut response = Response::new(Body::new(Chunks::new(body, charges)));
    let headers = response.headers_mut();
    if let Ok(v) = HeaderValue::from_str(track_hash) {
        headers.insert(TRACK_HASH_HEADER, v);
    }
    headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    headers.insert(
        CACHE_HEADER,
        HeaderValue::from_static(lookup.header_value()),
    );
    response
}

async fn optimize(
    State(state): State<AppState>,
    RawQuery(query): RawQuery,
    headers: HeaderMap,
    body: Body,
) -> Response {
    let result = async {
        let bytes = read_body(body, &headers, state.max_body_bytes()).await?;
        let mut query = parse_query(query.as_deref())?;
        let format = answer_format(&headers, &mut query, true)?;
        let kind = body_kind(&headers, BodyKind::JSON_OR_CSV)?;
        // A JSON request whose bytes were answered before names that answer's result: a hit
        // without decoding or checking the body again (a full Monza body costs ~1.5 ms to
        // decode, more than the rest of a hit).
        let request = (kind == BodyKind::Json && format == Format::Json)
            .then(|| cache::request_key("optimize", &query, &bytes));
        if let Some((computed, include)) = request.as_ref().and_then(|r| state.answered(r)) {
            return Ok(document_response(
                state.answer_json(&computed, &include)?,
                Lookup::Hit,
                computed.track_hash(),
            ));
        }
        let decoder = state.clone();
        let input = state
            .decode(bytes.len(), move || match kind {
                BodyKind::Json => optimize_from_json(&bytes, &query, &decoder),
                BodyKind::Csv => Ok(optimize_from_csv(&bytes, &query)?),
            })
            .await?;
        answer_optimize(&state, input, format, request).await
    };
    result.await.unwrap_or_else(|e| error_response(&e))
}

/// `GET /v1/optimize`: the built-in demo circuit with the query's options (as for a CSV
/// body), e.g. `GET /v1/optimize?format=svg` in a browser.
async fn optimize_demo(
    State(state): State<AppState>,
    RawQuery(query): RawQuery,
    headers: HeaderMap,
) -> Response {
    let result = async {
        let mut query = parse_query(query.as_deref())?;
        let format = answer_format(&headers, &mut query, true)?;
        let input = query_problem(&query, || Ok(crate::demo::demo_track()))?;
        answer_optimize(&state, input, format, None).await
    };
    result.await.unwrap_or_else(|e| error_response(&e))
}

/// The document of an optimization, its line as CSV, or its SVG (drawn on a worker from the
/// cached solution), as `format` says; a document answering the request whose bytes are
/// `request` is remembered for them ([`AppState::answered`]).
async fn answer_optimize(
    state: &AppState,
    input: OptimizeInput,
    format: Format,
    request: Option<cache::Digest>,
) -> Result<Response, ServiceError> {
    let (track, vehicle, options, include) = input;
    /// What the answer is made of: a picture is drawn from the problem too, a document or
    /// a CSV needs no copy of it.
    enum Answer {
        Document,
        Csv,
        Picture(View, Box<Problem>),
    }
    let answer = match format {
        Format::Json => Answer::Document,
        Format::Csv => Answer::Csv,
        Format::Svg(view) => Answer::Picture(
            view,
            Box::new(Problem {
                track: track.track().clone(),
                vehicle: vehicle.clone(),
                options: options.clone(),
            }),
        ),
    };
    // a document fills only the members its parts need; a CSV or a picture draws the paths
    let detail = match answer {
        Answer::Document => include.detail(),
        Answer::Csv | Answer::Picture(..) => Detail::ALL,
    };
    // a picture is drawn within the deadline of the optimization it draws
    let within = RequestJobs::default();
    let (computed, lookup) = state
        .optimize_for(&within, track, vehicle, options, detail)
        .await?;
    let Output::Optimize(solution) = computed.output() else {
        tracing::error!("an optimize cache key held an evaluate result");
        return Err(ServiceError::Internal);
    };
    let (view, problem) = match answer {
        Answer::Picture(view, problem) => (view, problem),
        Answer::Csv => return csv_response(state, &computed, lookup),
        Answer::Document => {
            if let Some(request) = request {
                state.remember_answer(request, &computed, &include).await;
            }
            return Ok(document_response(
                state.answer_json(&computed, &include)?,
                lookup,
                computed.track_hash(),
            ));
        }
    };
    let solution = solution.clone();
    let svg = state
        .run_job_for(&within, move |deadline| {
            picture_svg(view, &problem, &solution, deadline)
        })
        .await??;
    let charge = state.charge_answer(svg.len())?;
    let mut response = document_response(
        (vec![Bytes::from(svg)], vec![charge]),
        lookup,
        computed.track_hash(),
    );
    response.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("image/svg+xml"),
    );
    Ok(response)
}

async fn evaluate_line(
    State(state): State<AppState>,
    RawQuery(query): RawQuery,
    headers: HeaderMap,
    body: Body,
) -> Response {
    let result = async {
        let bytes = read_body(body, &headers, state.max_body_bytes()).await?;
        let mut query = parse_query(query.as_deref())?;
        let format = answer_format(&headers, &mut query, false)?;
        body_kind(&headers, BodyKind::JSON)?;
        let decoder = state.clone();
        let (line, track, vehicle, step_m, include) = state
            .decode(bytes.len(), move || {
                evaluate_from_json(&bytes, &query, &decoder)
            })
            .await?;
        let (computed, lookup) = state.evaluate(line, track, vehicle, step_m).await?;
        match (format, computed.output()) {
            (Format::Csv, Output::Evaluate(_)) => csv_response(&state, &computed, lookup),
            _ => Ok::<_, ServiceError>(document_response(
                state.answer_json(&computed, &include)?,
                lookup,
                computed.track_hash(),
            )),
        }
    };
    result.await.unwrap_or_else(|e| error_response(&e))
}

/// The media type of a sweep's answer: one JSON document per line.
pub const NDJSON: &str = "application/x-ndjson";

/// `POST /v1/sweep`: a JSON body (track, base vehicle, options, `vary` or `variants`),
/// answered as a stream of one JSON line per variant, in the sweep's order
/// ([`crate::sweep`]); errors before the first line are ordinary error documents.
async fn sweep(
    State(state): State<AppState>,
    RawQuery(query): RawQuery,
    headers: HeaderMap,
    body: Body,
) -> Response {
    let result = async {
        let bytes = read_body(body, &headers, state.max_body_bytes()).await?;
        let query = parse_query(query.as_deref())?;
        body_kind(&headers, BodyKind::JSON)?;
        only_include_in_query(&query)?;
        let (decoder, include) = (state.clone(), query_include(&query));
        let (permit, track, options, variants, include) = state
            .decode(bytes.len(), move || {
                input::sweep_request(decode_json(&bytes)?, include, &decoder)
            })
            .await?;
        let count = variants.vehicles.len();
        let detail = include.detail();
        let (track_hash, rx) = state
            .sweep(
                permit,
                track,
                options,
                variants.vehicles,
                detail,
                move |i, vehicle, hash, result| {
                    let result = result.map_err(|e| error_body(e)["error"].clone());
                    super::convert::sweep_line(i, vehicle.params(), result, hash, &include)
                },
            )
            .await?;
        let stream = tokio_stream::StreamExt::map(rx, Ok::<Bytes, std::convert::Infallible>);
        let mut response = Response::new(Body::from_stream(stream));
        let h = response.headers_mut();
        h.insert(header::CONTENT_TYPE, HeaderValue::from_static(NDJSON));
        if let Ok(v) = HeaderValue::from_str(&track_hash) {
            h.insert(TRACK_HASH_HEADER, v);
        }
        h.insert(SWEEP_VARIANTS_HEADER, HeaderValue::from(count));
        Ok::<_, ServiceError>(response)
    };
    result.await.unwrap_or_else(|e| error_response(&e))
}

/// The header of a sweep's answer that says how many lines follow.
pub const SWEEP_VARIANTS_HEADER: &str = "x-raceline-variants";

async fn healthz() -> Response {
    axum::Json(serde_json::json!({ "status": "alive" })).into_response()
}

async fn readyz(State(state): State<AppState>) -> Response {
    let (status, word) = if state.is_draining() {
        (StatusCode::SERVICE_UNAVAILABLE, "draining")
    } else if !state.is_ready() {
        (StatusCode::SERVICE_UNAVAILABLE, "busy")
    } else {
        (StatusCode::OK, "ready")
    };
    (status, axum::Json(serde_json::json!({ "status": word }))).into_response()
}

/// `GET /openapi.json`: the OpenAPI 3.1 document, built once.
async fn openapi_document() -> Response {
    static DOCUMENT: std::sync::OnceLock<Bytes> = std::sync::OnceLock::new();
    let body = DOCUMENT.get_or_init(|| Bytes::from(openapi::document().to_string()));
    ([(header::CONTENT_TYPE, "application/json")], body.clone()).into_response()
}

/// `GET /docs`: the API reference, a self-contained page that renders `/openapi.json`.
async fn api_reference_page() -> Response {
    (
        [(header::CONTENT_TYPE, "text/html; charset=utf-8")],
        openapi::REFERENCE_PAGE,
    )
        .into_response()
}

/// `GET /`: the workbench page (embedded; loads only `/workbench/*` and the API).
async fn workbench_page() -> Response {
    (
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (
                header::CONTENT_SECURITY_POLICY,
                workbench::CONTENT_SECURITY_POLICY,
            ),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        workbench::PAGE,
    )
        .into_response()
}

/// `GET /workbench/{asset}`: one of the page's embedded files, else 404.
async fn workbench_asset(AxumPath(name): AxumPath<String>) -> Response {
    match workbench::asset(&name) {
        Some(asset) => (
            [
                (header::CONTENT_TYPE, asset.content_type),
                (header::CACHE_CONTROL, "no-cache"),
            ],
            asset.body,
        )
            .into_response(),
        None => routing_error(
            StatusCode::NOT_FOUND,
            "not_found",
            format!(
                "no workbench file {name:?}; there are {}",
                workbench::names().join(", ")
            ),
        ),
    }
}

async fn metrics(State(state): State<AppState>) -> Response {
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        telemetry::render(&state),
    )
        .into_response()
}

/// A `{error: {code, message, field: null}}` answer for requests that reach no endpoint.
fn routing_error(status: StatusCode, code: &str, message: String) -> Response {
    let body = serde_json::json!({ "error": { "code": code, "message": message, "field": null } });
    (status, axum::Json(body)).into_response()
}

async fn method_not_allowed(request: Request) -> Response {
    let path = request.uri().path();
    // the route's pattern (`/workbench/{asset}`), which names it in the table
    let pattern = request
        .extensions()
        .get::<MatchedPath>()
        .map_or(path, |m| m.as_str());
    let allowed = ROUTES
        .iter()
        .find(|r| r.path == pattern)
        .map_or(String::new(), |r| r.methods.join(", "));
    let message = format!(
        "{} {path} is not served; use {}",
        request.method(),
        if allowed.is_empty() {
            "another method"
        } else {
            &allowed
        }
    );
    let mut response = routing_error(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        message,
    );
    if let Ok(v) = HeaderValue::from_str(&allowed) {
        response.headers_mut().insert(header::ALLOW, v);
    }
    response
}

async fn not_found(request: Request) -> Response {
    let calls: Vec<String> = ROUTES
        .iter()
        .filter(|r| r.path.starts_with("/v1/"))
        .flat_map(|r| r.methods.iter().map(move |m| format!("{m} {}", r.path)))
        .collect();
    let message = format!(
        "no endpoint {} {}; the API is {} (GET /docs describes it)",
        request.method(),
        request.uri().path(),
        calls.join(", ")
    );
    routing_error(StatusCode::NOT_FOUND, "not_found", message)
}

/// One log line and the request metrics per request.
async fn log_request(request: Request, next: Next) -> Response {
    let start = Instant::now();
    let method = request.method().clone();
    let path = request.uri().path().to_string();
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string())
        .unwrap_or_else(|| "unmatched".into());
    let request_id = RequestId::of(request.extensions()).to_string();
    let response = next.run(request).await;
    let seconds = start.elapsed().as_secs_f64();
    let status = response.status();
    let header = |name| {
        response
            .headers()
            .get(name)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("-")
    };
    let (cache, track_hash) = (header(CACHE_HEADER), header(TRACK_HASH_HEADER));
    tracing::info!(api = "rest", %method, path, status = status.as_u16(), latency_ms = seconds * 1e3, cache, track_hash, request_id, "request");
    telemetry::record_request("rest", route, status.as_u16().to_string(), seconds);
    response
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum BodyKind {
    Json,
    Csv,
}

impl BodyKind {
    /// What `POST /v1/optimize` reads.
    const JSON_OR_CSV: &'static [BodyKind] = &[BodyKind::Json, BodyKind::Csv];
    /// What `POST /v1/evaluate` and `POST /v1/sweep` read.
    const JSON: &'static [BodyKind] = &[BodyKind::Json];

    fn media_type(self) -> &'static str {
        match self {
            BodyKind::Json => "application/json",
            BodyKind::Csv => "text/csv",
        }
    }
}

/// The body's kind by its `Content-Type` (none or an empty one: JSON), one of `accepted`,
/// in UTF-8 (a `charset` parameter, if given, must say so).
fn body_kind(headers: &HeaderMap, accepted: &[BodyKind]) -> Result<BodyKind, ServiceError> {
    let Some(value) = headers.get(header::CONTENT_TYPE) else {
        return Ok(BodyKind::Json);
    };
    let refused = |content_type: String| ServiceError::UnsupportedMediaType {
        content_type,
        accepted: accepted
            .iter()
            .map(|k| k.media_type())
            .collect::<Vec<_>>()
            .join(" or "),
    };
    let text = value
        .to_str()
        .map_err(|_| refused(String::from_utf8_lossy(value.as_bytes()).into_owned()))?;
    let mut parts = text.split(';');
    let mime = parts.next().unwrap_or("").trim().to_ascii_lowercase();
    let kind = match mime.as_str() {
        "application/json" | "" => BodyKind::Json,
        "text/csv" => BodyKind::Csv,
        _ => return Err(refused(text.to_string())),
    };
    let charset_ok = parts.all(|p| match p.split_once('=') {
        Some((name, value)) if name.trim().eq_ignore_ascii_case("charset") => {
            let value = value.trim().trim_matches('"');
            value.eq_ignore_ascii_case("utf-8") || value.eq_ignore_ascii_case("utf8")
        }
        _ => true,
    });
    if !charset_ok || !accepted.contains(&kind) {
        return Err(refused(text.to_string()));
    }
    Ok(kind)
}

/// Past the limit, read and drop up to this much more before answering 413, so the client
/// has finished sending and sees the answer (closing on unread data resets the connection).
/// A body declared or found larger than that is cut off at once.
const DRAIN_CAP_BYTES: usize = 16 << 20;

async fn read_body(body: Body, headers: &HeaderMap, limit: usize) -> Result<Bytes, ServiceError> {
    let too_large = ServiceError::PayloadTooLarge { limit_bytes: limit };
    let hard_cap = limit.saturating_add(DRAIN_CAP_BYTES) as u64;
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if declared.is_some_and(|n| n > hard_cap) {
        return Err(too_large);
    }
    let mut body = body;
    let mut kept = Vec::new();
    let mut total: usize = 0;
    while let Some(frame) = body.frame().await {
        let frame = frame.map_err(body_error)?;
        let Ok(data) = frame.into_data() else {
            continue;
        };
        total = total.saturating_add(data.len());
        if total <= limit {
            kept.extend_from_slice(&data);
        } else if total as u64 > hard_cap {
            return Err(too_large);
        }
    }
    if total > limit {
        return Err(too_large);
    }
    Ok(Bytes::from(kept))
}

/// What a failed read of a body under [`super::body`]'s limits answers: the limit's own error
/// (408, 503), or a 400 when the client sent a broken body.
fn body_error(error: axum::Error) -> ServiceError {
    let unreadable = |e: &dyn std::fmt::Display| {
        ServiceError::Core(Error::invalid(
            "body",
            format!("could not read the request body: {e}"),
        ))
    };
    match error.into_inner().downcast::<BodyError>() {
        Ok(refused) => match *refused {
            BodyError::Refused(e) => e,
            BodyError::Transport(e) => unreadable(&e),
        },
        Err(other) => unreadable(&other),
    }
}

/// Which picture `POST /v1/optimize` should return instead of the document.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum View {
    /// The track map, the line coloured by speed.
    Map,
    /// Speed and curvature against distance, reference vs optimized.
    Profile,
}

/// What to answer with instead of the JSON document.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Format {
    /// The result document (the default).
    Json,
    /// A picture (`POST /v1/optimize` only).
    Svg(View),
    /// The line as TUM raceline CSV ([`crate::solution::Path::tum_csv`]).
    Csv,
}

/// `format=json|svg|csv` (or `Accept: image/svg+xml`) says what to answer with, `view=map|profile`
/// which picture; both are taken out of the query so the rest of it is options. `pictures`:
/// whether the route draws (evaluate does not).
fn answer_format(
    headers: &HeaderMap,
    query: &mut Vec<(String, String)>,
    pictures: bool,
) -> Result<Format, ServiceError> {
    let take = |query: &mut Vec<(String, String)>, key: &str| {
        let found = query
            .iter()
            .position(|(k, _)| k == key)
            .map(|i| query.remove(i).1);
        found
    };
    let format = take(query, "format");
    let view = take(query, "view");
    let accepts_svg = pictures
        && headers
            .get(header::ACCEPT)
            .and_then(|v| v.to_str().ok())
            .is_some_and(|v| v.contains("image/svg+xml"));
    let formats = if pictures {
        "json, svg or csv"
    } else {
        "json or csv"
    };
    let format = match format.as_deref() {
        Some("svg") if pictures => "svg",
        Some(f @ ("json" | "csv")) => f,
        Some(other) => {
            return Err(Error::invalid(
                "format",
                format!("unknown format {other:?}; use {formats}"),
            )
            .into())
        }
        None if accepts_svg => "svg",
        None => "json",
    };
    if format != "svg" {
        return match view {
            Some(_) => Err(Error::invalid(
                "view",
                "view needs format=svg (or Accept: image/svg+xml)",
            )
            .into()),
            None if format == "csv" => Ok(Format::Csv),
            None => Ok(Format::Json),
        };
    }
    match view.as_deref() {
        None | Some("map") => Ok(Format::Svg(View::Map)),
        Some("profile") => Ok(Format::Svg(View::Profile)),
        Some(other) => Err(Error::invalid(
            "view",
            format!("unknown view {other:?}; use map or profile"),
        )
        .into()),
    }
}

/// The line of a result as TUM raceline CSV (written once, shared by every answer), with the
/// document's headers.
fn csv_response(
    state: &AppState,
    computed: &Computed,
    lookup: Lookup,
) -> Result<Response, ServiceError> {
    let (csv, charge) = state.answer_csv(computed)?.ok_or(ServiceError::Internal)?;
    let mut response = document_response((csv, vec![charge]), lookup, computed.track_hash());
    response.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/csv; charset=utf-8"),
    );
    Ok(response)
}

/// Draw the picture of a solution, on a worker: a map rebuilds the track's edges, under the
/// job's `deadline` (a 504 past it, as for any job).
fn picture_svg(
    view: View,
    problem: &Problem,
    solution: &Solution,
    deadline: Instant,
) -> Result<String, ServiceError> {
    let reference = &solution.reference_path;
    let drawn = match view {
        View::Map => render::track_map_svg(
            &TrackGeometry::new(&problem.track, &Clock::new(Some(deadline)))?,
            reference,
            &solution.path,
            Some(&solution.spline.control_points),
            &render::MapOptions {
                title: format!(
                    "minimum-curvature line, lap {:.2} s (centre line {:.2} s)",
                    solution.metrics.lap_time_s, solution.reference.metrics.lap_time_s
                ),
                ..render::MapOptions::default()
            },
        ),
        View::Profile => render::profile_svg(
            ("reference (centre line)", reference),
            Some(("optimized", &solution.path)),
            &render::ProfileOptions::default(),
        ),
    };
    drawn.map_err(|e| match e {
        render::RenderError::Input(e) => ServiceError::Core(e),
        drawing @ render::RenderError::Drawing { .. } => {
            tracing::error!(error = %drawing, "a picture of a solution failed to draw");
            ServiceError::Internal
        }
    })
}

/// The query's key–value pairs; a key given twice is refused (as in a JSON body), except
/// `include`, whose values add up.
fn parse_query(query: Option<&str>) -> Result<Vec<(String, String)>, ServiceError> {
    let Some(query) = query else {
        return Ok(Vec::new());
    };
    let pairs: Vec<(String, String)> = serde_urlencoded::from_str(query).map_err(|e| {
        ServiceError::Core(Error::invalid(
            "query",
            format!("malformed query string: {e}"),
        ))
    })?;
    // a set, not a search of the keys before: a 64 KiB query holds some 16 000 keys, and
    // this runs on the async threads
    let mut seen = std::collections::HashSet::with_capacity(pairs.len());
    for (k, _) in &pairs {
        if k != "include" && k != "limit" && !seen.insert(k.as_str()) {
            return Err(Error::invalid(
                format!("query.{k}"),
                format!("duplicate query parameter {k}: give it once"),
            )
            .into());
        }
    }
    Ok(pairs)
}

/// Decode a JSON body in two steps: the text into a [`Strict`] value (only malformed text
/// is "malformed JSON"; a key given twice in any object is refused with its path), then that
/// value into `T` (type errors name their field). A leading byte-order mark is skipped.
fn decode_json(bytes: &[u8]) -> Result<Value, Error> {
    let bytes = bytes.strip_prefix("\u{feff}".as_bytes()).unwrap_or(bytes);
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let Strict(value) = decode_with("", &mut de)?;
    de.end()
        .map_err(|e| Error::invalid("body", format!("malformed JSON: {e}")))?;
    Ok(value)
}

/// A JSON value read with two rules of our own, the same at every depth: a key given twice in
/// one object is an error (serde_json's `Value` would keep the last silently), and a member
/// whose value is `null` is the same as an absent one (so `"traction": null` is the default).
struct Strict(Value);

impl<'de> Deserialize<'de> for Strict {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Strict, D::Error> {
        d.deserialize_any(StrictVisitor).map(Strict)
    }
}

struct StrictVisitor;

impl<'de> serde::de::Visitor<'de> for StrictVisitor {
    type Value = Value;

    fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("a JSON value")
    }
    fn visit_bool<E>(self, v: bool) -> Result<Value, E> {
        Ok(Value::Bool(v))
    }
    fn visit_i64<E>(self, v: i64) -> Result<Value, E> {
        Ok(Value::from(v))
    }
    fn visit_u64<E>(self, v: u64) -> Result<Value, E> {
        Ok(Value::from(v))
    }
    fn visit_f64<E>(self, v: f64) -> Result<Value, E> {
        Ok(Value::from(v))
    }
    fn visit_str<E>(self, v: &str) -> Result<Value, E> {
        Ok(Value::from(v))
    }
    fn visit_string<E>(self, v: String) -> Result<Value, E> {
        Ok(Value::String(v))
    }
    fn visit_unit<E>(self) -> Result<Value, E> {
        Ok(Value::Null)
    }
    fn visit_none<E>(self) -> Result<Value, E> {
        Ok(Value::Null)
    }
    fn visit_some<D: serde::Deserializer<'de>>(self, d: D) -> Result<Value, D::Error> {
        Strict::deserialize(d).map(|s| s.0)
    }
    fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> Result<Value, A::Error> {
        let mut items = Vec::new();
        while let Some(Strict(v)) = seq.next_element()? {
            items.push(v);
        }
        Ok(Value::Array(items))
    }
    fn visit_map<A: serde::de::MapAccess<'de>>(self, mut map: A) -> Result<Value, A::Error> {
        let mut seen = std::collections::HashSet::new();
        let mut object = Map::new();
        while let Some(key) = map.next_key::<String>()? {
            let Strict(v) = map.next_value()?;
            if !seen.insert(key.clone()) {
                return Err(serde::de::Error::custom(format!(
                    "duplicate field `{key}`: give each field once"
                )));
            }
            if !v.is_null() {
                object.insert(key, v);
            }
        }
        Ok(Value::Object(object))
    }
}

/// `include` from the query string, which overrides the body's.
fn query_include(query: &[(String, String)]) -> Option<Vec<String>> {
    let names: Vec<String> = query
        .iter()
        .filter(|(k, _)| k == "include")
        .map(|(_, v)| v.clone())
        .collect();
    if names.is_empty() {
        None
    } else {
        Some(names)
    }
}

fn only_include_in_query(query: &[(String, String)]) -> Result<(), Error> {
    match query.iter().find(|(k, _)| k != "include") {
        Some((k, v)) => Err(Error::invalid(
            format!("query.{k}"),
            format!("unknown query parameter {k}={v:?} for a JSON body; put it in the body, or use only include=..."),
        )),
        None => Ok(()),
    }
}

fn optimize_from_json(
    bytes: &[u8],
    query: &[(String, String)],
    state: &AppState,
) -> Result<OptimizeInput, ServiceError> {
    only_include_in_query(query)?;
    input::optimize_request(decode_json(bytes)?, query_include(query), state)
}

fn optimize_from_csv(bytes: &[u8], query: &[(String, String)]) -> Result<OptimizeInput, Error> {
    let text = std::str::from_utf8(bytes)
        .map_err(|e| Error::invalid("body", format!("the CSV is not UTF-8: {e}")))?;
    query_problem(query, || Track::from_csv(text))
}

/// The vehicle, options, `include` and `closed` of a query string (the CSV body's and the
/// GET form's) through the one input path, the track that `track` makes last.
fn query_problem(
    query: &[(String, String)],
    track: impl FnOnce() -> Result<Track, Error>,
) -> Result<OptimizeInput, Error> {
    let mut sections = input::query_members(query, &["include", "closed"])?;
    let closed = match query.iter().find(|(k, _)| k == "closed") {
        None => true,
        Some((_, v)) => v.parse().map_err(|_| {
            Error::invalid("query.closed", format!("must be true or false, got {v:?}"))
        })?,
    };
    input::optimize_parts(
        sections.remove("vehicle"),
        sections.remove("options"),
        query_include(query),
        || {
            let track = track()?;
            if closed {
                Ok(track.into())
            } else {
                track.into_closed(false).map(Into::into)
            }
        },
    )
}

fn evaluate_from_json(
    bytes: &[u8],
    query: &[(String, String)],
    state: &AppState,
) -> Result<EvaluateInput, ServiceError> {
    only_include_in_query(query)?;
    input::evaluate_request(decode_json(bytes)?, query_include(query), state)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_field_is_named_with_its_path() {
        let field = |body: &[u8]| {
            let state = AppState::new(&super::super::ServeConfig::default());
            let e = decode_json(body)
                .map_err(ServiceError::from)
                .and_then(|v| input::optimize_request(v, None, &state))
                .err()
                .unwrap();
            e.field().map(str::to_string)
        };
        assert_eq!(
            field(br#"{"track": {"points": []}, "vehicel": {}}"#).as_deref(),
            Some("vehicel")
        );
        assert_eq!(
            field(br#"{"track": {"points": [{"x_m": 1, "y_m": 2, "w_tr_right_m": 1, "w_tr_left_m": 1, "z_m": 0}]}}"#).as_deref(),
            Some("track.points[0].z_m")
        );
        assert_eq!(
            field(br#"{"track": {"points": []}, "options": {"stepm": 3}}"#).as_deref(),
            Some("options.stepm")
        );
        assert_eq!(field(br#"{"vehicle": {}}"#).as_deref(), Some("track"));
        assert_eq!(field(br#"{"track": "#).as_deref(), Some("body"));
        assert_eq!(
            field(br#"{"track": {"points": [{"x_m": "a"}]}}"#).as_deref(),
            Some("track.points[0].x_m")
        );
    }

    #[test]
    fn every_error_variant_has_an_http_status() {
        let cases = [
            (ServiceError::Core(Error::invalid("a", "b")), 400),
            (
                ServiceError::Core(Error::Infeasible {
                    message: "x".into(),
                }),
                422,
            ),
            (
                ServiceError::Core(Error::Solver {
                    message: "x".into(),
                }),
                500,
            ),
            (
                ServiceError::Core(Error::DeadlineExceeded {
                    elapsed_ms: 1.0,
                    limit_ms: 1.0,
                }),
                504,
            ),
            (
                ServiceError::Overloaded {
                    workers: 1,
                    queue: 0,
                    retry_after_s: 1,
                },
                503,
            ),
            (ServiceError::PayloadTooLarge { limit_bytes: 1 }, 413),
            (ServiceError::BodyTimeout { timeout_s: 1 }, 408),
            (ServiceError::SweepTimeout { timeout_s: 1 }, 504),
            (
                ServiceError::TooManySweeps {
                    limit: 1,
                    retry_after_s: 1,
                },
                503,
            ),
            (
                ServiceError::AnswerBudgetFull {
                    budget_bytes: 1,
                    retry_after_s: 1,
                },
                503,
            ),
            (
                ServiceError::BufferFull {
                    budget_bytes: 1,
                    retry_after_s: 1,
                },
                503,
            ),
            (
                ServiceError::TooManyConnections {
                    limit: 1,
                    retry_after_s: 1,
                },
                503,
            ),
            (ServiceError::ShuttingDown, 503),
            (
                ServiceError::UnsupportedMediaType {
                    content_type: "text/xml".into(),
                    accepted: "application/json".into(),
                },
                415,
            ),
            (ServiceError::Internal, 500),
        ];
        for (e, status) in cases {
            assert_eq!(status_of(&e).as_u16(), status, "{e}");
        }
    }

    /// A map rebuilds the track's edges, and cutting their loops can take longer than the
    /// whole optimize did: the picture's job ends at its deadline like any job.
    #[test]
    fn a_map_picture_past_its_job_deadline_is_a_deadline_error() {
        use crate::track::TrackPoint;
        // a circle whose half width exceeds its radius: its inner edge runs backwards all
        // round, so building the edges cuts loops (and checks the deadline)
        let points = (0..400)
            .map(|i| {
                let t = std::f64::consts::TAU * f64::from(i) / 400.0;
                TrackPoint {
                    x_m: 20.0 * t.cos(),
                    y_m: 20.0 * t.sin(),
                    w_tr_right_m: 30.0,
                    w_tr_left_m: 30.0,
                }
            })
            .collect();
        let demo = Problem::new(
            crate::demo::demo_track(),
            crate::Vehicle::default(),
            crate::Options::default(),
        )
        .unwrap();
        let solution = crate::optimize(&demo).unwrap();
        let problem = Problem {
            track: Track::new(points).unwrap(),
            ..demo
        };
        let drawn = picture_svg(View::Map, &problem, &solution, Instant::now());
        assert!(
            matches!(
                drawn,
                Err(ServiceError::Core(Error::DeadlineExceeded { .. }))
            ),
            "{:?}",
            drawn.map(|svg| svg.len())
        );
        // the same picture with time to spare draws
        let later = Instant::now() + std::time::Duration::from_secs(60);
        assert!(picture_svg(View::Map, &problem, &solution, later).is_ok());
    }
}
