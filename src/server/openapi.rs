//! The OpenAPI 3.1 document of the REST adapter (`GET /openapi.json`) and its offline
//! reference page (`GET /docs`).
//!
//! The document is built with `serde_json` from the code's own tables, not written by hand:
//! the paths from the router's [`ROUTES`], the `vehicle`, `options` and evaluate `options`
//! schemas and every query parameter from the [`Params::FIELDS`] tables (type, description,
//! bounds from the [`Kind`], `enum` from a choice's names, defaults from
//! [`Params::defaults`]), the `include` names from [`OPTIMIZE_PARTS`] / [`EVALUATE_PARTS`],
//! the error statuses from [`status_of`]'s cases and the bounds of a track point from
//! [`crate::track`]'s constants. The result documents (`Solution`, `Evaluation` and their
//! parts) are spelled out here; `tests/it/openapi.rs` checks real answers against them field
//! by field, and CI's schemathesis run (`.ci/schemathesis.sh`) checks every operation.

use serde_json::{json, Map, Value};

use super::input::query_fields;
use super::request_id::{REQUEST_ID_HEADER, REQUEST_ID_MAX_CHARS, REQUEST_ID_PUNCTUATION};
use super::rest::{
    status_of, CACHE_HEADER, NDJSON, ROUTES, SWEEP_VARIANTS_HEADER, TRACK_HASH_HEADER,
};
use super::service::{sweep_parts, EVALUATE_PARTS, ON_REQUEST_PARTS, OPTIMIZE_PARTS};
use super::{ServeConfig, ServiceError};
use crate::error::Error;
use crate::options::{EvaluateParams, OptionsParams};
use crate::schema::{text_name, Field, Kind, Params};
use crate::track::{MAX_COORDINATE_M, MAX_HALF_WIDTH_M, MAX_POINTS, MIN_POINTS};
use crate::vehicle::VehicleParams;

/// The API reference page: one self-contained HTML file (no external script, style or font)
/// that fetches `/openapi.json` and renders its operations and schemas.
pub const REFERENCE_PAGE: &str = include_str!("docs.html");

/// `#/components/schemas/{name}`.
fn schema_ref(name: &str) -> Value {
    json!({ "$ref": format!("#/components/schemas/{name}") })
}

/// The JSON schema of a field's value, with its bound, choices and default.
fn field_schema(field: &Field, default: Option<&Value>) -> Value {
    let mut schema = match &field.kind {
        Kind::Number { range, unit } => {
            // the unit also as data, for forms built from this document (the workbench's)
            let mut s = json!({ "type": "number", "x-unit": unit });
            if let Some(r) = range {
                s["minimum"] = json!(r.start());
                s["maximum"] = json!(r.end());
            }
            s
        }
        Kind::Count { range } => {
            json!({ "type": "integer", "minimum": range.start(), "maximum": range.end() })
        }
        Kind::Choice(names) => json!({ "type": "string", "enum": names }),
        Kind::Section => schema_ref("Section"),
        Kind::Limits { max } => {
            json!({ "type": "array", "maxItems": max, "items": schema_ref("LimitOverride") })
        }
        Kind::Spline => schema_ref("SplineDoc"),
    };
    let mut description = field.text();
    if let Kind::Number { unit, .. } = &field.kind {
        description.push_str(&format!(" Unit: {unit}."));
    }
    if let Some(object) = schema.as_object_mut() {
        if object.contains_key("$ref") {
            // 3.1 allows siblings of $ref; keep them to the description
            object.insert("description".into(), Value::from(description));
            return schema;
        }
        object.insert("description".into(), Value::from(description));
        if let Some(d) = default.filter(|d| !d.is_null()) {
            object.insert("default".into(), d.clone());
        }
    }
    schema
}

/// A request section's object schema from its field table; `include` adds the parts list.
fn params_schema<P: Params>(description: &str, include: Option<&[&str]>) -> Value {
    let defaults = P::defaults();
    let mut properties = Map::new();
    for field in P::FIELDS {
        properties.insert(
            field.name.to_string(),
            field_schema(field, defaults.get(field.name)),
        );
    }
    if let Some(parts) = include {
        properties.insert("include".into(), include_schema(parts));
    }
    json!({
        "type": "object",
        "description": description,
        "additionalProperties": false,
        "properties": properties,
    })
}

/// What `include` defaults to, in words.
fn default_parts() -> String {
    format!("every part but {}", ON_REQUEST_PARTS.join(" and "))
}

/// `include`: which top-level parts of the document to return (default: all). The service
/// also takes one comma-separated string; documented as the list only, since schemathesis 4's
/// coverage phase fails on a `oneOf` here.
fn include_schema(parts: &[&str]) -> Value {
    json!({
        "description": format!("Top-level parts of the result document to return (besides \
                        track_hash); one string of comma-separated names is also accepted. \
                        Default: {}.", default_parts()),
        "type": "array",
        "items": { "type": "string", "enum": parts },
    })
}

/// A number with a description.
fn number(description: &str) -> Value {
    json!({ "type": "number", "description": description })
}

/// What `fine_lap_time_s` of a lap-time start (or refinement) is.
fn fine_lap() -> String {
    format!(
        "Its line's lap time at stations {} times finer than metrics.lap_time_s's (at least {} m apart), s: the lap the starts and a refinement are ranked by, so that a line fast only between its stations does not win.",
        crate::solution::LAP_RANKING_SUBDIVISION,
        crate::options::STEP_RANGE_M.start()
    )
}

