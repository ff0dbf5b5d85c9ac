//! Wire conversions, both ways, in one module: a gRPC request → proto3 JSON for the one input
//! path ([`request_json`]; the proto's field names are the REST names), and a computed result
//! → its JSON document parts and its proto message ([`Computed`]), made once per result and
//! shared by every cache hit.

use std::sync::OnceLock;

use bytes::Bytes;
use prost::Message;
use prost_reflect::{DescriptorPool, DynamicMessage, SerializeOptions};
use serde_json::Value;

use super::errors::ServiceError;
use super::proto;
use super::service::{Include, Output};
use crate::cache::Weighted;
use crate::solution::{Evaluation, Excursion, Path, Solution, Timings, TrackView};

// ---- proto → the input path ---------------------------------------------------------------

fn descriptors() -> Option<&'static DescriptorPool> {
    static POOL: OnceLock<Option<DescriptorPool>> = OnceLock::new();
    POOL.get_or_init(|| DescriptorPool::decode(proto::FILE_DESCRIPTOR_SET).ok())
        .as_ref()
}

/// `message` (of the proto type `full_name`) as its proto3 JSON value: the REST request of
/// the same content, for [`super::input`]. Fields without presence are printed even when zero
/// (a track point at x = 0 is still a point); unset optional fields and messages are absent.
pub fn request_json<M: Message>(message: &M, full_name: &str) -> Result<Value, ServiceError> {
    let internal = |why: String| {
        tracing::error!(
            message = full_name,
            why,
            "cannot print a gRPC request as JSON"
        );
        ServiceError::Internal
    };
    let descriptor = descriptors()
        .and_then(|pool| pool.get_message_by_name(full_name))
        .ok_or_else(|| internal("no descriptor".into()))?;
    let dynamic = DynamicMessage::decode(descriptor.clone(), message.encode_to_vec().as_slice())
        .map_err(|e| internal(e.to_string()))?;
    let mut json = dynamic
        .serialize_with_options(
            serde_json::value::Serializer,
            &SerializeOptions::new().skip_default_fields(false),
        )
        .map_err(|e| internal(e.to_string()))?;
    wire_enums(&descriptor, &mut json);
    Ok(json)
}

/// Proto enum values as the REST document spells them: `OBJECTIVE_LAP_TIME` of enum
/// `Objective` is `"lap_time"`; the zero value (`…_UNSPECIFIED`) is the field left out, so
/// the default applies. Recurses into messages and lists.
fn wire_enums(descriptor: &prost_reflect::MessageDescriptor, json: &mut Value) {
    use prost_reflect::Kind;
    let Value::Object(map) = json else { return };
    for field in descriptor.fields() {
        let Some(value) = map.get_mut(field.json_name()) else {
            continue;
        };
        match field.kind() {
            Kind::Enum(e) => {
                let prefix = format!("{}_", screaming(e.name()));
                let wire = |v: &Value| match v.as_str() {
                    Some(name) if name.strip_prefix(&prefix) == Some("UNSPECIFIED") => None,
                    Some(name) => Some(Value::String(
                        name.strip_prefix(&prefix).unwrap_or(name).to_lowercase(),
                    )),
                    None => Some(v.clone()),
                };
                match wire(value) {
                    Some(v) => *value = v,
                    None => {
                        map.remove(field.json_name());
                    }
                }
            }
            Kind::Message(m) => match value {
                Value::Array(items) => items.iter_mut().for_each(|i| wire_enums(&m, i)),
                other => wire_enums(&m, other),
            },
            _ => {}
        }
    }
}

/// `LapTime` → `LAP_TIME`.
fn screaming(name: &str) -> String {
    let mut out = String::new();
    for (i, c) in name.chars().enumerate() {
        if c.is_uppercase() && i > 0 {
            out.push('_');
        }
        out.push(c.to_ascii_uppercase());
    }
    out
}

// ---- a result → both encodings ------------------------------------------------------------

