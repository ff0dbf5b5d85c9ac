//! `POST /v1/sweep` and the gRPC `Sweep` stream on real listeners (issue 12 item 3).

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use hyper::StatusCode;
use raceline::server::proto;
use serde_json::{json, Value};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

use super::harness::{
    config, expect_error, optimize_body, post_json, quick_options, start, track_json, track_points,
    track_proto, Gate, Server,
};

fn lines(body: &[u8]) -> Vec<Value> {
    String::from_utf8_lossy(body)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect()
}

fn sweep_body(vary: Value) -> Value {
    json!({ "track": track_json(&track_points()), "options": quick_options(), "vary": vary })
}

/// The gRPC `Sweep` of the fixture under [`quick_options`] over the grid `vary` (each axis
/// its values): every message of the stream.
async fn grpc_sweep(
    s: &super::harness::Server,
    vary: &[(&str, &[f64])],
) -> Vec<proto::SweepResponse> {
    let options = proto::Options {
        step_m: Some(5.0),
        control_points: Some(24),
        iterations: Some(3),
        ..Default::default()
    };
    let axis = |values: &[f64]| proto::Axis {
        values: values.to_vec(),
        ..Default::default()
    };
    let request = proto::SweepRequest {
        track: Some(track_proto(&track_points())),
        options: Some(options),
        vary: vary
            .iter()
            .map(|(name, values)| (name.to_string(), axis(values)))
            .collect(),
        ..Default::default()
    };
    let mut client = s.grpc_client().await;
    let mut stream = client.sweep(request).await.unwrap().into_inner();
    let mut grpc = Vec::new();
    while let Some(m) = stream.message().await.unwrap() {
        grpc.push(m);
    }
    grpc
}

