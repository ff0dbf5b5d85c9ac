//! Property tests over hostile input (issue 8): arbitrary bytes through the CSV and JSON
//! parsers, arbitrary structured requests through the REST request conversion (the router,
//! in process), and arbitrary small problems through the core's `optimize` and `evaluate`,
//! with the curvature objective and with the lap-time one.
//! The properties: no panic, no non-finite number in a success, an invalid input names a
//! field, and no request is a 5xx.
//!
//! Deterministic: a fixed seed and a fixed number of cases per test, so CI is bounded.
//! Run longer with `RACELINE_FUZZ_CASES=5000 cargo test --release --test main fuzz`, and
//! with another seed with `RACELINE_FUZZ_SEED=<u8>`.

use axum::body::Body;
use http_body_util::BodyExt;
use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
use raceline::server::{rest, AppState, ServeConfig};
use raceline::{
    evaluate, optimize, Error, Line, Options, OptionsParams, Problem, Track, Vehicle, VehicleParams,
};
use serde_json::{json, Value};
use tower::ServiceExt;

use super::fixtures::track_from_rows;

/// A runner with a fixed seed and `cases` cases (or `RACELINE_FUZZ_CASES`).
fn runner(cases: u32) -> TestRunner {
    let env = |name: &str| std::env::var(name).ok().and_then(|v| v.parse::<u32>().ok());
    let config = Config {
        cases: env("RACELINE_FUZZ_CASES").unwrap_or(cases),
        failure_persistence: None,
        ..Config::default()
    };
    let seed = env("RACELINE_FUZZ_SEED").map_or(7, |s| s as u8);
    TestRunner::new_with_rng(
        config,
        TestRng::from_seed(RngAlgorithm::ChaCha, &[seed; 32]),
    )
}

/// An invalid input must name what to change.
fn names_a_field(e: &Error) -> bool {
    !matches!(e, Error::InvalidInput { field, .. } if field.is_empty())
}

/// A number as a hostile client sends it: ordinary, extreme, tiny, negative or zero.
fn number() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -500.0..500.0f64,
        1 => Just(0.0),
        1 => Just(1e308),
        1 => Just(-1e308),
        1 => Just(5e-324),
        1 => Just(1e12),
        1 => 1e-9..1e-3f64,
    ]
}

/// CSV-like text: rows of 1–5 fields of hostile numbers or words, with the separators and
/// headers the reader accepts.
fn csv_text() -> impl Strategy<Value = String> {
    let field = prop_oneof![
        6 => number().prop_map(|x| format!("{x}")),
        1 => Just("NaN".to_string()),
        1 => Just("inf".to_string()),
        1 => Just("x_m".to_string()),
        1 => "[a-z#; ,]{0,6}",
    ];
    let row = (
        prop::collection::vec(field, 1..5),
        prop_oneof![Just(","), Just(";"), Just(" ")],
    )
        .prop_map(|(fields, sep)| fields.join(sep));
    (
        prop::collection::vec(row, 0..40),
        any::<bool>(),
        any::<bool>(),
    )
        .prop_map(|(rows, header, bom)| {
            let mut text = String::new();
            if bom {
                text.push('\u{feff}');
            }
            if header {
                text.push_str("# x_m,y_m,w_tr_right_m,w_tr_left_m\n");
            }
            text + &rows.join("\n")
        })
}

#[test]
fn arbitrary_bytes_and_csv_never_panic_the_parsers_and_errors_name_a_field() {
    let mut bytes = runner(300);
    bytes
        .run(&prop::collection::vec(any::<u8>(), 0..600), |b| {
            let text = String::from_utf8_lossy(&b);
            for r in [
                Track::from_csv(&text).map(|_| ()),
                Track::from_json(&text).map(|_| ()),
                Line::from_csv(&text).map(|_| ()),
            ] {
                if let Err(e) = r {
                    prop_assert!(names_a_field(&e), "{e}");
                }
            }
            Ok(())
        })
        .unwrap();
    let mut csv = runner(300);
    csv.run(&csv_text(), |text| {
        for r in [
            Track::from_csv(&text).map(|_| ()),
            Line::from_csv(&text).map(|_| ()),
        ] {
            if let Err(e) = r {
                prop_assert!(names_a_field(&e), "{e}");
            }
        }
        Ok(())
    })
    .unwrap();
}

/// A small closed track: `n` points on a wobbly circle, widths around `w`, optionally one
/// point replaced by hostile numbers.
fn small_track() -> impl Strategy<Value = Vec<[f64; 4]>> {
    (
        5usize..60,
        2.0..300.0f64,
        0.2..20.0f64,
        0.0..0.3f64,
        prop::option::weighted(0.2, (0usize..60, 0usize..4, number())),
    )
        .prop_map(|(n, radius, w, wobble, poke)| {
            let mut pts: Vec<[f64; 4]> = (0..n)
                .map(|i| {
                    let t = std::f64::consts::TAU * i as f64 / n as f64;
                    let r = radius * (1.0 + wobble * (3.0 * t).sin());
                    [r * t.cos(), r * t.sin(), w, w * (1.0 + wobble)]
                })
                .collect();
            if let Some((i, k, x)) = poke {
                pts[i % n][k] = x;
            }
            pts
        })
}

