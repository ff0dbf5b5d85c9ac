//! Hostile and careless requests (issue 8), each a finding that once aborted the process,
//! answered with wrong numbers or blamed the wrong thing: over real listeners on
//! 127.0.0.1:0, every one answered with the class and field it deserves while the server
//! stays up. The core-level twins (bounds, deadlines in every stage, edge distances on small
//! circles) are below the service cases.

use std::time::{Duration, Instant};

use hyper::StatusCode;
use raceline::clock::Clock;
use raceline::geometry::TrackGeometry;
use raceline::limits::{dense_check, station_rows, Hints};
use raceline::server::proto;
use raceline::server::ServeConfig;
use raceline::{
    evaluate, optimize, Error, Evaluand, Line, Options, OptionsParams, Problem, Track, Vehicle,
    VehicleParams,
};
use serde_json::{json, Value};

use super::fixtures::track_from_rows;
use super::harness::{
    config, expect_error, get, optimize_body, oval, post_json, request, start, track_csv,
    track_json, track_points,
};

/// The standard optimize body with `edit` applied.
fn edited(edit: &dyn Fn(&mut Value)) -> Value {
    let mut body = optimize_body();
    edit(&mut body);
    body
}

/// `n` points on a circle of `radius_m`, `half_width_m` to each side.
fn circle(n: usize, radius_m: f64, half_width_m: f64) -> Vec<[f64; 4]> {
    (0..n)
        .map(|i| {
            let t = std::f64::consts::TAU * i as f64 / n as f64;
            [
                radius_m * t.cos(),
                radius_m * t.sin(),
                half_width_m,
                half_width_m,
            ]
        })
        .collect()
}

/// The few-hundred-byte spline of the issue: knots spanning 8e12 m.
fn huge_spline() -> Value {
    json!({"degree": 3, "periodic": true,
        "knots": [0, 1e12, 2e12, 3e12, 4e12, 5e12, 6e12, 7e12, 8e12],
        "control_points": [[1e12, 0], [7e11, 7e11], [0, 1e12], [-7e11, 7e11], [-1e12, 0],
            [-7e11, -7e11], [0, -1e12], [7e11, -7e11]]})
}

/// The same knots around a 100 m circle of control points.
fn small_points_huge_knots() -> Value {
    let mut doc = huge_spline();
    for c in doc["control_points"].as_array_mut().unwrap() {
        for v in c.as_array_mut().unwrap() {
            *v = json!(v.as_f64().unwrap() * 1e-10);
        }
    }
    doc
}

/// A star: radius 100 m ± 40 m over ten lobes, 400 points, 10 m wide; eight control points
/// cannot follow it.
fn star() -> Vec<[f64; 4]> {
    (0..400)
        .map(|i| {
            let t = std::f64::consts::TAU * i as f64 / 400.0;
            let r = 100.0 + 40.0 * (10.0 * t).sin();
            [r * t.cos(), r * t.sin(), 5.0, 5.0]
        })
        .collect()
}

