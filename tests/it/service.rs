//! End-to-end tests of `raceline serve` against real listeners on 127.0.0.1:0.
//!
//! Sections:
//! - `equivalence`: REST = gRPC = the library = the CLI for the same input; proto3 JSON of the
//!   gRPC messages = the REST JSON; cached = uncached byte for byte; CSV body = JSON body; `include` filters parts without recomputing.
//! - `concurrency`: N identical concurrent requests run the pipeline once; a full queue is a
//!   503 / RESOURCE_EXHAUSTED at once; shutdown (the future, and a real
//!   SIGTERM) lets the in-flight job finish.
//! - `errors`: each bad-input class gets its status, code, field and message, and the server
//!   stays up; a panicking job is a 500 without internals.
//! - `ops`: health, readiness, metrics, gRPC health and reflection.
//!
//! No wall-clock thresholds: "at once" is shown by answering while every worker is held.
//! Fixtures are synthetic ovals (`harness`).

use http_body_util::BodyExt;
use hyper::StatusCode;
use raceline::server::proto;
use raceline::server::{AppState, ServeConfig};
use serde_json::{json, Value};
use tokio::net::TcpListener;

use super::harness::{
    config, expect_error, get, hold_workers, optimize_body, oval, post_json, post_owned,
    quick_options, request, request_with, start, track_csv, track_json, track_points, track_proto,
    until,
};

// ---- fixtures (the shared ones are in `harness`) ------------------------------------

fn quick_options_proto() -> proto::Options {
    proto::Options {
        step_m: Some(5.0),
        control_points: Some(24),
        iterations: Some(3),
        ..Default::default()
    }
}

// ---- equivalence --------------------------------------------------------------------------