fn vehicle_json() -> impl Strategy<Value = Value> {
    let limit = prop_oneof![19 => 0.5..40.0f64, 1 => number()];
    (
        limit.clone(),
        limit.clone(),
        limit,
        prop_oneof![19 => 5.0..150.0f64, 1 => number()],
        prop_oneof![19 => 0.1..3.0f64, 1 => number()],
        prop_oneof![9 => Just("ellipse"), 9 => Just("diamond"), 1 => Just("square")],
    )
        .prop_map(|(accel, brake, lat, v_max, width, traction)| {
            json!({"accel_mps2": accel, "brake_mps2": brake, "lat_left_mps2": lat,
                "lat_right_mps2": lat, "v_max_mps": v_max, "vehicle_width_m": width,
                "traction": traction})
        })
}

fn options_json() -> impl Strategy<Value = Value> {
    (
        prop::option::of(prop_oneof![9 => 0.1..10.0f64, 1 => number()]),
        prop::option::of(0u64..60),
        prop_oneof![Just("adaptive"), Just("uniform")],
        prop_oneof![Just("normal"), Just("free_xy")],
        1u64..5,
        prop::option::weighted(0.2, (number(), number())),
    )
        .prop_map(|(step, cps, knots, param, iterations, section)| {
            let mut o = json!({"knots": knots, "parameterization": param,
                "iterations": iterations});
            if let Some(s) = step {
                o["step_m"] = json!(s);
            }
            if let Some(n) = cps {
                o["control_points"] = json!(n);
            }
            if let Some((a, b)) = section {
                o["section"] = json!({"s_start_m": a, "s_end_m": b});
            }
            o
        })
}

fn track_json(points: &[[f64; 4]]) -> Value {
    let points: Vec<Value> = points
        .iter()
        .map(|[x, y, r, l]| json!({"x_m": x, "y_m": y, "w_tr_right_m": r, "w_tr_left_m": l}))
        .collect();
    json!({ "points": points })
}

/// A request through the router in process: its status and JSON body.
async fn call(state: &AppState, path: &str, body: Vec<u8>) -> (u16, Value) {
    let request = axum::http::Request::post(path)
        .header("content-type", "application/json")
        .body(Body::from(body))
        .unwrap();
    let response = rest::router(state.clone()).oneshot(request).await.unwrap();
    let status = response.status().as_u16();
    let bytes = response.into_body().collect().await.unwrap().to_bytes();
    (
        status,
        serde_json::from_slice(&bytes).unwrap_or(Value::Null),
    )
}

/// Every `null` in a success document, by path (none may be there but the optional limit
/// members of an evaluation without a track).
fn nulls(v: &Value, path: &str, out: &mut Vec<String>) {
    match v {
        Value::Null => out.push(path.to_string()),
        Value::Array(items) => items.iter().for_each(|x| nulls(x, path, out)),
        Value::Object(map) => map
            .iter()
            .for_each(|(k, x)| nulls(x, &format!("{path}.{k}"), out)),
        _ => {}
    }
}

#[test]
fn arbitrary_structured_requests_are_never_5xx_and_successes_are_finite() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let state = AppState::new(&ServeConfig {
        workers: 1,
        queue: 4,
        cache_mb: 0,
        job_timeout_ms: 20_000,
        ..ServeConfig::default()
    });
    let request = (
        small_track(),
        vehicle_json(),
        options_json(),
        any::<bool>(),
        0usize..8,
    );
    let mut runner = runner(64);
    let ok = std::cell::Cell::new(0);
    runner
        .run(&request, |(track, vehicle, options, evaluate, garble)| {
            let body = if evaluate {
                let line: Vec<Value> = track
                    .iter()
                    .map(|p| json!({"x_m": p[0], "y_m": p[1]}))
                    .collect();
                json!({"line": {"points": line}, "track": track_json(&track),
                    "vehicle": vehicle, "options": {"step_m": options.get("step_m")}})
            } else {
                json!({"track": track_json(&track), "vehicle": vehicle, "options": options})
            };
            let mut bytes = serde_json::to_vec(&body).unwrap();
            // some requests cut short or with a stray byte: the parser's turn
            match garble {
                1 => bytes.truncate(bytes.len() / 2),
                2 => bytes.insert(bytes.len() / 3, b'}'),
                _ => {}
            }
            let path = if evaluate {
                "/v1/evaluate"
            } else {
                "/v1/optimize"
            };
            let (status, doc) = rt.block_on(call(&state, path, bytes));
            prop_assert!(matches!(status, 200 | 400 | 422), "{status}: {doc}");
            if status == 200 {
                ok.set(ok.get() + 1);
                let mut found = Vec::new();
                nulls(&doc, "", &mut found);
                prop_assert!(found.is_empty(), "non-finite numbers at {found:?}");
            } else {
                prop_assert!(
                    status == 422 || doc["error"]["field"].is_string(),
                    "a 400 names a field: {doc}"
                );
            }
            Ok(())
        })
        .unwrap();
    // the cases must reach the core, not only the validation
    eprintln!("structured requests: {} answered 200", ok.get());
    assert!(
        ok.get() > 0,
        "no request was valid: the strategy only tests validation"
    );
}

