//! One contract: the schema's tables ([`raceline::schema`]) are what every wire accepts.
//!
//! - a request with several errors gets the same first error over REST and gRPC (the one
//!   input path, in its one order);
//! - the proto's `Vehicle`, `Options` and `EvaluateOptions` messages have exactly the
//!   schema's fields (plus `include`), so the gRPC request prints to the REST body;
//! - the proto's comments state the schema's defaults;
//! - every field of the tables is accepted as a query parameter with a CSV body.

use std::collections::BTreeMap;

use prost::Message;
use prost_reflect::{DescriptorPool, DynamicMessage};
use raceline::options::{EvaluateParams, OptionsParams};
use raceline::schema::{Kind, Params};
use raceline::server::proto;
use raceline::vehicle::VehicleParams;
use serde_json::{json, Value};

use super::harness::{config, post_json, request, start, track_csv, track_json, track_points};

fn pool() -> DescriptorPool {
    DescriptorPool::decode(proto::FILE_DESCRIPTOR_SET).unwrap()
}

/// A REST body as the gRPC request of the same content (proto3 JSON → message).
fn as_proto<M: Message + Default>(body: &Value, full_name: &str) -> M {
    let desc = pool().get_message_by_name(full_name).unwrap();
    let dynamic = DynamicMessage::deserialize(desc, body.clone())
        .unwrap_or_else(|e| panic!("{body} is not a {full_name}: {e}"));
    M::decode(dynamic.encode_to_vec().as_slice()).unwrap()
}

/// `(field, message)` of the first error of both wires.
async fn first_errors(
    s: &super::harness::Server,
    path: &str,
    body: &Value,
) -> ((String, String), (String, String)) {
    let reply = post_json(s.http, path, body).await;
    assert_eq!(
        reply.status,
        400,
        "{:?}",
        String::from_utf8_lossy(&reply.body)
    );
    let e = &reply.json()["error"];
    let rest = (
        e["field"].as_str().unwrap_or("").to_string(),
        e["message"].as_str().unwrap().to_string(),
    );
    let mut client = s.grpc_client().await;
    let status = if path.ends_with("optimize") {
        client
            .optimize(as_proto::<proto::OptimizeRequest>(
                body,
                "raceline.v1.OptimizeRequest",
            ))
            .await
            .unwrap_err()
    } else {
        client
            .evaluate(as_proto::<proto::EvaluateRequest>(
                body,
                "raceline.v1.EvaluateRequest",
            ))
            .await
            .unwrap_err()
    };
    assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status:?}");
    let field = status
        .metadata()
        .get("x-raceline-error-field")
        .map(|v| v.to_str().unwrap().to_string())
        .unwrap_or_default();
    (rest, (field, status.message().to_string()))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_with_several_errors_gets_the_same_first_error_on_both_wires() {
    let s = start(config(1, 4)).await;
    let bad_track = json!({"points": [{"x_m": 0, "y_m": 0, "w_tr_right_m": 1, "w_tr_left_m": 1}]});
    let good_track = track_json(&track_points());
    let line =
        json!({"points": [{"x_m": 0, "y_m": 0}, {"x_m": 1, "y_m": 0}, {"x_m": 1, "y_m": 1}]});
    let spline = json!({"degree": 3, "periodic": true, "knots": [0, 1, 2, 3, 4],
                        "control_points": [[0, 0], [1, 0], [1, 1], [0, 1]]});
    // (path, body, the field the first error must name): each body breaks every later
    // stage too, so a different order on either wire names a different field.
    let cases = [
        (
            "/v1/optimize",
            json!({"track": bad_track, "vehicle": {"accel_mps2": -1},
                   "options": {"step_m": 0, "include": ["nope"]}}),
            "vehicle.accel_mps2",
        ),
        (
            "/v1/optimize",
            json!({"track": bad_track, "options": {"step_m": 0, "include": ["nope"]}}),
            "options.step_m",
        ),
        (
            "/v1/optimize",
            json!({"track": bad_track, "options": {"include": ["nope"], "iterations": 3}}),
            "options.include",
        ),
        (
            "/v1/optimize",
            json!({"track": bad_track, "options": {"control_points": 40, "control_spacing_m": 20}}),
            "options.control_points",
        ),
        (
            "/v1/optimize",
            // types before bounds: the unknown name, not the out-of-range speed
            json!({"track": good_track, "vehicle": {"traction": "square", "v_max_mps": 0},
                   "options": {"knots": "random"}}),
            "vehicle.traction",
        ),
        (
            "/v1/evaluate",
            json!({"line": line, "spline": spline, "track": bad_track,
                   "vehicle": {"margin_m": -1}, "options": {"step_m": 0}}),
            "vehicle.margin_m",
        ),
        (
            "/v1/evaluate",
            json!({"line": line, "spline": spline, "track": bad_track,
                   "options": {"step_m": 0, "include": ["nope"]}}),
            "options.step_m",
        ),
        (
            "/v1/evaluate",
            json!({"line": line, "spline": spline, "track": bad_track,
                   "options": {"include": ["nope"]}}),
            "options.include",
        ),
    ];
    for (path, body, field) in cases {
        let (rest, grpc) = first_errors(&s, path, &body).await;
        assert_eq!(rest.0, field, "REST {path} {body}: {}", rest.1);
        assert_eq!(rest, grpc, "{path} {body}");
    }
    s.stop().await;
}

/// The names of a proto message's fields.
fn proto_fields(full_name: &str) -> Vec<String> {
    let desc = pool().get_message_by_name(full_name).unwrap();
    let mut names: Vec<String> = desc.fields().map(|f| f.json_name().to_string()).collect();
    names.sort();
    names
}