fn encode<T: serde::Serialize>(value: &T) -> Bytes {
    Bytes::from(serde_json::to_vec(value).unwrap_or_else(|_| b"null".to_vec()))
}

/// A computed result, encoded once for both wires and shared (in an `Arc`) by every hit:
/// the JSON document is assembled from the stored per-part bytes, so a hit returns exactly
/// the bytes of the miss for the same `include`.
#[derive(Debug)]
pub struct Computed {
    track_hash: String,
    output: Output,
    json_parts: Vec<(String, Bytes)>,
    proto: ProtoDoc,
    weight: usize,
}

#[derive(Debug)]
enum ProtoDoc {
    Optimize(Box<proto::OptimizeResponse>),
    Evaluate(Box<proto::EvaluateResponse>),
}

impl Computed {
    /// `track` (an optimization's checked track) is the `track` part.
    pub(crate) fn new(track_hash: String, output: Output, track: Option<TrackView>) -> Computed {
        let value = match &output {
            Output::Optimize(s) => serde_json::to_value(s),
            Output::Evaluate(e) => serde_json::to_value(e),
        };
        let mut json_parts: Vec<(String, Bytes)> = match value {
            Ok(serde_json::Value::Object(map)) => {
                map.into_iter().map(|(k, v)| (k, encode(&v))).collect()
            }
            _ => Vec::new(),
        };
        // the parts only sent on request (not in the CLI's document)
        if let Output::Optimize(s) = &output {
            json_parts.push(("reference_path".into(), encode(&s.reference_path)));
        }
        if let Some(t) = &track {
            json_parts.push(("track".into(), encode(t)));
        }
        json_parts.sort_by(|a, b| a.0.cmp(&b.0));
        let proto = match &output {
            Output::Optimize(s) => {
                ProtoDoc::Optimize(Box::new(optimize_response(s, track.as_ref(), &track_hash)))
            }
            Output::Evaluate(e) => ProtoDoc::Evaluate(Box::new(evaluate_response(e, &track_hash))),
        };
        let json_bytes: usize = json_parts.iter().map(|(k, v)| k.len() + v.len()).sum();
        let proto_bytes = match &proto {
            ProtoDoc::Optimize(m) => m.encoded_len(),
            ProtoDoc::Evaluate(m) => m.encoded_len(),
        };
        // The core value and the prost message hold roughly the proto's payload each.
        let weight = json_bytes + 3 * proto_bytes + 512;
        Computed {
            track_hash,
            output,
            json_parts,
            proto,
            weight,
        }
    }

    /// blake3 of the checked track (or, for an evaluation without a track, of the line), hex.
    pub fn track_hash(&self) -> &str {
        &self.track_hash
    }

    /// The core result.
    pub fn output(&self) -> &Output {
        &self.output
    }

    /// The JSON result document: `track_hash` and the included parts, compact.
    pub fn json(&self, include: &Include) -> Bytes {
        let mut out = Vec::with_capacity(self.weight);
        out.extend_from_slice(b"{\"track_hash\":");
        out.extend_from_slice(
            serde_json::to_string(&self.track_hash)
                .unwrap_or_default()
                .as_bytes(),
        );
        for (name, bytes) in &self.json_parts {
            if include.wants(name) {
                out.push(b',');
                out.extend_from_slice(serde_json::to_string(name).unwrap_or_default().as_bytes());
                out.push(b':');
                out.extend_from_slice(bytes);
            }
        }
        out.push(b'}');
        Bytes::from(out)
    }