/// An array of numbers with a description.
fn numbers(description: &str) -> Value {
    json!({ "type": "array", "items": { "type": "number" }, "description": description })
}

/// An integer count with a description.
fn count(description: &str) -> Value {
    json!({ "type": "integer", "minimum": 0, "description": description })
}

/// An object whose every listed property is required (more may be added in later versions).
fn object(description: &str, properties: Value) -> Value {
    let required: Vec<String> = properties
        .as_object()
        .map(|p| p.keys().cloned().collect())
        .unwrap_or_default();
    json!({
        "type": "object",
        "description": description,
        "properties": properties,
        "required": required,
    })
}

/// A lap-time start (or refinement) left out: its control points (`points`), its error's code
/// (one of [`crate::pipeline::left_out_codes`]) and message.
fn left_out(description: &str, points: &str) -> Value {
    object(
        description,
        json!({
            "control_points": count(points),
            "error": { "type": "string", "enum": crate::pipeline::left_out_codes(), "description": "The code of its error, as an answer of that start alone would carry it in error.code." },
            "message": { "type": "string", "description": "Its error's message." },
        }),
    )
}

/// An input object: every listed property required but those in `optional`, no other.
fn input_object(description: &str, properties: Value, optional: &[&str]) -> Value {
    let mut schema = object(description, properties);
    if let Some(required) = schema["required"].as_array_mut() {
        required.retain(|name| !optional.contains(&name.as_str().unwrap_or("")));
    }
    schema["additionalProperties"] = Value::Bool(false);
    schema
}

fn coordinate(description: &str) -> Value {
    json!({
        "type": "number",
        "minimum": -MAX_COORDINATE_M,
        "maximum": MAX_COORDINATE_M,
        "description": description,
    })
}

fn half_width(description: &str) -> Value {
    json!({
        "type": "number",
        "exclusiveMinimum": 0,
        "maximum": MAX_HALF_WIDTH_M,
        "description": description,
    })
}

