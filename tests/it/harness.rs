//! A `raceline serve` under test on 127.0.0.1:0 and the small clients the end-to-end
//! modules (`service`, `hostile`) share, with the synthetic oval they send.

use std::net::SocketAddr;
use std::sync::mpsc;
use std::sync::{Arc, Mutex};

use bytes::Bytes;
use http_body_util::{BodyExt, Full};
use hyper::StatusCode;
use hyper_util::client::legacy::Client;
use hyper_util::rt::TokioExecutor;
use raceline::server::proto::raceline_client::RacelineClient;
use raceline::server::{AppState, ServeConfig, ServeError};
use serde_json::{json, Value};
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

// ---- fixtures -----------------------------------------------------------------------------

/// A stadium oval: two straights of `straight_m` joined by half circles of `radius_m`,
/// counter-clockwise, a point every ~5 m, `half_width_m` to each side.
pub fn oval(straight_m: f64, radius_m: f64, half_width_m: f64) -> Vec<[f64; 4]> {
    let length = 2.0 * straight_m + 2.0 * std::f64::consts::PI * radius_m;
    let n = (length / 5.0).round() as usize;
    let arc = std::f64::consts::PI * radius_m;
    (0..n)
        .map(|i| {
            let s = length * i as f64 / n as f64;
            let (x, y) = if s < straight_m {
                (s - straight_m / 2.0, -radius_m)
            } else if s < straight_m + arc {
                let a = (s - straight_m) / radius_m - std::f64::consts::FRAC_PI_2;
                (straight_m / 2.0 + radius_m * a.cos(), radius_m * a.sin())
            } else if s < 2.0 * straight_m + arc {
                (straight_m / 2.0 - (s - straight_m - arc), radius_m)
            } else {
                let a = (s - 2.0 * straight_m - arc) / radius_m + std::f64::consts::FRAC_PI_2;
                (-straight_m / 2.0 + radius_m * a.cos(), radius_m * a.sin())
            };
            [x, y, half_width_m, half_width_m]
        })
        .collect()
}

/// The standard fixture: ~777 m long, 10 m wide.
pub fn track_points() -> Vec<[f64; 4]> {
    oval(200.0, 60.0, 5.0)
}

/// The points as a gRPC track message.
pub fn track_proto(points: &[[f64; 4]]) -> raceline::server::proto::Track {
    raceline::server::proto::Track {
        points: points
            .iter()
            .map(|[x, y, r, l]| raceline::server::proto::TrackPoint {
                x_m: *x,
                y_m: *y,
                w_tr_right_m: *r,
                w_tr_left_m: *l,
            })
            .collect(),
        ..Default::default()
    }
}

pub fn track_json(points: &[[f64; 4]]) -> Value {
    let points: Vec<Value> = points
        .iter()
        .map(|[x, y, r, l]| json!({"x_m": x, "y_m": y, "w_tr_right_m": r, "w_tr_left_m": l}))
        .collect();
    json!({ "points": points })
}

/// A quick, still real, optimization: a few control points and iterations.
pub fn quick_options() -> Value {
    json!({ "step_m": 5.0, "control_points": 24, "iterations": 3 })
}
/// [`quick_options`] on 20 control points, so that a lap-time start's refinement (at twice
/// the points) keeps three stations per control point on the 5 m step.
pub fn refinable_options() -> Value {
    let mut options = quick_options();
    options["control_points"] = json!(20);
    options
}
/// [`refinable_options`] under the lap-time objective, with 3 lap-time iterations.
pub fn lap_time_options() -> Value {
    let mut options = refinable_options();
    options["objective"] = json!("lap_time");
    options["lap_time_iterations"] = json!(3);
    options
}
pub fn optimize_body() -> Value {
    json!({ "track": track_json(&track_points()), "options": quick_options() })
}
// ---- a server under test ------------------------------------------------------------------

pub struct Server {
    pub http: SocketAddr,
    pub grpc: SocketAddr,
    pub state: AppState,
    pub stop: Option<oneshot::Sender<()>>,
    pub task: JoinHandle<Result<(), ServeError>>,
}

pub fn config(workers: usize, queue: usize) -> ServeConfig {
    ServeConfig {
        workers,
        queue,
        ..ServeConfig::default()
    }
}

pub async fn start(config: ServeConfig) -> Server {
    let http = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let grpc = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let (http_addr, grpc_addr) = (http.local_addr().unwrap(), grpc.local_addr().unwrap());
    let state = AppState::new(&config);
    let (stop, stopped) = oneshot::channel::<()>();
    let task = tokio::spawn(raceline::server::serve(
        state.clone(),
        http,
        grpc,
        async move {
            let _ = stopped.await;
        },
    ));
    Server {
        http: http_addr,
        grpc: grpc_addr,
        state,
        stop: Some(stop),
        task,
    }
}

impl Server {
    pub async fn stop(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        self.task.await.unwrap().unwrap();
    }

    pub async fn grpc_client(&self) -> RacelineClient<tonic::transport::Channel> {
        RacelineClient::connect(format!("http://{}", self.grpc))
            .await
            .unwrap()
    }
}

pub struct Reply {
    pub status: StatusCode,
    pub headers: hyper::HeaderMap,
    pub body: Bytes,
}

