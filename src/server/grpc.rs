//! The gRPC adapter (tonic): `raceline.v1.Raceline` next to the standard health service
//! (`grpc.health.v1`) and server reflection (v1 and v1alpha) from the compiled descriptor set.
//!
//! Like the REST adapter it only converts: the request as proto3 JSON into the one input path
//! ([`super::input`]), [`AppState`], then the [`Computed`](super::convert::Computed)'s proto
//! message ([`super::convert`] both ways). [`status_of`] is its one error mapping. The
//! response metadata `x-raceline-cache` says `hit` or `miss`.

use std::time::{Duration, Instant};

use prost::Message;
use tokio::net::TcpListener;
use tonic::metadata::MetadataValue;
use tonic::{Code, Request, Response, Status};

use super::body::{BodyLimits, GrpcBodyLimitsLayer};
use super::config::ServeConfig;
use super::conn;
use super::errors::ServiceError;
use super::proto::raceline_server::{Raceline, RacelineServer};
use super::proto::{self};
use super::request_id::{RequestId, RequestIdLayer};
use super::rest::{CACHE_HEADER, TRACK_HASH_HEADER};
use super::service::AppState;
use super::shutdown::Drain;
use super::{convert, input};
use super::{telemetry, ServeError};
use crate::cache::{self, Lookup};
use crate::error::Error;

/// The adapter's one mapping from errors to gRPC statuses.
pub fn status_of(error: &ServiceError) -> Status {
    let code = match error {
        ServiceError::Core(core) => match core {
            Error::InvalidInput { .. } => Code::InvalidArgument,
            Error::Infeasible { .. } => Code::FailedPrecondition,
            Error::Solver { .. } => Code::Internal,
            Error::DeadlineExceeded { .. } => Code::DeadlineExceeded,
        },
        ServiceError::Overloaded { .. }
        | ServiceError::PayloadTooLarge { .. }
        | ServiceError::BufferFull { .. }
        | ServiceError::TooManyConnections { .. }
        | ServiceError::TooManySweeps { .. }
        | ServiceError::AnswerBudgetFull { .. } => Code::ResourceExhausted,
        ServiceError::ShuttingDown => Code::Unavailable,
        ServiceError::BodyTimeout { .. } | ServiceError::SweepTimeout { .. } => {
            Code::DeadlineExceeded
        }
        ServiceError::UnsupportedMediaType { .. } => Code::InvalidArgument,
        ServiceError::UnknownTrack { .. } => Code::NotFound,
        ServiceError::Internal => Code::Internal,
    };
    let mut status = Status::new(code, error.message());
    let md = status.metadata_mut();
    if let Ok(v) = MetadataValue::try_from(error.code()) {
        md.insert("x-raceline-error-code", v);
    }
    if let Some(field) = error.field_shown() {
        if let Ok(v) = MetadataValue::try_from(field.as_str()) {
            md.insert("x-raceline-error-field", v);
        }
    }
    if let Some(retry_after_s) = error.retry_after_s() {
        md.insert("retry-after", MetadataValue::from(retry_after_s));
    }
    status
}

/// An input path's check of a request's JSON (`input::optimize_request`, …).
type Check<T> = fn(serde_json::Value, Option<Vec<String>>, &AppState) -> Result<T, ServiceError>;

/// `request` (of `size` bytes encoded) as proto3 JSON through the one input path, `check`
/// (`input::optimize_request`, …): off the async threads when it is large
/// ([`AppState::decode`]).
async fn checked<M, T>(
    state: &AppState,
    request: M,
    size: usize,
    full_name: &'static str,
    check: Check<T>,
) -> Result<T, ServiceError>
where
    M: prost::Message + Send + 'static,
    T: Send + 'static,
{
    let decoder = state.clone();
    state
        .decode(size, move || {
            check(convert::request_json(&request, full_name)?, None, &decoder)
        })
        .await
}

/// The `raceline.v1.Raceline` service over the shared state.
#[derive(Debug, Clone)]
pub struct RacelineService {
    state: AppState,
}

impl RacelineService {
    /// A service over `state`.
    pub fn new(state: AppState) -> RacelineService {
        RacelineService { state }
    }
}

/// An answer with its cache and track-hash metadata, charged against `--max-answer-mb` for
/// its encoded size and its call's state ([`ServeConfig::GRPC_CALL_STATE_BYTES`]) until it
/// has been sent (`GrpcBodyLimitsLayer` in `super::body` moves the charge onto the body).
fn answer<T: Message>(
    state: &AppState,
    message: T,
    lookup: Lookup,
    track_hash: &str,
) -> Result<Response<T>, ServiceError> {
    let charge = state.charge_answer(message.encoded_len() + ServeConfig::GRPC_CALL_STATE_BYTES)?;
    let mut response = Response::new(message);
    response.extensions_mut().insert(charge);
    if let Ok(v) = MetadataValue::try_from(track_hash) {
        response.metadata_mut().insert(TRACK_HASH_HEADER, v);
    }
    response.metadata_mut().insert(
        CACHE_HEADER,
        MetadataValue::from_static(lookup.header_value()),
    );
    Ok(response)
}