/// Every component schema.
fn schemas() -> Value {
    let metrics = object(
        "Metrics of one line under one vehicle.",
        json!({
            "lap_time_s": number("Lap time, s."),
            "length_m": number("Line length, m."),
            "avg_speed_mps": number("length / lap time, m/s."),
            "max_speed_mps": number("Highest station speed, m/s."),
            "min_speed_mps": number("Lowest station speed, m/s."),
            "max_lat_accel_mps2": number("max |v² κ|, m/s²."),
            "max_accel_mps2": number("Largest longitudinal acceleration, m/s²."),
            "max_brake_mps2": number("Largest deceleration as a positive magnitude, m/s²."),
            "kappa_sq_integral": number("Σ κ_j² Δs_j over the stations, rad²/m."),
            "max_abs_kappa_radpm": number("max |κ|, rad/m."),
        }),
    );
    let path = object(
        "A discretized line, one entry per station, in TUM's names and conventions.",
        json!({
            "s_m": numbers("Arc length from the start, m."),
            "x_m": numbers("x, m."),
            "y_m": numbers("y, m."),
            "psi_rad": numbers("Heading, 0 = north (+y), positive counter-clockwise, in (−π, π]."),
            "kappa_radpm": numbers("Curvature, positive in left turns, rad/m."),
            "vx_mps": numbers("Speed, m/s."),
            "ax_mps2": numbers("Longitudinal acceleration towards the next station, m/s²."),
            "n_m": numbers("Signed lateral offset from the track's centre line, positive left, m."),
        }),
    );
    let timings = object(
        "Wall-clock per stage, ms.",
        json!({
            "fit": number("Reference fit, knot placement and stations, ms."),
            "qp": number("All QP formulation, solves and dense checks, ms."),
            "qss": number("Resampling, velocity profiles and metrics, ms."),
            "total": number("Everything, ms."),
        }),
    );
    let mut solver = object(
        "What the solver did.",
        json!({
            "status": { "type": "string", "description": "How the iterations ended (a snake_case name, e.g. converged or max_iterations)." },
            "qp_count": count("QP solves, screening rounds included."),
            "qp_fallbacks": count("QPs the banded interior-point method handed to Clarabel (breakdown, no convergence, or infeasible rows); 0 on a well-posed track."),
            "iterations": count("Iterations: Gauss–Newton (re-linearizations), then lap-time ones."),
            "objective": { "type": "string", "enum": crate::options::Objective::NAMES, "description": "What the loop minimized (options.objective)." },
            "variables": count("QP decision variables."),
            "constraints": count("Track-limit rows in the last QP."),
            "candidate_constraints": count("Candidate track-limit rows."),
            "objective_history": numbers("True ∫κ² ds after each accepted iteration, the reference first."),
            "qp_solve_ms": numbers("Wall-clock of each QP, ms."),
            "reused": { "type": "array", "items": { "type": "string", "enum": crate::pipeline::REUSED_STAGES }, "description": "Stages taken from the service's stage cache instead of computed (line: the optimized spline of an earlier request that differed only in what the line does not depend on, e.g. the acceleration limits; curvature_line: under the lap-time objective, the minimum-curvature line of the same track, clearance and options, which the lap-time iterations continue from, every further start from its own curvature line too); empty when everything was computed." },
            "lap_time_history_s": numbers("With the lap_time objective: the QSS lap time on the cost stations of the minimum-curvature line, then after each accepted lap-time iteration, s (empty otherwise)."),
            "lap_time_starts": {
                "type": "array",
                "description": "With the lap_time objective and more than one start (options.lap_time_starts): each start that ran, in start order, with its line (its refinement's where that answered); the one marked chosen answers, and the rest of this report is its own (empty otherwise).",
                "items": object(
                    "One start: the curvature line and the lap-time iterations at one control-point count, then its refinement at twice the count where that is faster.",
                    json!({
                        "control_points": count("Spline control points of this start's line (twice the start's count when its refinement answered)."),
                        "lap_time_s": number("Its line's lap time, evaluated as metrics.lap_time_s is, s."),
                        "fine_lap_time_s": number(&fine_lap()),
                        "max_track_limit_violation_m": number("Its line's largest excursion beyond the clearance to an edge, m."),
                        "qp_count": count("QP solves of this start, its curvature loop's and its refinement's included."),
                        "chosen": { "type": "boolean", "description": "Whether this start's line is the answer: the fastest (by fine_lap_time_s) of those within 1 cm of the limits (the least outside, when none is)." },
                    }),
                ),
            },
            "lap_time_starts_left_out": {
                "type": "array",
                "description": "With the lap_time objective and more than one start: each start that gave no line (the request's own included, when another start gave one), in start order, and why (no line fits at its control-point count, a check refuses its problem, or its QP failed); when no start gives a line, the request's own start's error is the answer's (empty otherwise).",
                "items": left_out("A lap-time start that gave no line.", "Spline control points of the start."),
            },
            "lap_time_refine_left_out": left_out(
                "With the lap_time objective and options.lap_time_refine_iterations above 0: the chosen start's refinement when it gave no line (too few stations per control point at twice the start's count, no line fits, or its QP failed), and why; the start's own line answers (absent when the refinement ran, or was not asked for).",
                "Spline control points of the refinement.",
            ),
            "lap_time_refine": object(
                "With the lap_time objective and options.lap_time_refine_iterations above 0: the chosen start's refinement (every start is refined), the lap-time iterations from its line with twice its control points (absent when none ran).",
                json!({
                    "control_points": count("Spline control points of the refinement."),
                    "lap_time_s": number("Its line's lap time, evaluated as metrics.lap_time_s is, s."),
                    "fine_lap_time_s": number(&fine_lap()),
                    "max_track_limit_violation_m": number("Its line's largest excursion beyond the clearance to an edge, m."),
                    "qp_count": count("QP solves of the refinement."),
                    "chosen": { "type": "boolean", "description": "Whether the refined line is the answer (faster by fine_lap_time_s within 1 cm of the limits than the start's own); the rest of this report is then its own." },
                }),
            ),
        }),
    );
    // present only when a refinement ran, or when one gave no line
    if let Some(required) = solver["required"].as_array_mut() {
        required.retain(|name| name != "lap_time_refine" && name != "lap_time_refine_left_out");
    }
    let spline = input_object(
        "A cubic B-spline: periodic (closed tracks, S+1 knots) or clamped (open tracks, S+4 \
         knots with the first and last repeated four times); the parameter is metres of chord \
         length.",
        json!({
            "degree": { "type": "integer", "const": 3, "description": "Always 3." },
            "periodic": { "type": "boolean", "description": "Whether the spline is periodic (closed track)." },
            "knots": numbers("Knot vector, m."),
            "control_points": {
                "type": "array",
                "description": "Control points [x_m, y_m].",
                "items": { "type": "array", "items": { "type": "number" }, "minItems": 2, "maxItems": 2 },
            },
        }),
        &[],
    );
    let xy_list = |description: &str| {
        json!({
            "type": "array",
            "description": description,
            "items": { "type": "array", "items": { "type": "number" }, "minItems": 2, "maxItems": 2 },
        })
    };
    let excursions = json!({
        "type": "array",
        "description": "Where the line leaves the track limits by more than 1 cm, at its stations, in order (one over the start line first); empty when it holds them (and without a track).",
        "items": object("A stretch of consecutive stations outside the limits.", json!({
            "s_start_m": number("The first station outside, m along the line."),
            "s_end_m": number("The last station outside, m along the line (below s_start_m when it wraps)."),
            "max_excess_m": number("The largest excess over the stretch, m."),
        })),
    });
    let mut optimize_document = object(
        "The result of optimize: `raceline optimize --json` plus track_hash. With `include`, \
         only the chosen parts are present.",
        json!({
            "track_hash": { "type": "string", "description": "blake3 of the checked track points, hex." },
            "spline": schema_ref("SplineDoc"),
            "path": schema_ref("Path"),
            "metrics": schema_ref("Metrics"),
            "reference": object("The reference (centre) line's result.", json!({ "metrics": schema_ref("Metrics") })),
            "solver": schema_ref("SolverReport"),
            "timings_ms": schema_ref("Timings"),
            "max_track_limit_violation_m": number("Largest intrusion of the final spline into the band of half the width plus the margin along the input edges (dense 0.1 m check), m; 0 when it holds."),
            "min_edge_distance_m": number("Smallest distance from the line to an input edge on the same check, m."),
            "max_custom_limit_violation_m": number("With options.limits: the largest excursion beyond the custom ranges, m."),
            "track_limit_excursions": excursions.clone(),
            "reference_path": { "$ref": "#/components/schemas/Path", "description": "Only when include names it: the reference line discretized like path." },
            "track": object("Only when include names it: the checked track, for drawing.", json!({
                "closed": { "type": "boolean", "description": "Whether the track is a closed circuit." },
                "points": { "type": "array", "items": schema_ref("TrackPoint"), "description": "The centre-line points with their widths (send them back as track.points)." },
                "left_edge": xy_list("The left edge [x_m, y_m]."),
                "right_edge": xy_list("The right edge [x_m, y_m]."),
            })),
        }),
    );
    optimize_document["required"] = json!(["track_hash"]);
    let mut evaluate_document = object(
        "The result of evaluate, plus track_hash. With `include`, only the chosen parts are present.",
        json!({
            "track_hash": { "type": "string", "description": "blake3 of the checked track (or, without a track, of the line), hex." },
            "path": schema_ref("Path"),
            "metrics": schema_ref("Metrics"),
            "timings_ms": schema_ref("Timings"),
            "max_track_limit_violation_m": { "type": ["number", "null"], "description": "As in optimize, when a track was given." },
            "min_edge_distance_m": { "type": ["number", "null"], "description": "As in optimize, when a track was given." },
            "track_limit_excursions": excursions,
        }),
    );
    evaluate_document["required"] = json!(["track_hash"]);
    let points = |item: &str, description: &str| {
        json!({
            "type": "array",
            "items": schema_ref(item),
            "minItems": MIN_POINTS,
            "maxItems": MAX_POINTS,
            "description": description,
        })
    };
    json!({
        "Vehicle": params_schema::<VehicleParams>("Vehicle parameters; every field is optional.", None),
        "Options": params_schema::<OptionsParams>("Optimizer options; every field is optional.", Some(OPTIMIZE_PARTS)),
        "EvaluateOptions": params_schema::<EvaluateParams>("Options of evaluate; every field is optional.", Some(EVALUATE_PARTS)),
        "TrackPoint": input_object("One raw track point.", json!({
            "x_m": coordinate("x on the centre line, m."),
            "y_m": coordinate("y on the centre line, m."),
            "w_tr_right_m": half_width("Distance to the right edge along the normal, m."),
            "w_tr_left_m": half_width("Distance to the left edge along the normal, m."),
        }), &[]),
        "Track": input_object("A track: closed (a circuit, the default) or open (a road segment); its points, or the same as TUM CSV text in csv.", json!({
            "points": points("TrackPoint", "The centre line with its widths, in driving order."),
            "csv": { "type": "string", "description": "Instead of points: TUM CSV text (x_m,y_m,w_tr_right_m,w_tr_left_m, or x, y, total width), parsed as the CLI parses a file." },
            "hash": { "type": "string", "pattern": "^[0-9a-f]{64}$", "description": "Instead of points or csv (and closed): a previous answer's track_hash, served from this server's track store; a 404 unknown_track when it does not hold it (never sent here, or evicted): send the points again." },
            "closed": { "type": "boolean", "default": true, "description": "false: an open road segment." },
        }), &["closed", "csv", "hash"]),
        "LinePoint": input_object("A point of a line to evaluate.", json!({
            "x_m": coordinate("x, m."),
            "y_m": coordinate("y, m."),
        }), &[]),
        "Line": input_object("A closed line to evaluate: its points, or the same as CSV text in csv.", json!({
            "points": points("LinePoint", "The line's points in driving order."),
            "csv": { "type": "string", "description": "Instead of points: CSV text whose # header names x_m and y_m (a TUM raceline file), else x and y in the first two columns." },
        }), &["csv"]),
        "SplineDoc": spline,
        "Section": input_object("A stretch of the lap between two stations along the base line, m; s_start_m > s_end_m wraps past the start line.", json!({
            "s_start_m": number("Where the section starts, m along the base line."),
            "s_end_m": number("Where it ends, m along the base line."),
        }), &[]),
        "LimitOverride": input_object("An admissible lateral range over a section: offsets from the centre line, positive left, right_m < left_m.", json!({
            "s_start_m": number("Where the override starts, m along the base line."),
            "s_end_m": number("Where it ends, m along the base line (wraps when below s_start_m)."),
            "left_m": number("Largest offset to the left of the centre line, m."),
            "right_m": number("Smallest offset (to the right when negative), m."),
        }), &[]),
        "OptimizeRequest": input_object("An optimize request.", json!({
            "track": schema_ref("Track"),
            "vehicle": schema_ref("Vehicle"),
            "options": schema_ref("Options"),
        }), &["vehicle", "options"]),
        "Axis": {
            "description": "The values of one grid axis: a list of numbers, {values}, or {from, to, step} (to inclusive).",
            "type": ["array", "object"],
            "items": { "type": "number" },
            "properties": {
                "values": { "type": "array", "items": { "type": "number" } },
                "from": { "type": "number" },
                "to": { "type": "number" },
                "step": { "type": "number", "exclusiveMinimum": 0 },
            },
            "additionalProperties": false,
        },
        "SweepRequest": {
            "type": "object",
            // "exactly one of vary and variants" is the service's check (a 400), as for evaluate
            "description": format!("A sweep: one track and options, and either vary (a grid over number fields of the vehicle: axes in the vehicle's field order, the last fastest) or variants (a list, each the vehicle fields it changes); at most --max-sweep-variants (default {}) variants. options.include picks each line's parts (default metrics).", crate::sweep::DEFAULT_MAX_VARIANTS),
            "additionalProperties": false,
            "required": ["track"],
            "properties": {
                "track": schema_ref("Track"),
                "vehicle": schema_ref("Vehicle"),
                "options": schema_ref("Options"),
                "vary": {
                    "type": "object",
                    "description": "Vehicle field → its values.",
                    "propertyNames": { "enum": crate::sweep::number_fields() },
                    "additionalProperties": schema_ref("Axis"),
                },
                "variants": { "type": "array", "items": schema_ref("Vehicle") },
            },
        },
        "SweepLine": {
            "type": "object",
            "description": "One line of a sweep's answer: the variant's index and whole vehicle, and exactly one of its result (an optimize document with the included parts) and its error.",
            "properties": {
                "index": { "type": "integer", "minimum": 0 },
                "vehicle": schema_ref("Vehicle"),
                "result": schema_ref("OptimizeDocument"),
                "error": schema_ref("ErrorDetail"),
            },
            "required": ["index", "vehicle"],
            "oneOf": [{ "required": ["result"] }, { "required": ["error"] }],
        },
        "EvaluateRequest": {
            "type": "object",
            // "exactly one of line and spline" is the service's check (a 400 naming them), not a
            // oneOf here: schemathesis 4's coverage phase fails on a oneOf of `required`s
            "description": "An evaluate request: exactly one of line and spline (else a 400), optionally the track it runs on.",
            "additionalProperties": false,
            "properties": {
                "line": schema_ref("Line"),
                "spline": schema_ref("SplineDoc"),
                "track": schema_ref("Track"),
                "vehicle": schema_ref("Vehicle"),
                "options": schema_ref("EvaluateOptions"),
            },
        },
        "Metrics": metrics,
        "Path": path,
        "Timings": timings,
        "SolverReport": solver,
        "OptimizeDocument": optimize_document,
        "EvaluateDocument": evaluate_document,
        "Error": object("Every error answer.", json!({ "error": schema_ref("ErrorDetail") })),
        "ErrorDetail": object("What failed: in an error answer, or a sweep's line for a variant that failed.", json!({
            "code": { "type": "string", "description": "A stable machine-readable code (invalid_input, infeasible, deadline_exceeded, overloaded, …)." },
            "message": { "type": "string", "description": "What failed, with the offending value, and how to fix it." },
            "field": { "type": ["string", "null"], "description": "The offending input field (e.g. options.step_m), if any." },
        })),
        "Status": object("A probe's answer.", json!({
            "status": { "type": "string", "enum": ["alive", "ready", "busy", "draining"] },
        })),
    })
}