    /// The gRPC `OptimizeResponse` with only the included parts set.
    pub fn optimize_proto(&self, include: &Include) -> Option<proto::OptimizeResponse> {
        let ProtoDoc::Optimize(full) = &self.proto else {
            return None;
        };
        let mut m = (**full).clone();
        let keep = |name: &str| include.wants(name);
        if !keep("spline") {
            m.spline = None;
        }
        if !keep("path") {
            m.path = None;
        }
        if !keep("metrics") {
            m.metrics = None;
        }
        if !keep("reference") {
            m.reference = None;
        }
        if !keep("solver") {
            m.solver = None;
        }
        if !keep("timings_ms") {
            m.timings_ms = None;
        }
        if !keep("max_track_limit_violation_m") {
            m.max_track_limit_violation_m = None;
        }
        if !keep("min_edge_distance_m") {
            m.min_edge_distance_m = None;
        }
        if !keep("max_custom_limit_violation_m") {
            m.max_custom_limit_violation_m = None;
        }
        if !keep("reference_path") {
            m.reference_path = None;
        }
        if !keep("track") {
            m.track = None;
        }
        if !keep("track_limit_excursions") {
            m.track_limit_excursions.clear();
        }
        Some(m)
    }

    /// The gRPC `EvaluateResponse` with only the included parts set.
    pub fn evaluate_proto(&self, include: &Include) -> Option<proto::EvaluateResponse> {
        let ProtoDoc::Evaluate(full) = &self.proto else {
            return None;
        };
        let mut m = (**full).clone();
        if !include.wants("path") {
            m.path = None;
        }
        if !include.wants("metrics") {
            m.metrics = None;
        }
        if !include.wants("timings_ms") {
            m.timings_ms = None;
        }
        if !include.wants("max_track_limit_violation_m") {
            m.max_track_limit_violation_m = None;
        }
        if !include.wants("min_edge_distance_m") {
            m.min_edge_distance_m = None;
        }
        if !include.wants("track_limit_excursions") {
            m.track_limit_excursions.clear();
        }
        Some(m)
    }
}

impl Weighted for Computed {
    fn weight_bytes(&self) -> usize {
        self.weight
    }
}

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
        objective: objective(r.objective) as i32,
        lap_time_history_s: r.lap_time_history_s.clone(),
        reused: r.reused.clone(),
    }
}

/// The proto enum of an objective (exhaustive: a new one fails to compile here).
fn objective(o: crate::options::Objective) -> proto::Objective {
    use crate::options::Objective;
    match o {
        Objective::Curvature => proto::Objective::Curvature,
        Objective::LapTime => proto::Objective::LapTime,
    }
}

fn points(xy: &[[f64; 2]]) -> Vec<prost_types::ListValue> {
    xy.iter()
        .map(|[x, y]| prost_types::ListValue {
            values: vec![number(*x), number(*y)],
        })
        .collect()
}

fn excursions(list: &[Excursion]) -> Vec<proto::Excursion> {
    list.iter()
        .map(|e| proto::Excursion {
            s_start_m: e.s_start_m,
            s_end_m: e.s_end_m,
            max_excess_m: e.max_excess_m,
        })
        .collect()
}

fn track_view(t: &TrackView) -> proto::TrackView {
    proto::TrackView {
        closed: t.closed,
        points: t
            .points
            .iter()
            .map(|p| proto::TrackPoint {
                x_m: p.x_m,
                y_m: p.y_m,
                w_tr_right_m: p.w_tr_right_m,
                w_tr_left_m: p.w_tr_left_m,
            })
            .collect(),
        left_edge: points(&t.left_edge),
        right_edge: points(&t.right_edge),
    }
}

/// The full `OptimizeResponse` of a solution (`track`: the checked track's view).
pub fn optimize_response(
    s: &Solution,
    track: Option<&TrackView>,
    track_hash: &str,
) -> proto::OptimizeResponse {
    proto::OptimizeResponse {
        track_hash: track_hash.to_string(),
        spline: Some(proto::Spline {
            degree: s.spline.degree as u32,
            periodic: s.spline.periodic,
            knots: s.spline.knots.clone(),
            control_points: points(&s.spline.control_points),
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
        reference_path: Some(path(&s.reference_path)),
        track: track.map(track_view),
        track_limit_excursions: excursions(&s.track_limit_excursions),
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
        track_limit_excursions: excursions(&e.track_limit_excursions),
    }
}
