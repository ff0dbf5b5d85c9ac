//! The gRPC adapter (tonic): `raceline.v1.Raceline` next to the standard health service
//! (`grpc.health.v1`) and server reflection (v1 and v1alpha) from the compiled descriptor set.
//!
//! Like the REST adapter it only converts: proto → checked core types, [`AppState`], then the
//! [`Computed`](super::service::Computed) → proto. [`status_of`] is its one error mapping. The
//! response metadata `x-raceline-cache` says `hit` or `miss`.

use std::time::{Duration, Instant};

use tokio::net::TcpListener;
use tonic::metadata::MetadataValue;
use tonic::{Code, Request, Response, Status};

use super::body::{BodyLimits, GrpcBodyLimitsLayer};
use super::conn;
use super::errors::ServiceError;
use super::proto::raceline_server::{Raceline, RacelineServer};
use super::proto::{self};
use super::service::{AppState, Include, EVALUATE_PARTS, OPTIMIZE_PARTS};
use super::shutdown::Drain;
use super::{telemetry, ServeError};
use crate::cache::Lookup;
use crate::error::Error;
use crate::options::{LimitOverride, Options, OptionsParams, Section};
use crate::pipeline::{evaluate_step_m, Evaluand};
use crate::solution::{Evaluation, Path, Solution, SplineDoc, Timings};
use crate::track::{Track, TrackPoint};
use crate::vehicle::{Vehicle, VehicleParams};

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
        | ServiceError::TooManyConnections { .. } => Code::ResourceExhausted,
        ServiceError::ShuttingDown => Code::Unavailable,
        ServiceError::BodyTimeout { .. } => Code::DeadlineExceeded,
        ServiceError::UnsupportedMediaType { .. } => Code::InvalidArgument,
        ServiceError::Internal => Code::Internal,
    };
    let mut status = Status::new(code, error.to_string());
    let md = status.metadata_mut();
    if let Ok(v) = MetadataValue::try_from(error.code()) {
        md.insert("x-raceline-error-code", v);
    }
    if let Some(field) = error.field() {
        if let Ok(v) = MetadataValue::try_from(field) {
            md.insert("x-raceline-error-field", v);
        }
    }
    if let Some(retry_after_s) = error.retry_after_s() {
        md.insert("retry-after", MetadataValue::from(retry_after_s));
    }
    status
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

fn with_cache_header<T>(message: T, lookup: Lookup, track_hash: &str) -> Response<T> {
    let mut response = Response::new(message);
    if let Ok(v) = MetadataValue::try_from(track_hash) {
        response.metadata_mut().insert("x-raceline-track-hash", v);
    }
    response.metadata_mut().insert(
        "x-raceline-cache",
        MetadataValue::from_static(lookup.header_value()),
    );
    response
}

fn log_rpc<T>(method: &'static str, start: Instant, result: &Result<Response<T>, Status>) {
    let seconds = start.elapsed().as_secs_f64();
    let (code, cache) = match result {
        Ok(r) => (
            Code::Ok,
            r.metadata()
                .get("x-raceline-cache")
                .and_then(|v| v.to_str().ok())
                .unwrap_or("-")
                .to_string(),
        ),
        Err(s) => (s.code(), "-".to_string()),
    };
    tracing::info!(api = "grpc", method, status = ?code, latency_ms = seconds * 1e3, cache, "request");
    telemetry::record_request("grpc", method.to_string(), format!("{code:?}"), seconds);
}

#[tonic::async_trait]
impl Raceline for RacelineService {
    async fn optimize(
        &self,
        request: Request<proto::OptimizeRequest>,
    ) -> Result<Response<proto::OptimizeResponse>, Status> {
        let start = Instant::now();
        let result = async {
            let (track, vehicle, options, include) = optimize_input(request.into_inner())?;
            let (computed, lookup) = self.state.optimize(track, vehicle, options).await?;
            let message = computed
                .optimize_proto(&include)
                .ok_or(ServiceError::Internal)?;
            Ok::<_, ServiceError>(with_cache_header(message, lookup, computed.track_hash()))
        }
        .await
        .map_err(|e| status_of(&e));
        log_rpc("/raceline.v1.Raceline/Optimize", start, &result);
        result
    }