/// What a 503 says: the errors that pass with time share it.
const BUSY: &str = "Overloaded (the queue full at the request's first job, never at a later one; the body or answer budget; the connection or sweep cap) or draining; retry after Retry-After seconds.";

/// What each error status means, from one representative [`ServiceError`] per status (so a
/// status here is one [`status_of`] gives).
fn error_statuses() -> Vec<(u16, &'static str)> {
    let invalid = || Error::invalid("body", "");
    let cases: [(ServiceError, &str); 10] = [
        (
            ServiceError::UnknownTrack {
                hash: String::new(),
            },
            "track.hash names no track this server holds (never sent here, or evicted); send the points again.",
        ),
        (
            ServiceError::Core(invalid()),
            "Malformed or out-of-range input; `field` names it.",
        ),
        (
            ServiceError::BodyTimeout { timeout_s: 0 },
            "The request body did not arrive within --body-timeout-s (the connection is then closed).",
        ),
        (
            ServiceError::PayloadTooLarge { limit_bytes: 0 },
            "The request body is larger than --max-body-mb.",
        ),
        (
            ServiceError::UnsupportedMediaType {
                content_type: String::new(),
                accepted: String::new(),
            },
            "A content type the operation does not read (optimize: application/json or text/csv; evaluate and sweep: application/json), or a charset other than UTF-8.",
        ),
        (
            ServiceError::Core(Error::Infeasible {
                message: String::new(),
            }),
            "A well-formed problem without a solution (e.g. a track too narrow for the vehicle).",
        ),
        (
            ServiceError::Internal,
            "The solver failed on valid input, or a bug; not worth retrying.",
        ),
        (
            ServiceError::ShuttingDown,
            BUSY,
        ),
        (
            ServiceError::Core(Error::DeadlineExceeded {
                elapsed_ms: 0.0,
                limit_ms: 0.0,
            }),
            "The job ran past --job-timeout-ms.",
        ),
        (
            ServiceError::TooManyConnections {
                limit: 0,
                retry_after_s: 0,
            },
            BUSY,
        ),
    ];
    let mut statuses: Vec<(u16, &str)> = cases
        .iter()
        .map(|(e, what)| (status_of(e).as_u16(), *what))
        .collect();
    statuses.sort();
    statuses.dedup_by_key(|(status, _)| *status);
    statuses
}