impl Reply {
    /// Assert the answer is a 200, showing its body when it is not.
    #[track_caller]
    pub fn assert_ok(&self) {
        assert_eq!(
            self.status,
            StatusCode::OK,
            "{}",
            String::from_utf8_lossy(&self.body)
        );
    }

    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {:?}", String::from_utf8_lossy(&self.body)))
    }
    pub fn cache(&self) -> &str {
        self.headers
            .get("x-raceline-cache")
            .map(|v| v.to_str().unwrap())
            .unwrap_or("-")
    }
}

pub async fn request(
    addr: SocketAddr,
    method: &str,
    path: &str,
    content_type: &str,
    body: Vec<u8>,
) -> Reply {
    request_with(addr, method, path, &[("content-type", content_type)], body).await
}

/// [`request`] with the request headers `headers` (raw bytes, as a careless client sends them).
pub async fn request_with(
    addr: SocketAddr,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: Vec<u8>,
) -> Reply {
    let client = Client::builder(TokioExecutor::new()).build_http::<Full<Bytes>>();
    let mut req = hyper::Request::builder()
        .method(method)
        .uri(format!("http://{addr}{path}"));
    for (name, value) in headers {
        req = req.header(
            *name,
            hyper::header::HeaderValue::from_bytes(value.as_bytes()).unwrap(),
        );
    }
    let req = req.body(Full::new(Bytes::from(body))).unwrap();
    let response = client.request(req).await.unwrap();
    let status = response.status();
    let headers = response.headers().clone();
    let body = response.into_body().collect().await.unwrap().to_bytes();
    Reply {
        status,
        headers,
        body,
    }
}

pub async fn post_json(addr: SocketAddr, path: &str, body: &Value) -> Reply {
    request(
        addr,
        "POST",
        path,
        "application/json",
        serde_json::to_vec(body).unwrap(),
    )
    .await
}

pub async fn post_owned(addr: SocketAddr, path: &'static str, body: Value) -> Reply {
    post_json(addr, path, &body).await
}

pub async fn get(addr: SocketAddr, path: &str) -> Reply {
    request(addr, "GET", path, "application/json", Vec::new()).await
}

/// The value of the sample `name` (with its labels, as `/metrics` writes them:
/// `raceline_line_runs_total{kind="curvature"}`) on the server at `http`, if it has one.
pub async fn metric(http: SocketAddr, name: &str) -> Option<f64> {
    let metrics = get(http, "/metrics").await;
    String::from_utf8_lossy(&metrics.body)
        .lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ').map(str::to_string))
        .map(|v| v.trim().parse().unwrap())
}

/// Occupies every worker with jobs that wait on the returned gate.
pub struct Gate {
    open: mpsc::Sender<()>,
    jobs: Vec<JoinHandle<()>>,
}

pub async fn hold_workers(state: &AppState, n: usize) -> Gate {
    let (open, wait) = mpsc::channel::<()>();
    let wait = Arc::new(Mutex::new(wait));
    let jobs = (0..n)
        .map(|_| {
            let (state, wait) = (state.clone(), Arc::clone(&wait));
            tokio::spawn(async move {
                state
                    .run_job(move |_| {
                        let _ = wait.lock().unwrap().recv();
                    })
                    .await
                    .unwrap();
            })
        })
        .collect();
    until(|| state.pool().running() == n).await;
    Gate { open, jobs }
}

impl Gate {
    pub async fn release(self) {
        for _ in 0..self.jobs.len() {
            let _ = self.open.send(());
        }
        for j in self.jobs {
            j.await.unwrap();
        }
    }
}

/// Waits for a condition that other tasks make true (no timing assumption; a broken server
/// fails the test by hanging the bounded loop out).
pub async fn until(mut condition: impl FnMut() -> bool) {
    for _ in 0..100_000 {
        if condition() {
            return;
        }
        tokio::time::sleep(std::time::Duration::from_millis(1)).await;
    }
    panic!("condition never became true");
}

/// The points as a TUM CSV.
pub fn track_csv(points: &[[f64; 4]]) -> String {
    let mut out = String::from("# x_m,y_m,w_tr_right_m,w_tr_left_m\n");
    for [x, y, r, l] in points {
        out.push_str(&format!("{x},{y},{r},{l}\n"));
    }
    out
}

/// A request that must fail with `status`, `code`, `field` (when given) and a message that
/// says `says`, after which the server still answers `/healthz`.
pub async fn expect_error(
    s: &Server,
    path: &str,
    body: &Value,
    status: StatusCode,
    code: &str,
    field: Option<&str>,
    says: &str,
) {
    let reply = post_json(s.http, path, body).await;
    assert_eq!(
        reply.status,
        status,
        "{:?}",
        String::from_utf8_lossy(&reply.body)
    );
    let error = &reply.json()["error"];
    assert_eq!(error["code"], code, "{error}");
    if let Some(field) = field {
        assert_eq!(error["field"], field, "{error}");
    }
    assert!(
        error["message"].as_str().unwrap().contains(says),
        "{error} should say {says:?}"
    );
    assert_eq!(
        get(s.http, "/healthz").await.status,
        StatusCode::OK,
        "the server must stay up"
    );
}