/// One RPC's log line and request metrics, begun when the call arrives (its request id is
/// read then: the handler consumes the request) and written by [`RpcLog::finish`].
struct RpcLog {
    method: &'static str,
    request_id: String,
    start: Instant,
}

impl RpcLog {
    fn begin<M>(method: &'static str, request: &Request<M>) -> RpcLog {
        RpcLog {
            method,
            request_id: RequestId::of(request.extensions()).to_string(),
            start: Instant::now(),
        }
    }

    fn finish<T>(self, result: &Result<Response<T>, Status>) {
        let RpcLog {
            method,
            request_id,
            start,
        } = self;
        let seconds = start.elapsed().as_secs_f64();
        let (code, cache, track_hash) = match result {
            Ok(r) => {
                let metadata = |name| {
                    r.metadata()
                        .get(name)
                        .and_then(|v| v.to_str().ok())
                        .unwrap_or("-")
                        .to_string()
                };
                (
                    Code::Ok,
                    metadata(CACHE_HEADER),
                    metadata(TRACK_HASH_HEADER),
                )
            }
            Err(s) => (s.code(), "-".to_string(), "-".to_string()),
        };
        tracing::info!(api = "grpc", method, status = ?code, latency_ms = seconds * 1e3, cache, track_hash, request_id, "request");
        telemetry::record_request("grpc", method.to_string(), format!("{code:?}"), seconds);
    }
}

#[tonic::async_trait]
impl Raceline for RacelineService {
    async fn optimize(
        &self,
        request: Request<proto::OptimizeRequest>,
    ) -> Result<Response<proto::OptimizeResponse>, Status> {
        let log = RpcLog::begin("/raceline.v1.Raceline/Optimize", &request);
        let result = async {
            let request = request.into_inner();
            // as on REST: a request whose bytes (its message, encoded again: prost encodes a
            // message one way) were answered before is a hit without converting and checking it
            let encoded = request.encode_to_vec();
            let bytes = cache::request_key("grpc optimize", &[], &encoded);
            if let Some((computed, include)) = self.state.answered(&bytes) {
                let message = computed
                    .optimize_proto(&include)
                    .ok_or(ServiceError::Internal)?;
                return answer(&self.state, message, Lookup::Hit, computed.track_hash());
            }
            let (track, vehicle, options, include) = checked(
                &self.state,
                request,
                encoded.len(),
                "raceline.v1.OptimizeRequest",
                input::optimize_request,
            )
            .await?;
            let (computed, lookup) = self
                .state
                .optimize(track, vehicle, options, include.detail())
                .await?;
            self.state.remember_answer(bytes, &computed, &include).await;
            let message = computed
                .optimize_proto(&include)
                .ok_or(ServiceError::Internal)?;
            answer(&self.state, message, lookup, computed.track_hash())
        }
        .await
        .map_err(|e| status_of(&e));
        log.finish(&result);
        result
    }

    type SweepStream = std::pin::Pin<
        Box<dyn tokio_stream::Stream<Item = Result<proto::SweepResponse, Status>> + Send>,
    >;

    async fn sweep(
        &self,
        request: Request<proto::SweepRequest>,
    ) -> Result<Response<Self::SweepStream>, Status> {
        let log = RpcLog::begin("/raceline.v1.Raceline/Sweep", &request);
        let result = async {
            let request = request.into_inner();
            let size = request.encoded_len();
            let (permit, track, options, variants, include) = checked(
                &self.state,
                request,
                size,
                "raceline.v1.SweepRequest",
                input::sweep_request,
            )
            .await?;
            let detail = include.detail();
            let (track_hash, rx) = self
                .state
                .sweep(
                    permit,
                    track,
                    options,
                    variants.vehicles,
                    detail,
                    move |i, vehicle, hash, result| {
                        let result = result.map_err(|e| proto::SweepError {
                            code: e.code().to_string(),
                            message: e.message(),
                            field: e.field_shown(),
                        });
                        convert::sweep_message(i, vehicle.params(), result, hash, &include)
                    },
                )
                .await?;
            let stream: Self::SweepStream = Box::pin(tokio_stream::StreamExt::map(rx, Ok));
            let mut response = Response::new(stream);
            if let Ok(v) = MetadataValue::try_from(track_hash.as_str()) {
                response.metadata_mut().insert(TRACK_HASH_HEADER, v);
            }
            Ok::<_, ServiceError>(response)
        }
        .await
        .map_err(|e| status_of(&e));
        log.finish(&result);
        result
    }

    async fn evaluate(
        &self,
        request: Request<proto::EvaluateRequest>,
    ) -> Result<Response<proto::EvaluateResponse>, Status> {
        let log = RpcLog::begin("/raceline.v1.Raceline/Evaluate", &request);
        let result = async {
            let request = request.into_inner();
            let size = request.encoded_len();
            let (line, track, vehicle, step_m, include) = checked(
                &self.state,
                request,
                size,
                "raceline.v1.EvaluateRequest",
                input::evaluate_request,
            )
            .await?;
            let (computed, lookup) = self.state.evaluate(line, track, vehicle, step_m).await?;
            let message = computed
                .evaluate_proto(&include)
                .ok_or(ServiceError::Internal)?;
            answer(&self.state, message, lookup, computed.track_hash())
        }
        .await
        .map_err(|e| status_of(&e));
        log.finish(&result);
        result
    }
}