/// The error responses of an operation, for the `statuses` that apply to it.
fn error_responses(responses: &mut Map<String, Value>, statuses: &[u16]) {
    for (status, what) in error_statuses() {
        if !statuses.contains(&status) {
            continue;
        }
        let mut response = json!({
            "description": what,
            "content": { "application/json": { "schema": schema_ref("Error") } },
        });
        if status == 503 {
            response["headers"] = json!({ "Retry-After": {
                "description": "Seconds to wait before retrying.",
                "schema": { "type": "integer" },
            }});
        }
        responses.insert(status.to_string(), response);
    }
}

/// The query parameters of a CSV body or the GET form: every vehicle and option field a text
/// can hold, from the field tables; `limit` repeats.
fn query_parameters(csv_only: bool) -> Vec<Value> {
    let number = r"-?[0-9]+(\.[0-9]+)?";
    let mut parameters: Vec<Value> = query_fields()
        .map(|field| {
            let section = if VehicleParams::field(field.name).is_some_and(|f| f == field) {
                VehicleParams::defaults()
            } else {
                OptionsParams::defaults()
            };
            let schema = match field.kind {
                Kind::Section => json!({
                    "type": "string",
                    "pattern": format!("^{number}:{number}$"),
                    "description": "START:END, metres along the base line.",
                }),
                Kind::Limits { max } => json!({
                    "type": "array",
                    "maxItems": max,
                    "items": { "type": "string", "pattern": format!("^{number}:{number}:{number}:{number}$") },
                    "description": "START:END:LEFT:RIGHT in metres, once per override.",
                }),
                _ => field_schema(field, section.get(field.name)),
            };
            let mut description = field.text();
            if csv_only {
                description.push_str(" Only with a text/csv body.");
            }
            json!({
                "name": text_name(field),
                "in": "query",
                "required": false,
                "description": description,
                "schema": schema,
                "style": "form",
                "explode": true,
            })
        })
        .collect();
    let mut closed = json!({
        "name": "closed",
        "in": "query",
        "required": false,
        "description": "false: the track is an open road segment.",
        "schema": { "type": "boolean", "default": true },
    });
    if csv_only {
        closed["description"] =
            json!("false: the CSV track is an open road segment. Only with a text/csv body.");
    }
    parameters.push(closed);
    parameters
}