/// Drops wall-clock parts, which differ between runs by nature.
fn without_timings(mut v: Value) -> Value {
    if let Some(o) = v.as_object_mut() {
        o.remove("timings_ms");
        if let Some(solver) = o.get_mut("solver").and_then(Value::as_object_mut) {
            solver.remove("qp_solve_ms");
        }
    }
    v
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rest_grpc_and_library_give_the_same_numbers() {
    // Separate servers, so neither answer is the other's cache hit.
    let (a, b) = (start(config(1, 4)).await, start(config(1, 4)).await);
    let rest = post_json(a.http, "/v1/optimize", &optimize_body()).await;
    assert_eq!(rest.status, StatusCode::OK, "{:?}", rest.body);
    assert_eq!(rest.cache(), "miss");
    let rest = rest.json();

    let mut client = b.grpc_client().await;
    let request = proto::OptimizeRequest {
        track: Some(track_proto(&track_points())),
        vehicle: None,
        options: Some(quick_options_proto()),
    };
    let response = client.optimize(request).await.unwrap();
    assert_eq!(response.metadata().get("x-raceline-cache").unwrap(), "miss");
    let grpc = response.into_inner();

    assert_eq!(rest["track_hash"], json!(grpc.track_hash));
    let m = grpc.metrics.unwrap();
    assert_eq!(
        rest["metrics"]["lap_time_s"].as_f64().unwrap(),
        m.lap_time_s
    );
    assert_eq!(
        rest["metrics"]["kappa_sq_integral"].as_f64().unwrap(),
        m.kappa_sq_integral
    );
    let path = grpc.path.unwrap();
    assert_eq!(
        serde_json::from_value::<Vec<f64>>(rest["path"]["vx_mps"].clone()).unwrap(),
        path.vx_mps
    );
    assert_eq!(
        serde_json::from_value::<Vec<f64>>(rest["path"]["x_m"].clone()).unwrap(),
        path.x_m
    );
    assert_eq!(
        rest["max_track_limit_violation_m"].as_f64(),
        grpc.max_track_limit_violation_m
    );
    let status = proto::SolverStatus::try_from(grpc.solver.unwrap().status).unwrap();
    assert_eq!(
        rest["solver"]["status"],
        json!(snake_status(status.as_str_name()))
    );
    let points = grpc.spline.unwrap().control_points;
    let first: Vec<f64> = points[0]
        .values
        .iter()
        .map(|v| match v.kind {
            Some(prost_types::value::Kind::NumberValue(x)) => x,
            _ => f64::NAN,
        })
        .collect();
    assert_eq!(json!(first), rest["spline"]["control_points"][0]);

    // The library, directly: the same document but for timings.
    let problem = raceline::Problem {
        track: raceline::Track::new(
            track_points()
                .iter()
                .map(|[x, y, r, l]| raceline::TrackPoint {
                    x_m: *x,
                    y_m: *y,
                    w_tr_right_m: *r,
                    w_tr_left_m: *l,
                })
                .collect(),
        )
        .unwrap(),
        vehicle: raceline::Vehicle::default(),
        options: raceline::Options::new(serde_json::from_value(quick_options()).unwrap()).unwrap(),
    };
    let mut library = serde_json::to_value(raceline::optimize(&problem).unwrap()).unwrap();
    library["track_hash"] = rest["track_hash"].clone();
    assert_eq!(without_timings(library), without_timings(rest));
    a.stop().await;
    b.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rest_and_the_cli_give_the_same_document() {
    let s = start(config(1, 4)).await;
    let rest = post_json(s.http, "/v1/optimize", &optimize_body()).await;
    assert_eq!(rest.status, StatusCode::OK);
    let dir = std::env::temp_dir().join(format!("raceline-service-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("oval.csv");
    std::fs::write(&file, track_csv(&track_points())).unwrap();
    let output = std::process::Command::new(env!("CARGO_BIN_EXE_raceline"))
        .arg("optimize")
        .arg(&file)
        .args([
            "--json",
            "--step-m",
            "5",
            "--control-points",
            "24",
            "--iterations",
            "3",
        ])
        .output()
        .unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let mut cli: Value = serde_json::from_slice(&output.stdout).unwrap();
    let rest = rest.json();
    cli["track_hash"] = rest["track_hash"].clone();
    assert_eq!(without_timings(cli), without_timings(rest));
    s.stop().await;
}

/// The REST document's `solver.status` for a proto enum name: `SOLVER_STATUS_NO_DESCENT` is
/// `no_descent`.
fn snake_status(proto_name: &str) -> String {
    proto_name
        .strip_prefix("SOLVER_STATUS_")
        .unwrap_or(proto_name)
        .to_lowercase()
}

/// Every JSON number as an f64 (serde_json keeps 3 and 3.0 apart; proto3 JSON writes 3).
fn numbers_as_f64(v: Value) -> Value {
    match v {
        Value::Number(n) => json!(n.as_f64().unwrap()),
        Value::Array(a) => Value::Array(a.into_iter().map(numbers_as_f64).collect()),
        Value::Object(o) => {
            Value::Object(o.into_iter().map(|(k, v)| (k, numbers_as_f64(v))).collect())
        }
        other => other,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn proto3_json_of_the_grpc_messages_is_the_rest_json() {
    use prost::Message;
    use prost_reflect::{DescriptorPool, DynamicMessage, SerializeOptions};
    let pool = DescriptorPool::decode(raceline::server::proto::FILE_DESCRIPTOR_SET).unwrap();

    // The REST body parses as a proto3-JSON OptimizeRequest, to the same request.
    let body = optimize_body();
    let request_desc = pool
        .get_message_by_name("raceline.v1.OptimizeRequest")
        .unwrap();
    let dynamic = DynamicMessage::deserialize(request_desc, body.clone()).unwrap();
    let request = proto::OptimizeRequest::decode(dynamic.encode_to_vec().as_slice()).unwrap();
    assert_eq!(request.track, Some(track_proto(&track_points())));
    assert_eq!(request.options, Some(quick_options_proto()));

    // The gRPC answer, printed as proto3 JSON with defaults, is the REST document.
    let s = start(config(1, 4)).await;
    let rest = post_json(s.http, "/v1/optimize", &body).await.json();
    let grpc = s
        .grpc_client()
        .await
        .optimize(request)
        .await
        .unwrap()
        .into_inner();
    let response_desc = pool
        .get_message_by_name("raceline.v1.OptimizeResponse")
        .unwrap();
    let dynamic = DynamicMessage::decode(response_desc, grpc.encode_to_vec().as_slice()).unwrap();
    let options = SerializeOptions::new().skip_default_fields(false);
    let mut printed = dynamic
        .serialize_with_options(serde_json::value::Serializer, &options)
        .unwrap();
    // proto3 JSON names the enum value; the REST document has its snake_case name
    let name = printed["solver"]["status"].as_str().unwrap().to_string();
    assert!(name.starts_with("SOLVER_STATUS_"), "{name}");
    printed["solver"]["status"] = json!(snake_status(&name));
    // likewise the objective: OBJECTIVE_CURVATURE is "curvature"
    let name = printed["solver"]["objective"].as_str().unwrap().to_string();
    let wire = name.strip_prefix("OBJECTIVE_").unwrap().to_lowercase();
    printed["solver"]["objective"] = json!(wire);
    assert_eq!(numbers_as_f64(printed), numbers_as_f64(rest));
    s.stop().await;
}

/// The same request bytes again are a hit answered by their bytes alone (nothing decoded or
/// checked again), with the bytes of the miss; other bytes for the same result (another
/// `include`) go the whole way once, then are answered by theirs; gRPC likewise, by the
/// message's bytes; a draining server answers no hit by bytes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_same_request_bytes_are_answered_by_their_bytes_alone() {
    let s = start(config(1, 4)).await;
    let miss = post_json(s.http, "/v1/optimize", &optimize_body()).await;
    assert_eq!(miss.status, StatusCode::OK);
    assert_eq!(s.state.answered_by_bytes(), 0);
    let hit = post_json(s.http, "/v1/optimize", &optimize_body()).await;
    assert_eq!(hit.cache(), "hit");
    assert_eq!(miss.body, hit.body);
    assert_eq!(s.state.answered_by_bytes(), 1);

    let path = "/v1/optimize?include=metrics";
    let metrics = post_json(s.http, path, &optimize_body()).await;
    assert_eq!(metrics.cache(), "hit");
    assert_eq!(s.state.answered_by_bytes(), 1, "new bytes go the whole way");
    let again = post_json(s.http, path, &optimize_body()).await;
    assert_eq!(s.state.answered_by_bytes(), 2);
    assert_eq!(again.body, metrics.body);
    let doc = again.json();
    assert_eq!(doc.as_object().unwrap().len(), 2, "{doc}");
    assert_eq!(doc["metrics"], miss.json()["metrics"]);
    assert_eq!(s.state.pipeline_runs(), 1);

    // gRPC alike, by the message's bytes: once the whole way, then by them
    let request = || proto::OptimizeRequest {
        track: Some(track_proto(&track_points())),
        vehicle: None,
        options: Some(quick_options_proto()),
    };
    let mut client = s.grpc_client().await;
    let first = client.optimize(request()).await.unwrap();
    assert_eq!(first.metadata().get("x-raceline-cache").unwrap(), "hit");
    assert_eq!(s.state.answered_by_bytes(), 2);
    let second = client.optimize(request()).await.unwrap();
    assert_eq!(second.metadata().get("x-raceline-cache").unwrap(), "hit");
    assert_eq!(s.state.answered_by_bytes(), 3);
    assert_eq!(first.into_inner(), second.into_inner());
    assert_eq!(s.state.pipeline_runs(), 1);

    s.state.set_draining();
    let refused = post_json(s.http, "/v1/optimize", &optimize_body()).await;
    assert_eq!(refused.status, StatusCode::SERVICE_UNAVAILABLE);
    assert_eq!(s.state.answered_by_bytes(), 3);
    s.stop().await;
}

/// A chosen set of parts is computed with only what it needs (`include=metrics` profiles
/// neither the reference line nor builds the paths), so that result answers no more than its
/// parts: a later request for more is another result (the same line stage, its speed stage
/// again) equal to a fresh server's; the default document's result, with every member,
/// answers any set of parts.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_result_computed_for_fewer_parts_answers_only_those() {
    let s = start(config(1, 4)).await;
    let fresh_server = start(config(1, 4)).await;
    let strip = |v: &Value| {
        let mut v = without_timings(v.clone());
        if let Some(solver) = v.get_mut("solver") {
            solver.as_object_mut().unwrap().remove("reused");
        }
        v
    };
    let metrics = post_json(s.http, "/v1/optimize?include=metrics", &optimize_body()).await;
    assert_eq!(metrics.cache(), "miss");
    assert_eq!(s.state.line_runs(), 1);

    let path = "/v1/optimize?include=reference_path,solver";
    let reference = post_json(s.http, path, &optimize_body()).await;
    assert_eq!(
        reference.cache(),
        "miss",
        "the metrics-only result has no paths"
    );
    let reference = reference.json();
    assert_eq!(reference["solver"]["reused"], json!(["line"]));
    assert!(!reference["reference_path"]["s_m"]
        .as_array()
        .unwrap()
        .is_empty());
    let fresh = post_json(fresh_server.http, path, &optimize_body())
        .await
        .json();
    assert_eq!(strip(&reference), strip(&fresh));

    let whole = post_json(s.http, "/v1/optimize", &optimize_body()).await;
    assert_eq!(whole.cache(), "miss");
    let whole = whole.json();
    assert!(!whole["path"]["s_m"].as_array().unwrap().is_empty());
    let fresh = post_json(fresh_server.http, "/v1/optimize", &optimize_body())
        .await
        .json();
    assert_eq!(strip(&whole), strip(&fresh));
    assert_eq!(metrics.json()["metrics"], whole["metrics"]);
    assert_eq!(s.state.line_runs(), 1, "one line stage for the three");

    // another set of parts, in other bytes: answered by the default document's result
    let mut body = optimize_body();
    body["options"]["include"] = json!(["metrics", "spline"]);
    let narrower = post_json(s.http, "/v1/optimize", &body).await;
    assert_eq!(narrower.cache(), "hit");
    assert_eq!(narrower.json()["spline"], whole["spline"]);
    fresh_server.stop().await;
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cache_hit_returns_the_bytes_of_the_miss() {
    let s = start(config(1, 4)).await;
    let miss = post_json(s.http, "/v1/optimize", &optimize_body()).await;
    let hit = post_json(s.http, "/v1/optimize", &optimize_body()).await;
    assert_eq!((miss.status, hit.status), (StatusCode::OK, StatusCode::OK));
    assert_eq!((miss.cache(), hit.cache()), ("miss", "hit"));
    assert_eq!(
        miss.body, hit.body,
        "a hit must be byte-identical to the miss"
    );
    assert_eq!(s.state.pipeline_runs(), 1);

    // `include` filters the same entry: no new computation, only the parts asked for.
    let metrics_only = post_json(
        s.http,
        "/v1/optimize?include=metrics,solver",
        &optimize_body(),
    )
    .await;
    assert_eq!(metrics_only.cache(), "hit");
    let doc = metrics_only.json();
    let keys: Vec<&str> = doc
        .as_object()
        .unwrap()
        .keys()
        .map(String::as_str)
        .collect();
    assert_eq!(keys.len(), 3, "{keys:?}");
    assert!(keys.contains(&"track_hash") && keys.contains(&"metrics") && keys.contains(&"solver"));
    assert_eq!(doc["metrics"], miss.json()["metrics"]);
    let mut body = optimize_body();
    body["options"]["include"] = json!(["metrics"]);
    let again = post_json(s.http, "/v1/optimize", &body).await;
    assert_eq!(again.json()["metrics"], doc["metrics"]);

    // gRPC hits the same entry.
    let mut client = s.grpc_client().await;
    let response = client
        .optimize(proto::OptimizeRequest {
            track: Some(track_proto(&track_points())),
            vehicle: None,
            options: Some(quick_options_proto()),
        })
        .await
        .unwrap();
    assert_eq!(response.metadata().get("x-raceline-cache").unwrap(), "hit");
    assert_eq!(s.state.pipeline_runs(), 1);

    // A different option is a different computation.
    let mut other = optimize_body();
    other["options"]["iterations"] = json!(2);
    assert_eq!(
        post_json(s.http, "/v1/optimize", &other).await.cache(),
        "miss"
    );
    assert_eq!(s.state.pipeline_runs(), 2);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_csv_body_is_the_same_problem_as_its_json() {
    let s = start(config(1, 4)).await;
    let json_reply = post_json(s.http, "/v1/optimize", &optimize_body()).await;
    assert_eq!(json_reply.status, StatusCode::OK);
    let csv = request(
        s.http,
        "POST",
        "/v1/optimize?step_m=5&control_points=24&iterations=3",
        "text/csv",
        track_csv(&track_points()).into_bytes(),
    )
    .await;
    assert_eq!(csv.status, StatusCode::OK, "{:?}", csv.body);
    assert_eq!(
        csv.cache(),
        "hit",
        "the same checked inputs must give the same key"
    );
    assert_eq!(csv.body, json_reply.body);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn evaluate_over_rest_and_grpc_agree_and_cache() {
    let s = start(config(1, 4)).await;
    let centre: Vec<Value> = track_points()
        .iter()
        .map(|p| json!({"x_m": p[0], "y_m": p[1]}))
        .collect();
    let body = json!({
        "line": {"points": centre},
        "track": track_json(&track_points()),
        "options": {"step_m": 5.0},
    });
    let miss = post_json(s.http, "/v1/evaluate", &body).await;
    miss.assert_ok();
    let hit = post_json(s.http, "/v1/evaluate", &body).await;
    assert_eq!((miss.cache(), hit.cache()), ("miss", "hit"));
    assert_eq!(miss.body, hit.body);
    let rest = miss.json();
    assert!(rest["max_track_limit_violation_m"].is_number(), "{rest}");

    let request = proto::EvaluateRequest {
        line: Some(proto::Line {
            points: track_points()
                .iter()
                .map(|p| proto::LinePoint {
                    x_m: p[0],
                    y_m: p[1],
                })
                .collect(),
            csv: None,
        }),
        track: Some(track_proto(&track_points())),
        vehicle: None,
        options: Some(proto::EvaluateOptions {
            step_m: Some(5.0),
            include: vec!["metrics".into()],
        }),
        spline: None,
    };
    let response = s.grpc_client().await.evaluate(request).await.unwrap();
    assert_eq!(response.metadata().get("x-raceline-cache").unwrap(), "hit");
    let grpc = response.into_inner();
    assert!(
        grpc.path.is_none() && grpc.timings_ms.is_none(),
        "include=metrics only"
    );
    assert_eq!(
        rest["metrics"]["lap_time_s"].as_f64().unwrap(),
        grpc.metrics.unwrap().lap_time_s
    );
    assert_eq!(rest["track_hash"], json!(grpc.track_hash));
    assert_eq!(s.state.pipeline_runs(), 1);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_returned_spline_evaluates_to_the_same_metrics_over_both_wires() {
    let s = start(config(1, 4)).await;
    let opt = post_json(s.http, "/v1/optimize", &optimize_body()).await;
    assert_eq!(opt.status, StatusCode::OK);
    let opt = opt.json();
    let body = json!({
        "spline": opt["spline"],
        "track": track_json(&track_points()),
        "options": {"step_m": quick_options()["step_m"]},
    });
    let rest = post_json(s.http, "/v1/evaluate", &body).await;
    rest.assert_ok();
    let rest = rest.json();
    assert_eq!(
        rest["metrics"], opt["metrics"],
        "the round trip gives the optimized metrics"
    );

    let spline = s
        .grpc_client()
        .await
        .optimize(proto::OptimizeRequest {
            track: Some(track_proto(&track_points())),
            vehicle: None,
            options: Some(quick_options_proto()),
        })
        .await
        .unwrap()
        .into_inner()
        .spline;
    let request = proto::EvaluateRequest {
        line: None,
        spline,
        track: Some(track_proto(&track_points())),
        vehicle: None,
        options: Some(proto::EvaluateOptions {
            step_m: quick_options()["step_m"].as_f64(),
            include: vec!["metrics".into()],
        }),
    };
    let grpc = s
        .grpc_client()
        .await
        .evaluate(request)
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        rest["metrics"]["lap_time_s"].as_f64().unwrap(),
        grpc.metrics.unwrap().lap_time_s
    );

    // both or neither is a 400 naming the field, and the server stays up
    let both = json!({"spline": opt["spline"], "line": {"points": []}});
    let e = post_json(s.http, "/v1/evaluate", &both).await;
    assert_eq!(e.status, StatusCode::BAD_REQUEST);
    assert_eq!(e.json()["error"]["field"], "spline");
    let neither = json!({"track": track_json(&track_points())});
    assert_eq!(
        post_json(s.http, "/v1/evaluate", &neither).await.json()["error"]["field"],
        "line"
    );
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn format_svg_returns_the_pictures_of_the_cached_result() {
    let s = start(config(1, 4)).await;
    let doc = post_json(s.http, "/v1/optimize", &optimize_body()).await;
    assert_eq!(doc.status, StatusCode::OK);
    for (path, marker) in [
        ("/v1/optimize?format=svg", "speed (m/s)"),
        ("/v1/optimize?format=svg&view=profile", "curvature"),
    ] {
        let r = post_json(s.http, path, &optimize_body()).await;
        assert_eq!(
            r.status,
            StatusCode::OK,
            "{path}: {:?}",
            String::from_utf8_lossy(&r.body)
        );
        assert_eq!(
            r.cache(),
            "hit",
            "the picture is drawn from the cached solution"
        );
        let svg = String::from_utf8(r.body.to_vec()).unwrap();
        assert!(
            svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>") && svg.contains(marker),
            "{path}"
        );
    }
    assert_eq!(s.state.pipeline_runs(), 1);
    // GET: the demo circuit, options in the query, straight into a browser
    let demo = get(
        s.http,
        "/v1/optimize?format=svg&step_m=5&control_points=40&iterations=3",
    )
    .await;
    demo.assert_ok();
    assert!(String::from_utf8(demo.body.to_vec())
        .unwrap()
        .contains("speed (m/s)"));
    let demo_json = get(
        s.http,
        "/v1/optimize?step_m=5&control_points=40&iterations=3&include=metrics",
    )
    .await;
    assert_eq!(demo_json.status, StatusCode::OK);
    assert!(demo_json.json()["metrics"]["lap_time_s"].is_number());
    let bad = post_json(s.http, "/v1/optimize?format=png", &optimize_body()).await;
    assert_eq!(bad.status, StatusCode::BAD_REQUEST);
    assert_eq!(bad.json()["error"]["field"], "format");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn section_and_limits_reach_the_core_over_both_wires() {
    let s = start(config(1, 4)).await;
    let plain = post_json(s.http, "/v1/optimize", &optimize_body()).await;
    assert_eq!(plain.status, StatusCode::OK);
    let mut body = optimize_body();
    body["options"]["section"] = json!({"s_start_m": 100.0, "s_end_m": 400.0});
    body["options"]["limits"] =
        json!([{"s_start_m": 150.0, "s_end_m": 250.0, "left_m": 2.0, "right_m": -2.0}]);
    let rest = post_json(s.http, "/v1/optimize", &body).await;
    rest.assert_ok();
    assert_eq!(
        rest.cache(),
        "miss",
        "section and limits are part of the key"
    );
    let rest = rest.json();
    assert!(
        rest["max_custom_limit_violation_m"].is_number(),
        "{}",
        rest["max_custom_limit_violation_m"]
    );

    let options = proto::Options {
        section: Some(proto::Section {
            s_start_m: 100.0,
            s_end_m: 400.0,
        }),
        limits: vec![proto::LimitOverride {
            s_start_m: 150.0,
            s_end_m: 250.0,
            left_m: 2.0,
            right_m: -2.0,
        }],
        ..quick_options_proto()
    };
    let response = s
        .grpc_client()
        .await
        .optimize(proto::OptimizeRequest {
            track: Some(track_proto(&track_points())),
            vehicle: None,
            options: Some(options),
        })
        .await
        .unwrap();
    assert_eq!(response.metadata().get("x-raceline-cache").unwrap(), "hit");
    let grpc = response.into_inner();
    assert_eq!(
        rest["max_custom_limit_violation_m"].as_f64(),
        grpc.max_custom_limit_violation_m
    );
    assert_eq!(s.state.pipeline_runs(), 2);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_lap_time_objective_reaches_the_core_over_both_wires_and_the_cache_key() {
    let s = start(config(1, 4)).await;
    let plain = post_json(s.http, "/v1/optimize", &body_for_refinement())
        .await
        .json();
    let mut body = body_for_refinement();
    body["options"]["objective"] = json!("lap_time");
    let rest = post_json(s.http, "/v1/optimize", &body).await;
    rest.assert_ok();
    assert_eq!(rest.cache(), "miss", "the objective is part of the key");
    let rest = rest.json();
    assert_eq!(rest["solver"]["objective"], json!("lap_time"));
    assert_eq!(plain["solver"]["objective"], json!("curvature"));
    assert!(
        rest["metrics"]["lap_time_s"].as_f64() < plain["metrics"]["lap_time_s"].as_f64(),
        "{} vs {}",
        rest["metrics"]["lap_time_s"],
        plain["metrics"]["lap_time_s"]
    );
    assert!(!rest["solver"]["lap_time_history_s"]
        .as_array()
        .unwrap()
        .is_empty());

    // the proto enum: the same problem (a cache hit on REST's entry), the same numbers
    let with_objective = |objective: proto::Objective| proto::OptimizeRequest {
        track: Some(track_proto(&track_points())),
        vehicle: None,
        options: Some(proto::Options {
            objective: Some(objective as i32),
            control_points: Some(20),
            ..quick_options_proto()
        }),
    };
    let mut client = s.grpc_client().await;
    let response = client
        .optimize(with_objective(proto::Objective::LapTime))
        .await
        .unwrap();
    assert_eq!(response.metadata().get("x-raceline-cache").unwrap(), "hit");
    let grpc = response.into_inner();
    let solver = grpc.solver.unwrap();
    assert_eq!(solver.objective, proto::Objective::LapTime as i32);
    assert_eq!(
        serde_json::from_value::<Vec<f64>>(rest["solver"]["lap_time_history_s"].clone()).unwrap(),
        solver.lap_time_history_s
    );
    assert_eq!(
        rest["metrics"]["lap_time_s"].as_f64().unwrap(),
        grpc.metrics.unwrap().lap_time_s
    );
    // the default three starts, the same on both wires, the answer the chosen one
    let starts = rest["solver"]["lap_time_starts"].as_array().unwrap();
    assert_eq!(starts.len(), 3, "{starts:?}");
    assert_eq!(solver.lap_time_starts.len(), 3);
    for (r, g) in starts.iter().zip(&solver.lap_time_starts) {
        assert_eq!(
            r["control_points"].as_u64().unwrap(),
            u64::from(g.control_points)
        );
        assert_eq!(r["lap_time_s"].as_f64().unwrap(), g.lap_time_s);
        assert_eq!(r["fine_lap_time_s"].as_f64().unwrap(), g.fine_lap_time_s);
        assert_eq!(r["qp_count"].as_u64().unwrap(), u64::from(g.qp_count));
        assert_eq!(r["chosen"].as_bool().unwrap(), g.chosen);
    }
    let chosen: Vec<&serde_json::Value> = starts
        .iter()
        .filter(|s| s["chosen"] == json!(true))
        .collect();
    assert_eq!(chosen.len(), 1);
    // the chosen start's refinement, the same on both wires; the chosen start's line (the
    // answer) is the refinement's when that is chosen
    let refine = &rest["solver"]["lap_time_refine"];
    let g = solver.lap_time_refine.unwrap();
    assert_eq!(refine["lap_time_s"].as_f64().unwrap(), g.lap_time_s);
    assert_eq!(
        refine["fine_lap_time_s"].as_f64().unwrap(),
        g.fine_lap_time_s
    );
    assert_eq!(refine["qp_count"].as_u64().unwrap(), u64::from(g.qp_count));
    assert_eq!(refine["chosen"].as_bool().unwrap(), g.chosen);
    assert_eq!(chosen[0]["lap_time_s"], rest["metrics"]["lap_time_s"]);
    let points = chosen[0]["control_points"].as_u64().unwrap();
    if g.chosen {
        assert_eq!(refine["control_points"].as_u64().unwrap(), points);
        assert_eq!(refine["lap_time_s"], chosen[0]["lap_time_s"]);
    } else {
        assert_eq!(refine["control_points"].as_u64().unwrap(), 2 * points);
    }
    // OBJECTIVE_UNSPECIFIED is the default: the curvature problem (a hit on the first entry)
    let response = client
        .optimize(with_objective(proto::Objective::Unspecified))
        .await
        .unwrap();
    assert_eq!(response.metadata().get("x-raceline-cache").unwrap(), "hit");
    // the curvature line, then the two further starts' curvature lines, the three starts'
    // lap-time lines and their refinements
    assert_eq!(s.state.pipeline_runs(), 9);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_open_track_is_a_different_problem_on_both_wires() {
    let s = start(config(1, 4)).await;
    let closed = post_json(s.http, "/v1/optimize", &optimize_body()).await;
    let mut body = optimize_body();
    body["track"]["closed"] = json!(false);
    body["options"]["start_speed_mps"] = json!(20.0);
    let open = post_json(s.http, "/v1/optimize", &body).await;
    open.assert_ok();
    assert_eq!((closed.cache(), open.cache()), ("miss", "miss"));
    assert_ne!(closed.json()["track_hash"], open.json()["track_hash"]);
    let mut track = track_proto(&track_points());
    track.closed = Some(false);
    let options = proto::Options {
        start_speed_mps: Some(20.0),
        ..quick_options_proto()
    };
    let response = s
        .grpc_client()
        .await
        .optimize(proto::OptimizeRequest {
            track: Some(track),
            vehicle: None,
            options: Some(options),
        })
        .await
        .unwrap();
    assert_eq!(response.metadata().get("x-raceline-cache").unwrap(), "hit");
    assert_eq!(
        json!(response.into_inner().track_hash),
        open.json()["track_hash"]
    );
    s.stop().await;
}

// ---- concurrency --------------------------------------------------------------------------

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_identical_requests_run_the_pipeline_once() {
    let s = start(config(1, 4)).await;
    let gate = hold_workers(&s.state, 1).await;
    let requests: Vec<_> = (0..8)
        .map(|_| tokio::spawn(post_owned(s.http, "/v1/optimize", optimize_body())))
        .collect();
    // One job is queued behind the held worker; the other seven wait on it.
    until(|| s.state.pool().queued() == 1).await;
    gate.release().await;
    let mut bodies = Vec::new();
    for r in requests {
        let r = r.await.unwrap();
        assert_eq!(r.status, StatusCode::OK);
        bodies.push(r.body);
    }
    assert_eq!(s.state.pipeline_runs(), 1);
    assert!(bodies.windows(2).all(|w| w[0] == w[1]));
    s.stop().await;
}

/// A burst of distinct lap-time requests (each several jobs: the starts' lines, the choice,
/// the speed stage) against two workers and no queue: the overload refuses requests before
/// their work starts, never half-way. The burst's line runs are those of the requests it
/// answered, each run again alone on a server of its own; before, a request refused at a
/// later job had thrown its earlier jobs' work away (40 on Monza: 0 answered, 6 line runs).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_overload_refuses_a_request_at_its_first_job_not_after_its_work_ran() {
    let body = |i: usize| {
        json!({
            "track": track_json(&track_points()),
            "vehicle": { "vehicle_width_m": 1.0 + 0.01 * i as f64 },
            "options": super::harness::lap_time_options(),
        })
    };
    let s = start(config(2, 0)).await;
    let burst = (0..24).map(|i| post_owned(s.http, "/v1/optimize?include=metrics", body(i)));
    let replies = tokio::time::timeout(
        std::time::Duration::from_secs(300),
        futures_util::future::join_all(burst),
    )
    .await
    .expect("the burst was answered");
    let mut answered = Vec::new();
    for (i, r) in replies.iter().enumerate() {
        if r.status == StatusCode::OK {
            answered.push(i);
        } else {
            assert_eq!(r.status, StatusCode::SERVICE_UNAVAILABLE);
            assert_eq!(r.json()["error"]["code"], "overloaded");
        }
    }
    assert!(!answered.is_empty());
    let burst_runs = s.state.line_runs();
    s.stop().await;
    let alone = start(config(1, 4)).await;
    for &i in &answered {
        post_json(alone.http, "/v1/optimize?include=metrics", &body(i))
            .await
            .assert_ok();
    }
    assert_eq!(
        burst_runs,
        alone.state.line_runs(),
        "{} of 24 answered",
        answered.len()
    );
    alone.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_queue_is_refused_at_once_and_the_server_recovers() {
    let s = start(config(1, 0)).await;
    let gate = hold_workers(&s.state, 1).await;
    // Answered while the only worker is still held: the request did not wait for it.
    let refused = post_json(s.http, "/v1/optimize", &optimize_body()).await;
    assert_eq!(refused.status, StatusCode::SERVICE_UNAVAILABLE);
    assert!(refused.headers.get("retry-after").is_some());
    assert_eq!(refused.json()["error"]["code"], "overloaded");
    assert_eq!(
        get(s.http, "/readyz").await.status,
        StatusCode::SERVICE_UNAVAILABLE
    );
    let mut client = s.grpc_client().await;
    let status = client
        .optimize(proto::OptimizeRequest {
            track: Some(track_proto(&track_points())),
            vehicle: None,
            options: Some(quick_options_proto()),
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), tonic::Code::ResourceExhausted);
    assert_eq!(s.state.pipeline_runs(), 0);
    gate.release().await;
    assert_eq!(get(s.http, "/readyz").await.status, StatusCode::OK);
    assert_eq!(
        post_json(s.http, "/v1/optimize", &optimize_body())
            .await
            .status,
        StatusCode::OK
    );
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_finishes_the_in_flight_job() {
    let mut s = start(config(1, 2)).await;
    let gate = hold_workers(&s.state, 1).await;
    let in_flight = tokio::spawn(post_owned(s.http, "/v1/optimize", optimize_body()));
    until(|| s.state.pool().queued() == 1).await;
    let _ = s.stop.take().unwrap().send(());
    until(|| s.state.is_draining()).await;
    gate.release().await;
    let reply = in_flight.await.unwrap();
    assert_eq!(reply.status, StatusCode::OK, "{:?}", reply.body);
    assert!(reply.json()["solver"]["status"].as_str().is_some());
    s.task.await.unwrap().unwrap();
}

#[cfg(unix)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_drains_the_in_flight_job_and_stops() {
    // The handler is installed by this call, before the signal is sent.
    let signal = raceline::server::shutdown::terminate_signal();
    let http = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let grpc = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = http.local_addr().unwrap();
    let state = AppState::new(&config(1, 2));
    let task = tokio::spawn(raceline::server::serve(state.clone(), http, grpc, signal));
    let gate = hold_workers(&state, 1).await;
    let in_flight = tokio::spawn(post_owned(addr, "/v1/optimize", optimize_body()));
    until(|| state.pool().queued() == 1).await;
    let kill = std::process::Command::new("kill")
        .args(["-TERM", &std::process::id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    until(|| state.is_draining()).await;
    gate.release().await;
    assert_eq!(in_flight.await.unwrap().status, StatusCode::OK);
    task.await.unwrap().unwrap();
}

// ---- errors -------------------------------------------------------------------------------

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_requests_are_400s_that_name_the_field() {
    let s = start(config(1, 4)).await;
    let bad = StatusCode::BAD_REQUEST;
    // (a change to a valid body, the field the error names, what its message says)
    let edited = |edit: fn(&mut Value)| {
        let mut body = optimize_body();
        edit(&mut body);
        body
    };
    let cases: [(Value, &str, &str); 10] = [
        (
            edited(|b| b["vehicel"] = json!({})),
            "vehicel",
            "unknown field",
        ),
        (
            edited(|b| b["options"]["stepm"] = json!(3)),
            "options.stepm",
            "unknown field",
        ),
        (
            edited(|b| b["track"]["points"][3]["x_m"] = json!("east")),
            "track.points[3].x_m",
            "expected a number, got \"east\"",
        ),
        (
            edited(|b| b["options"]["iterations"] = json!(-1)),
            "options.iterations",
            "expected a whole number, got -1",
        ),
        (
            edited(|b| b["vehicle"] = json!({"traction": "circle"})),
            "vehicle.traction",
            "unknown value \"circle\"; use one of ellipse, diamond",
        ),
        (
            edited(|b| b["vehicle"] = json!(5)),
            "vehicle",
            "expected an object of vehicle fields, got 5",
        ),
        (json!({"options": {}}), "track", "missing field"),
        (
            edited(|b| b["vehicle"] = json!({"accel_mps2": -1.0})),
            "vehicle.accel_mps2",
            "-1",
        ),
        (
            edited(|b| b["options"]["step_m"] = json!(0.0)),
            "options.step_m",
            "got 0",
        ),
        (
            edited(|b| b["options"]["include"] = json!(["lap"])),
            "options.include",
            "\"lap\"",
        ),
    ];
    for (body, field, says) in &cases {
        expect_error(
            &s,
            "/v1/optimize",
            body,
            bad,
            "invalid_input",
            Some(field),
            says,
        )
        .await;
    }

    let reply = request(
        s.http,
        "POST",
        "/v1/optimize",
        "application/json",
        b"{\"track\": ".to_vec(),
    )
    .await;
    assert_eq!(
        (reply.status, reply.json()["error"]["field"].clone()),
        (bad, json!("body"))
    );
    let reply = request(
        s.http,
        "POST",
        "/v1/optimize",
        "application/xml",
        b"<track/>".to_vec(),
    )
    .await;
    assert_eq!(reply.status, StatusCode::UNSUPPORTED_MEDIA_TYPE);
    let reply = request(
        s.http,
        "POST",
        "/v1/optimize?colour=red",
        "text/csv",
        b"1,2,3,4\n".to_vec(),
    )
    .await;
    assert_eq!(
        (reply.status, reply.json()["error"]["field"].clone()),
        (bad, json!("query.colour"))
    );

    let mut client = s.grpc_client().await;
    let status = client
        .optimize(proto::OptimizeRequest {
            track: Some(track_proto(&track_points())),
            vehicle: Some(proto::Vehicle {
                accel_mps2: Some(-1.0),
                ..Default::default()
            }),
            options: None,
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), tonic::Code::InvalidArgument);
    assert!(
        status.message().contains("vehicle.accel_mps2"),
        "{}",
        status.message()
    );
    assert_eq!(get(s.http, "/healthz").await.status, StatusCode::OK);
    s.stop().await;
}

/// A gRPC double can be NaN or infinite, which no JSON document can hold. Each is refused as
/// INVALID_ARGUMENT naming the field by its REST path, in the core's one wording, whether it
/// is a plain double, one in a list, one in a map or a `google.protobuf.Value`. A NaN in a
/// spline's control points (a `Value`) was INTERNAL, with an ERROR in the log: proto3 JSON
/// cannot print it there. Elsewhere it said `expected a number, got "NaN"`, which the client
/// had sent.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_non_finite_grpc_double_is_refused_naming_its_field_as_rest_names_it() {
    use prost_types::{value::Kind, ListValue, Value as Pv};
    let s = start(config(1, 4)).await;
    let mut client = s.grpc_client().await;
    fn refused<T>(r: Result<T, tonic::Status>) -> (tonic::Code, String, Option<String>) {
        let Err(status) = r else {
            panic!("not refused")
        };
        let field = status
            .metadata()
            .get("x-raceline-error-field")
            .and_then(|v| v.to_str().ok())
            .map(str::to_string);
        (status.code(), status.message().to_string(), field)
    }
    let invalid = |field: &str, value: &str| {
        (
            tonic::Code::InvalidArgument,
            format!("invalid {field}: must be finite, got {value}"),
            Some(field.to_string()),
        )
    };

    let mut points = track_points();
    points[3][0] = f64::NAN;
    let reply = client
        .optimize(proto::OptimizeRequest {
            track: Some(track_proto(&points)),
            ..Default::default()
        })
        .await;
    assert_eq!(refused(reply), invalid("track.points[3].x_m", "NaN"));

    let reply = client
        .optimize(proto::OptimizeRequest {
            track: Some(track_proto(&track_points())),
            vehicle: Some(proto::Vehicle {
                accel_mps2: Some(f64::INFINITY),
                ..Default::default()
            }),
            options: None,
        })
        .await;
    assert_eq!(refused(reply), invalid("vehicle.accel_mps2", "inf"));

    let number = |x: f64| Pv {
        kind: Some(Kind::NumberValue(x)),
    };
    let control_points = (0..8)
        .map(|i| ListValue {
            values: vec![
                number(if i == 2 { f64::NAN } else { i as f64 }),
                number(1.0),
            ],
        })
        .collect();
    let reply = client
        .evaluate(proto::EvaluateRequest {
            spline: Some(proto::Spline {
                degree: 3,
                periodic: true,
                knots: (0..9).map(f64::from).collect(),
                control_points,
            }),
            ..Default::default()
        })
        .await;
    assert_eq!(
        refused(reply),
        invalid("spline.control_points[2][0]", "NaN")
    );

    let reply = client
        .sweep(proto::SweepRequest {
            track: Some(track_proto(&track_points())),
            vary: [(
                "accel_mps2".to_string(),
                proto::Axis {
                    values: vec![8.0, f64::NEG_INFINITY],
                    ..Default::default()
                },
            )]
            .into_iter()
            .collect(),
            ..Default::default()
        })
        .await;
    assert_eq!(refused(reply), invalid("vary.accel_mps2.values[1]", "-inf"));

    assert_eq!(get(s.http, "/healthz").await.status, StatusCode::OK);
    s.stop().await;
}

/// Each endpoint refuses with 415 a body type it does not read, and says what it reads:
/// evaluate and sweep told a CSV sender to send "application/json or text/csv". A charset
/// other than UTF-8 was decoded as UTF-8, and a type that is not ASCII was read as JSON.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_endpoint_refuses_a_body_type_it_does_not_read_and_names_what_it_reads() {
    let s = start(config(1, 4)).await;
    let json_body = serde_json::to_vec(&optimize_body()).unwrap();
    let cases: [(&str, &str, &str); 5] = [
        (
            "/v1/evaluate",
            "text/csv",
            "send application/json (in UTF-8)",
        ),
        ("/v1/sweep", "text/csv", "send application/json (in UTF-8)"),
        (
            "/v1/optimize",
            "application/xml",
            "send application/json or text/csv (in UTF-8)",
        ),
        (
            "/v1/optimize",
            "application/json; charset=utf-16",
            "application/json or text/csv",
        ),
        ("/v1/optimize", "\u{ff}json", "application/json or text/csv"),
    ];
    for (path, content_type, says) in cases {
        let headers = [("content-type", content_type)];
        let reply = request_with(s.http, "POST", path, &headers, json_body.clone()).await;
        assert_eq!(
            reply.status,
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "{path} {content_type:?}"
        );
        let message = reply.json()["error"]["message"]
            .as_str()
            .unwrap()
            .to_string();
        assert!(message.contains(says), "{path} {content_type:?}: {message}");
    }
    // what they do read, with the charset said either way
    for content_type in [
        "application/json; charset=UTF-8",
        "application/json;charset=\"utf-8\"",
    ] {
        let headers = [("content-type", content_type)];
        let reply = request_with(s.http, "POST", "/v1/optimize", &headers, json_body.clone()).await;
        assert_eq!(reply.status, StatusCode::OK, "{content_type}");
    }
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_track_point_is_a_400_naming_the_point() {
    let s = start(config(1, 4)).await;
    let mut body = optimize_body();
    body["track"]["points"][5]["w_tr_left_m"] = json!(-2.0);
    let reply = post_json(s.http, "/v1/optimize", &body).await;
    assert_eq!(reply.status, StatusCode::BAD_REQUEST);
    let field = reply.json()["error"]["field"].as_str().unwrap().to_string();
    assert!(field.starts_with("track.points[5]"), "{field}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_body_over_the_limit_is_a_413() {
    let s = start(ServeConfig {
        max_body_mb: 1,
        ..config(1, 4)
    })
    .await;
    let big = vec![b' '; 2 << 20];
    let reply = request(s.http, "POST", "/v1/optimize", "application/json", big).await;
    assert_eq!(reply.status, StatusCode::PAYLOAD_TOO_LARGE);
    assert_eq!(reply.json()["error"]["code"], "payload_too_large");
    assert_eq!(get(s.http, "/healthz").await.status, StatusCode::OK);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_track_too_narrow_for_the_car_is_a_422() {
    let s = start(config(1, 4)).await;
    let body = json!({ "track": track_json(&oval(200.0, 60.0, 0.8)), "options": quick_options() });
    expect_error(
        &s,
        "/v1/optimize",
        &body,
        StatusCode::UNPROCESSABLE_ENTITY,
        "infeasible",
        None,
        "infeasible",
    )
    .await;
    let mut client = s.grpc_client().await;
    let status = client
        .optimize(proto::OptimizeRequest {
            track: Some(track_proto(&oval(200.0, 60.0, 0.8))),
            vehicle: None,
            options: Some(quick_options_proto()),
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), tonic::Code::FailedPrecondition);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_past_its_deadline_is_a_504() {
    let s = start(ServeConfig {
        job_timeout_ms: 0,
        ..config(1, 4)
    })
    .await;
    expect_error(
        &s,
        "/v1/optimize",
        &optimize_body(),
        StatusCode::GATEWAY_TIMEOUT,
        "deadline_exceeded",
        None,
        "deadline",
    )
    .await;
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panicking_job_is_a_500_without_internals_and_the_server_goes_on() {
    let s = start(config(1, 0)).await;
    let error = s
        .state
        .run_job(|_| -> u32 { panic!("secret internals") })
        .await
        .unwrap_err();
    let response = raceline::server::rest::error_response(&error);
    assert_eq!(response.status(), StatusCode::INTERNAL_SERVER_ERROR);
    let body = response.into_body().collect().await.unwrap().to_bytes();
    assert!(!String::from_utf8_lossy(&body).contains("secret"));
    let status = raceline::server::grpc::status_of(&error);
    assert_eq!(status.code(), tonic::Code::Internal);
    assert!(!status.message().contains("secret"));
    // The one worker survived the panic.
    assert_eq!(s.state.run_job(|_| 5).await.unwrap(), 5);
    assert_eq!(
        post_json(s.http, "/v1/optimize", &optimize_body())
            .await
            .status,
        StatusCode::OK
    );
    s.stop().await;
}

// ---- ops ----------------------------------------------------------------------------------

/// Every answer of both listeners carries a request id in `x-request-id`: the client's own
/// where it is usable (a result, a refused request and an unknown path alike), else one made
/// by the server, 32 hex digits and another each answer, also in place of an unusable one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_answer_carries_the_clients_request_id_or_a_new_one_on_both_listeners() {
    let s = start(config(1, 4)).await;
    let id = |headers: &hyper::HeaderMap| {
        let v = headers.get("x-request-id").expect("an x-request-id");
        v.to_str().unwrap().to_string()
    };
    let made = |id: &str| id.len() == 32 && id.bytes().all(|b| b.is_ascii_hexdigit());
    let json_body = |v: Value| serde_json::to_vec(&v).unwrap();
    for (i, (method, path, body, status)) in [
        (
            "POST",
            "/v1/optimize",
            json_body(optimize_body()),
            StatusCode::OK,
        ),
        (
            "POST",
            "/v1/optimize",
            json_body(json!({"bad": 1})),
            StatusCode::BAD_REQUEST,
        ),
        ("GET", "/nowhere", Vec::new(), StatusCode::NOT_FOUND),
    ]
    .into_iter()
    .enumerate()
    {
        let sent = format!("trace:{i}/span=a-b_c.d+e");
        let headers = [
            ("content-type", "application/json"),
            ("x-request-id", &sent),
        ];
        let reply = request_with(s.http, method, path, &headers, body.clone()).await;
        assert_eq!(reply.status, status, "{path}");
        assert_eq!(id(&reply.headers), sent, "{path}");
        let (a, b) = (
            request_with(s.http, method, path, &headers[..1], body.clone()).await,
            request_with(s.http, method, path, &headers[..1], body.clone()).await,
        );
        assert!(made(&id(&a.headers)) && made(&id(&b.headers)), "{path}");
        assert_ne!(id(&a.headers), id(&b.headers), "{path}");
        let too_long = "x".repeat(129);
        for unusable in ["two words", "semi;colon", too_long.as_str()] {
            let headers = [headers[0], ("x-request-id", unusable)];
            let reply = request_with(s.http, method, path, &headers, body.clone()).await;
            assert!(made(&id(&reply.headers)), "{path} {unusable}");
        }
    }

    let mut client = s.grpc_client().await;
    let with_id = |id: &str, message: proto::OptimizeRequest| {
        let mut request = tonic::Request::new(message);
        request
            .metadata_mut()
            .insert("x-request-id", id.parse().unwrap());
        request
    };
    let good = || proto::OptimizeRequest {
        track: Some(track_proto(&track_points())),
        vehicle: None,
        options: Some(quick_options_proto()),
    };
    let answer = client.optimize(with_id("grpc-1", good())).await.unwrap();
    assert_eq!(id(&answer.metadata().clone().into_headers()), "grpc-1");
    let bad = proto::OptimizeRequest {
        track: None,
        ..good()
    };
    let refused = client.optimize(with_id("grpc-2", bad)).await.unwrap_err();
    assert_eq!(refused.code(), tonic::Code::InvalidArgument);
    assert_eq!(id(&refused.metadata().clone().into_headers()), "grpc-2");
    let plain = client.optimize(good()).await.unwrap();
    assert!(made(&id(&plain.metadata().clone().into_headers())));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_readiness_metrics_and_grpc_health() {
    let s = start(config(1, 4)).await;
    assert_eq!(get(s.http, "/healthz").await.status, StatusCode::OK);
    assert_eq!(get(s.http, "/readyz").await.status, StatusCode::OK);
    let nowhere = get(s.http, "/nowhere").await;
    assert_eq!(nowhere.status, StatusCode::NOT_FOUND);
    // the hint names every call of the API (it once left the sweep out)
    let hint = nowhere.json()["error"]["message"]
        .as_str()
        .unwrap()
        .to_string();
    for call in ["POST /v1/optimize", "POST /v1/evaluate", "POST /v1/sweep"] {
        assert!(hint.contains(call), "{hint}");
    }
    let wrong_method = get(s.http, "/v1/evaluate").await;
    assert_eq!(wrong_method.status, StatusCode::METHOD_NOT_ALLOWED);
    assert_eq!(wrong_method.json()["error"]["code"], "method_not_allowed");
    let _ = post_json(s.http, "/v1/optimize", &json!({"bad": 1})).await;
    assert_eq!(
        post_json(s.http, "/v1/optimize", &optimize_body())
            .await
            .status,
        StatusCode::OK
    );
    let metrics = get(s.http, "/metrics").await;
    let text = String::from_utf8_lossy(&metrics.body);
    for name in [
        "raceline_requests_total",
        "raceline_request_duration_seconds_bucket",
        "raceline_queue_depth",
        "raceline_cache_entries",
    ] {
        assert!(text.contains(name), "{name} missing from /metrics:\n{text}");
    }
    // which version and algorithm the replica runs (a rollout that changes lines shows)
    let build = format!(
        "raceline_build_info{{version=\"{v}\",algorithm=\"raceline/{v}/algorithm-",
        v = env!("CARGO_PKG_VERSION")
    );
    assert!(
        text.lines()
            .any(|l| l.starts_with(&build) && l.ends_with("\"} 1")),
        "no {build}…\"}} 1 in /metrics:\n{text}"
    );
    // every store of --cache-mb shows what it holds: after one optimization, each holds some
    for store in ["results", "tracks", "lines", "requests"] {
        let line = format!("raceline_store_bytes{{store=\"{store}\"}} ");
        let held: f64 = text
            .lines()
            .find_map(|l| l.strip_prefix(line.as_str()))
            .and_then(|v| v.trim().parse().ok())
            .unwrap_or_else(|| panic!("no {line} in /metrics:\n{text}"));
        assert!(held > 0.0, "{store}: {held}");
    }

    let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", s.grpc))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    for service in ["", "raceline.v1.Raceline"] {
        let reply = health
            .check(tonic_health::pb::HealthCheckRequest {
                service: service.into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            reply.status,
            tonic_health::pb::health_check_response::ServingStatus::Serving as i32
        );
    }
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reflection_lists_the_service() {
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    let s = start(config(1, 4)).await;
    let mut client = ServerReflectionClient::new(
        tonic::transport::Endpoint::from_shared(format!("http://{}", s.grpc))
            .unwrap()
            .connect()
            .await
            .unwrap(),
    );
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut stream = client
        .server_reflection_info(tokio_stream::iter([request]))
        .await
        .unwrap()
        .into_inner();
    let reply = stream.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = reply.message_response else {
        panic!("{reply:?}")
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(
        names.contains(&"raceline.v1.Raceline".to_string()),
        "{names:?}"
    );
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_variant_in_what_the_line_does_not_depend_on_reruns_only_the_speed_stage() {
    let s = start(config(1, 4)).await;
    let a = post_json(s.http, "/v1/optimize", &optimize_body())
        .await
        .json();
    assert_eq!(a["solver"]["reused"], json!([]));
    assert_eq!((s.state.pipeline_runs(), s.state.line_runs()), (1, 1));
    // other acceleration limits, top speed and traction model: the same line, another profile
    let mut variant = optimize_body();
    variant["vehicle"] =
        json!({ "accel_mps2": 6.0, "brake_mps2": 12.0, "v_max_mps": 40.0, "traction": "diamond" });
    let b = post_json(s.http, "/v1/optimize", &variant).await;
    assert_eq!(b.cache(), "miss", "another result");
    let b = b.json();
    assert_eq!((s.state.pipeline_runs(), s.state.line_runs()), (2, 1));
    assert_eq!(b["solver"]["reused"], json!(["line"]));
    assert_eq!(b["spline"], a["spline"]);
    assert_ne!(b["metrics"]["lap_time_s"], a["metrics"]["lap_time_s"]);
    // the same variant computed from nothing elsewhere: the same document, but for what says
    // how it was computed
    let fresh_server = start(config(1, 4)).await;
    let fresh = post_json(fresh_server.http, "/v1/optimize", &variant)
        .await
        .json();
    assert_eq!(fresh["solver"]["reused"], json!([]));
    let strip = |v: Value| {
        let mut v = without_timings(v);
        v["solver"].as_object_mut().unwrap().remove("reused");
        v
    };
    assert_eq!(strip(b), strip(fresh));
    // the width shapes the line: a new line stage
    variant["vehicle"]["vehicle_width_m"] = json!(1.5);
    let c = post_json(s.http, "/v1/optimize", &variant).await.json();
    assert_eq!(c["solver"]["reused"], json!([]));
    assert_eq!(s.state.line_runs(), 2);
    // under the lap-time objective the limits shape the line too
    let lap = lap_time_body;
    post_json(s.http, "/v1/optimize", &lap(8.0)).await;
    let runs = s.state.line_runs();
    let other = post_json(s.http, "/v1/optimize", &lap(6.0)).await.json();
    // its own line (a job per start, each with its refinement), continued from the
    // curvature lines the first one cached
    assert_eq!(s.state.line_runs(), runs + 6);
    assert_eq!(other["solver"]["reused"], json!(["curvature_line"]));
    fresh_server.stop().await;
    s.stop().await;
}

/// The quick optimize body on [`super::harness::refinable_options`].
fn body_for_refinement() -> Value {
    json!({ "track": track_json(&track_points()), "options": super::harness::refinable_options() })
}

/// The body of [`super::harness::lap_time_options`], for a vehicle of `accel_mps2`.
fn lap_time_body(accel_mps2: f64) -> Value {
    json!({
        "track": track_json(&track_points()),
        "options": super::harness::lap_time_options(),
        "vehicle": { "accel_mps2": accel_mps2 },
    })
}

/// A lone lap-time request runs its starts side by side when the pool has a free worker
/// beside the one it takes: each start's curvature line, then its lap-time line, are jobs in
/// the pool at once. On one worker, or with a worker busy, they run one after another. The
/// answer is the same every way.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lone_lap_time_request_runs_its_starts_side_by_side_on_free_workers() {
    let lap = || lap_time_body(8.0);
    let one = start(config(1, 4)).await;
    let serial = without_timings(post_json(one.http, "/v1/optimize", &lap()).await.json());
    assert_eq!(one.state.pool().most_admitted(), 1, "one job at a time");
    assert_eq!(
        serial["solver"]["lap_time_starts"]
            .as_array()
            .unwrap()
            .len(),
        3
    );
    // two workers, one of them busy: one job at a time beside the busy one
    let busy = start(config(2, 4)).await;
    let (release, gate) = std::sync::mpsc::channel::<()>();
    let blocker = busy
        .state
        .pool()
        .submit(move || {
            let _ = gate.recv();
        })
        .unwrap();
    let beside = without_timings(post_json(busy.http, "/v1/optimize", &lap()).await.json());
    assert_eq!(busy.state.pool().most_admitted(), 2);
    release.send(()).unwrap();
    blocker.await.unwrap();
    // two idle workers: the three starts' curvature jobs are admitted at once
    let idle = start(config(2, 4)).await;
    let parallel = without_timings(post_json(idle.http, "/v1/optimize", &lap()).await.json());
    assert!(
        idle.state.pool().most_admitted() >= 3,
        "{} jobs at most",
        idle.state.pool().most_admitted()
    );
    assert_eq!(idle.state.line_runs(), 9);
    assert_eq!(serial, beside);
    assert_eq!(serial, parallel);
    for s in [one, busy, idle] {
        s.stop().await;
    }
}

/// A further lap-time start that a check refuses is left out, not the request's failure, and
/// the answer lists it the same on both wires: on the 777 m oval at a 2 m step, 125 control
/// points pass the stations check (3 stations per control point) and the start at 1.2 times
/// that, 150, does not. Its error is the one a request for it alone gets. The chosen start's
/// refinement, at twice its control points, is refused the same way and listed too.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_further_start_or_a_refinement_a_check_refuses_is_listed_left_out_the_same_on_both_wires()
{
    let s = start(config(2, 4)).await;
    let options = |control_points: u32| {
        json!({
            "objective": "lap_time",
            "step_m": 2.0,
            "control_points": control_points,
            "lap_time_iterations": 2,
            "lap_time_refine_iterations": 2,
        })
    };
    let body = |control_points| json!({ "track": track_json(&track_points()), "options": options(control_points) });
    let rest = post_json(s.http, "/v1/optimize", &body(125)).await;
    rest.assert_ok();
    let rest = rest.json();
    let ran: Vec<u64> = rest["solver"]["lap_time_starts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["control_points"].as_u64().unwrap())
        .collect();
    assert_eq!(ran, [125, 113]);
    let alone = post_json(s.http, "/v1/optimize", &body(150)).await;
    assert_eq!(alone.status, StatusCode::BAD_REQUEST);
    let alone = alone.json();
    assert_eq!(
        rest["solver"]["lap_time_starts_left_out"],
        json!([{
            "control_points": 150,
            "error": alone["error"]["code"],
            "message": alone["error"]["message"],
        }])
    );
    assert_eq!(alone["error"]["code"], json!("invalid_input"));
    let chosen = rest["solver"]["lap_time_starts"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["chosen"] == json!(true))
        .unwrap()["control_points"]
        .as_u64()
        .unwrap();
    let refine = &rest["solver"]["lap_time_refine_left_out"];
    assert_eq!(refine["control_points"], json!(2 * chosen), "{refine}");
    assert_eq!(refine["error"], json!("invalid_input"), "{refine}");
    assert!(rest["solver"].get("lap_time_refine").is_none());
    // gRPC: the same problem (a hit on REST's entry), the same lists
    let mut client = s.grpc_client().await;
    let grpc = client
        .optimize(proto::OptimizeRequest {
            track: Some(track_proto(&track_points())),
            vehicle: None,
            options: Some(proto::Options {
                objective: Some(proto::Objective::LapTime as i32),
                step_m: Some(2.0),
                control_points: Some(125),
                lap_time_iterations: Some(2),
                lap_time_refine_iterations: Some(2),
                ..Default::default()
            }),
        })
        .await
        .unwrap();
    assert_eq!(grpc.metadata().get("x-raceline-cache").unwrap(), "hit");
    let solver = grpc.into_inner().solver.unwrap();
    let grpc_refine = solver.lap_time_refine_left_out.unwrap();
    assert_eq!(json!(grpc_refine.control_points), refine["control_points"]);
    assert_eq!(json!(grpc_refine.error), refine["error"]);
    assert_eq!(json!(grpc_refine.message), refine["message"]);
    assert!(solver.lap_time_refine.is_none());
    let left = solver.lap_time_starts_left_out;
    assert_eq!(left.len(), 1);
    assert_eq!(left[0].control_points, 150);
    assert_eq!(left[0].error, "invalid_input");
    assert_eq!(json!(left[0].message), alone["error"]["message"]);
    s.stop().await;
}

/// REST answers a lap-time request whose own start has no line from a further start, as
/// the library does (`a_lap_time_job_answers_from_a_further_start_when_its_own_start_has_no_line`):
/// its starts side by side on two idle workers, the same lap and the same starts left out.
/// The service once ended the request with its own start's error.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lap_time_request_answers_from_a_further_start_as_the_library_does() {
    let Some(dir) = super::fixtures::tracks_dir() else {
        return;
    };
    let problem = super::real_tracks::own_start_left_out(&dir);
    let sol = raceline::optimize(&problem).unwrap_or_else(|e| panic!("{e}"));
    let s = start(config(2, 4)).await;
    let body = json!({
        "track": { "csv": std::fs::read_to_string(dir.join("YasMarina.csv")).unwrap() },
        "options": serde_json::to_value(problem.options.params()).unwrap(),
    });
    let rest = post_json(s.http, "/v1/optimize", &body).await;
    rest.assert_ok();
    let rest = rest.json();
    assert_eq!(
        rest["metrics"]["lap_time_s"].as_f64(),
        Some(sol.metrics.lap_time_s)
    );
    let left = &rest["solver"]["lap_time_starts_left_out"];
    assert_eq!(
        *left,
        serde_json::to_value(&sol.solver.lap_time_starts_left_out).unwrap()
    );
    assert_eq!(left.as_array().map(Vec::len), Some(2), "{left}");
    s.stop().await;
}

/// The lap-time objective starts from the minimum-curvature line: a lap-time request after a
/// curvature one on the same track continues from the cached line instead of running the
/// curvature loop again, and answers what a server that never saw the curvature request
/// answers; that server, in turn, caches the curvature line it computed on the way. The
/// further starts' curvature lines are cached too: a request for another vehicle computes
/// only its lap-time line.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lap_time_request_continues_from_the_cached_curvature_line() {
    let lap = || lap_time_body(8.0);
    let strip = |v: Value| {
        let mut v = without_timings(v);
        v["solver"].as_object_mut().unwrap().remove("reused");
        v
    };
    let s = start(config(1, 4)).await;
    post_json(s.http, "/v1/optimize", &body_for_refinement()).await;
    assert_eq!(s.state.line_runs(), 1);
    let warm = post_json(s.http, "/v1/optimize", &lap()).await.json();
    assert_eq!(warm["solver"]["reused"], json!(["curvature_line"]));
    assert_eq!(
        s.state.line_runs(),
        9,
        "the request's own curvature line not again: the two further starts', the three starts' lap-time lines and their refinements"
    );
    // another vehicle: every start's curvature line is cached, only its starts' lap-time lines
    // and their refinements run
    let mut other = lap();
    other["vehicle"]["accel_mps2"] = json!(6.0);
    let other = post_json(s.http, "/v1/optimize", &other).await.json();
    assert_eq!(other["solver"]["reused"], json!(["curvature_line"]));
    assert_eq!(
        other["solver"]["lap_time_starts"].as_array().unwrap().len(),
        3
    );
    assert_eq!(s.state.line_runs(), 15);
    // from nothing: each start's curvature line and then its lap-time line and its
    // refinement, the same answer, and `raceline_line_runs_total` says which was which (the
    // recorder is the process's, so other tests may add to it meanwhile)
    let fresh = start(config(1, 4)).await;
    let kinds = ["curvature", "lap_time_start", "refinement"];
    let mut before = Vec::new();
    for kind in kinds {
        before.push(line_runs_metric(fresh.http, kind).await);
    }
    let cold = post_json(fresh.http, "/v1/optimize", &lap()).await.json();
    assert_eq!(cold["solver"]["reused"], json!([]));
    assert_eq!(fresh.state.line_runs(), 9);
    for (kind, before) in kinds.into_iter().zip(before) {
        let after = line_runs_metric(fresh.http, kind).await;
        assert!(after >= before + 3.0, "{kind}: {before} -> {after}");
    }
    assert!(
        cold["solver"]["lap_time_history_s"]
            .as_array()
            .unwrap()
            .len()
            > 1
    );
    assert_eq!(strip(warm), strip(cold));
    // and the curvature line it went through is in the stage cache
    let curvature = post_json(fresh.http, "/v1/optimize", &body_for_refinement())
        .await
        .json();
    assert_eq!(curvature["solver"]["reused"], json!(["line"]));
    assert_eq!(fresh.state.line_runs(), 9);
    fresh.stop().await;
    s.stop().await;
}

/// `raceline_line_runs_total{kind="<kind>"}` on the server at `http` (0 before the first
/// such run).
async fn line_runs_metric(http: std::net::SocketAddr, kind: &str) -> f64 {
    let name = format!("raceline_line_runs_total{{kind=\"{kind}\"}}");
    super::harness::metric(http, &name).await.unwrap_or(0.0)
}

/// The container's probe, `raceline-healthcheck`, exits 0 against a serving port named by
/// `RACELINE_HTTP` (the variable `raceline serve` reads) and 1 against a port nobody serves.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_healthcheck_probe_passes_on_a_serving_port_and_fails_on_a_closed_one() {
    let s = start(config(1, 4)).await;
    let closed = {
        let l = TcpListener::bind("127.0.0.1:0").await.unwrap();
        l.local_addr().unwrap()
    };
    let probe = |addr: std::net::SocketAddr| {
        tokio::task::spawn_blocking(move || {
            std::process::Command::new(env!("CARGO_BIN_EXE_raceline-healthcheck"))
                .env_clear()
                .env(ServeConfig::ENV_HTTP, addr.to_string())
                .output()
                .expect("running raceline-healthcheck")
        })
    };
    let up = probe(s.http).await.unwrap();
    assert!(up.status.success(), "{up:?}");
    let down = probe(closed).await.unwrap();
    assert_eq!(down.status.code(), Some(1), "{down:?}");
    assert!(
        String::from_utf8_lossy(&down.stderr).contains(&closed.to_string()),
        "{down:?}"
    );
    s.stop().await;
}
