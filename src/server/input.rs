//! The one input path of both wires. A request arrives as a JSON value — REST's body, REST's
//! query string mapped through the schema's [`Field`] table, gRPC's message printed as proto3
//! JSON (whose field names are the REST names, see the proto) — and [`optimize_request`] or
//! [`evaluate_request`] turns it into checked core types, in one defined order:
//!
//! 1. the request's own keys (an unknown one is refused);
//! 2. `vehicle` (unknown fields, types, bounds);
//! 3. `options` (unknown fields, types, bounds, cross-field checks), then `include`;
//! 4. evaluate only: `line` / `spline`;
//! 5. `track` (types, then the track's own checks; a `track.hash` is looked up last).
//!
//! So a request with several errors gets the same first error on every wire.

use serde::Deserialize;
use serde_json::{Map, Value};

use super::errors::ServiceError;
use super::service::{
    sweep_parts, AppState, Include, KnownTrack, SweepPermit, TrackInput, EVALUATE_PARTS,
    OPTIMIZE_PARTS,
};
use crate::error::{Error, Result};
use crate::options::{EvaluateParams, Options, OptionsParams};
use crate::pipeline::{evaluate_step_m, Evaluand};
use crate::schema::{decode, decode_section, text_name, Field, Kind, Params};
use crate::solution::SplineDoc;
use crate::track::{Track, TrackPoint};
use crate::vehicle::{Vehicle, VehicleParams};

/// A checked optimize request.
pub type OptimizeInput = (KnownTrack, Vehicle, Options, Include);

/// A checked sweep request: the track, the options, the variants and each answer's parts.
pub type SweepInput = (
    SweepPermit,
    KnownTrack,
    Options,
    crate::sweep::Variants,
    Include,
);

/// A checked evaluate request: the line, its track (if given), the vehicle, the station step.
pub type EvaluateInput = (Evaluand, Option<Track>, Vehicle, f64, Include);

