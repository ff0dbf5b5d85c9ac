//! What the browser workbench (issue 11) needs from the service, on real listeners: the page
//! and its files under a policy that forbids other origins, the parts it asks for (`track`,
//! `reference_path`) only when asked, where a line leaves the track, tracks and lines as CSV
//! text in JSON, and `format=csv`. The page itself is tested in Chromium
//! (`tests/browser/workbench.py`, run by `.ci/browser.sh`).

use hyper::StatusCode;
use raceline::server::proto;
use raceline::server::workbench;
use serde_json::{json, Value};

use super::harness::{
    config, get, optimize_body, post_json, quick_options, start, track_csv, track_json,
    track_points, track_proto,
};

fn numbers(v: &Value) -> Vec<f64> {
    serde_json::from_value(v.clone()).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_page_and_its_files_are_served_under_a_policy_that_forbids_other_origins() {
    let s = start(config(1, 2)).await;
    let page = get(s.http, "/").await;
    assert_eq!(page.status, StatusCode::OK);
    assert!(page.headers["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/html"));
    let csp = page.headers["content-security-policy"].to_str().unwrap();
    assert!(csp.starts_with("default-src 'self'"), "{csp}");
    assert!(csp.contains("connect-src 'self'") && csp.contains("script-src 'self'"));
    let html = String::from_utf8(page.body.to_vec()).unwrap();
    assert!(html.contains(r#"<script type="module" src="/workbench/app.js">"#));
    for asset in workbench::ASSETS {
        let r = get(s.http, &format!("/workbench/{}", asset.name)).await;
        assert_eq!(r.status, StatusCode::OK, "{}", asset.name);
        assert_eq!(r.headers["content-type"], asset.content_type);
        assert_eq!(r.body, asset.body.as_bytes(), "{}", asset.name);
    }
    let missing = get(s.http, "/workbench/missing.js").await;
    assert_eq!(missing.status, StatusCode::NOT_FOUND);
    assert_eq!(missing.json()["error"]["code"], "not_found");
    assert!(missing.json()["error"]["message"]
        .as_str()
        .unwrap()
        .contains("app.js"));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_track_and_the_reference_path_come_only_when_asked_for_on_both_wires() {
    let s = start(config(1, 4)).await;
    let plain = post_json(s.http, "/v1/optimize", &optimize_body())
        .await
        .json();
    assert!(plain.get("track").is_none() && plain.get("reference_path").is_none());
    assert!(plain["track_limit_excursions"].is_array(), "a default part");

    let asked = post_json(
        s.http,
        "/v1/optimize?include=track,reference_path,reference,path",
        &optimize_body(),
    )
    .await;
    assert_eq!(asked.cache(), "hit", "include is not part of the key");
    let asked = asked.json();
    // the checked points come back as they were sent, with both edges
    let points = asked["track"]["points"].as_array().unwrap();
    assert_eq!(points.len(), track_points().len());
    assert_eq!(points[3]["x_m"], json!(track_points()[3][0]));
    assert_eq!(asked["track"]["closed"], true);
    let left = asked["track"]["left_edge"].as_array().unwrap();
    assert_eq!(left.len(), track_points().len());
    // the oval is 10 m wide: each edge point is 5 m from its centre point
    let (c, l) = (track_points()[0], &left[0]);
    let d = (l[0].as_f64().unwrap() - c[0]).hypot(l[1].as_f64().unwrap() - c[1]);
    assert!((d - 5.0).abs() < 1e-9, "{d}");
    // the reference path is the line reference.metrics measures
    let r = &asked["reference_path"];
    let s_m = numbers(&r["s_m"]);
    for column in [
        "x_m",
        "y_m",
        "kappa_radpm",
        "vx_mps",
        "ax_mps2",
        "n_m",
        "psi_rad",
    ] {
        assert_eq!(numbers(&r[column]).len(), s_m.len(), "{column}");
    }
    let length = asked["reference"]["metrics"]["length_m"].as_f64().unwrap();
    assert!(*s_m.last().unwrap() < length && *s_m.last().unwrap() > 0.98 * length);
    let max_v = numbers(&r["vx_mps"]).into_iter().fold(0.0, f64::max);
    assert_eq!(
        max_v,
        asked["reference"]["metrics"]["max_speed_mps"]
            .as_f64()
            .unwrap()
    );
    assert_ne!(r["x_m"], asked["path"]["x_m"]);

    // gRPC: the same parts, set only when named
    let mut client = s.grpc_client().await;
    let request = |include: &str| proto::OptimizeRequest {
        track: Some(track_proto(&track_points())),
        vehicle: None,
        options: Some(proto::Options {
            step_m: Some(5.0),
            control_points: Some(24),
            iterations: Some(3),
            include: include
                .split(',')
                .filter(|p| !p.is_empty())
                .map(String::from)
                .collect(),
            ..Default::default()
        }),
    };
    let plain = client.optimize(request("")).await.unwrap().into_inner();
    assert!(plain.track.is_none() && plain.reference_path.is_none());
    let asked = client
        .optimize(request("track,reference_path"))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(asked.track.unwrap().points.len(), track_points().len());
    assert_eq!(asked.reference_path.unwrap().s_m, s_m);
    assert!(asked.path.is_none());
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_line_pushed_off_the_track_is_listed_where_it_leaves_on_both_wires() {
    let s = start(config(1, 4)).await;
    let doc = post_json(s.http, "/v1/optimize", &optimize_body())
        .await
        .json();
    assert_eq!(
        doc["track_limit_excursions"],
        json!([]),
        "the optimized line holds"
    );
    // push the second-last control point 12 m outwards: it acts on [t_{S-2}, t_{S+2}], which
    // spans the start line, so the stretch that leaves the 10 m wide track wraps
    let mut spline = doc["spline"].clone();
    let k = spline["control_points"].as_array().unwrap().len() - 2;
    let cp = spline["control_points"][k].as_array().unwrap().clone();
    let (x, y) = (cp[0].as_f64().unwrap(), cp[1].as_f64().unwrap());
    let r = x.hypot(y);
    spline["control_points"][k] = json!([x * (r + 12.0) / r, y * (r + 12.0) / r]);
    let body = json!({
        "spline": spline,
        "track": track_json(&track_points()),
        "options": { "step_m": 5.0 },
    });
    let rest = post_json(s.http, "/v1/evaluate", &body).await.json();
    let list = rest["track_limit_excursions"].as_array().unwrap();
    assert_eq!(list.len(), 1, "{list:?}");
    let e = &list[0];
    let (a, b) = (
        e["s_start_m"].as_f64().unwrap(),
        e["s_end_m"].as_f64().unwrap(),
    );
    assert!(a > b, "the stretch wraps past the start line: {a} → {b}");
    let length = rest["metrics"]["length_m"].as_f64().unwrap();
    assert!(a > 0.8 * length && b < 0.2 * length, "{a} {b} of {length}");
    // at the stations it is at most the dense check's violation, and close to it
    let worst = e["max_excess_m"].as_f64().unwrap();
    let dense = rest["max_track_limit_violation_m"].as_f64().unwrap();
    assert!(
        worst <= dense + 1e-9 && worst > 0.9 * dense,
        "{worst} vs {dense}"
    );

    // gRPC, on its own server so the answer is computed again: the same stretch
    let t = start(config(1, 4)).await;
    let mut client = t.grpc_client().await;
    let number = |v: &Value| prost_types::Value {
        kind: Some(prost_types::value::Kind::NumberValue(v.as_f64().unwrap())),
    };
    let grpc = client
        .evaluate(proto::EvaluateRequest {
            spline: Some(proto::Spline {
                degree: 3,
                periodic: true,
                knots: numbers(&spline["knots"]),
                control_points: spline["control_points"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|p| prost_types::ListValue {
                        values: vec![number(&p[0]), number(&p[1])],
                    })
                    .collect(),
            }),
            track: Some(track_proto(&track_points())),
            options: Some(proto::EvaluateOptions {
                step_m: Some(5.0),
                ..Default::default()
            }),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(grpc.track_limit_excursions.len(), 1);
    let g = &grpc.track_limit_excursions[0];
    assert_eq!((g.s_start_m, g.s_end_m, g.max_excess_m), (a, b, worst));
    t.stop().await;
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_track_or_a_line_may_come_as_csv_text_parsed_as_the_cli_parses_files() {
    let s = start(config(1, 4)).await;
    let by_points = post_json(s.http, "/v1/optimize?include=metrics", &optimize_body()).await;
    let text = track_csv(&track_points());
    let by_csv = post_json(
        s.http,
        "/v1/optimize?include=metrics",
        &json!({ "track": { "csv": text }, "options": quick_options() }),
    )
    .await;
    assert_eq!(
        by_csv.cache(),
        "hit",
        "the same checked track: {:?}",
        by_csv.body
    );
    assert_eq!(by_csv.body, by_points.body);

    let both = post_json(
        s.http,
        "/v1/optimize",
        &json!({ "track": { "csv": text, "points": track_json(&track_points())["points"] } }),
    )
    .await;
    assert_eq!(both.status, StatusCode::BAD_REQUEST);
    assert_eq!(both.json()["error"]["field"], "track.csv");
    let broken = post_json(
        s.http,
        "/v1/optimize",
        &json!({ "track": { "csv": "0,0,5,5\n10,0,5,5\n20,abc,5,5\n" } }),
    )
    .await;
    assert_eq!(broken.status, StatusCode::BAD_REQUEST);
    let error = &broken.json()["error"];
    assert_eq!(error["field"], "track.csv");
    assert!(
        error["message"].as_str().unwrap().contains("line 3"),
        "{error}"
    );
    let open = post_json(
        s.http,
        "/v1/optimize?include=track",
        &json!({ "track": { "csv": text, "closed": false }, "options": quick_options() }),
    )
    .await;
    assert_eq!(open.json()["track"]["closed"], false);

    // a line: the oval's centre points as a raceline CSV with a # header
    let mut line_csv = String::from("# s_m; x_m; y_m; psi_rad\n");
    for (i, p) in track_points().iter().enumerate() {
        line_csv.push_str(&format!("{i}; {}; {}; 0\n", p[0], p[1]));
    }
    let points: Vec<Value> = track_points()
        .iter()
        .map(|p| json!({ "x_m": p[0], "y_m": p[1] }))
        .collect();
    let as_points = post_json(
        s.http,
        "/v1/evaluate?include=metrics",
        &json!({ "line": { "points": points }, "options": { "step_m": 5.0 } }),
    )
    .await;
    let as_csv = post_json(
        s.http,
        "/v1/evaluate?include=metrics",
        &json!({ "line": { "csv": line_csv }, "options": { "step_m": 5.0 } }),
    )
    .await;
    assert_eq!(as_csv.status, StatusCode::OK, "{:?}", as_csv.body);
    assert_eq!(as_csv.body, as_points.body);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn format_csv_answers_the_line_as_a_tum_raceline_file() {
    let s = start(config(1, 4)).await;
    let doc = post_json(s.http, "/v1/optimize", &optimize_body())
        .await
        .json();
    let csv = post_json(s.http, "/v1/optimize?format=csv", &optimize_body()).await;
    assert_eq!(csv.status, StatusCode::OK);
    assert_eq!(csv.cache(), "hit");
    assert!(csv.headers["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/csv"));
    let text = String::from_utf8(csv.body.to_vec()).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines[0], raceline::solution::Path::TUM_CSV_HEADER);
    assert_eq!(lines.len() - 1, numbers(&doc["path"]["s_m"]).len());
    let row: Vec<f64> = lines[1].split(',').map(|v| v.parse().unwrap()).collect();
    assert!((row[5] - numbers(&doc["path"]["vx_mps"])[0]).abs() < 1e-6);

    let body = json!({ "spline": doc["spline"], "options": { "step_m": 5.0 } });
    let evaluated = post_json(s.http, "/v1/evaluate?format=csv", &body).await;
    assert_eq!(evaluated.status, StatusCode::OK);
    assert!(evaluated.body.starts_with(b"# s_m,x_m,y_m"));
    let picture = post_json(s.http, "/v1/evaluate?format=svg", &body).await;
    assert_eq!(picture.status, StatusCode::BAD_REQUEST);
    assert!(picture.json()["error"]["message"]
        .as_str()
        .unwrap()
        .contains("use json or csv"));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_track_named_by_its_hash_is_served_from_the_store_on_both_wires() {
    let s = start(config(1, 4)).await;
    let first = post_json(s.http, "/v1/optimize?include=metrics", &optimize_body()).await;
    let hash = first.json()["track_hash"].as_str().unwrap().to_string();
    // another vehicle on the same track, named by its hash: a few hundred bytes
    let by_hash = json!({
        "track": { "hash": hash },
        "vehicle": { "accel_mps2": 6.0 },
        "options": quick_options(),
    });
    assert!(by_hash.to_string().len() < 300);
    let r = post_json(s.http, "/v1/optimize?include=metrics", &by_hash).await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    assert_eq!(r.cache(), "miss", "another vehicle is another result");
    assert_eq!(r.json()["track_hash"], json!(hash));
    let mut with_points = optimize_body();
    with_points["vehicle"] = json!({ "accel_mps2": 6.0 });
    let same = post_json(s.http, "/v1/optimize?include=metrics", &with_points).await;
    assert_eq!(same.cache(), "hit", "the hash names exactly the track");
    assert_eq!(same.body, r.body);
    // evaluate takes it too
    let doc = post_json(s.http, "/v1/optimize", &optimize_body())
        .await
        .json();
    let evaluated = post_json(
        s.http,
        "/v1/evaluate?include=max_track_limit_violation_m",
        &json!({ "spline": doc["spline"], "track": { "hash": hash }, "options": { "step_m": 5.0 } }),
    )
    .await;
    assert_eq!(evaluated.status, StatusCode::OK, "{:?}", evaluated.body);
    assert!(evaluated.json()["max_track_limit_violation_m"].is_number());

    // an unknown (or evicted) hash, and a hash with points
    let unknown = json!({ "track": { "hash": "ab".repeat(32) } });
    let r = post_json(s.http, "/v1/optimize", &unknown).await;
    assert_eq!(r.status, StatusCode::NOT_FOUND);
    let error = &r.json()["error"];
    assert_eq!(error["code"], "unknown_track");
    assert_eq!(error["field"], "track.hash");
    assert!(error["message"]
        .as_str()
        .unwrap()
        .contains("send track.points"));
    let both =
        json!({ "track": { "hash": hash, "points": track_json(&track_points())["points"] } });
    let r = post_json(s.http, "/v1/optimize", &both).await;
    assert_eq!(r.status, StatusCode::BAD_REQUEST);
    assert_eq!(r.json()["error"]["field"], "track.hash");

    // gRPC: the same store
    let mut client = s.grpc_client().await;
    let request = |hash: &str| proto::OptimizeRequest {
        track: Some(proto::Track {
            hash: Some(hash.to_string()),
            ..Default::default()
        }),
        vehicle: Some(proto::Vehicle {
            accel_mps2: Some(6.0),
            ..Default::default()
        }),
        options: Some(proto::Options {
            step_m: Some(5.0),
            control_points: Some(24),
            iterations: Some(3),
            include: vec!["metrics".into()],
            ..Default::default()
        }),
    };
    let response = client.optimize(request(&hash)).await.unwrap();
    assert_eq!(response.metadata().get("x-raceline-cache").unwrap(), "hit");
    assert_eq!(response.into_inner().track_hash, hash);
    let status = client
        .optimize(request(&"cd".repeat(32)))
        .await
        .unwrap_err();
    assert_eq!(status.code(), tonic::Code::NotFound);
    assert_eq!(
        status.metadata().get("x-raceline-error-code").unwrap(),
        "unknown_track"
    );
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_a_store_every_hash_is_unknown() {
    let s = start(raceline::server::ServeConfig {
        cache_mb: 0,
        ..config(1, 4)
    })
    .await;
    let first = post_json(s.http, "/v1/optimize?include=metrics", &optimize_body()).await;
    let hash = first.json()["track_hash"].as_str().unwrap().to_string();
    let r = post_json(
        s.http,
        "/v1/optimize",
        &json!({ "track": { "hash": hash } }),
    )
    .await;
    assert_eq!(r.status, StatusCode::NOT_FOUND);
    assert_eq!(r.json()["error"]["code"], "unknown_track");
    s.stop().await;
}