/// `include`, `format` and `view`: the query parameters every optimize form takes.
fn picture_parameters(parts: &[&str]) -> Vec<Value> {
    vec![
        include_parameter(parts),
        json!({
            "name": "format",
            "in": "query",
            "required": false,
            "description": "svg: answer with a picture (image/svg+xml) instead of the document; also chosen by Accept: image/svg+xml.",
            "schema": { "type": "string", "enum": ["json", "svg"], "default": "json" },
        }),
        json!({
            "name": "view",
            "in": "query",
            "required": false,
            "description": "With format=svg: map (the track map coloured by speed) or profile (speed and curvature against distance).",
            "schema": { "type": "string", "enum": ["map", "profile"], "default": "map" },
        }),
    ]
}

fn include_parameter(parts: &[&str]) -> Value {
    json!({
        "name": "include",
        "in": "query",
        "required": false,
        "description": format!("Top-level parts of the document to return (repeatable, or comma-separated); overrides options.include. Default: {}.", default_parts()),
        "schema": { "type": "array", "items": { "type": "string", "enum": parts } },
        "style": "form",
        "explode": true,
    })
}

/// A response header's documentation: its description and a schema of `kind`.
fn header(description: &str, kind: &str) -> Value {
    json!({ "description": description, "schema": { "type": kind } })
}

/// The `headers` of a response, by the names the router sends them under.
fn headers<const N: usize>(list: [(&str, Value); N]) -> Value {
    Value::Object(list.into_iter().map(|(k, v)| (k.to_string(), v)).collect())
}

/// The result cache's header: hit or miss.
fn cache_header() -> (&'static str, Value) {
    let mut doc = header("hit or miss", "string");
    doc["schema"]["enum"] = json!(["hit", "miss"]);
    (CACHE_HEADER, doc)
}

/// The request id every answer carries ([`super::request_id`]).
fn request_id_header() -> (&'static str, Value) {
    let doc = header(
        &format!(
            "The request's id, as its log line names it: the client's own {REQUEST_ID_HEADER} \
             where it has 1 to {REQUEST_ID_MAX_CHARS} ASCII letters, digits or \
             {REQUEST_ID_PUNCTUATION}, else a new one (32 hex digits; an unusable id is \
             replaced, not refused)."
        ),
        "string",
    );
    (REQUEST_ID_HEADER, doc)
}

/// The 200 of an optimize form: the document, or with `format=svg` the picture.
fn optimize_ok() -> Value {
    json!({
        "description": format!("The result document (or with format=svg the picture). {CACHE_HEADER} says hit or miss."),
        "headers": headers([cache_header(), (TRACK_HASH_HEADER, header("The document's track_hash.", "string"))]),
        "content": {
            "application/json": { "schema": schema_ref("OptimizeDocument") },
            "image/svg+xml": { "schema": { "type": "string" } },
        },
    })
}