/// Serve Raceline, health and reflection on `listener` until the drain starts, then finish
/// in-flight calls until it expires. Connection limits and timeouts: [`super::conn`] (the
/// handshake and idle timeouts, the cap) and [`super::body`] (the body deadline, the budget).
pub async fn serve(state: AppState, listener: TcpListener, drain: Drain) -> Result<(), ServeError> {
    let failed = |message: String| ServeError::Server {
        server: "grpc",
        message,
    };
    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_serving::<RacelineServer<RacelineService>>()
        .await;
    health
        .set_service_status("", tonic_health::ServingStatus::Serving)
        .await;
    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
        .build_v1()
        .map_err(|e| failed(e.to_string()))?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
        .build_v1alpha()
        .map_err(|e| failed(e.to_string()))?;
    let config = state.config().clone();
    let body_limits = BodyLimits::new(&state, drain.clone());
    let incoming = conn::grpc_incoming(listener, &state, &drain);
    let max_body = state.max_body_bytes();
    let raceline =
        RacelineServer::new(RacelineService::new(state)).max_decoding_message_size(max_body);
    let started = drain.signal();
    let signal = async move {
        started.await;
        health
            .set_not_serving::<RacelineServer<RacelineService>>()
            .await;
        health
            .set_service_status("", tonic_health::ServingStatus::NotServing)
            .await;
    };
    let seconds = Duration::from_secs;
    tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(seconds(config.grpc_keepalive_interval_s)))
        .http2_keepalive_timeout(Some(seconds(config.grpc_keepalive_timeout_s)))
        .max_concurrent_streams(config.grpc_max_streams)
        .http2_max_header_list_size(ServeConfig::MAX_GRPC_METADATA_BYTES)
        .initial_connection_window_size(ServeConfig::GRPC_WINDOW_BYTES)
        .initial_stream_window_size(ServeConfig::GRPC_WINDOW_BYTES)
        .http2_max_pending_accept_reset_streams(Some(ServeConfig::GRPC_MAX_PENDING_RESETS))
        .http2_max_local_error_reset_streams(Some(ServeConfig::GRPC_MAX_LOCAL_RESETS))
        .layer(GrpcBodyLimitsLayer(body_limits))
        .layer(RequestIdLayer)
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(raceline)
        .serve_with_incoming_shutdown(incoming, signal)
        .await
        .map_err(|e| failed(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_error_variant_has_a_grpc_code() {
        let cases = [
            (
                ServiceError::Core(Error::invalid("a", "b")),
                Code::InvalidArgument,
            ),
            (
                ServiceError::Core(Error::Infeasible {
                    message: "x".into(),
                }),
                Code::FailedPrecondition,
            ),
            (
                ServiceError::Core(Error::Solver {
                    message: "x".into(),
                }),
                Code::Internal,
            ),
            (
                ServiceError::Core(Error::DeadlineExceeded {
                    elapsed_ms: 1.0,
                    limit_ms: 1.0,
                }),
                Code::DeadlineExceeded,
            ),
            (
                ServiceError::Overloaded {
                    workers: 1,
                    queue: 0,
                    retry_after_s: 1,
                },
                Code::ResourceExhausted,
            ),
            (
                ServiceError::BodyTimeout { timeout_s: 1 },
                Code::DeadlineExceeded,
            ),
            (
                ServiceError::SweepTimeout { timeout_s: 1 },
                Code::DeadlineExceeded,
            ),
            (
                ServiceError::TooManySweeps {
                    limit: 1,
                    retry_after_s: 1,
                },
                Code::ResourceExhausted,
            ),
            (
                ServiceError::AnswerBudgetFull {
                    budget_bytes: 1,
                    retry_after_s: 1,
                },
                Code::ResourceExhausted,
            ),
            (
                ServiceError::BufferFull {
                    budget_bytes: 1,
                    retry_after_s: 1,
                },
                Code::ResourceExhausted,
            ),
            (
                ServiceError::PayloadTooLarge { limit_bytes: 1 },
                Code::ResourceExhausted,
            ),
            (
                ServiceError::TooManyConnections {
                    limit: 1,
                    retry_after_s: 1,
                },
                Code::ResourceExhausted,
            ),
            (ServiceError::ShuttingDown, Code::Unavailable),
            (
                ServiceError::UnsupportedMediaType {
                    content_type: "text/xml".into(),
                    accepted: "application/json".into(),
                },
                Code::InvalidArgument,
            ),
            (ServiceError::Internal, Code::Internal),
        ];
        for (e, code) in cases {
            assert_eq!(status_of(&e).code(), code, "{e}");
        }
        assert_eq!(
            status_of(&ServiceError::Internal).message(),
            "internal error; the request was not completed"
        );
    }
}