#[tokio::test]
async fn a_sweep_answers_each_variant_in_order_as_a_single_optimize_would() {
    let s = start(config(2, 8)).await;
    // named out of schema order: the axes still run accel (slowest), then lat_left
    let vary = json!({ "lat_left_mps2": { "from": 12.0, "to": 15.0, "step": 3.0 }, "accel_mps2": [8.0, 10.0] });
    let reply = post_json(s.http, "/v1/sweep", &sweep_body(vary)).await;
    assert_eq!(reply.status, StatusCode::OK, "{:?}", reply.body);
    assert_eq!(reply.headers["content-type"], "application/x-ndjson");
    assert_eq!(reply.headers["x-raceline-variants"], "4");
    let got = lines(&reply.body);
    let order: Vec<(u64, f64, f64)> = got
        .iter()
        .map(|l| {
            (
                l["index"].as_u64().unwrap(),
                l["vehicle"]["accel_mps2"].as_f64().unwrap(),
                l["vehicle"]["lat_left_mps2"].as_f64().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        order,
        [(0, 8., 12.), (1, 8., 15.), (2, 10., 12.), (3, 10., 15.)]
    );
    // one line stage for the four (they differ only in what the line does not read)
    assert_eq!(s.state.line_runs(), 1);
    for line in &got {
        // metrics only by default
        let result = line["result"].as_object().unwrap();
        let keys: Vec<&str> = result.keys().map(String::as_str).collect();
        assert_eq!(keys, ["metrics", "track_hash"]);
        let single = post_json(
            s.http,
            "/v1/optimize?include=metrics",
            &json!({
                "track": track_json(&track_points()),
                "options": quick_options(),
                "vehicle": line["vehicle"],
            }),
        )
        .await
        .json();
        assert_eq!(line["result"], single, "variant {}", line["index"]);
    }
    // with more parts: a path whose speeds are the variant's
    let body = json!({
        "track": track_json(&track_points()),
        "options": { "step_m": 5.0, "control_points": 24, "iterations": 3, "include": ["path", "solver"] },
        "variants": [{ "v_max_mps": 20.0 }, { "v_max_mps": 30.0 }],
    });
    let got = lines(&post_json(s.http, "/v1/sweep", &body).await.body);
    let top = |l: &Value| {
        l["result"]["path"]["vx_mps"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .fold(0.0, f64::max)
    };
    assert!(top(&got[0]) <= 20.0 + 1e-9 && top(&got[1]) > 20.0);
    assert_eq!(got[1]["result"]["solver"]["reused"], json!(["line"]));
    s.stop().await;
}

/// A later variant with no line (a car wider than the track) is that variant's error line,
/// and the variants after it answer, on both wires; the first variant's is the request's
/// status.
#[tokio::test]
async fn a_later_variant_with_no_line_is_its_own_error_line_and_the_sweep_goes_on() {
    let s = start(config(2, 8)).await;
    let vary = json!({ "accel_mps2": [8.0, 10.0], "vehicle_width_m": [2.0, 99.0] });
    let reply = post_json(s.http, "/v1/sweep", &sweep_body(vary)).await;
    reply.assert_ok();
    let got = lines(&reply.body);
    assert_eq!(got.len(), 4);
    for (line, wide) in got.iter().zip([false, true, false, true]) {
        if wide {
            assert_eq!(line["error"]["code"], "infeasible", "{line}");
            assert!(line.get("result").is_none(), "{line}");
        } else {
            assert!(line["result"]["metrics"]["lap_time_s"].is_f64(), "{line}");
        }
    }
    // the same message on each, as the CLI's table prints it
    assert_eq!(got[1]["error"], got[3]["error"]);
    // gRPC: the same lines
    let grpc = grpc_sweep(
        &s,
        &[
            ("accel_mps2", &[8.0, 10.0]),
            ("vehicle_width_m", &[2.0, 99.0]),
        ],
    )
    .await;
    assert_eq!(grpc.len(), 4);
    for (g, r) in grpc.iter().zip(&got) {
        match &g.error {
            Some(e) => {
                assert_eq!(e.code, r["error"]["code"].as_str().unwrap());
                assert_eq!(e.message, r["error"]["message"].as_str().unwrap());
                assert!(g.result.is_none());
            }
            None => assert_eq!(
                g.result
                    .as_ref()
                    .unwrap()
                    .metrics
                    .as_ref()
                    .unwrap()
                    .lap_time_s,
                r["result"]["metrics"]["lap_time_s"].as_f64().unwrap()
            ),
        }
    }
    let vary = json!({ "vehicle_width_m": [99.0, 2.0] });
    expect_error(
        &s,
        "/v1/sweep",
        &sweep_body(vary),
        StatusCode::UNPROCESSABLE_ENTITY,
        "infeasible",
        None,
        "the vehicle needs 99 m",
    )
    .await;
    s.stop().await;
}

#[tokio::test]
async fn the_grpc_sweep_gives_the_rest_sweep_s_answers() {
    let s = start(config(2, 8)).await;
    let vary = json!({ "brake_mps2": [15.0, 25.0], "v_max_mps": { "values": [40.0, 60.0] } });
    let rest = lines(&post_json(s.http, "/v1/sweep", &sweep_body(vary)).await.body);
    let grpc = grpc_sweep(
        &s,
        &[("brake_mps2", &[15.0, 25.0]), ("v_max_mps", &[40.0, 60.0])],
    )
    .await;
    assert_eq!(grpc.len(), rest.len());
    for (g, r) in grpc.iter().zip(&rest) {
        assert_eq!(g.index as u64, r["index"].as_u64().unwrap());
        let v = g.vehicle.as_ref().unwrap();
        assert_eq!(v.brake_mps2, r["vehicle"]["brake_mps2"].as_f64());
        assert_eq!(v.v_max_mps, r["vehicle"]["v_max_mps"].as_f64());
        let m = g.result.as_ref().unwrap().metrics.as_ref().unwrap();
        assert_eq!(
            m.lap_time_s,
            r["result"]["metrics"]["lap_time_s"].as_f64().unwrap()
        );
        assert!(g.result.as_ref().unwrap().path.is_none());
    }
    s.stop().await;
}

#[tokio::test]
async fn a_sweep_over_its_bound_or_with_a_bad_variant_is_a_400_before_any_work() {
    let mut c = config(2, 8);
    c.max_sweep_variants = 10;
    let s = start(c).await;
    let over = sweep_body(json!({ "accel_mps2": { "from": 1.0, "to": 11.0, "step": 1.0 } }));
    expect_error(
        &s,
        "/v1/sweep",
        &over,
        StatusCode::BAD_REQUEST,
        "invalid_input",
        Some("vary.accel_mps2"),
        "11 variants; at most 10",
    )
    .await;
    let grid = sweep_body(
        json!({ "accel_mps2": [5.0, 6.0], "brake_mps2": [1.0, 2.0, 3.0, 4.0, 5.0, 6.0] }),
    );
    expect_error(
        &s,
        "/v1/sweep",
        &grid,
        StatusCode::BAD_REQUEST,
        "invalid_input",
        Some("vary"),
        "12 variants",
    )
    .await;
    let bad = sweep_body(json!({ "accel_mps2": [5.0, 0.0] }));
    expect_error(
        &s,
        "/v1/sweep",
        &bad,
        StatusCode::BAD_REQUEST,
        "invalid_input",
        Some("vary.accel_mps2"),
        "variant 1",
    )
    .await;
    let mut both = sweep_body(json!({ "accel_mps2": [5.0] }));
    both["variants"] = json!([{ "accel_mps2": 6.0 }]);
    expect_error(
        &s,
        "/v1/sweep",
        &both,
        StatusCode::BAD_REQUEST,
        "invalid_input",
        Some("variants"),
        "not both",
    )
    .await;
    let traction = sweep_body(json!({ "traction": [1.0] }));
    expect_error(
        &s,
        "/v1/sweep",
        &traction,
        StatusCode::BAD_REQUEST,
        "invalid_input",
        Some("vary.traction"),
        "not a number",
    )
    .await;
    assert_eq!(
        s.state.pipeline_runs(),
        0,
        "nothing may run for a refused sweep"
    );
    s.stop().await;
}

/// A 10 000-variant sweep with large lines (`include=path`) sent on a raw connection, whose
/// answer the caller reads as little of as it likes.
async fn long_sweep_on_a_raw_connection(addr: std::net::SocketAddr) -> tokio::net::TcpStream {
    let body = json!({
        "track": track_json(&track_points()),
        "options": { "step_m": 5.0, "control_points": 24, "iterations": 3, "include": "path" },
        "vary": { "accel_mps2": { "from": 1.0, "to": 10.999, "step": 0.001 } },
    });
    let body = serde_json::to_vec(&body).unwrap();
    let mut tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let head = format!(
        "POST /v1/sweep HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\r\n",
        body.len()
    );
    tcp.write_all(head.as_bytes()).await.unwrap();
    tcp.write_all(&body).await.unwrap();
    tcp
}

/// A 10 000-variant sweep with large lines (`include=path`), whose client reads a few and
/// hangs up: the variants not yet computed are not computed.
#[tokio::test]
async fn a_client_that_disconnects_cancels_the_rest_of_its_sweep() {
    let s = start(config(2, 8)).await;
    let mut tcp = long_sweep_on_a_raw_connection(s.http).await;
    let mut buf = vec![0u8; 1 << 16];
    let mut seen = 0;
    while seen < 200_000 {
        let n = tokio::time::timeout(Duration::from_secs(60), tcp.read(&mut buf))
            .await
            .expect("the sweep answers")
            .unwrap();
        assert!(n > 0, "the sweep ended early");
        seen += n;
    }
    drop(tcp);
    let done = settled(&s.state).await;
    assert!(
        done < 10_000,
        "{done} of 10 000 variants computed after the client left"
    );
    s.stop().await;
}

/// A server of one worker and one queue place whose base line (the optimize body's, the
/// first line group of a sweep that varies no width away from it) is cached, so that a
/// sweep starts without a job, with the worker held.
async fn one_held_worker_with_the_base_line_cached() -> (Server, Gate) {
    let s = start(config(1, 1)).await;
    post_json(s.http, "/v1/optimize", &optimize_body())
        .await
        .assert_ok();
    let gate = super::harness::hold_workers(&s.state, 1).await;
    (s, gate)
}

/// Single requests that fill the queue do not end a sweep: its chunks run in the capacity
/// the sweep slots reserve, past a full queue, in order with the single jobs waiting. A
/// sweep once ended with `overloaded` at the chunk the pool refused (one 10 010-variant
/// Monza sweep of three, 40 distinct optimizes sent meanwhile). Here the one worker is held
/// and the queue's one place taken by a single miss when the sweep (its line already
/// cached) submits its first chunk.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn single_requests_that_fill_the_queue_do_not_end_a_sweep() {
    let (s, gate) = one_held_worker_with_the_base_line_cached().await;
    let mut wide = optimize_body();
    wide["vehicle"] = json!({ "vehicle_width_m": 1.5 });
    let single = tokio::spawn(super::harness::post_owned(s.http, "/v1/optimize", wide));
    super::harness::until(|| s.state.pool().queued() == 1).await;
    let mut wider = optimize_body();
    wider["vehicle"] = json!({ "vehicle_width_m": 1.6 });
    let refused = post_json(s.http, "/v1/optimize", &wider).await;
    assert_eq!(
        refused.status,
        StatusCode::SERVICE_UNAVAILABLE,
        "the queue is full"
    );
    let body = sweep_body(json!({ "accel_mps2": [8.0, 9.0, 10.0] }));
    let sweep = tokio::spawn(super::harness::post_owned(s.http, "/v1/sweep", body));
    // the chunk queued past the bound, or (refused) the sweep already answered: bounded
    // either way
    super::harness::until(|| s.state.pool().queued() == 2 || sweep.is_finished()).await;
    gate.release().await;
    let sweep = sweep.await.unwrap();
    sweep.assert_ok();
    let got = lines(&sweep.body);
    assert_eq!(got.len(), 3, "{got:?}");
    assert!(got.iter().all(|l| l.get("result").is_some()), "{got:?}");
    single.await.unwrap().assert_ok();
    s.stop().await;
}

/// A sweep's later line stage (a variant of another width: a line group of its own) is
/// computed in the capacity the sweep slots reserve, as its chunks are: a full queue does
/// not end the sweep there. The one worker runs the first chunk and then a job that holds
/// it, with another waiting in the queue's one place, when the sweep submits the second
/// group's line.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_queue_does_not_end_a_sweep_at_a_later_line_group() {
    let (s, gate) = one_held_worker_with_the_base_line_cached().await;
    let body = sweep_body(json!({ "vehicle_width_m": [2.0, 1.7] }));
    let sweep = tokio::spawn(super::harness::post_owned(s.http, "/v1/sweep", body));
    super::harness::until(|| s.state.pool().queued() == 1 || sweep.is_finished()).await;
    // behind the first chunk, two jobs that hold the worker and the queue's place
    let (open, wait) = std::sync::mpsc::channel::<()>();
    let wait = Arc::new(Mutex::new(wait));
    let started = Arc::new(AtomicUsize::new(0));
    let holders: Vec<_> = (0..2)
        .map(|_| {
            let (wait, started) = (Arc::clone(&wait), Arc::clone(&started));
            s.state
                .pool()
                .submit_reserved(move || {
                    started.fetch_add(1, Ordering::SeqCst);
                    let _ = wait.lock().unwrap().recv();
                })
                .unwrap()
        })
        .collect();
    gate.release().await;
    // the first chunk done, one holder runs and the other waits: the queue is full when
    // the second group's line comes (queued past it, or refused and the sweep ended)
    super::harness::until(|| {
        started.load(Ordering::SeqCst) == 1 && s.state.pool().queued() == 2 || sweep.is_finished()
    })
    .await;
    assert!(!s.state.pool().has_room(), "the queue is full");
    for _ in &holders {
        open.send(()).unwrap();
    }
    for h in holders {
        h.await.unwrap();
    }
    let sweep = sweep.await.unwrap();
    sweep.assert_ok();
    let got = lines(&sweep.body);
    assert_eq!(got.len(), 2, "{got:?}");
    assert!(got.iter().all(|l| l.get("result").is_some()), "{got:?}");
    s.stop().await;
}

/// A single optimization (a miss: another track) sent while a 10 000-variant sweep runs on
/// one worker is answered before the sweep ends: the sweep holds the worker one chunk at a
/// time, so the single job queues behind one chunk, not behind the sweep.
#[tokio::test]
async fn a_single_optimize_during_a_long_sweep_is_answered_before_the_sweep_ends() {
    let s = start(config(1, 4)).await;
    let body = sweep_body(json!({ "accel_mps2": { "from": 1.0, "to": 10.999, "step": 0.001 } }));
    let addr = s.http;
    let sweep = tokio::spawn(async move { post_json(addr, "/v1/sweep", &body).await });
    super::harness::until(|| s.state.sweep_variants() >= 200).await;
    let other = json!({
        "track": track_json(&super::harness::oval(150.0, 40.0, 6.0)),
        "options": quick_options(),
    });
    let single = post_json(s.http, "/v1/optimize?include=metrics", &other).await;
    let done = s.state.sweep_variants();
    assert_eq!(single.status, StatusCode::OK);
    assert!(
        done < 10_000,
        "the single request waited for the whole sweep ({done} variants)"
    );
    let reply = sweep.await.unwrap();
    assert_eq!(lines(&reply.body).len(), 10_000);
    s.stop().await;
}

/// The same over gRPC: a client that drops the `Sweep` stream after a few answers.
#[tokio::test]
async fn a_grpc_client_that_drops_the_stream_cancels_the_rest_of_its_sweep() {
    let s = start(config(2, 8)).await;
    let mut client = s.grpc_client().await;
    let request = proto::SweepRequest {
        track: Some(track_proto(&track_points())),
        options: Some(proto::Options {
            step_m: Some(5.0),
            control_points: Some(24),
            iterations: Some(3),
            include: vec!["path".into()],
            ..Default::default()
        }),
        vary: [(
            "accel_mps2".to_string(),
            proto::Axis {
                from: Some(1.0),
                to: Some(10.999),
                step: Some(0.001),
                ..Default::default()
            },
        )]
        .into_iter()
        .collect(),
        ..Default::default()
    };
    let mut stream = client.sweep(request).await.unwrap().into_inner();
    for _ in 0..5 {
        assert!(stream.message().await.unwrap().is_some());
    }
    drop(stream);
    drop(client);
    let done = settled(&s.state).await;
    assert!(
        done < 10_000,
        "{done} of 10 000 variants computed after the client left"
    );
    s.stop().await;
}

/// The number of sweep variants computed once it stops moving (bounded wait).
async fn settled(state: &raceline::server::AppState) -> u64 {
    let mut last = state.sweep_variants();
    for _ in 0..400 {
        tokio::time::sleep(Duration::from_millis(50)).await;
        let now = state.sweep_variants();
        if now == last && now > 0 {
            break;
        }
        last = now;
    }
    state.sweep_variants()
}

/// A drain stops a running sweep at its next chunk: the stream ends short of its count, so a
/// long sweep does not hold the drain up.
#[tokio::test]
async fn a_drain_ends_a_running_sweep_early() {
    let s = start(config(2, 8)).await;
    let body = json!({
        "track": track_json(&track_points()),
        "options": { "step_m": 5.0, "control_points": 24, "iterations": 3, "include": "path" },
        "vary": { "accel_mps2": { "from": 1.0, "to": 10.999, "step": 0.001 } },
    });
    let addr = s.http;
    let sweep = tokio::spawn(async move { post_json(addr, "/v1/sweep", &body).await });
    super::harness::until(|| s.state.sweep_variants() >= 100).await;
    s.state.set_draining();
    let reply = tokio::time::timeout(Duration::from_secs(60), sweep)
        .await
        .expect("the stream ends")
        .unwrap();
    assert_eq!(reply.status, StatusCode::OK);
    assert_eq!(reply.headers["x-raceline-variants"], "10000");
    let got = lines(&reply.body).len();
    assert!(
        got < 10_000,
        "the sweep ran to its end ({got} lines) during a drain"
    );
    s.stop().await;
}

/// Under the lap-time objective the line reads the whole vehicle: every variant gets its
/// own line stage (each continuing from the shared curvature lines of its starts), and each answer is
/// still that of a single optimize of its vehicle.
#[tokio::test]
async fn a_lap_time_sweep_gives_each_variant_its_own_line() {
    let s = start(config(2, 8)).await;
    let options = super::harness::lap_time_options();
    let body = json!({
        "track": track_json(&track_points()),
        "options": options,
        "vary": { "accel_mps2": [4.0, 7.0, 10.0] },
    });
    let got = lines(&post_json(s.http, "/v1/sweep", &body).await.body);
    assert_eq!(got.len(), 3);
    assert_eq!(
        s.state.line_runs(),
        21,
        "a lap-time line and its refinement per variant and start, and the curvature lines (one per start) all three start from"
    );
    for line in &got {
        let single = post_json(
            s.http,
            "/v1/optimize?include=metrics",
            &json!({ "track": track_json(&track_points()), "options": options, "vehicle": line["vehicle"] }),
        )
        .await
        .json();
        assert_eq!(line["result"], single, "variant {}", line["index"]);
    }
    // the singles found the sweep's lines in the stage cache
    assert_eq!(s.state.line_runs(), 21);
    s.stop().await;
}

/// A lap-time sweep's first line runs its starts side by side on an idle pool, as a single
/// request does: with one variant (its first line, then its speed stage) the three starts'
/// curvature jobs are admitted at once on two idle workers, and on one worker one job at a
/// time; the answer is the same.
#[tokio::test]
async fn a_lap_time_sweeps_first_line_runs_its_starts_side_by_side_on_an_idle_pool() {
    let body = json!({
        "track": track_json(&track_points()),
        "options": super::harness::lap_time_options(),
        "vary": { "accel_mps2": [8.0] },
    });
    let one = start(config(1, 8)).await;
    let serial = lines(&post_json(one.http, "/v1/sweep", &body).await.body);
    assert_eq!(one.state.pool().most_admitted(), 1, "one job at a time");
    let idle = start(config(2, 8)).await;
    let parallel = lines(&post_json(idle.http, "/v1/sweep", &body).await.body);
    assert!(
        idle.state.pool().most_admitted() >= 3,
        "{} jobs at most",
        idle.state.pool().most_admitted()
    );
    assert_eq!(serial.len(), 1);
    assert_eq!(serial[0]["result"], parallel[0]["result"]);
    for s in [one, idle] {
        s.stop().await;
    }
}

/// A sweep ends at `--sweep-timeout-s`: its last line is a `deadline_exceeded` error for the
/// first variant it left out, after the lines of every variant before it in order. Without
/// the deadline these 100 000 lap-time lines (one line stage each) would hold both workers
/// for many minutes on behalf of one request of a few hundred bytes.
#[tokio::test]
async fn a_sweep_past_its_deadline_ends_with_a_deadline_line_for_the_first_variant_left_out() {
    let mut c = config(2, 8);
    c.sweep_timeout_s = 1;
    let s = start(c).await;
    let body = json!({
        "track": track_json(&track_points()),
        "options": { "step_m": 5.0, "control_points": 24, "iterations": 3, "objective": "lap_time", "lap_time_iterations": 3 },
        "vary": { "accel_mps2": { "from": 1.0, "to": 10.9999, "step": 0.0001 } },
    });
    let reply = tokio::time::timeout(
        Duration::from_secs(60),
        post_json(s.http, "/v1/sweep", &body),
    )
    .await
    .expect("the sweep ends at its deadline");
    assert_eq!(reply.status, StatusCode::OK);
    assert_eq!(reply.headers["x-raceline-variants"], "100000");
    let got = lines(&reply.body);
    let (last, answered) = got.split_last().expect("some lines");
    assert!(got.len() < 100_000, "{} lines", got.len());
    for (i, line) in answered.iter().enumerate() {
        assert_eq!(line["index"], i, "{line}");
        assert!(line.get("result").is_some(), "{line}");
    }
    assert_eq!(last["index"], answered.len());
    assert_eq!(last["error"]["code"], "deadline_exceeded", "{last}");
    let message = last["error"]["message"].as_str().unwrap();
    assert!(
        message.contains("deadline of 1 s (--sweep-timeout-s)"),
        "{message}"
    );
    s.stop().await;
}

/// Three sweeps at once on one worker with a queue of two: together they hold at most two
/// pool jobs (one running, one waiting), so single requests still find room in the queue, and
/// no sweep is cut short by a refused chunk. (Before, each sweep kept two chunks in the pool:
/// three filled it, refusing the singles with 503 and ending sweeps early.)
#[tokio::test]
async fn sweeps_at_once_leave_the_queue_to_single_requests_and_all_run_to_their_end() {
    let s = start(config(1, 2)).await;
    // the sweeps' shared line stage, computed first
    let warm = post_json(s.http, "/v1/optimize?include=metrics", &optimize_body()).await;
    assert_eq!(warm.status, StatusCode::OK);
    let sweeps: Vec<_> = (0..3)
        .map(|k| {
            let from = 1.0 + f64::from(k);
            let body = sweep_body(
                json!({ "accel_mps2": { "from": from, "to": from + 0.9999, "step": 0.0001 } }),
            );
            let addr = s.http;
            tokio::spawn(async move { post_json(addr, "/v1/sweep", &body).await })
        })
        .collect();
    super::harness::until(|| s.state.sweep_variants() >= 500).await;
    for k in 0..5 {
        // another track each time: a miss, a line stage and a speed stage
        let other = json!({
            "track": track_json(&super::harness::oval(150.0 + 10.0 * f64::from(k), 40.0, 6.0)),
            "options": quick_options(),
        });
        let single = post_json(s.http, "/v1/optimize?include=metrics", &other).await;
        assert_eq!(
            single.status,
            StatusCode::OK,
            "single {k}: {:?}",
            single.json()
        );
    }
    for (k, sweep) in sweeps.into_iter().enumerate() {
        let reply = tokio::time::timeout(Duration::from_secs(120), sweep)
            .await
            .expect("the sweeps end")
            .unwrap();
        assert_eq!(reply.status, StatusCode::OK, "sweep {k}");
        let got = lines(&reply.body);
        assert_eq!(got.len(), 10_000, "sweep {k} was cut short");
        assert!(got.iter().all(|l| l.get("result").is_some()), "sweep {k}");
    }
    s.stop().await;
}

/// `--max-sweeps` bounds the sweeps held at once (each holds its variants until it ends, 6.4
/// MB for a 100 000-variant grid of a few hundred bytes): one more is refused with 503,
/// `too_many_sweeps` and `Retry-After`, and a sweep is admitted again once the running one
/// ends (here: its client leaves).
#[tokio::test]
async fn a_sweep_beyond_max_sweeps_is_a_503_with_retry_after_until_one_ends() {
    let mut c = config(2, 8);
    c.max_sweeps = 1;
    let s = start(c).await;
    let mut tcp = long_sweep_on_a_raw_connection(s.http).await;
    let mut buf = vec![0u8; 1 << 16];
    let n = tokio::time::timeout(Duration::from_secs(60), tcp.read(&mut buf))
        .await
        .expect("the first sweep answers")
        .unwrap();
    assert!(String::from_utf8_lossy(&buf[..n]).starts_with("HTTP/1.1 200"));
    // (the process-wide gauge is set from whichever test's server renders last)
    assert_eq!(s.state.sweeps_running(), 1);
    let metrics = super::harness::get(s.http, "/metrics").await;
    assert!(String::from_utf8_lossy(&metrics.body).contains("raceline_sweeps_running "));
    let short = sweep_body(json!({ "accel_mps2": [8.0, 9.0] }));
    let refused = post_json(s.http, "/v1/sweep", &short).await;
    assert_eq!(refused.status, StatusCode::SERVICE_UNAVAILABLE);
    assert_eq!(refused.headers["retry-after"], "1");
    let error = &refused.json()["error"];
    assert_eq!(error["code"], "too_many_sweeps", "{error}");
    assert!(
        error["message"]
            .as_str()
            .unwrap()
            .contains("(--max-sweeps)"),
        "{error}"
    );
    drop(tcp);
    let mut admitted = false;
    for _ in 0..600 {
        let reply = post_json(s.http, "/v1/sweep", &short).await;
        if reply.status == StatusCode::OK {
            assert_eq!(lines(&reply.body).len(), 2);
            admitted = true;
            break;
        }
        assert_eq!(reply.json()["error"]["code"], "too_many_sweeps");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(
        admitted,
        "no sweep admitted after the first one's client left"
    );
    s.stop().await;
}

/// Sweeps that start together, each with a first line of its own to compute (under the
/// lap-time objective every variant's line is its own), on one worker with a queue of two:
/// their first lines take sweep slots too, so none fills the queue and every sweep starts.
/// (Before, the first lines went to the pool beside the chunks, and a sweep found it full:
/// 503 at its start.)
#[tokio::test]
async fn sweeps_that_start_together_with_lines_to_compute_all_start() {
    let s = start(config(1, 2)).await;
    let sweeps: Vec<_> = (0..4)
        .map(|k| {
            let from = 4.0 + f64::from(k);
            let body = json!({
                "track": track_json(&track_points()),
                "options": { "step_m": 5.0, "control_points": 24, "iterations": 3, "objective": "lap_time", "lap_time_iterations": 3 },
                "vary": { "accel_mps2": { "from": from, "to": from + 0.09, "step": 0.01 } },
            });
            let addr = s.http;
            tokio::spawn(async move { post_json(addr, "/v1/sweep", &body).await })
        })
        .collect();
    for (k, sweep) in sweeps.into_iter().enumerate() {
        let reply = tokio::time::timeout(Duration::from_secs(120), sweep)
            .await
            .expect("the sweeps end")
            .unwrap();
        assert_eq!(
            reply.status,
            StatusCode::OK,
            "sweep {k}: {:?}",
            reply.json()
        );
        let got = lines(&reply.body);
        assert_eq!(got.len(), 10, "sweep {k}");
        assert!(got.iter().all(|l| l.get("result").is_some()), "sweep {k}");
    }
    s.stop().await;
}