/// The keys of an optimize request.
const OPTIMIZE_KEYS: &[&str] = &["track", "vehicle", "options"];
/// The keys of a sweep request.
const SWEEP_KEYS: &[&str] = &["track", "vehicle", "options", "vary", "variants"];
/// The keys of an evaluate request.
const EVALUATE_KEYS: &[&str] = &["line", "spline", "track", "vehicle", "options"];

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TrackBody {
    #[serde(default)]
    points: Vec<TrackPoint>,
    /// Instead of the points: a previous answer's `track_hash`, served from this server's
    /// track store.
    #[serde(default)]
    hash: Option<String>,
    /// The points as TUM CSV text, parsed by the CLI's parser (for a browser's upload).
    #[serde(default)]
    csv: Option<String>,
    #[serde(default)]
    closed: Option<bool>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LinePoint {
    x_m: f64,
    y_m: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LineBody {
    #[serde(default)]
    points: Vec<LinePoint>,
    /// The points as CSV text (a raceline file), parsed by the CLI's parser.
    #[serde(default)]
    csv: Option<String>,
}

/// `points` or `csv` of `what` (`track` or `line`), exactly one; an empty `points` is absent
/// (proto3 cannot tell the two apart).
fn points_or_csv<P>(what: &str, points: Vec<P>, csv: Option<String>) -> Result<PointsOrCsv<P>> {
    match (points.is_empty(), csv) {
        (false, Some(_)) => Err(Error::invalid(
            format!("{what}.csv"),
            format!("give either {what}.points or {what}.csv, not both"),
        )),
        (_, Some(text)) => Ok(PointsOrCsv::Csv(text)),
        (_, None) => Ok(PointsOrCsv::Points(points)),
    }
}

enum PointsOrCsv<P> {
    Points(Vec<P>),
    Csv(String),
}

/// The request's members by name; a key outside `keys` is refused.
fn members(request: Value, keys: &[&str]) -> Result<Map<String, Value>> {
    let Value::Object(map) = request else {
        return Err(Error::invalid(
            "body",
            format!("must be a JSON object with members {}", keys.join(", ")),
        ));
    };
    if let Some(k) = map.keys().find(|k| !keys.contains(&k.as_str())) {
        return Err(Error::invalid(
            k.as_str(),
            format!("unknown field `{k}`, expected one of {}", keys.join(", ")),
        ));
    }
    Ok(map)
}

/// The checked options of a request and the part names its `options.include` lists (taken
/// out first: they are not an optimizer option).
fn options_and_include(mut options: Option<Value>) -> Result<(Options, Vec<String>)> {
    let include = take_include(&mut options)?;
    Ok((
        Options::new(decode_section::<OptionsParams>(options)?)?,
        include,
    ))
}

/// Take `include` out of an options object: a list of names or a comma-separated string.
fn take_include(options: &mut Option<Value>) -> Result<Vec<String>> {
    let Some(Value::Object(map)) = options else {
        return Ok(Vec::new());
    };
    match map.remove("include") {
        None | Some(Value::Null) => Ok(Vec::new()),
        Some(Value::String(s)) => Ok(vec![s]),
        Some(Value::Array(items)) => items
            .into_iter()
            .enumerate()
            .map(|(i, v)| match v {
                Value::String(s) => Ok(s),
                other => Err(Error::invalid(
                    format!("options.include[{i}]"),
                    format!("must be a part name, got {other}"),
                )),
            })
            .collect(),
        Some(other) => Err(Error::invalid(
            "options.include",
            format!("must be a list of part names, got {other}"),
        )),
    }
}

/// [`track`] of a request that must have one (optimize, sweep).
fn required_track(value: Option<Value>) -> Result<TrackInput> {
    match value {
        Some(value) => track(value),
        None => Err(Error::invalid(
            "track",
            "missing field `track`; send track.points",
        )),
    }
}

fn track(value: Value) -> Result<TrackInput> {
    let body: TrackBody = decode("track", value)?;
    if let Some(hash) = body.hash {
        // the hash names a checked track, its flag included: nothing else may come with it
        if !body.points.is_empty() || body.csv.is_some() || body.closed.is_some() {
            return Err(Error::invalid(
                "track.hash",
                "give either track.hash or the track itself (points or csv, and closed), not both",
            ));
        }
        return Ok(TrackInput::Hash(hash));
    }
    let closed = body.closed.unwrap_or(true);
    match points_or_csv("track", body.points, body.csv)? {
        PointsOrCsv::Points(points) => Track::with_closed(points, closed),
        PointsOrCsv::Csv(text) if closed => Track::from_csv(&text),
        PointsOrCsv::Csv(text) => Track::from_csv(&text)?.into_closed(false),
    }
    .map(TrackInput::Given)
}

/// An optimize request → checked track, vehicle, options and parts, in the module's order.
/// `include` (from a query string) overrides the body's `options.include`; `state` holds the
/// tracks a `track.hash` may name.
pub fn optimize_request(
    request: Value,
    include: Option<Vec<String>>,
    state: &AppState,
) -> std::result::Result<OptimizeInput, ServiceError> {
    let mut m = members(request, OPTIMIZE_KEYS)?;
    let vehicle = m.remove("vehicle");
    let options = m.remove("options");
    let body = m.remove("track");
    let (track, vehicle, options, include) =
        optimize_parts(vehicle, options, include, || required_track(body))?;
    Ok((state.resolve(track)?, vehicle, options, include))
}

/// The checks of an optimize request in the module's order, for a track that comes from
/// elsewhere than the JSON body (a CSV body, the demo circuit): `make_track` runs last.
pub fn optimize_parts<T>(
    vehicle: Option<Value>,
    options: Option<Value>,
    include: Option<Vec<String>>,
    make_track: impl FnOnce() -> Result<T>,
) -> Result<(T, Vehicle, Options, Include)> {
    let vehicle = Vehicle::new(decode_section::<VehicleParams>(vehicle)?)?;
    let (options, body_include) = options_and_include(options)?;
    let include = Include::parse(include.unwrap_or(body_include), OPTIMIZE_PARTS)?;
    Ok((make_track()?, vehicle, options, include))
}

/// A sweep request → its admission under `--max-sweeps` (first: a refused sweep costs
/// nothing), checked track, options, variants and parts, in the module's order (the base
/// vehicle as check 2; `vary` or `variants`, at most `--max-sweep-variants`, after
/// `include`). The parts default to `metrics`.
pub fn sweep_request(
    request: Value,
    include: Option<Vec<String>>,
    state: &AppState,
) -> std::result::Result<SweepInput, ServiceError> {
    use crate::sweep::{grid, grid_variants, list_variants};
    // before the variants are made: their memory is bounded by --max-sweeps
    let permit = state.admit_sweep()?;
    let mut m = members(request, SWEEP_KEYS)?;
    let base = decode_section::<VehicleParams>(m.remove("vehicle"))?;
    Vehicle::new(base.clone())?;
    let (options, body_include) = options_and_include(m.remove("options"))?;
    let mut names = include.unwrap_or(body_include);
    if names.is_empty() {
        names.push("metrics".into());
    }
    let include = Include::parse(names, &sweep_parts())?;
    let max = state.config().max_sweep_variants;
    let vary = m.remove("vary").filter(|v| !is_empty(v));
    let list = m.remove("variants").filter(|v| !is_empty(v));
    let variants = match (vary, list) {
        (Some(_), Some(_)) => {
            return Err(Error::invalid("variants", "give either vary or variants, not both").into())
        }
        (None, None) => {
            return Err(Error::invalid(
                "vary",
                "missing field `vary`; give vary (a grid) or variants (a list)",
            )
            .into())
        }
        (Some(vary), None) => grid_variants(&base, &grid(axes(vary)?, max)?)?,
        (None, Some(Value::Array(list))) => list_variants(&base, list, max)?,
        (None, Some(other)) => {
            return Err(Error::invalid(
                "variants",
                format!("must be a list of vehicle objects, got {other}"),
            )
            .into())
        }
    };
    let track = required_track(m.remove("track"))?;
    Ok((permit, state.resolve(track)?, options, variants, include))
}

/// An empty list or object: absent (proto3 prints an unset map or list so).
fn is_empty(v: &Value) -> bool {
    match v {
        Value::Null => true,
        Value::Array(a) => a.is_empty(),
        Value::Object(o) => o.is_empty(),
        _ => false,
    }
}

/// `vary`: field name → a list of numbers, `{"values": [...]}` or `{"from", "to", "step"}`.
fn axes(vary: Value) -> Result<Vec<(String, crate::sweep::Values)>> {
    use crate::sweep::Values;
    let Value::Object(map) = vary else {
        return Err(Error::invalid(
            "vary",
            format!("must be an object of vehicle field → values, got {vary}"),
        ));
    };
    let numbers = |field: &str, items: Vec<Value>| {
        items
            .into_iter()
            .enumerate()
            .map(|(i, v)| {
                v.as_f64().ok_or_else(|| {
                    Error::invalid(
                        format!("{field}[{i}]"),
                        format!("must be a number, got {v}"),
                    )
                })
            })
            .collect::<Result<Vec<f64>>>()
    };
    map.into_iter()
        .map(|(name, spec)| {
            let field = format!("vary.{name}");
            let values = match spec {
                Value::Array(items) => Values::List(numbers(&field, items)?),
                Value::Object(mut o) => {
                    let list = o.remove("values").filter(|v| !is_empty(v));
                    let mut part = |k: &str| -> Result<Option<f64>> {
                        match o.remove(k) {
                            None | Some(Value::Null) => Ok(None),
                            Some(v) => v.as_f64().map(Some).ok_or_else(|| {
                                Error::invalid(
                                    format!("{field}.{k}"),
                                    format!("must be a number, got {v}"),
                                )
                            }),
                        }
                    };
                    let range = (part("from")?, part("to")?, part("step")?);
                    if let Some(k) = o.keys().next() {
                        return Err(Error::invalid(
                            format!("{field}.{k}"),
                            format!("unknown field `{k}`, expected values, or from, to and step"),
                        ));
                    }
                    match (list, range) {
                        (Some(Value::Array(items)), (None, None, None)) => {
                            Values::List(numbers(&field, items)?)
                        }
                        (None, (Some(from), Some(to), Some(step))) => {
                            Values::Range { from, to, step }
                        }
                        _ => {
                            return Err(Error::invalid(
                                field,
                                "give values (a list), or from, to and step",
                            ))
                        }
                    }
                }
                other => {
                    return Err(Error::invalid(
                        field,
                        format!("must be a list of numbers or {{from, to, step}}, got {other}"),
                    ))
                }
            };
            Ok((name, values))
        })
        .collect()
}

/// An evaluate request → checked line, track, vehicle, step and parts, in the module's order
/// (`state`: as for [`optimize_request`]).
pub fn evaluate_request(
    request: Value,
    include: Option<Vec<String>>,
    state: &AppState,
) -> std::result::Result<EvaluateInput, ServiceError> {
    let mut m = members(request, EVALUATE_KEYS)?;
    let vehicle = Vehicle::new(decode_section::<VehicleParams>(m.remove("vehicle"))?)?;
    let mut options = m.remove("options");
    let body_include = take_include(&mut options)?;
    let options = decode_section::<EvaluateParams>(options)?;
    options.check_bounds()?;
    let include = Include::parse(include.unwrap_or(body_include), EVALUATE_PARTS)?;
    let line = m
        .remove("line")
        .map(|v| {
            let body = decode::<LineBody>("line", v)?;
            Ok::<_, Error>(match points_or_csv("line", body.points, body.csv)? {
                PointsOrCsv::Points(points) => points.into_iter().map(|p| [p.x_m, p.y_m]).collect(),
                PointsOrCsv::Csv(text) => crate::track::Line::from_csv(&text)?.points().to_vec(),
            })
        })
        .transpose()?;
    let spline = m
        .remove("spline")
        .map(|v| decode::<SplineDoc>("spline", v))
        .transpose()?;
    let line = Evaluand::one_of(line, spline)?;
    let track = m.remove("track").map(track).transpose()?;
    let track = track
        .map(|t| state.resolve(t).map(KnownTrack::into_track))
        .transpose()?;
    let step_m = evaluate_step_m(options.step_m, &line, track.as_ref());
    Ok((line, track, vehicle, step_m, include))
}

/// A field of `vehicle` or `options` by its query / flag name, with its section.
pub fn flat_field(name: &str) -> Option<(&'static str, &'static Field)> {
    VehicleParams::field(name)
        .map(|f| (VehicleParams::SECTION, f))
        .or_else(|| OptionsParams::field(name).map(|f| (OptionsParams::SECTION, f)))
}

/// The parameters a query string can set (every vehicle and option field a text can hold).
pub fn query_fields() -> impl Iterator<Item = &'static Field> {
    VehicleParams::FIELDS
        .iter()
        .chain(OptionsParams::FIELDS)
        .filter(|f| !matches!(f.kind, Kind::Spline))
}

/// A query string's vehicle and option parameters as a request's `vehicle` and `options`
/// members, each value parsed as its field's kind says (`section=START:END`, `limit=...`
/// repeatable); `extra` are the other parameters the caller takes itself.
pub fn query_members(
    pairs: &[(String, String)],
    extra: &[&'static str],
) -> Result<Map<String, Value>> {
    let mut sections: Map<String, Value> = Map::new();
    for (k, v) in pairs {
        if extra.contains(&k.as_str()) {
            continue;
        }
        let found = match k.as_str() {
            "limit" => OptionsParams::field("limits").map(|f| (OptionsParams::SECTION, f)),
            name => flat_field(name)
                .filter(|(_, f)| !matches!(f.kind, Kind::Spline | Kind::Limits { .. })),
        };
        let Some((section, field)) = found else {
            let names: Vec<&str> = extra
                .iter()
                .copied()
                .chain(query_fields().map(text_name))
                .collect();
            return Err(Error::invalid(
                format!("query.{k}"),
                format!(
                    "unknown query parameter {k}={v:?}; use {}",
                    names.join(", ")
                ),
            ));
        };
        let value = field
            .parse_text(v)
            .map_err(|m| Error::invalid(format!("query.{k}"), m))?;
        let object = sections
            .entry(section)
            .or_insert_with(|| Value::Object(Map::new()));
        if let Value::Object(object) = object {
            if matches!(field.kind, Kind::Limits { .. }) {
                let list = object
                    .entry(field.name)
                    .or_insert_with(|| Value::Array(Vec::new()));
                if let Value::Array(list) = list {
                    list.push(value);
                }
            } else {
                object.insert(field.name.to_string(), value);
            }
        }
    }
    Ok(sections)
}