/// The operation `method` on `path` (lower-case method), or `None` if it is not described.
fn operation(path: &str, method: &str) -> Option<Value> {
    let mut responses = Map::new();
    let op = match (path, method) {
        ("/v1/optimize", "post") => {
            responses.insert("200".into(), optimize_ok());
            error_responses(
                &mut responses,
                &[400, 404, 408, 413, 415, 422, 500, 503, 504],
            );
            let mut parameters = picture_parameters(OPTIMIZE_PARTS);
            parameters.extend(query_parameters(true));
            json!({
                "operationId": "optimize",
                "summary": "Optimize the racing line of a track",
                "description": "A JSON body (track, vehicle, options), or a TUM CSV body \
                    (x_m,y_m,w_tr_right_m,w_tr_left_m; Content-Type: text/csv) with the vehicle \
                    and options as query parameters. With a JSON body the query may hold only \
                    include, format and view.",
                "parameters": parameters,
                "requestBody": {
                    "required": true,
                    "content": {
                        "application/json": { "schema": schema_ref("OptimizeRequest") },
                        "text/csv": { "schema": { "type": "string", "description": "TUM CSV: x_m,y_m,w_tr_right_m,w_tr_left_m, one point a line; a # header line is skipped." }, "example": csv_example() },
                    },
                },
            })
        }
        ("/v1/optimize", "get") => {
            responses.insert("200".into(), optimize_ok());
            error_responses(&mut responses, &[400, 422, 500, 503, 504]);
            let mut parameters = picture_parameters(OPTIMIZE_PARTS);
            parameters.extend(query_parameters(false));
            json!({
                "operationId": "optimizeDemo",
                "summary": "Optimize the built-in demo circuit",
                "description": "The query's vehicle and options as for a CSV body; ?format=svg opens in a browser.",
                "parameters": parameters,
            })
        }
        ("/v1/evaluate", "post") => {
            responses.insert(
                "200".into(),
                json!({
                    "description": "The evaluation document.",
                    "headers": headers([cache_header()]),
                    "content": { "application/json": { "schema": schema_ref("EvaluateDocument") } },
                }),
            );
            error_responses(
                &mut responses,
                &[400, 404, 408, 413, 415, 422, 500, 503, 504],
            );
            json!({
                "operationId": "evaluate",
                "summary": "Evaluate a given line (points or a spline) under a vehicle",
                "parameters": [include_parameter(EVALUATE_PARTS)],
                "requestBody": {
                    "required": true,
                    "content": { "application/json": { "schema": schema_ref("EvaluateRequest"), "example": evaluate_example() } },
                },
            })
        }
        ("/v1/sweep", "post") => {
            responses.insert(
                "200".into(),
                json!({
                    "description": format!("One JSON line (SweepLine) per variant, in the sweep's order, streamed as they are computed. {SWEEP_VARIANTS_HEADER} says how many follow. A sweep past --sweep-timeout-s (default {} s), or whose answers find no room in --max-answer-mb (the first at once, a later chunk after a job timeout's wait), ends with a line whose error (deadline_exceeded, answer_budget_full) is that of the first variant left out; a stream that ends earlier still (the server shutting down) has fewer lines.", ServeConfig::DEFAULT_SWEEP_TIMEOUT_S),
                    "headers": headers([
                        (SWEEP_VARIANTS_HEADER, header("The number of variants.", "integer")),
                        (TRACK_HASH_HEADER, header("The track's hash.", "string")),
                    ]),
                    "content": ndjson_content(),
                }),
            );
            error_responses(
                &mut responses,
                &[400, 404, 408, 413, 415, 422, 500, 503, 504],
            );
            json!({
                "operationId": "sweep",
                "summary": "One track under many vehicles, answered as a stream of lines",
                "parameters": [include_parameter(&sweep_parts())],
                "requestBody": {
                    "required": true,
                    "content": { "application/json": { "schema": schema_ref("SweepRequest"), "example": sweep_example() } },
                },
            })
        }
        ("/healthz", "get") => {
            responses.insert(
                "200".into(),
                json_response("The process is alive.", schema_ref("Status")),
            );
            json!({ "operationId": "healthz", "summary": "Liveness" })
        }
        ("/readyz", "get") => {
            responses.insert(
                "200".into(),
                json_response("Ready for work.", schema_ref("Status")),
            );
            responses.insert(
                "503".into(),
                json_response(
                    "Draining, or every worker busy and the queue full.",
                    schema_ref("Status"),
                ),
            );
            json!({ "operationId": "readyz", "summary": "Readiness" })
        }
        ("/metrics", "get") => {
            responses.insert(
                "200".into(),
                json!({
                    "description": "Prometheus text exposition.",
                    "content": { "text/plain": { "schema": { "type": "string" } } },
                }),
            );
            json!({ "operationId": "metrics", "summary": "Prometheus metrics" })
        }
        ("/openapi.json", "get") => {
            responses.insert(
                "200".into(),
                json_response("This document.", json!({ "type": "object" })),
            );
            json!({ "operationId": "openapi", "summary": "This OpenAPI 3.1 document" })
        }
        ("/docs", "get") => {
            responses.insert(
                "200".into(),
                json!({
                    "description": "A self-contained HTML page rendering this document.",
                    "content": { "text/html": { "schema": { "type": "string" } } },
                }),
            );
            json!({ "operationId": "docs", "summary": "The API reference page" })
        }
        ("/", "get") => {
            responses.insert(
                "200".into(),
                json!({
                    "description": "The racing-line workbench: a single page that loads only /workbench/* and this API.",
                    "content": { "text/html": { "schema": { "type": "string" } } },
                }),
            );
            json!({ "operationId": "workbench", "summary": "The browser workbench" })
        }
        ("/workbench/{asset}", "get") => {
            responses.insert(
                "200".into(),
                json!({
                    "description": "One of the workbench's embedded files.",
                    "content": {
                        "text/javascript": { "schema": { "type": "string" } },
                        "text/css": { "schema": { "type": "string" } },
                    },
                }),
            );
            responses.insert(
                "404".into(),
                json_response("No such file.", schema_ref("Error")),
            );
            json!({
                "operationId": "workbenchAsset",
                "summary": "A file of the workbench",
                "parameters": [{
                    "name": "asset",
                    "in": "path",
                    "required": true,
                    "schema": { "type": "string", "enum": super::workbench::names() },
                }],
            })
        }
        _ => return None,
    };
    let mut op = op;
    // every answer of the router, an error included, carries the request id
    for response in responses.values_mut() {
        let (name, doc) = request_id_header();
        response["headers"][name] = doc;
    }
    op["responses"] = Value::Object(responses);
    Some(op)
}