    async fn evaluate(
        &self,
        request: Request<proto::EvaluateRequest>,
    ) -> Result<Response<proto::EvaluateResponse>, Status> {
        let start = Instant::now();
        let result = async {
            let (line, track, vehicle, step_m, include) = evaluate_input(request.into_inner())?;
            let (computed, lookup) = self.state.evaluate(line, track, vehicle, step_m).await?;
            let message = computed
                .evaluate_proto(&include)
                .ok_or(ServiceError::Internal)?;
            Ok::<_, ServiceError>(with_cache_header(message, lookup, computed.track_hash()))
        }
        .await
        .map_err(|e| status_of(&e));
        log_rpc("/raceline.v1.Raceline/Evaluate", start, &result);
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
        .layer(GrpcBodyLimitsLayer(body_limits))
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(raceline)
        .serve_with_incoming_shutdown(incoming, signal)
        .await
        .map_err(|e| failed(e.to_string()))
}

// ---- proto → core -------------------------------------------------------------------------

fn track_points(track: proto::Track) -> Vec<TrackPoint> {
    track
        .points
        .into_iter()
        .map(|p| TrackPoint {
            x_m: p.x_m,
            y_m: p.y_m,
            w_tr_right_m: p.w_tr_right_m,
            w_tr_left_m: p.w_tr_left_m,
        })
        .collect()
}

fn checked_track(track: proto::Track) -> Result<Track, Error> {
    let closed = track.closed.unwrap_or(true);
    Track::with_closed(track_points(track), closed)
}

fn vehicle_params(v: Option<proto::Vehicle>) -> Result<VehicleParams, Error> {
    let mut p = VehicleParams::default();
    let Some(v) = v else { return Ok(p) };
    let set = |dst: &mut f64, src: Option<f64>| {
        if let Some(x) = src {
            *dst = x;
        }
    };
    set(&mut p.accel_mps2, v.accel_mps2);
    set(&mut p.brake_mps2, v.brake_mps2);
    set(&mut p.lat_left_mps2, v.lat_left_mps2);
    set(&mut p.lat_right_mps2, v.lat_right_mps2);
    set(&mut p.v_max_mps, v.v_max_mps);
    set(&mut p.vehicle_width_m, v.vehicle_width_m);
    set(&mut p.margin_m, v.margin_m);
    if let Some(t) = v.traction {
        p.traction = t.parse()?;
    }
    Ok(p)
}

fn options_params(o: &proto::Options) -> Result<OptionsParams, Error> {
    let mut p = OptionsParams {
        step_m: o.step_m,
        control_points: o.control_points.map(|n| n as usize),
        control_spacing_m: o.control_spacing_m,
        ..Default::default()
    };
    if let Some(k) = &o.knots {
        p.knots = k.parse()?;
    }
    if let Some(k) = &o.parameterization {
        p.parameterization = k.parse()?;
    }
    if let Some(k) = &o.linearization {
        p.linearization = k.parse()?;
    }
    if let Some(n) = o.iterations {
        p.iterations = n as usize;
    }
    if let Some(x) = o.tolerance {
        p.tolerance = x;
    }
    if let Some(x) = o.trust_region_m {
        p.trust_region_m = x;
    }
    p.section = o.section.map(|s| Section {
        s_start_m: s.s_start_m,
        s_end_m: s.s_end_m,
    });
    p.limits = o
        .limits
        .iter()
        .map(|l| LimitOverride {
            s_start_m: l.s_start_m,
            s_end_m: l.s_end_m,
            left_m: l.left_m,
            right_m: l.right_m,
        })
        .collect();
    p.initial_spline = o.initial_spline.as_ref().map(spline_doc).transpose()?;
    p.start_speed_mps = o.start_speed_mps;
    p.end_speed_mps = o.end_speed_mps;
    Ok(p)
}

/// A proto spline as the core's document; each control point must be two numbers.
fn spline_doc(s: &proto::Spline) -> Result<SplineDoc, Error> {
    let control_points = s
        .control_points
        .iter()
        .enumerate()
        .map(|(i, list)| {
            let xy: Vec<f64> = list
                .values
                .iter()
                .filter_map(|v| match v.kind {
                    Some(prost_types::value::Kind::NumberValue(x)) => Some(x),
                    _ => None,
                })
                .collect();
            match xy[..] {
                [x, y] if list.values.len() == 2 => Ok([x, y]),
                _ => Err(Error::invalid(
                    format!("options.initial_spline.control_points[{i}]"),
                    format!(
                        "must be two numbers [x_m, y_m], got {} values",
                        list.values.len()
                    ),
                )),
            }
        })
        .collect::<Result<Vec<_>, Error>>()?;
    Ok(SplineDoc {
        degree: s.degree as usize,
        periodic: s.periodic,
        knots: s.knots.clone(),
        control_points,
    })
}

fn optimize_input(request: proto::OptimizeRequest) -> Result<OptimizeInput, Error> {
    let track = request
        .track
        .ok_or_else(|| Error::invalid("track", "missing; send track.points"))?;
    // The cheap checks first, the track last (the same order as REST).
    let vehicle = Vehicle::new(vehicle_params(request.vehicle)?)?;
    let options = request.options.unwrap_or_default();
    let include = Include::parse(&options.include, OPTIMIZE_PARTS)?;
    let options = Options::new(options_params(&options)?)?;
    Ok((checked_track(track)?, vehicle, options, include))
}

type OptimizeInput = (Track, Vehicle, Options, Include);

type EvaluateInput = (Evaluand, Option<Track>, Vehicle, f64, Include);

fn evaluate_input(request: proto::EvaluateRequest) -> Result<EvaluateInput, Error> {
    let spline = request.spline.as_ref().map(spline_doc).transpose()?;
    let line = Evaluand::one_of(
        request
            .line
            .map(|l| l.points.into_iter().map(|p| [p.x_m, p.y_m]).collect()),
        spline,
    )?;
    let vehicle = Vehicle::new(vehicle_params(request.vehicle)?)?;
    let options = request.options.unwrap_or_default();
    let include = Include::parse(&options.include, EVALUATE_PARTS)?;
    let track = request.track.map(checked_track).transpose()?;
    let step_m = evaluate_step_m(options.step_m, &line, track.as_ref());
    Ok((line, track, vehicle, step_m, include))
}

// ---- core → proto -------------------------------------------------------------------------

fn path(p: &Path) -> proto::Path {
    proto::Path {
        s_m: p.s_m.clone(),
        x_m: p.x_m.clone(),
        y_m: p.y_m.clone(),
        psi_rad: p.psi_rad.clone(),
        kappa_radpm: p.kappa_radpm.clone(),
        vx_mps: p.vx_mps.clone(),
        ax_mps2: p.ax_mps2.clone(),
        n_m: p.n_m.clone(),
    }
}

fn metrics(m: &crate::metrics::Metrics) -> proto::Metrics {
    proto::Metrics {
        lap_time_s: m.lap_time_s,
        length_m: m.length_m,
        avg_speed_mps: m.avg_speed_mps,
        max_speed_mps: m.max_speed_mps,
        min_speed_mps: m.min_speed_mps,
        max_lat_accel_mps2: m.max_lat_accel_mps2,
        max_accel_mps2: m.max_accel_mps2,
        max_brake_mps2: m.max_brake_mps2,
        kappa_sq_integral: m.kappa_sq_integral,
        max_abs_kappa_radpm: m.max_abs_kappa_radpm,
    }
}

fn timings(t: &Timings) -> proto::Timings {
    proto::Timings {
        fit: t.fit,
        qp: t.qp,
        qss: t.qss,
        total: t.total,
    }
}

fn number(x: f64) -> prost_types::Value {
    prost_types::Value {
        kind: Some(prost_types::value::Kind::NumberValue(x)),
    }
}

/// The solver report, its status as the proto enum (the one conversion of
/// [`SolverStatus`](crate::solution::SolverStatus): exhaustive, no `_` arm).
fn solver_report(r: &crate::solution::SolverReport) -> proto::SolverReport {
    use crate::solution::SolverStatus;
    let status = match r.status {
        SolverStatus::Converged => proto::SolverStatus::Converged,
        SolverStatus::NoDescent => proto::SolverStatus::NoDescent,
        SolverStatus::StalledRepair { .. } => proto::SolverStatus::StalledRepair,
        SolverStatus::RepairUnfinished { .. } => proto::SolverStatus::RepairUnfinished,
        SolverStatus::MaxIterations => proto::SolverStatus::MaxIterations,
    };
    proto::SolverReport {
        status: status as i32,
        excess_m: r.status.excess_m(),
        qp_count: r.qp_count as u32,
        iterations: r.iterations as u32,
        variables: r.variables as u32,
        constraints: r.constraints as u32,
        candidate_constraints: r.candidate_constraints as u32,
        objective_history: r.objective_history.clone(),
        qp_solve_ms: r.qp_solve_ms.clone(),
    }
}

/// The full `OptimizeResponse` of a solution.
pub fn optimize_response(s: &Solution, track_hash: &str) -> proto::OptimizeResponse {
    proto::OptimizeResponse {
        track_hash: track_hash.to_string(),
        spline: Some(proto::Spline {
            degree: s.spline.degree as u32,
            periodic: s.spline.periodic,
            knots: s.spline.knots.clone(),
            control_points: s
                .spline
                .control_points
                .iter()
                .map(|[x, y]| prost_types::ListValue {
                    values: vec![number(*x), number(*y)],
                })
                .collect(),
        }),
        path: Some(path(&s.path)),
        metrics: Some(metrics(&s.metrics)),
        reference: Some(proto::Reference {
            metrics: Some(metrics(&s.reference.metrics)),
        }),
        solver: Some(solver_report(&s.solver)),
        timings_ms: Some(timings(&s.timings_ms)),
        max_track_limit_violation_m: Some(s.max_track_limit_violation_m),
        min_edge_distance_m: Some(s.min_edge_distance_m),
        max_custom_limit_violation_m: s.max_custom_limit_violation_m,
    }
}

/// The full `EvaluateResponse` of an evaluation.
pub fn evaluate_response(e: &Evaluation, track_hash: &str) -> proto::EvaluateResponse {
    proto::EvaluateResponse {
        track_hash: track_hash.to_string(),
        path: Some(path(&e.path)),
        metrics: Some(metrics(&e.metrics)),
        timings_ms: Some(timings(&e.timings_ms)),
        max_track_limit_violation_m: e.max_track_limit_violation_m,
        min_edge_distance_m: e.min_edge_distance_m,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_error_has_a_code() {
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
                ServiceError::BufferFull {
                    budget_bytes: 1,
                    retry_after_s: 1,
                },
                Code::ResourceExhausted,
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