fn line_json(points: &[[f64; 4]]) -> Value {
    let points: Vec<Value> = points
        .iter()
        .map(|p| json!({"x_m": p[0], "y_m": p[1]}))
        .collect();
    json!({ "points": points })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn requests_implying_unbounded_work_are_400s_before_any_work() {
    let s = start(config(1, 4)).await;
    let bad = StatusCode::BAD_REQUEST;
    let big_circle = json!({ "track": track_json(&circle(200, 1e7, 5.0)),
        "options": {"control_points": 8} });
    // (path, body, the field named, what the message says)
    let cases: Vec<(&str, Value, &str, &str)> = vec![
        (
            "/v1/evaluate",
            json!({ "spline": huge_spline() }),
            "spline.control_points[0]",
            "coordinates are metres",
        ),
        (
            "/v1/optimize",
            edited(&|b| b["options"]["initial_spline"] = huge_spline()),
            "options.initial_spline.control_points[0]",
            "coordinates are metres",
        ),
        (
            "/v1/evaluate",
            json!({ "spline": small_points_huge_knots() }),
            "spline.knots",
            "span",
        ),
        (
            "/v1/evaluate",
            json!({ "line": line_json(&circle(50, 1e7, 1.0)) }),
            "line.points",
            "km long",
        ),
        ("/v1/optimize", big_circle, "track.points", "km long"),
        (
            "/v1/optimize",
            json!({ "track": track_json(&circle(16, 1e200, 1.0)) }),
            "track.points[0].x_m",
            "coordinates are metres",
        ),
        (
            "/v1/optimize",
            edited(&|b| b["track"]["points"][7]["x_m"] = json!(1e308)),
            "track.points[7].x_m",
            "1e308",
        ),
        (
            "/v1/optimize",
            json!({ "track": track_json(&circle(2000, 14_000.0, 5.0)),
                "options": {"step_m": 0.1} }),
            "options.step_m",
            "use a step of at least",
        ),
        (
            "/v1/optimize",
            edited(&|b| {
                let limit =
                    json!({"s_start_m": 0.0, "s_end_m": 50.0, "left_m": 1.0, "right_m": -1.0});
                b["options"]["limits"] = json!(vec![limit; raceline::options::MAX_LIMITS + 1]);
            }),
            "options.limits",
            "at most 100 custom limits, got 101",
        ),
    ];
    for (path, body, field, says) in &cases {
        expect_error(&s, path, body, bad, "invalid_input", Some(field), says).await;
    }
    let mut client = s.grpc_client().await;
    let knots: Vec<f64> = (0..9).map(|k| k as f64 * 1e12).collect();
    let ctrl = (0..8)
        .map(|k| {
            let t = std::f64::consts::TAU * k as f64 / 8.0;
            prost_types::ListValue {
                values: [1e12 * t.cos(), 1e12 * t.sin()]
                    .map(|x| prost_types::Value {
                        kind: Some(prost_types::value::Kind::NumberValue(x)),
                    })
                    .to_vec(),
            }
        })
        .collect();
    let status = client
        .evaluate(proto::EvaluateRequest {
            spline: Some(proto::Spline {
                degree: 3,
                periodic: true,
                knots,
                control_points: ctrl,
            }),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), tonic::Code::InvalidArgument);
    assert!(
        status.message().contains("spline.control_points[0]"),
        "{status:?}"
    );
    assert_eq!(get(s.http, "/healthz").await.status, StatusCode::OK);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn out_of_range_numbers_are_400s_that_name_the_field_and_the_cause() {
    let s = start(config(1, 4)).await;
    let bad = StatusCode::BAD_REQUEST;
    let millimetres: Vec<[f64; 4]> = track_points()
        .iter()
        .map(|p| p.map(|v| v * 1000.0))
        .collect();
    let cases: Vec<(Value, &str, &str)> = vec![
        (
            edited(&|b| b["vehicle"] = json!({"v_max_mps": 1e308, "lat_left_mps2": 1e308})),
            "vehicle.lat_left_mps2",
            "between 0.01 and 1000",
        ),
        (
            edited(&|b| b["vehicle"] = json!({"v_max_mps": 5e-324})),
            "vehicle.v_max_mps",
            "between 0.1 and 1000",
        ),
        (
            json!({ "track": track_json(&millimetres) }),
            "track.points",
            "a track in millimetres",
        ),
        (
            edited(&|b| b["track"]["points"][2]["w_tr_left_m"] = json!(1e6)),
            "track.points[2].w_tr_left_m",
            "at most 500 m",
        ),
        (
            edited(&|b| {
                b["options"]["parameterization"] = json!("free_xy");
                b["options"]["trust_region_m"] = json!(1e308);
            }),
            "options.trust_region_m",
            "between",
        ),
        (
            edited(&|b| b["options"]["step_m"] = json!(50.0)),
            "options.step_m",
            "stations per control point",
        ),
        (
            json!({ "track": track_json(&star()), "options": {"control_points": 8} }),
            "options.control_points",
            "use more control points",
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
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn duplicate_keys_are_refused_in_every_object_and_in_the_query() {
    let s = start(config(1, 4)).await;
    let bad = StatusCode::BAD_REQUEST;
    let text = serde_json::to_string(&optimize_body()).unwrap();
    let twice = text.replacen("\"step_m\":5.0", "\"step_m\":5.0,\"step_m\":7.0", 1);
    assert_ne!(text, twice, "the fixture has options.step_m");
    let reply = request(
        s.http,
        "POST",
        "/v1/optimize",
        "application/json",
        twice.into(),
    )
    .await;
    assert_eq!(reply.status, bad);
    assert_eq!(reply.json()["error"]["field"], "options.step_m");
    assert!(reply.json()["error"]["message"]
        .as_str()
        .unwrap()
        .contains("duplicate"));
    let reply = request(
        s.http,
        "POST",
        "/v1/optimize?step_m=5&control_points=24&step_m=7",
        "text/csv",
        track_csv(&track_points()).into(),
    )
    .await;
    assert_eq!(reply.status, bad);
    assert_eq!(reply.json()["error"]["field"], "query.step_m");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn null_members_bom_and_the_documented_minimum_track_are_accepted() {
    let s = start(config(1, 4)).await;
    let mut body = optimize_body();
    body["vehicle"] = json!({"traction": null, "accel_mps2": null});
    let with_nulls = post_json(s.http, "/v1/optimize", &body).await;
    assert_eq!(with_nulls.status, StatusCode::OK, "{:?}", with_nulls.body);
    body["vehicle"] = json!({});
    let plain = post_json(s.http, "/v1/optimize", &body).await;
    assert_eq!(with_nulls.body, plain.body, "null is the default");

    let csv = format!("\u{feff}{}", track_csv(&track_points()));
    let reply = request(
        s.http,
        "POST",
        "/v1/optimize?step_m=5&control_points=24&iterations=3",
        "text/csv",
        csv.into(),
    )
    .await;
    assert_eq!(reply.status, StatusCode::OK, "{:?}", reply.body);

    // five points (the documented minimum) with the defaults: nothing the client never sent
    // is blamed
    let five = json!({ "track": track_json(&circle(5, 60.0, 6.0)) });
    let reply = post_json(s.http, "/v1/optimize", &five).await;
    assert_eq!(reply.status, StatusCode::OK, "{:?}", reply.body);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_evaluate_past_its_deadline_is_a_504() {
    let s = start(ServeConfig {
        job_timeout_ms: 1,
        ..config(1, 4)
    })
    .await;
    // a 90 km line at 0.5 m: 180 000 stations, far more than a millisecond of work
    let long = json!({ "line": line_json(&circle(5000, 14_000.0, 1.0)),
        "options": {"step_m": 0.5} });
    let t = Instant::now();
    expect_error(
        &s,
        "/v1/evaluate",
        &long,
        StatusCode::GATEWAY_TIMEOUT,
        "deadline_exceeded",
        None,
        "deadline",
    )
    .await;
    eprintln!(
        "evaluate past a 1 ms deadline answered after {:?}",
        t.elapsed()
    );
    s.stop().await;
}

/// 100 000 points (the most a track may have) in hairpins 0.6 m apart, 0.2 m wide but for
/// one point of 500 m (the widest a half width may be): the edges fold back at every
/// hairpin, and the search for their loops reaches as far as the widest point says (a
/// quarter of the lap here), over segments that all lie close together.
fn folded_meander() -> Vec<[f64; 4]> {
    let (column, height, gap) = (200, 20.0, 0.6);
    let columns = 490;
    let mut points = Vec::with_capacity(100_000);
    for c in 0..columns {
        for k in 0..column {
            let f = k as f64 / (column - 1) as f64;
            let y = if c % 2 == 0 { f } else { 1.0 - f } * height;
            let x = c as f64 * gap + 0.25 * (std::f64::consts::PI * f).sin();
            points.push([x, y, 0.2, 0.2]);
        }
    }
    // back along the bottom to the start
    let (end, back) = (points[points.len() - 1][0], 100_000 - points.len());
    for k in 0..back {
        let f = k as f64 / back as f64;
        let y = -3.0 - 2.0 * (std::f64::consts::PI * f).sin();
        points.push([end * (1.0 - f), y, 0.2, 0.2]);
    }
    points[5000][3] = 500.0;
    points
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_track_whose_edges_fold_everywhere_is_a_504_at_its_deadline_not_after_cutting_them() {
    // the edges take seconds even stepping over far segments (6.4 s for this shape on
    // this workplace's VM), so a 100 ms deadline passes inside them with a wide margin
    let s = start(ServeConfig {
        job_timeout_ms: 100,
        ..config(1, 4)
    })
    .await;
    let csv = track_csv(&folded_meander());
    let t = Instant::now();
    // before the edges' loop cutting checked the deadline (and stepped over far segments)
    // this answer came after 86 s on this workplace's VM; a bound of 40 s tells the two
    // apart without timing the service
    let reply = tokio::time::timeout(
        Duration::from_secs(40),
        request(s.http, "POST", "/v1/optimize", "text/csv", csv.into_bytes()),
    )
    .await
    .expect("a job past its 100 ms deadline is answered well within 40 s");
    assert_eq!(
        reply.status,
        StatusCode::GATEWAY_TIMEOUT,
        "{:?}",
        String::from_utf8_lossy(&reply.body)
    );
    assert_eq!(reply.json()["error"]["code"], "deadline_exceeded");
    eprintln!(
        "folded edges past a 100 ms deadline answered after {:?}",
        t.elapsed()
    );
    assert_eq!(get(s.http, "/healthz").await.status, StatusCode::OK);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_small_circle_evaluates_to_its_true_edge_distance_over_rest() {
    let s = start(config(1, 4)).await;
    let points = circle(200, 1.0, 0.3);
    let body = json!({ "line": line_json(&points), "track": track_json(&points),
        "vehicle": {"vehicle_width_m": 0.2} });
    let reply = post_json(s.http, "/v1/evaluate", &body).await;
    assert_eq!(reply.status, StatusCode::OK);
    let d = reply.json()["min_edge_distance_m"].as_f64().unwrap();
    assert!((d - 0.3).abs() < 2e-3, "{d}");
    let reply = post_json(
        s.http,
        "/v1/optimize",
        &json!({ "track": track_json(&points), "vehicle": {"vehicle_width_m": 0.2} }),
    )
    .await;
    assert_eq!(reply.status, StatusCode::OK, "{:?}", reply.body);
    s.stop().await;
}

// ---- the core ---------------------------------------------------------------------------

fn track_of(points: &[[f64; 4]]) -> Track {
    track_from_rows(points).unwrap()
}

fn car(width: f64) -> Vehicle {
    Vehicle::new(VehicleParams {
        vehicle_width_m: width,
        ..Default::default()
    })
    .unwrap()
}

#[test]
fn edge_distances_are_right_on_circles_of_every_radius() {
    for radius in [1.0, 2.0, 3.0, 4.0, 10.0] {
        let points = circle(200, radius, 0.3);
        let track = track_of(&points);
        let line = Line::new(points.iter().map(|p| [p[0], p[1]]).collect()).unwrap();
        let e = evaluate(&line, Some(&track), &car(0.2), 0.1 * radius).unwrap();
        let d = e.min_edge_distance_m.unwrap();
        assert!((d - 0.3).abs() < 2e-3, "radius {radius}: {d}");
        let sol = optimize(&Problem::new(track, car(0.2), Options::default()).unwrap())
            .unwrap_or_else(|e| panic!("radius {radius}: {e}"));
        assert!(sol.max_track_limit_violation_m < 0.01, "radius {radius}");
    }
}

#[test]
fn more_custom_limits_than_the_bound_are_refused_before_any_work() {
    let limit = raceline::options::LimitOverride {
        s_start_m: 0.0,
        s_end_m: 50.0,
        left_m: 1.0,
        right_m: -1.0,
    };
    let with = |n| {
        Options::new(raceline::options::OptionsParams {
            limits: vec![limit; n],
            ..Default::default()
        })
    };
    assert!(with(raceline::options::MAX_LIMITS).is_ok());
    let refused = with(raceline::options::MAX_LIMITS + 1).unwrap_err();
    assert!(
        matches!(&refused, Error::InvalidInput { field, .. } if field.to_string() == "options.limits"),
        "{refused:?}"
    );
}

#[test]
fn every_stage_stops_at_an_expired_deadline() {
    let track = track_of(&oval(200.0, 60.0, 5.0));
    let expired = Clock::new(Some(Instant::now()));
    let exceeded = |r: Result<(), Error>, stage: &str| {
        assert!(
            matches!(r, Err(Error::DeadlineExceeded { .. })),
            "{stage}: {r:?}"
        );
    };
    let options = Options::default();
    exceeded(
        raceline::reference::build(&track, &options, &expired).map(|_| ()),
        "fit",
    );
    // a circle whose half width exceeds its radius: its inner edge runs backwards all
    // round, so building the edges cuts loops, which checks the deadline (an oval's edges
    // need no cutting)
    exceeded(
        TrackGeometry::new(&track_of(&circle(400, 20.0, 30.0)), &expired).map(|_| ()),
        "edges",
    );
    let refl = raceline::reference::build(&track, &options, &Clock::new(None)).unwrap();
    let geo = TrackGeometry::new(&track, &Clock::new(None)).unwrap();
    let us: Vec<f64> = refl.stations.iter().map(|s| s.u).collect();
    exceeded(
        station_rows(&refl.spline, &us, &geo, 1.0, |u| u, &expired).map(|_| ()),
        "limit rows",
    );
    exceeded(
        dense_check(&refl.spline, &geo, 1.0, Hints::Parameter, &expired).map(|_| ()),
        "dense check",
    );
    let problem = Problem::new(track.clone(), Vehicle::default(), options).unwrap();
    exceeded(
        raceline::optimize_until(&problem, Some(Instant::now())).map(|_| ()),
        "optimize",
    );
    let line = Evaluand::Points(
        Line::new(
            oval(200.0, 60.0, 5.0)
                .iter()
                .map(|p| [p[0], p[1]])
                .collect(),
        )
        .unwrap(),
    );
    exceeded(
        raceline::pipeline::evaluate_until(&line, Some(&track), &Vehicle::default(), 3.0, {
            Some(Instant::now())
        })
        .map(|_| ()),
        "evaluate",
    );
}

#[test]
fn the_work_budget_names_the_step() {
    let track = track_of(&oval(200.0, 60.0, 5.0));
    let fine = Options::new(OptionsParams {
        step_m: Some(0.1),
        ..Default::default()
    })
    .unwrap();
    let tight = raceline::pipeline::Budget { max_stations: 1000 };
    let e =
        Problem::with_budget(track.clone(), Vehicle::default(), fine.clone(), &tight).unwrap_err();
    assert_eq!(e.field(), Some("options.step_m"), "{e}");
    assert!(e.to_string().contains("limit of 1000"), "{e}");
    Problem::new(track, Vehicle::default(), fine).unwrap();
}

#[test]
fn a_budget_above_the_default_is_honoured_by_the_job_itself() {
    // 88 km at 0.4 m: 220 000 stations, over the default 200 000
    let line = Evaluand::Points(
        Line::new(
            circle(5000, 14_000.0, 1.0)
                .iter()
                .map(|p| [p[0], p[1]])
                .collect(),
        )
        .unwrap(),
    );
    let vehicle = Vehicle::default();
    let e = raceline::pipeline::evaluate_until(&line, None, &vehicle, 0.4, None).unwrap_err();
    assert_eq!(e.field(), Some("options.step_m"), "{e}");
    let larger = raceline::pipeline::Budget {
        max_stations: 300_000,
    };
    raceline::pipeline::evaluate_within(&line, None, &vehicle, 0.4, None, &larger).unwrap();
}