fn schema_fields<P: Params>(extra: &[&str]) -> Vec<String> {
    let mut names: Vec<String> = P::FIELDS
        .iter()
        .map(|f| f.name.to_string())
        .chain(extra.iter().map(|s| s.to_string()))
        .collect();
    names.sort();
    names
}

#[test]
fn the_proto_messages_have_exactly_the_schema_fields() {
    assert_eq!(
        proto_fields("raceline.v1.Vehicle"),
        schema_fields::<VehicleParams>(&[])
    );
    assert_eq!(
        proto_fields("raceline.v1.Options"),
        schema_fields::<OptionsParams>(&["include"])
    );
    assert_eq!(
        proto_fields("raceline.v1.EvaluateOptions"),
        schema_fields::<EvaluateParams>(&["include"])
    );
}

/// The comment above each field of the proto message `message`, by field name, from the
/// proto's source (what a gRPC client's generated code shows).
fn proto_comments(message: &str) -> BTreeMap<String, String> {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/proto/raceline/v1/raceline.proto"
    );
    let text = std::fs::read_to_string(path).unwrap();
    let mut comments = BTreeMap::new();
    let mut lines = text.lines().map(str::trim);
    lines
        .by_ref()
        .find(|l| l.strip_prefix("message ") == Some(&format!("{message} {{")))
        .unwrap_or_else(|| panic!("the proto has no message {message}"));
    let mut comment = String::new();
    for line in lines.take_while(|l| *l != "}") {
        if let Some(c) = line.strip_prefix("//") {
            comment.push_str(c.trim());
            comment.push(' ');
        } else if let Some((declaration, _)) = line.split_once(" = ") {
            let name = declaration.split_whitespace().last().unwrap_or_default();
            comments.insert(name.to_string(), std::mem::take(&mut comment));
        }
    }
    comments
}

/// The default a proto comment states: the value after "default " (`(default 10)`, `(count;
/// default 6)`, `(default OBJECTIVE_CURVATURE; …)`), or the quoted choice that "(default)"
/// follows (`"ellipse" (default)`).
fn stated_default(comment: &str) -> Option<String> {
    if let Some(at) = comment.find("\" (default)") {
        let before = &comment[..at];
        return Some(before[before.rfind('"')? + 1..].to_string());
    }
    let rest = &comment[comment.find("default ")? + "default ".len()..];
    let value = rest
        .split(|c: char| !(c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | '+' | '_')))
        .next()?;
    // an enum's value is named for the enum (`OBJECTIVE_CURVATURE` is `curvature`)
    Some(match value.split_once('_') {
        Some((prefix, name)) if prefix.chars().all(|c| c.is_ascii_uppercase()) => {
            name.to_ascii_lowercase()
        }
        _ => value.to_string(),
    })
}

/// Every field of `P` with a fixed default has a comment in the proto's `message` that
/// states it (numbers compared as numbers); one whose default the track decides is left to
/// the comment's words.
fn proto_states_the_defaults<P: Params>(message: &str) {
    let comments = proto_comments(message);
    let defaults = P::defaults();
    for field in P::FIELDS {
        let comment = &comments[field.name];
        let stated = stated_default(comment);
        match &defaults[field.name] {
            Value::Number(n) => assert_eq!(
                stated.and_then(|s| s.parse::<f64>().ok()),
                n.as_f64(),
                "{message}.{}: {comment}",
                field.name
            ),
            Value::String(s) => assert_eq!(
                stated.as_ref(),
                Some(s),
                "{message}.{}: {comment}",
                field.name
            ),
            _ => {}
        }
    }
}

/// The proto's comments say each field's default, and gRPC clients read them there: they
/// are held to the schema's defaults, so that changing one without the other fails.
#[test]
fn the_proto_comments_state_the_schema_defaults() {
    proto_states_the_defaults::<VehicleParams>("Vehicle");
    proto_states_the_defaults::<OptionsParams>("Options");
    proto_states_the_defaults::<EvaluateParams>("EvaluateOptions");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_text_field_of_the_schema_is_a_query_parameter_with_a_csv_body() {
    let s = start(config(1, 4)).await;
    let csv = track_csv(&track_points());
    for (section, fields) in [
        ("vehicle", VehicleParams::FIELDS),
        ("options", OptionsParams::FIELDS),
    ] {
        for field in fields {
            let (name, text) = match &field.kind {
                // not text: the spline is JSON only
                Kind::Spline => continue,
                // out of range on purpose: the 400 names the field, so the value reached it
                Kind::Number { .. } => (field.name, "1e9".to_string()),
                Kind::Count { .. } => (field.name, "1000000".to_string()),
                Kind::Choice(_) => (field.name, "no_such_value".to_string()),
                Kind::Section => (field.name, "5:5".to_string()),
                Kind::Limits { .. } => ("limit", "10:20:1:2".to_string()),
            };
            let reply = request(
                s.http,
                "POST",
                &format!("/v1/optimize?{name}={text}"),
                "text/csv",
                csv.clone().into_bytes(),
            )
            .await;
            assert_eq!(reply.status, 400, "{name}={text}");
            let e = reply.json()["error"].clone();
            let got = e["field"].as_str().unwrap_or("");
            assert!(
                got.starts_with(&format!("{section}.{}", field.name))
                    || got == format!("query.{name}"),
                "{name}={text}: {e}"
            );
            assert!(
                !e["message"]
                    .as_str()
                    .unwrap()
                    .contains("unknown query parameter"),
                "{name} must be a known parameter: {e}"
            );
        }
    }
    s.stop().await;
}