/// `cases` cases of `strategy` through `solve`, which builds a problem from each and optimizes
/// it. What the core may answer to bounded input: a solution whose path is finite and whose
/// lap time is positive, or an error that names what to change and is not the solver's
/// failure. At least one case must reach a solution; `what` names them in the count printed.
fn core_cases<S: Strategy>(
    what: &str,
    cases: u32,
    strategy: S,
    solve: impl Fn(S::Value) -> Result<raceline::Solution, Error>,
) {
    let solved = std::cell::Cell::new(0);
    runner(cases)
        .run(&strategy, |value| {
            match solve(value) {
                Ok(s) => {
                    for (name, column) in s.path.columns() {
                        assert!(column.iter().all(|x| x.is_finite()), "optimize {name}");
                    }
                    assert!(s.metrics.lap_time_s.is_finite() && s.metrics.lap_time_s > 0.0);
                    solved.set(solved.get() + 1);
                }
                Err(e) => {
                    prop_assert!(names_a_field(&e), "{e}");
                    prop_assert!(
                        !matches!(e, Error::Solver { .. }),
                        "a solver failure on bounded input: {e}"
                    );
                }
            }
            Ok(())
        })
        .unwrap();
    eprintln!("{what}: {} optimized", solved.get());
    assert!(solved.get() > 0, "no problem reached the optimizer");
}

#[test]
fn arbitrary_small_problems_never_panic_the_core_and_successes_are_finite() {
    let problem = (small_track(), 0.05..3.0f64, prop::option::of(8usize..40));
    core_cases(
        "small problems",
        64,
        problem,
        |(points, width, control_points)| {
            let track = track_from_rows(&points)?;
            let vehicle = Vehicle::new(VehicleParams {
                vehicle_width_m: width,
                ..Default::default()
            })?;
            let options = Options::new(OptionsParams {
                control_points,
                ..Default::default()
            })?;
            let line = Line::new(points.iter().map(|p| [p[0], p[1]]).collect())?;
            let e = evaluate(&line, Some(&track), &vehicle, 1.0)?;
            for (name, column) in e.path.columns() {
                assert!(column.iter().all(|x| x.is_finite()), "evaluate {name}");
            }
            optimize(&Problem::new(track, vehicle, options)?)
        },
    );
}

/// The lap-time objective on arbitrary small problems: closed or open, with or without a
/// section and a custom limit, few iterations, any number of starts and refinements, either
/// traction shape. The lap-time loop, its starts, their ranking at finer stations and the
/// refinements add paths of their own beyond the curvature loop; none may panic, return a
/// non-finite line or lap, or fail in the solver on bounded input.
#[test]
fn arbitrary_lap_time_problems_never_panic_the_core_and_successes_are_finite() {
    let shape = (
        small_track(),
        0.05..3.0f64,
        prop::bool::weighted(0.25),
        prop::bool::weighted(0.3),
    );
    let run = (
        1usize..8,
        1usize..5,
        0usize..8,
        prop::option::weighted(0.25, (0.0..1.0f64, 0.0..1.0f64)),
        prop::option::weighted(0.2, (0.0..1.0f64, 0.05..0.5f64, -1.0..1.0f64)),
    );
    core_cases(
        "small lap-time problems",
        32,
        (shape, run),
        |((points, width, open, diamond), run)| {
            let (iterations, starts, refine, section, limit) = run;
            let track = track_from_rows(&points)?.into_closed(!open)?;
            let length = track.centre_length_m();
            let vehicle = Vehicle::new(VehicleParams {
                vehicle_width_m: width,
                traction: if diamond {
                    raceline::vehicle::Traction::Diamond
                } else {
                    raceline::vehicle::Traction::Ellipse
                },
                ..Default::default()
            })?;
            let options = Options::new(OptionsParams {
                objective: raceline::options::Objective::LapTime,
                lap_time_iterations: iterations,
                lap_time_starts: starts,
                lap_time_refine_iterations: refine,
                section: section.map(|(a, b)| raceline::options::Section {
                    s_start_m: a * length,
                    s_end_m: b * length,
                }),
                limits: limit
                    .map(|(at, long, offset)| {
                        let w = points[0][2].min(points[0][3]);
                        raceline::options::LimitOverride {
                            s_start_m: at * length,
                            s_end_m: (at + long).min(0.99) * length,
                            left_m: (offset + 0.5) * w,
                            right_m: (offset - 0.5) * w,
                        }
                    })
                    .into_iter()
                    .collect(),
                ..Default::default()
            })?;
            optimize(&Problem::new(track, vehicle, options)?)
        },
    );
}