/// The example track: a circle of radius 50 m, 10 m wide, 16 points (small enough to solve in
/// milliseconds, so schemathesis's examples phase checks real answers). Given for the CSV body
/// and evaluate; an example on the optimize JSON body trips schemathesis 4's coverage phase
/// (an internal error), and the Rust tests send that body themselves.
fn example_points() -> Vec<[f64; 4]> {
    (0..16)
        .map(|i| {
            let a = f64::from(i) / 16.0 * std::f64::consts::TAU;
            let round = |v: f64| (v * 1e3).round() / 1e3;
            [round(50.0 * a.cos()), round(50.0 * a.sin()), 5.0, 5.0]
        })
        .collect()
}

fn csv_example() -> Value {
    let lines: Vec<String> = example_points()
        .iter()
        .map(|[x, y, r, l]| format!("{x},{y},{r},{l}"))
        .collect();
    Value::from(format!(
        "# x_m,y_m,w_tr_right_m,w_tr_left_m\n{}\n",
        lines.join("\n")
    ))
}

fn evaluate_example() -> Value {
    let line: Vec<Value> = example_points()
        .iter()
        .map(|[x, y, _, _]| json!({ "x_m": x, "y_m": y }))
        .collect();
    json!({ "line": { "points": line }, "options": { "step_m": 5.0 } })
}

fn ndjson_content() -> Value {
    let mut content = Map::new();
    content.insert(NDJSON.into(), json!({ "schema": schema_ref("SweepLine") }));
    Value::Object(content)
}

fn sweep_example() -> Value {
    let track: Vec<Value> = example_points()
        .iter()
        .map(|[x, y, r, l]| json!({ "x_m": x, "y_m": y, "w_tr_right_m": r, "w_tr_left_m": l }))
        .collect();
    json!({ "track": { "points": track }, "vary": { "accel_mps2": [8.0, 10.0] } })
}

fn json_response(description: &str, schema: Value) -> Value {
    json!({ "description": description, "content": { "application/json": { "schema": schema } } })
}

/// The OpenAPI 3.1 document of every route of the REST router.
pub fn document() -> Value {
    let mut paths = Map::new();
    for route in ROUTES {
        let mut item = Map::new();
        for method in route.methods {
            let method = method.to_ascii_lowercase();
            if let Some(op) = operation(route.path, &method) {
                item.insert(method, op);
            }
        }
        paths.insert(route.path.to_string(), Value::Object(item));
    }
    json!({
        "openapi": "3.1.0",
        "info": {
            "title": "raceline",
            "version": env!("CARGO_PKG_VERSION"),
            "description": "Minimum-curvature racing lines. Errors are {error: {code, message, field}}; \
                an unknown path answers 404 and a method a path does not serve 405, both with that \
                document. The same service speaks gRPC (raceline.v1.Raceline) on its own port.",
            "license": { "name": "Apache-2.0", "identifier": "Apache-2.0" },
        },
        "paths": paths,
        "components": { "schemas": schemas() },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_route_method_has_an_operation() {
        for route in ROUTES {
            for method in route.methods {
                assert!(
                    operation(route.path, &method.to_ascii_lowercase()).is_some(),
                    "{method} {} has no operation",
                    route.path
                );
            }
        }
    }

    #[test]
    fn error_statuses_are_the_ones_status_of_gives() {
        let statuses: Vec<u16> = error_statuses().iter().map(|(s, _)| *s).collect();
        assert_eq!(statuses, [400, 404, 408, 413, 415, 422, 500, 503, 504]);
    }

    #[test]
    fn counts_are_integers_and_numbers_are_numbers() {
        let doc = document();
        let options = &doc["components"]["schemas"]["Options"]["properties"];
        assert_eq!(options["iterations"]["type"], "integer");
        assert_eq!(options["tolerance"]["type"], "number");
        assert_eq!(options["iterations"]["default"], 6);
    }
}
