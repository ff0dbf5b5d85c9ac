//! `raceline serve` against careless or hostile clients, on real listeners on 127.0.0.1:0:
//! partial request heads, stalled bodies, idle and half-open connections, more connections
//! than the cap, uploads beyond the buffered-bytes budget, a missing HTTP/2 preface, and a
//! drain (in process and of the real binary on SIGTERM) that ends while clients hold on.
//!
//! Timeouts are configured short (1–4 s) so the tests run fast, and every wait is bounded by
//! a tokio timeout: a server that never closes a connection fails the test at [`BOUND`]
//! instead of hanging. No performance threshold is asserted; a bound is only ever "closed
//! by the server well after its timeout could fire", never "fast enough".

use std::future::Future;
use std::net::SocketAddr;
use std::time::Duration;

use hyper::StatusCode;
use raceline::server::ServeConfig;
use serde_json::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

#[path = "../../examples/common/loopback.rs"]
mod loopback;

use super::harness::{
    get, hold_workers, optimize_body, post_json, post_owned, request_with, start, track_points,
    until, Server,
};

/// How long any wait may take before the test fails: far beyond every timeout configured
/// here, so reaching it means the server did not act, not that it was slow.
const BOUND: Duration = Duration::from_secs(20);

/// A head that never ends (no blank line).
const PARTIAL_HEAD: &[u8] =
    b"POST /v1/optimize HTTP/1.1\r\nhost: raceline\r\ncontent-type: application/json\r\n";

/// The HTTP/2 client preface and an empty SETTINGS frame: a handshake, then silence.
const H2_HANDSHAKE: &[u8] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n\x00\x00\x00\x04\x00\x00\x00\x00\x00";

/// Every timeout long, so that a test shortens only the one it is about.
fn patient(workers: usize) -> ServeConfig {
    ServeConfig {
        workers,
        queue: 2,
        header_timeout_s: 60,
        body_timeout_s: 60,
        idle_timeout_s: 60,
        grpc_handshake_timeout_s: 60,
        drain_timeout_s: 60,
        ..ServeConfig::default()
    }
}

/// `future`, or a failure naming `what` after [`BOUND`].
async fn bounded<T>(what: &str, future: impl Future<Output = T>) -> T {
    tokio::time::timeout(BOUND, future)
        .await
        .unwrap_or_else(|_| panic!("{what}: nothing happened within {BOUND:?}"))
}

async fn connect(addr: SocketAddr) -> TcpStream {
    bounded("connect", TcpStream::connect(addr)).await.unwrap()
}

/// Read until the server closes the connection (EOF or reset); what it sent before.
async fn read_until_closed(stream: &mut TcpStream, what: &str) -> Vec<u8> {
    bounded(what, async {
        let mut received = Vec::new();
        let mut buf = [0u8; 4096];
        loop {
            match stream.read(&mut buf).await {
                Ok(0) | Err(_) => return received,
                Ok(n) => received.extend_from_slice(&buf[..n]),
            }
        }
    })
    .await
}

/// One HTTP/1.1 response (head and `content-length` body) from a kept-alive connection.
async fn read_response(stream: &mut TcpStream) -> (String, String) {
    bounded("a response", async {
        let mut received = Vec::new();
        let mut buf = [0u8; 4096];
        loop {
            let text = String::from_utf8_lossy(&received).to_string();
            if let Some(end) = text.find("\r\n\r\n") {
                let head = text[..end].to_ascii_lowercase();
                let length: usize = head
                    .lines()
                    .find_map(|l| l.strip_prefix("content-length: "))
                    .map_or(0, |v| v.trim().parse().unwrap());
                if received.len() >= end + 4 + length {
                    return (head, text[end + 4..end + 4 + length].to_string());
                }
            }
            let n = stream.read(&mut buf).await.unwrap();
            assert!(n > 0, "closed mid-response: {text:?}");
            received.extend_from_slice(&buf[..n]);
        }
    })
    .await
}

/// The gRPC health service's status for the whole server, over a fresh connection (retried
/// while the listener refuses it: a freed slot is given back just after its socket closes).
async fn grpc_health(addr: SocketAddr) -> i32 {
    use tonic_health::pb::health_client::HealthClient;
    use tonic_health::pb::HealthCheckRequest;
    bounded("gRPC health", async {
        loop {
            let endpoint = tonic::transport::Endpoint::from_shared(format!("http://{addr}"));
            if let Ok(channel) = endpoint.unwrap().connect().await {
                let check = HealthClient::new(channel)
                    .check(HealthCheckRequest {
                        service: String::new(),
                    })
                    .await;
                if let Ok(reply) = check {
                    return reply.into_inner().status;
                }
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    })
    .await
}

/// `GET /healthz`'s status over a fresh connection, `None` if the connection was reset.
async fn healthz_status(addr: SocketAddr) -> Option<u16> {
    let mut stream = connect(addr).await;
    stream
        .write_all(b"GET /healthz HTTP/1.1\r\nhost: raceline\r\nconnection: close\r\n\r\n")
        .await
        .ok()?;
    let answer = read_until_closed(&mut stream, "/healthz").await;
    String::from_utf8_lossy(&answer)
        .strip_prefix("HTTP/1.1 ")?
        .get(..3)?
        .parse()
        .ok()
}

const SERVING: i32 = tonic_health::pb::health_check_response::ServingStatus::Serving as i32;

fn error_code(body: &str) -> String {
    let value: Value = serde_json::from_str(body).unwrap_or_else(|e| panic!("{e}: {body:?}"));
    value["error"]["code"].as_str().unwrap_or("").to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn partial_headers_are_closed_after_the_header_timeout() {
    let s = start(ServeConfig {
        header_timeout_s: 1,
        ..patient(1)
    })
    .await;
    let mut slow = connect(s.http).await;
    slow.write_all(PARTIAL_HEAD).await.unwrap();
    let sent = read_until_closed(&mut slow, "closing a partial head").await;
    assert!(sent.is_empty(), "{:?}", String::from_utf8_lossy(&sent));
    // A connection that sends nothing at all is held no longer.
    let mut silent = connect(s.http).await;
    read_until_closed(&mut silent, "closing a silent connection").await;
    assert_eq!(get(s.http, "/healthz").await.status, StatusCode::OK);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_body_gets_408_after_the_body_timeout() {
    let s = start(ServeConfig {
        body_timeout_s: 1,
        ..patient(1)
    })
    .await;
    let mut stalled = connect(s.http).await;
    stalled
        .write_all(b"POST /v1/optimize HTTP/1.1\r\nhost: raceline\r\ncontent-type: application/json\r\ncontent-length: 1000\r\n\r\n{\"track\": ")
        .await
        .unwrap();
    let answer = read_until_closed(&mut stalled, "answering a stalled body").await;
    let answer = String::from_utf8_lossy(&answer).to_string();
    let (head, body) = answer.split_once("\r\n\r\n").unwrap();
    assert!(head.starts_with("HTTP/1.1 408"), "{answer}");
    assert!(
        head.to_ascii_lowercase().contains("connection: close"),
        "{answer}"
    );
    assert_eq!(error_code(body), "body_timeout");
    assert_eq!(s.state.buffered_bytes(), 0, "the budget is given back");
    assert_eq!(get(s.http, "/healthz").await.status, StatusCode::OK);
    s.stop().await;
}

/// Every timeout long but the idle timeout, `idle_s`, and a minimum answer rate (64 MiB/s)
/// far above what a test's slow reader takes, so that the rate rule, not the machine's
/// speed, decides when its answer is cut.
fn far_above_the_minimum_answer_rate(idle_s: u64) -> ServeConfig {
    ServeConfig {
        idle_timeout_s: idle_s,
        grpc_keepalive_interval_s: idle_s / 2,
        min_answer_rate_kib_s: 64 << 10,
        ..patient(1)
    }
}

/// A client that reads its answer steadily but more slowly than `--min-answer-rate-kib-s`
/// never lets the idle timeout fire: each read makes room for the next write. Once the
/// answer has waited on it for the idle timeout plus what the rate allows for what it took,
/// the connection is closed, counted as `slow_answer`, before the answer is complete. (The
/// rate is set far above what the test reads, so that only the rule, not the machine's
/// speed, decides; the idle timeout is set well above the gaps between the server's writes.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_answer_read_more_slowly_than_the_minimum_rate_is_cut_before_it_completes() {
    let s = start(far_above_the_minimum_answer_rate(8)).await;
    let slow = "raceline_connections_closed_total{api=\"rest\",reason=\"slow_answer\"}";
    let before = metric(s.http, slow).await.unwrap_or(0.0);
    // an 11 km oval's path and reference path at 0.1 m: a document of about 25 MB
    let body = serde_json::json!({
        "track": super::harness::track_json(&super::harness::oval(4000.0, 500.0, 6.0)),
        "options": { "step_m": 0.1, "include": ["path", "reference_path"] },
    })
    .to_string();
    let mut client = connect(s.http).await;
    let head = format!(
        "POST /v1/optimize HTTP/1.1\r\nhost: raceline\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\r\n",
        body.len()
    );
    client.write_all(head.as_bytes()).await.unwrap();
    client.write_all(body.as_bytes()).await.unwrap();
    // 16 KiB every 10 ms at most: well under a tenth of the rate
    let received = bounded("the answer, read slowly", async {
        let mut received = Vec::new();
        let mut buf = vec![0u8; 16 << 10];
        loop {
            match client.read(&mut buf).await {
                Ok(0) | Err(_) => return received,
                Ok(n) => received.extend_from_slice(&buf[..n]),
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await;
    let text = String::from_utf8_lossy(&received);
    let (head, rest) = text.split_once("\r\n\r\n").expect("an answer's head");
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    let complete = match head
        .to_ascii_lowercase()
        .lines()
        .find_map(|l| l.strip_prefix("content-length: ").map(str::to_string))
    {
        Some(length) => rest.len() >= length.trim().parse::<usize>().unwrap(),
        None => rest.ends_with("\r\n0\r\n\r\n"),
    };
    assert!(!complete, "the whole answer arrived: {} bytes", rest.len());
    assert_eq!(metric(s.http, slow).await, Some(before + 1.0));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_keep_alive_connection_is_closed_after_the_idle_timeout_not_the_header_timeout() {
    let s = start(ServeConfig {
        header_timeout_s: 1,
        idle_timeout_s: 4,
        ..patient(1)
    })
    .await;
    let healthz = b"GET /healthz HTTP/1.1\r\nhost: raceline\r\n\r\n";
    let mut kept = connect(s.http).await;
    kept.write_all(healthz).await.unwrap();
    assert!(read_response(&mut kept).await.0.starts_with("http/1.1 200"));
    // Idle past the header timeout, within the idle timeout: still open for the next request.
    tokio::time::sleep(Duration::from_secs(2)).await;
    kept.write_all(healthz).await.unwrap();
    assert!(read_response(&mut kept).await.0.starts_with("http/1.1 200"));
    let sent = read_until_closed(&mut kept, "closing an idle connection").await;
    assert!(sent.is_empty(), "{:?}", String::from_utf8_lossy(&sent));
    s.stop().await;
}

/// `n` REST connections that send nothing, each holding a slot under the cap.
async fn hold_connections(addr: SocketAddr, n: usize) -> Vec<TcpStream> {
    let mut held = Vec::new();
    for _ in 0..n {
        held.push(connect(addr).await);
    }
    held
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn beyond_the_rest_connection_cap_new_connections_get_503_and_close_while_grpc_answers() {
    let s = start(ServeConfig {
        max_connections: 4,
        header_timeout_s: 3,
        ..patient(1)
    })
    .await;
    let mut held = hold_connections(s.http, 4).await;
    // The fifth is answered and closed as it is accepted, long before any timeout: only the
    // cap writes this answer.
    let mut fifth = connect(s.http).await;
    let answer = read_until_closed(&mut fifth, "refusing a connection over the cap").await;
    let answer = String::from_utf8_lossy(&answer).to_string();
    let (head, body) = answer.split_once("\r\n\r\n").unwrap();
    assert!(head.starts_with("HTTP/1.1 503"), "{answer}");
    assert!(head.contains("retry-after: 1"), "{answer}");
    assert_eq!(error_code(body), "too_many_connections");
    assert_eq!(
        grpc_health(s.grpc).await,
        SERVING,
        "the gRPC listener has its own cap"
    );
    // The held connections time out, and their slots come back.
    for h in &mut held {
        read_until_closed(h, "closing a held connection").await;
    }
    bounded("/healthz answering again", async {
        while healthz_status(s.http).await != Some(200) {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    })
    .await;
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn beyond_the_grpc_connection_cap_new_connections_close_at_once_while_rest_answers() {
    let s = start(ServeConfig {
        max_connections: 3,
        grpc_handshake_timeout_s: 3,
        ..patient(1)
    })
    .await;
    let mut held = hold_connections(s.grpc, 3).await;
    let mut fourth = connect(s.grpc).await;
    fourth.write_all(H2_HANDSHAKE).await.unwrap();
    let sent = read_until_closed(&mut fourth, "refusing a connection over the cap").await;
    assert!(sent.is_empty(), "closed before any HTTP/2 frame: {sent:?}");
    assert_eq!(get(s.http, "/healthz").await.status, StatusCode::OK);
    for h in &mut held {
        read_until_closed(h, "closing a held connection").await;
    }
    assert_eq!(grpc_health(s.grpc).await, SERVING);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_buffered_bytes_budget_refuses_new_uploads_with_retry_after_while_one_holds_it() {
    let s = start(ServeConfig {
        max_body_mb: 1,
        max_buffered_mb: 1,
        ..patient(1)
    })
    .await;
    // One upload holds all of the budget but a byte, and stalls.
    let budget = 1 << 20;
    let mut holder = connect(s.http).await;
    let head = format!("POST /v1/optimize HTTP/1.1\r\nhost: raceline\r\ncontent-type: application/json\r\ncontent-length: {budget}\r\n\r\n");
    holder.write_all(head.as_bytes()).await.unwrap();
    holder.write_all(&vec![b' '; budget - 1]).await.unwrap();
    bounded(
        "the holder's bytes buffered",
        until(|| s.state.buffered_bytes() == budget - 1),
    )
    .await;

    let refused = post_json(s.http, "/v1/optimize", &optimize_body()).await;
    assert_eq!(refused.status, StatusCode::SERVICE_UNAVAILABLE);
    assert_eq!(refused.headers["retry-after"], "1");
    assert_eq!(refused.json()["error"]["code"], "buffer_full");
    let status = s
        .grpc_client()
        .await
        .optimize(raceline::server::proto::OptimizeRequest::default())
        .await
        .unwrap_err();
    assert_eq!(status.code(), tonic::Code::ResourceExhausted, "{status:?}");
    assert_eq!(status.metadata().get("retry-after").unwrap(), "1");

    // The holder finishes (an empty JSON document: a 400); the budget is free again.
    holder.write_all(b" ").await.unwrap();
    let (head, _) = read_response(&mut holder).await;
    assert!(head.starts_with("http/1.1 400"), "{head}");
    bounded(
        "the budget given back",
        until(|| s.state.buffered_bytes() == 0),
    )
    .await;
    let served = post_json(s.http, "/v1/optimize", &optimize_body()).await;
    assert_eq!(served.status, StatusCode::OK);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_grpc_connection_that_never_sends_the_http2_preface_is_closed_after_the_handshake_timeout(
) {
    let s = start(ServeConfig {
        grpc_handshake_timeout_s: 1,
        ..patient(1)
    })
    .await;
    let mut silent = connect(s.grpc).await;
    let mut half = connect(s.grpc).await;
    half.write_all(&H2_HANDSHAKE[..10]).await.unwrap();
    read_until_closed(&mut silent, "closing a connection without a preface").await;
    read_until_closed(&mut half, "closing a connection with half a preface").await;
    assert_eq!(grpc_health(s.grpc).await, SERVING);
    s.stop().await;
}

/// The hostile clients of the drain tests, each holding a connection its own way.
struct Hostile {
    partial_head: TcpStream,
    stalled_body: TcpStream,
    no_preface: TcpStream,
    /// Shook hands, then answers nothing (not the GOAWAY's ping either).
    silent_h2: TcpStream,
}

async fn hostile_clients(http: SocketAddr, grpc: SocketAddr) -> Hostile {
    let mut partial_head = connect(http).await;
    partial_head.write_all(PARTIAL_HEAD).await.unwrap();
    let mut stalled_body = connect(http).await;
    stalled_body
        .write_all(b"POST /v1/optimize HTTP/1.1\r\nhost: raceline\r\ncontent-length: 100\r\n\r\n{")
        .await
        .unwrap();
    let no_preface = connect(grpc).await;
    let mut silent_h2 = connect(grpc).await;
    silent_h2.write_all(H2_HANDSHAKE).await.unwrap();
    Hostile {
        partial_head,
        stalled_body,
        no_preface,
        silent_h2,
    }
}

impl Hostile {
    /// Every one of them has been disconnected by the server, the stalled body with a 503
    /// `shutting_down`.
    async fn all_closed(mut self) {
        read_until_closed(&mut self.partial_head, "closing the partial head").await;
        let answer = read_until_closed(&mut self.stalled_body, "closing the stalled body").await;
        let answer = String::from_utf8_lossy(&answer);
        assert!(
            answer.starts_with("HTTP/1.1 503") && answer.contains("shutting_down"),
            "{answer}"
        );
        read_until_closed(&mut self.no_preface, "closing the missing preface").await;
        read_until_closed(&mut self.silent_h2, "closing the silent HTTP/2 client").await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_drain_ends_while_hostile_clients_hold_on_and_the_job_in_flight_gets_its_200() {
    // Every client timeout is 60 s: only the drain can free these connections in time.
    let mut s: Server = start(ServeConfig {
        drain_timeout_s: 3,
        ..patient(1)
    })
    .await;
    let gate = hold_workers(&s.state, 1).await;
    let in_flight = tokio::spawn(post_owned(s.http, "/v1/optimize", optimize_body()));
    bounded("the request queued", until(|| s.state.pool().queued() == 1)).await;
    // The in-flight request holds its body's bytes until it is answered; the stalled body's
    // first byte comes on top once its request is under way.
    let in_flight_bytes = s.state.buffered_bytes();
    let hostile = hostile_clients(s.http, s.grpc).await;
    bounded(
        "the stalled body under way",
        until(|| s.state.buffered_bytes() > in_flight_bytes),
    )
    .await;

    let _ = s.stop.take().unwrap().send(());
    bounded("the drain to start", until(|| s.state.is_draining())).await;
    gate.release().await;
    let reply = bounded("the in-flight job's answer", in_flight)
        .await
        .unwrap();
    assert_eq!(reply.status, StatusCode::OK, "{:?}", reply.body);
    bounded("the drain", s.task).await.unwrap().unwrap();
    hostile.all_closed().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn at_the_drain_timeout_requests_whose_jobs_are_stuck_are_cut_and_serve_returns() {
    let mut s: Server = start(ServeConfig {
        drain_timeout_s: 2,
        ..patient(1)
    })
    .await;
    // The only worker never finishes during the drain; a REST and a gRPC request wait on it.
    let gate = hold_workers(&s.state, 1).await;
    let rest = tokio::spawn(async move {
        let mut stream = connect(s.http).await;
        let body = serde_json::to_vec(&optimize_body()).unwrap();
        let head = format!("POST /v1/optimize HTTP/1.1\r\nhost: raceline\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\r\n", body.len());
        stream.write_all(head.as_bytes()).await.unwrap();
        stream.write_all(&body).await.unwrap();
        read_until_closed(&mut stream, "cutting the stuck REST request").await
    });
    let mut client = s.grpc_client().await;
    let grpc = tokio::spawn(async move {
        use raceline::server::proto;
        // Default options: not the REST request's problem, so a job of its own.
        let points = track_points()
            .iter()
            .map(|&[x_m, y_m, w_tr_right_m, w_tr_left_m]| proto::TrackPoint {
                x_m,
                y_m,
                w_tr_right_m,
                w_tr_left_m,
            })
            .collect();
        let track = proto::Track {
            points,
            ..Default::default()
        };
        let request = proto::OptimizeRequest {
            track: Some(track),
            ..Default::default()
        };
        client.optimize(request).await
    });
    bounded(
        "both requests queued",
        until(|| s.state.pool().queued() == 2),
    )
    .await;
    let _ = s.stop.take().unwrap().send(());
    bounded("the drain", s.task).await.unwrap().unwrap();
    assert!(rest.await.unwrap().is_empty(), "cut without an answer");
    let cut = bounded("the stuck gRPC call", grpc).await.unwrap();
    assert!(
        cut.is_err(),
        "cut with a transport error, not answered: {cut:?}"
    );
    gate.release().await;
}

/// A `raceline serve` child process and the addresses it logged.
struct Child {
    process: std::process::Child,
    http: SocketAddr,
    grpc: SocketAddr,
    /// Its log lines after the startup line, as it writes them.
    logs: std::sync::mpsc::Receiver<String>,
    /// Its log lines before the startup line.
    startup: Vec<String>,
}

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.process.kill();
        let _ = self.process.wait();
    }
}

impl Child {
    /// Send SIGTERM and wait (bounded) for the process to exit.
    async fn terminate(&mut self) -> std::process::ExitStatus {
        let kill = std::process::Command::new("kill")
            .args(["-TERM", &self.process.id().to_string()])
            .status()
            .unwrap();
        assert!(kill.success());
        bounded("the process to exit", async {
            loop {
                if let Some(status) = self.process.try_wait().unwrap() {
                    return status;
                }
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        })
        .await
    }
}

/// `raceline serve` on 127.0.0.1:0 for both listeners, JSON logs, with `args` after.
fn serve_command(args: &[&str]) -> std::process::Command {
    let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_raceline"));
    command.args(loopback::SERVE_ON_LOOPBACK).args(args);
    command
}

/// Start the real binary on 127.0.0.1:0 with `args`; its listen addresses come from its
/// JSON startup log line (the service logs to stdout).
async fn spawn_serve(args: &[&str]) -> Child {
    spawn_serve_logging(args, "info").await
}

/// [`spawn_serve`] with `rust_log` as `RUST_LOG`.
async fn spawn_serve_logging(args: &[&str], rust_log: &str) -> Child {
    spawn_child(serve_command(args).env("RUST_LOG", rust_log)).await
}

/// Start `command`, a [`serve_command`] (or a shell that execs one), and read its listen
/// addresses from its JSON startup log line.
async fn spawn_child(command: &mut std::process::Command) -> Child {
    use std::io::BufRead;
    let mut process = command
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let stdout = process.stdout.take().unwrap();
    let read_addresses = tokio::task::spawn_blocking(move || {
        let mut lines = std::io::BufReader::new(stdout).lines();
        let mut startup = Vec::new();
        let fields = loop {
            let line = lines
                .next()
                .expect("raceline serve exited before logging its addresses")
                .unwrap();
            let Ok(log) = serde_json::from_str::<Value>(&line) else {
                continue;
            };
            if log["fields"]["message"] == "raceline serving" {
                break log["fields"].clone();
            }
            startup.push(line);
        };
        // Keep draining its log so that it never blocks on a full pipe.
        let (tx, logs) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in lines.map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        (fields, logs, startup)
    });
    let (fields, logs, startup) = bounded("the startup log line", read_addresses)
        .await
        .unwrap();
    let addr = |name: &str| fields[name].as_str().unwrap().parse().unwrap();
    Child {
        http: addr("http"),
        grpc: addr("grpc"),
        process,
        logs,
        startup,
    }
}

/// [`serve_command`] with `args`, run by `sh` after the shell command `first` (a `ulimit`,
/// a move into a cgroup), which must succeed.
fn serve_command_after(first: &str, args: &[&str]) -> std::process::Command {
    let serve = serve_command(args);
    let mut command = std::process::Command::new("sh");
    command
        .arg("-c")
        .arg(format!("{first} && exec \"$0\" \"$@\""))
        .arg(serve.get_program())
        .args(serve.get_args())
        .env("RUST_LOG", "info");
    command
}

/// The soft and hard limits of open files of this process, from `/proc/self/limits`.
#[cfg(target_os = "linux")]
fn own_open_files_limits() -> (Option<u64>, Option<u64>) {
    let limits = std::fs::read_to_string("/proc/self/limits").unwrap();
    let line = limits
        .lines()
        .find_map(|l| l.strip_prefix("Max open files"))
        .unwrap();
    let mut values = line.split_whitespace().map(|v| v.parse().ok());
    (values.next().flatten(), values.next().flatten())
}

/// Started with a soft open-files limit of 100, below the 264 that two listeners of
/// `--max-connections 100` and the reserve need, the real binary raises it to 264 and logs
/// so. A flood that fills the gRPC listener's cap then leaves REST answering: under 100 open
/// files the flood alone would take every one, and REST could accept nothing. With the hard
/// limit at 100 as well it cannot raise it, and warns naming `--max-connections`.
#[cfg(target_os = "linux")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_low_open_files_limit_is_raised_so_a_flood_of_one_listener_leaves_the_other_answering() {
    let (soft, hard) = own_open_files_limits();
    if hard.is_some_and(|h| h < 264) || soft.is_some_and(|s| s < 200) {
        eprintln!("skipped: this process may hold too few files ({soft:?}, {hard:?})");
        return;
    }
    let patient = [
        "--max-connections",
        "100",
        "--header-timeout-s",
        "60",
        "--grpc-handshake-timeout-s",
        "60",
        "--idle-timeout-s",
        "60",
    ];
    let child = spawn_child(&mut serve_command_after("ulimit -S -n 100", &patient)).await;
    let raised = child
        .startup
        .iter()
        .find(|l| l.contains("raised the open-files limit"))
        .unwrap_or_else(|| panic!("no line of the raise: {:?}", child.startup));
    let fields = &serde_json::from_str::<Value>(raised).unwrap()["fields"];
    assert_eq!(
        (fields["from"].as_u64(), fields["to"].as_u64()),
        (Some(100), Some(264))
    );
    assert_eq!(metric(child.http, "process_max_fds").await, Some(264.0));
    let mut flood = Vec::new();
    for _ in 0..100 {
        flood.push(connect(child.grpc).await);
    }
    bounded("the gRPC listener to hold the flood", async {
        let open = "raceline_connections_open{api=\"grpc\"}";
        while metric(child.http, open).await != Some(100.0) {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await;
    assert_eq!(healthz_status(child.http).await, Some(200));
    drop(flood);
    drop(child);
    let capped = spawn_child(&mut serve_command_after("ulimit -n 100", &patient)).await;
    let warning = capped
        .startup
        .iter()
        .find(|l| l.contains("\"WARN\"") && l.contains("open-files limit"))
        .unwrap_or_else(|| panic!("no warning: {:?}", capped.startup));
    for part in ["limit of 100", "the 264", "--max-connections 100"] {
        assert!(warning.contains(part), "{part}: {warning}");
    }
}

/// A REST request head is bounded by `ServeConfig::MAX_HEAD_BYTES`: one within it is
/// answered; one over it, finished or not, is refused with 431 at once (long before the
/// header timeout) instead of being buffered; a head that is not HTTP is a 400. Each refusal,
/// which never reaches the router, is counted by its reason and logged with its peer (the
/// real binary, so that only this test's refusals are counted).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn request_heads_over_their_bound_are_refused_with_431_counted_and_logged() {
    let child = spawn_serve(&["--header-timeout-s", "60", "--idle-timeout-s", "60"]).await;
    let head = |pad: usize, end: &str| {
        let start = "GET /healthz HTTP/1.1\r\nhost: raceline\r\nconnection: close\r\nx-pad: ";
        format!("{start}{}{end}", "a".repeat(pad - start.len()))
    };
    let status = |answer: &[u8]| {
        String::from_utf8_lossy(answer)
            .get(..12)
            .map(str::to_string)
    };
    let max = ServeConfig::MAX_HEAD_BYTES;
    let mut within = connect(child.http).await;
    within
        .write_all(head(max - 100, "\r\n\r\n").as_bytes())
        .await
        .unwrap();
    let answer = read_until_closed(&mut within, "a head within the bound").await;
    assert_eq!(status(&answer).as_deref(), Some("HTTP/1.1 200"));
    // finished, and a byte over, and unfinished (a client holding the server's memory)
    for (what, request) in [
        ("finished", head(max + 1, "\r\n\r\n")),
        ("unfinished", head(max + 1000, "")),
    ] {
        let mut over = connect(child.http).await;
        let _ = over.write_all(request.as_bytes()).await;
        let answer = read_until_closed(&mut over, what).await;
        assert_eq!(status(&answer).as_deref(), Some("HTTP/1.1 431"), "{what}");
    }
    let mut garbage = connect(child.http).await;
    garbage.write_all(b"NOT HTTP AT ALL\r\n\r\n").await.unwrap();
    let answer = read_until_closed(&mut garbage, "a malformed head").await;
    assert_eq!(status(&answer).as_deref(), Some("HTTP/1.1 400"));
    let closed = |reason: &str| {
        format!("raceline_connections_closed_total{{api=\"rest\",reason=\"{reason}\"}}")
    };
    assert_eq!(
        metric(child.http, &closed("head_too_large")).await,
        Some(2.0)
    );
    assert_eq!(
        metric(child.http, &closed("malformed_head")).await,
        Some(1.0)
    );
    let Child { logs, .. } = &child;
    let mut refused = Vec::new();
    bounded("the refusals' log lines", async {
        while refused.len() < 3 {
            match logs.try_recv() {
                Ok(line) => {
                    let log: Value = serde_json::from_str(&line).unwrap_or_default();
                    if log["fields"]["message"] == "request head refused" {
                        let peer = log["fields"]["peer"].as_str().unwrap_or("");
                        assert!(peer.starts_with("127.0.0.1:"), "{line}");
                        refused.push(log["fields"]["reason"].as_str().unwrap().to_string());
                    }
                }
                Err(_) => tokio::time::sleep(Duration::from_millis(20)).await,
            }
        }
    })
    .await;
    refused.sort();
    assert_eq!(
        refused,
        ["head_too_large", "head_too_large", "malformed_head"]
    );
}

/// A gRPC call's metadata is bounded by `ServeConfig::MAX_GRPC_METADATA_BYTES`: a call
/// whose header list is a byte under it is answered, one at it is answered 431 with its stream
/// refused (a raw HTTP/2 client, which sends what it is given), and the connection serves the
/// next call.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_metadata_over_its_bound_is_refused_and_the_connection_serves_on() {
    let s = start(patient(1)).await;
    let tcp = connect(s.grpc).await;
    let (client, connection) = bounded("the handshake", h2::client::handshake(tcp))
        .await
        .unwrap();
    tokio::spawn(connection);
    let max = ServeConfig::MAX_GRPC_METADATA_BYTES as usize;
    // a health check whose one extra field takes the header list to `size` bytes
    let call = |client: h2::client::SendRequest<bytes::Bytes>, size: usize| async move {
        let mut client = bounded("a stream", client.ready()).await.unwrap();
        let fields = [
            (":method", "POST".len()),
            (":scheme", "http".len()),
            (":path", "/grpc.health.v1.Health/Check".len()),
            (":authority", s.grpc.to_string().len()),
            ("content-type", "application/grpc".len()),
            ("te", "trailers".len()),
        ];
        let used: usize = fields.iter().map(|(n, v)| n.len() + v + 32).sum();
        let pad = size - used - "x-pad".len() - 32;
        let request = axum::http::Request::builder()
            .method("POST")
            .uri(format!("http://{}/grpc.health.v1.Health/Check", s.grpc))
            .header("content-type", "application/grpc")
            .header("te", "trailers")
            .header("x-pad", "a".repeat(pad))
            .body(())
            .unwrap();
        let (response, mut send) = client.send_request(request, false).unwrap();
        // an empty HealthCheckRequest, as one uncompressed gRPC message
        send.send_data(bytes::Bytes::from_static(&[0, 0, 0, 0, 0]), true)
            .unwrap();
        let response = bounded("the answer", response).await;
        (client, response)
    };
    let (client, within) = call(client, max - 1).await;
    let within = within.unwrap();
    assert_eq!(within.status(), StatusCode::OK);
    let (client, over) = call(client, max).await;
    match over {
        Ok(response) => assert_eq!(
            response.status(),
            StatusCode::REQUEST_HEADER_FIELDS_TOO_LARGE
        ),
        Err(e) => assert_eq!(e.reason(), Some(h2::Reason::REFUSED_STREAM), "{e}"),
    }
    let (_, after) = call(client, 1000).await;
    assert_eq!(after.unwrap().status(), StatusCode::OK);
    s.stop().await;
}

/// The log line of each request names the request id its answer carries, and the track hash
/// where the answer has one, on both listeners (the real binary's JSON log): an operator finds
/// a request by the id its client saw, and the track it was for.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_request_log_line_names_the_request_id_and_track_hash_its_answer_carries() {
    use raceline::server::proto;
    let child = spawn_serve(&[]).await;
    let pair = |h: &hyper::HeaderMap| {
        let text = |name| h.get(name).map_or("-", |v| v.to_str().unwrap()).to_string();
        (text("x-request-id"), text("x-raceline-track-hash"))
    };
    let sent = [("x-request-id", "from-the-client-1")];
    let mut expected = vec![
        pair(
            &request_with(child.http, "GET", "/healthz", &sent, Vec::new())
                .await
                .headers,
        ),
        pair(&get(child.http, "/nowhere").await.headers),
        pair(
            &post_json(child.http, "/v1/optimize", &optimize_body())
                .await
                .headers,
        ),
    ];
    assert_eq!(expected[0].0, "from-the-client-1");
    let mut client =
        proto::raceline_client::RacelineClient::connect(format!("http://{}", child.grpc))
            .await
            .unwrap();
    let refused = client
        .evaluate(proto::EvaluateRequest::default())
        .await
        .unwrap_err();
    expected.push(pair(&refused.metadata().clone().into_headers()));
    let answered = client
        .optimize(proto::OptimizeRequest {
            track: Some(super::harness::track_proto(&track_points())),
            vehicle: None,
            options: None,
        })
        .await
        .unwrap();
    expected.push(pair(&answered.metadata().clone().into_headers()));
    assert!(
        expected[2].1.len() > 1 && expected[4].1 == expected[2].1,
        "{expected:?}"
    );
    let Child { logs, .. } = &child;
    let mut logged: Vec<(String, String)> = Vec::new();
    bounded("the request log lines", async {
        while !expected.iter().all(|p| logged.contains(p)) {
            match logs.try_recv() {
                Ok(line) => {
                    let log: Value = serde_json::from_str(&line).unwrap_or_default();
                    let field = |name: &str| log["fields"][name].as_str().unwrap_or("").to_string();
                    if log["fields"]["message"] == "request" {
                        logged.push((field("request_id"), field("track_hash")));
                    }
                }
                Err(_) => tokio::time::sleep(Duration::from_millis(20)).await,
            }
        }
    })
    .await;
}

#[cfg(unix)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_exits_the_process_within_the_drain_timeout_whatever_clients_do() {
    let mut child = spawn_serve(&[
        "--workers",
        "1",
        "--drain-timeout-s",
        "2",
        "--job-timeout-ms",
        "1000",
        "--header-timeout-s",
        "60",
        "--body-timeout-s",
        "60",
        "--idle-timeout-s",
        "60",
        "--grpc-handshake-timeout-s",
        "60",
    ])
    .await;
    assert_eq!(get(child.http, "/healthz").await.status, StatusCode::OK);
    let hostile = hostile_clients(child.http, child.grpc).await;
    // The stalled body is being received (so its request is under way, not a head).
    bounded("the stalled body to be buffered", async {
        while metric(child.http, "raceline_request_bytes_buffered").await != Some(1.0) {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await;
    let status = child.terminate().await;
    assert!(status.success(), "{status}");
    hostile.all_closed().await;
}

/// With its log pipes gone (stdout and stderr both closed, as when the log collector reading
/// them dies), the real binary still answers, counts the lines it could not write, and exits
/// on SIGTERM. Before, tracing-subscriber reported each failed write with `eprintln!`, which
/// panicked on the closed stderr: every request's connection was dropped unanswered, and
/// after SIGTERM the process never exited.
#[cfg(unix)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_whose_log_pipes_are_gone_still_answers_and_exits_on_sigterm() {
    use super::harness::metric;
    use std::io::BufRead;
    let mut process = serve_command(&[])
        .env("RUST_LOG", "info")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let (stdout, stderr) = (
        process.stdout.take().unwrap(),
        process.stderr.take().unwrap(),
    );
    let fields = bounded(
        "the startup log line",
        tokio::task::spawn_blocking(move || {
            let line = std::io::BufReader::new(stdout)
                .lines()
                .map_while(Result::ok)
                .find(|l| l.contains("raceline serving"))
                .expect("a startup line");
            // the reader goes here: nothing reads either pipe any more
            serde_json::from_str::<Value>(&line).unwrap()["fields"].clone()
        }),
    )
    .await
    .unwrap();
    drop(stderr);
    let addr = |name: &str| fields[name].as_str().unwrap().parse().unwrap();
    let (_, logs) = std::sync::mpsc::channel();
    let mut child = Child {
        http: addr("http"),
        grpc: addr("grpc"),
        process,
        logs,
        startup: Vec::new(),
    };
    for _ in 0..3 {
        let reply = bounded("an answer", get(child.http, "/healthz")).await;
        assert_eq!(reply.status, StatusCode::OK);
    }
    let lost = metric(child.http, "raceline_log_lines_lost_total").await;
    assert!(lost.is_some_and(|n| n >= 3.0), "{lost:?}");
    let status = child.terminate().await;
    assert!(status.success(), "{status}");
}

/// The process's resident memory, bytes (Linux).
#[cfg(target_os = "linux")]
fn resident_bytes(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kb: u64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap();
    kb * 1024
}

/// The answers of one cached result share its memory while they are in flight: 40 clients
/// that ask for a large document by hash (a few hundred bytes each) and read none of it add
/// far less than one copy of it to the process. Each answer held a copy of its own before: 100
/// such clients of a 17 MB Monza document held 1.7 GB.
#[cfg(target_os = "linux")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unread_answers_of_one_large_result_share_its_memory() {
    let child = spawn_serve(&["--workers", "1"]).await;
    let first = large_oval(0.1, &["path", "reference_path"]);
    let first = bounded(
        "the first answer",
        post_json(child.http, "/v1/optimize", &first),
    )
    .await;
    assert_eq!(first.status, StatusCode::OK);
    let doc_len = first.body.len() as u64;
    assert!(doc_len > 5_000_000, "a large document: {doc_len} bytes");
    let hash = first.json()["track_hash"].as_str().unwrap().to_string();
    let by_hash = large_by_hash(&hash);
    let before = resident_bytes(child.process.id());
    let mut clients = Vec::new();
    for _ in 0..40 {
        let (tcp, head) = unread_rest(child.http, "/v1/optimize", &by_hash).await;
        assert_eq!(head, "HTTP/1.1 200");
        clients.push(tcp);
    }
    let grown = resident_bytes(child.process.id()).saturating_sub(before);
    assert!(
        grown < doc_len,
        "40 unread answers of a {doc_len}-byte document grew the process by {grown} bytes"
    );
    drop(clients);
}

/// A POST of `body` to `path` (an optimize, a sweep) on a raw connection with a small
/// receive window whose client reads only the status line of its answer: the connection
/// (kept) and that line.
async fn unread_rest(addr: SocketAddr, path: &str, body: &Value) -> (TcpStream, String) {
    let body = serde_json::to_vec(body).unwrap();
    let request = [
        format!(
            "POST {path} HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\r\n",
            body.len()
        )
        .into_bytes(),
        body,
    ]
    .concat();
    // a small receive window, so the kernel does not take the answer off the server
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.set_recv_buffer_size(4096).unwrap();
    let mut tcp = bounded("connect", socket.connect(addr)).await.unwrap();
    tcp.write_all(&request).await.unwrap();
    let mut head = [0u8; 12];
    bounded("the answer starts", tcp.read_exact(&mut head))
        .await
        .unwrap();
    (tcp, String::from_utf8_lossy(&head).into_owned())
}

/// The REST answers being sent share `--max-answer-mb` with gRPC's: a client that asked for
/// one large result after another and read none held every one of them (the cache evicts a
/// result, its unread answers keep its bytes): twelve 55 MB answers of a dense 19.7 km track,
/// one a second from one client, took the process to 986 MB. Answers of one result share the
/// charges of its parts, as they share their bytes; an answer of another result that would pass the budget is
/// a 503 `answer_budget_full` with `Retry-After`, and goes once the unread ones are gone.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unread_rest_answers_of_distinct_results_are_bounded_by_the_answer_budget() {
    let s = start(ServeConfig {
        max_answer_mb: 8,
        ..super::harness::config(2, 8)
    })
    .await;
    let ask = |step_m: f64| large_oval(step_m, &["path", "reference_path"]);
    // two unread answers of one result share its charge
    let (first, head) = unread_rest(s.http, "/v1/optimize", &ask(0.1)).await;
    assert_eq!(head, "HTTP/1.1 200");
    let (again, head) = unread_rest(s.http, "/v1/optimize", &ask(0.1)).await;
    assert_eq!(
        head, "HTTP/1.1 200",
        "an unread answer of the same result was refused"
    );
    // another large result is refused while they are unread
    let other = ask(0.11);
    let refused = bounded("the refusal", post_json(s.http, "/v1/optimize", &other)).await;
    assert_eq!(refused.status, StatusCode::SERVICE_UNAVAILABLE);
    assert_eq!(refused.json()["error"]["code"], "answer_budget_full");
    assert!(refused.headers.contains_key("retry-after"));
    drop((first, again));
    assert_eq!(
        rest_tries_until_answered(s.http, &other).await,
        Some(StatusCode::OK),
        "no answer went once the unread ones were gone"
    );
    s.stop().await;
}

/// An unread REST answer holds the budget only for the parts it sends: two unread answers of
/// the path alone of two large results (3.7 and 3.3 MB) fit an 8 MiB budget together, and a
/// third result's path and reference path (6 MB) does not fit beside them. Each was charged
/// its result's whole weight before (every part and the CSV, over 8 MiB), so the second was
/// refused though what it held was less than half the budget.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unread_rest_answers_are_charged_the_parts_they_send() {
    let s = start(ServeConfig {
        max_answer_mb: 8,
        ..super::harness::config(2, 8)
    })
    .await;
    let ask = large_oval;
    let (first, head) = unread_rest(s.http, "/v1/optimize", &ask(0.1, &["path"])).await;
    assert_eq!(head, "HTTP/1.1 200");
    let (second, head) = unread_rest(s.http, "/v1/optimize", &ask(0.11, &["path"])).await;
    assert_eq!(
        head, "HTTP/1.1 200",
        "the path of another result was refused"
    );
    let both = ask(0.12, &["path", "reference_path"]);
    let refused = bounded("the refusal", post_json(s.http, "/v1/optimize", &both)).await;
    assert_eq!(refused.status, StatusCode::SERVICE_UNAVAILABLE);
    assert_eq!(refused.json()["error"]["code"], "answer_budget_full");
    drop((first, second));
    assert_eq!(
        rest_tries_until_answered(s.http, &both).await,
        Some(StatusCode::OK),
        "no answer went once the unread ones were gone"
    );
    s.stop().await;
}

/// A REST optimize of `body` sent until it is not a 503, at most 200 times 50 ms apart: the
/// status of the last try, if any was not a 503.
async fn rest_tries_until_answered(http: SocketAddr, body: &Value) -> Option<StatusCode> {
    for _ in 0..200 {
        let reply = bounded("the answer", post_json(http, "/v1/optimize", body)).await;
        if reply.status != StatusCode::SERVICE_UNAVAILABLE {
            return Some(reply.status);
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    None
}

/// An optimize of a 2.5 km oval (600 m straights, 200 m radius, 6 m half width) at `step_m`
/// with the `include` parts: at 0.1 m its path alone is 3.7 MB.
fn large_oval(step_m: f64, include: &[&str]) -> Value {
    serde_json::json!({
        "track": super::harness::track_json(&super::harness::oval(600.0, 200.0, 6.0)),
        "options": { "step_m": step_m, "include": include },
    })
}

/// The track hash of a large result, optimized over REST (an oval's path and reference path
/// at 0.1 m: a document of more than 5 MB, a proto answer of a few MB).
async fn large_result_hash(http: SocketAddr) -> String {
    let first = large_oval(0.1, &["path", "reference_path"]);
    let first = bounded("the first answer", post_json(http, "/v1/optimize", &first)).await;
    assert_eq!(first.status, StatusCode::OK);
    first.json()["track_hash"].as_str().unwrap().to_string()
}

/// A gRPC optimize of the track `hash` names at 0.1 m, with the `include` parts.
fn by_hash(hash: &str, include: &[&str]) -> raceline::server::proto::OptimizeRequest {
    use raceline::server::proto;
    proto::OptimizeRequest {
        track: Some(proto::Track {
            hash: Some(hash.to_string()),
            ..Default::default()
        }),
        options: Some(proto::Options {
            step_m: Some(0.1),
            include: include.iter().map(|p| p.to_string()).collect(),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// The sweep variants the server at `http` has computed (`raceline_sweep_variants_total`).
async fn sweep_variants(http: SocketAddr) -> u64 {
    metric(http, "raceline_sweep_variants_total")
        .await
        .unwrap_or(0.0) as u64
}

/// [`super::harness::metric`], bounded in time.
async fn metric(http: SocketAddr, name: &str) -> Option<f64> {
    bounded("the metrics", super::harness::metric(http, name)).await
}

/// Waits until the sweeps of the server at `http` stop computing (their buffers full, or
/// their waits for room in the answer budget begun).
async fn until_sweeps_stop(http: SocketAddr) {
    let mut last = u64::MAX;
    for _ in 0..100 {
        tokio::time::sleep(Duration::from_millis(300)).await;
        let now = sweep_variants(http).await;
        if now == last {
            break;
        }
        last = now;
    }
}

/// [`large_result_hash`]'s REST request, by the track's `hash`.
fn large_by_hash(hash: &str) -> Value {
    serde_json::json!({
        "track": { "hash": hash },
        "options": { "step_m": 0.1, "include": ["path", "reference_path"] },
    })
}

/// A sweep of the track `hash` names asking for the path at 0.1 m, over `accel_mps2` from 5
/// to `to` by 0.05 (the answers of [`large_result_hash`]'s track are a few MB).
fn large_sweep(hash: &str, to: f64) -> Value {
    serde_json::json!({
        "track": { "hash": hash },
        "options": { "step_m": 0.1, "include": ["path"] },
        "vary": { "accel_mps2": { "from": 5.0, "to": to, "step": 0.05 } },
    })
}

/// A sweep whose client reads none of it holds a few of its answers, not its chunks of 32:
/// one sweep that asked for the path at 0.1 m on Monza (8 MB an answer) and read nothing took
/// the server to 1.4 GiB (eight, to 10.4 GiB). A chunk now makes about 4 MiB of answers, sized
/// by the sweep's first, and one chunk waits in the channel.
#[cfg(target_os = "linux")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unread_sweep_of_large_answers_holds_a_few_of_them_not_its_chunks() {
    let child = spawn_serve(&["--workers", "2"]).await;
    let hash = large_result_hash(child.http).await;
    let sweep = |to: f64| large_sweep(&hash, to);
    // the size of one answer, from a sweep of one variant read whole
    let one = bounded(
        "a sweep of one",
        post_json(child.http, "/v1/sweep", &sweep(5.0)),
    )
    .await;
    assert_eq!(one.status, StatusCode::OK);
    let line = one.body.len() as u64;
    assert!(line > 1_000_000, "a large answer: {line} bytes");
    let before = resident_bytes(child.process.id());
    let (held, head) = unread_rest(child.http, "/v1/sweep", &sweep(14.95)).await;
    assert_eq!(head, "HTTP/1.1 200");
    until_sweeps_stop(child.http).await;
    let grown = resident_bytes(child.process.id()).saturating_sub(before);
    assert!(
        grown < 16 * line,
        "an unread sweep of {line}-byte answers grew the process by {grown} bytes ({} answers)",
        grown / line
    );
    drop(held);
}

/// A server with a 12 MiB answer budget and a sweep of large answers (a few MB each) whose
/// client reads none of it, stopped: its answers hold the budget but for less than its next
/// chunk, which waits for room. The server, the track's hash and the sweep's connection.
async fn a_budget_held_by_an_unread_sweep() -> (Child, String, TcpStream) {
    let child = spawn_serve(&["--workers", "2", "--max-answer-mb", "12"]).await;
    let hash = large_result_hash(child.http).await;
    let (held, head) = unread_rest(child.http, "/v1/sweep", &large_sweep(&hash, 14.95)).await;
    assert_eq!(head, "HTTP/1.1 200");
    until_sweeps_stop(child.http).await;
    (child, hash, held)
}

/// A sweep's answers waiting for their connection count against `--max-answer-mb` like any
/// other answer: four sweeps of 56 MB answers whose clients read nothing took a server to
/// 1.4 GiB (eight: 2.5 GiB) past every budget. While one holds the budget, a large REST
/// answer is refused with `answer_budget_full`, and goes once the sweep's client is gone.
#[cfg(target_os = "linux")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unread_sweeps_answers_count_against_the_answer_budget() {
    let (child, hash, held) = a_budget_held_by_an_unread_sweep().await;
    let large = large_by_hash(&hash);
    let refused = bounded("the refusal", post_json(child.http, "/v1/optimize", &large)).await;
    assert_eq!(refused.status, StatusCode::SERVICE_UNAVAILABLE);
    assert_eq!(refused.json()["error"]["code"], "answer_budget_full");
    drop(held);
    assert_eq!(
        rest_tries_until_answered(child.http, &large).await,
        Some(StatusCode::OK),
        "no answer went once the sweep's client was gone"
    );
}

/// `raceline_answer_bytes_held` shows what the answers being sent hold of `--max-answer-mb`:
/// an unread sweep's, at most the budget, and nothing once its client is gone.
#[cfg(target_os = "linux")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_answer_bytes_held_gauge_shows_what_unread_answers_hold() {
    let (child, _, held) = a_budget_held_by_an_unread_sweep().await;
    let now = metric(child.http, "raceline_answer_bytes_held").await;
    assert!(
        now.is_some_and(|b| b > 0.0 && b <= (12 << 20) as f64),
        "{now:?}"
    );
    drop(held);
    let mut last = now;
    for _ in 0..200 {
        last = metric(child.http, "raceline_answer_bytes_held").await;
        if last == Some(0.0) {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(
        last,
        Some(0.0),
        "the sweep's answers still held once its client was gone"
    );
}

/// A sweep's chunk that waits for room in the answer budget takes none of what is left
/// meanwhile: a small gRPC answer still goes. (A waiter queued on the budget would be handed
/// every byte freed, and every other answer refused while it waits.)
#[cfg(target_os = "linux")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sweep_waiting_for_room_in_the_answer_budget_leaves_what_is_left_to_other_answers() {
    let (child, hash, held) = a_budget_held_by_an_unread_sweep().await;
    let mut client = bounded(
        "the gRPC client",
        raceline::server::proto::raceline_client::RacelineClient::connect(format!(
            "http://{}",
            child.grpc
        )),
    )
    .await
    .unwrap();
    let answer = bounded(
        "a small answer",
        client.optimize(by_hash(&hash, &["metrics"])),
    )
    .await;
    assert!(answer.is_ok(), "{answer:?}");
    drop(held);
}

/// A sweep whose first answer finds no room in the answer budget ends at once with an
/// `answer_budget_full` line, as a single answer is refused: here the budget is held by one
/// unread REST answer larger than it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sweep_whose_first_answer_finds_the_answer_budget_full_ends_with_answer_budget_full() {
    let s = start(ServeConfig {
        max_answer_mb: 4,
        ..super::harness::config(2, 8)
    })
    .await;
    let hash = large_result_hash(s.http).await;
    let (held, head) = unread_rest(s.http, "/v1/optimize", &large_by_hash(&hash)).await;
    assert_eq!(head, "HTTP/1.1 200");
    let sweep = bounded(
        "the sweep",
        post_json(s.http, "/v1/sweep", &large_sweep(&hash, 6.0)),
    )
    .await;
    assert_eq!(sweep.status, StatusCode::OK);
    let lines: Vec<Value> = String::from_utf8_lossy(&sweep.body)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 1, "the sweep went on: {} lines", lines.len());
    assert_eq!(
        lines[0]["error"]["code"], "answer_budget_full",
        "{}",
        lines[0]
    );
    drop(held);
    s.stop().await;
}

/// One gRPC `Optimize` by `hash` (path and reference path at 0.1 m) on a raw HTTP/2
/// connection whose client never reads the answer's body: the connection (kept, with its
/// response) and the call's `grpc-status` when the answer came as headers alone (a refusal).
async fn unread_grpc_answer(
    addr: SocketAddr,
    hash: &str,
) -> (
    h2::client::SendRequest<bytes::Bytes>,
    axum::http::Response<h2::RecvStream>,
    Option<String>,
) {
    use prost::Message as _;
    let request = by_hash(hash, &["path", "reference_path"]).encode_to_vec();
    let mut frame = vec![0u8];
    frame.extend_from_slice(&(request.len() as u32).to_be_bytes());
    frame.extend_from_slice(&request);
    let (client, _) = raw_grpc_connection(addr, 65_535).await;
    let (response, _) = raw_grpc_call(&client, "/raceline.v1.Raceline/Optimize", frame, true).await;
    let response = bounded("the answer's head", response).await.unwrap();
    let status = response
        .headers()
        .get("grpc-status")
        .map(|v| v.to_str().unwrap().to_string());
    (client, response, status)
}

/// `n` unread gRPC answers of the result `hash` names ([`unread_grpc_answer`]): their
/// connections and answers (kept), and each call's `grpc-status` if it came as headers alone.
async fn unread_grpc_answers(
    addr: SocketAddr,
    hash: &str,
    n: usize,
) -> (
    Vec<(
        h2::client::SendRequest<bytes::Bytes>,
        axum::http::Response<h2::RecvStream>,
    )>,
    Vec<Option<String>>,
) {
    let mut held = Vec::new();
    let mut statuses = Vec::new();
    for _ in 0..n {
        let (client, response, status) = unread_grpc_answer(addr, hash).await;
        statuses.push(status);
        held.push((client, response));
    }
    (held, statuses)
}

/// `request` sent until it is answered, at most `tries` times `pause` apart: the code of each
/// try (every refusal must be `RESOURCE_EXHAUSTED`).
async fn tries_until_answered(
    client: &mut raceline::server::proto::raceline_client::RacelineClient<
        tonic::transport::Channel,
    >,
    request: &raceline::server::proto::OptimizeRequest,
    tries: usize,
    pause: Duration,
) -> Vec<tonic::Code> {
    let mut codes = Vec::new();
    for _ in 0..tries {
        match client.optimize(request.clone()).await {
            Ok(_) => {
                codes.push(tonic::Code::Ok);
                break;
            }
            Err(status) => {
                assert_eq!(status.code(), tonic::Code::ResourceExhausted, "{status}");
                codes.push(status.code());
                tokio::time::sleep(pause).await;
            }
        }
    }
    codes
}

/// tonic holds a gRPC answer's encoding until the client has read it, so calls that read
/// nothing could hold gigabytes (40 unread 7.8 MB Monza answers held 312 MB): the answers
/// being sent are charged against `--max-answer-mb`, and one that would pass it is refused
/// with `RESOURCE_EXHAUSTED`; once the unread calls are gone, an answer goes again. (Without
/// the charge held until the client has taken the answer, every unread call is answered.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unread_grpc_answers_are_bounded_by_the_answer_budget() {
    let s = start(ServeConfig {
        max_answer_mb: 8,
        ..super::harness::config(2, 8)
    })
    .await;
    let hash = large_result_hash(s.http).await;
    let (held, statuses) = unread_grpc_answers(s.grpc, &hash, 6).await;
    // answered (status in the trailers, not read) or refused (8: RESOURCE_EXHAUSTED)
    assert!(statuses[0].is_none(), "{statuses:?}");
    assert!(
        statuses.iter().any(|s| s.as_deref() == Some("8")),
        "every unread answer was taken on: {statuses:?}"
    );
    drop(held);
    let mut client = s.grpc_client().await;
    let request = by_hash(&hash, &["path"]);
    let tries = tries_until_answered(&mut client, &request, 200, Duration::from_millis(50)).await;
    assert_eq!(
        tries.last(),
        Some(&tonic::Code::Ok),
        "no answer went once the unread calls were gone"
    );
    s.stop().await;
}

/// A gRPC client that keeps its connection alive (it answers the server's pings, so the
/// connection's reads never go quiet) but reads none of its answers held them, and their
/// share of `--max-answer-mb`, for as long as it stayed: a few such clients refused every
/// other gRPC answer for good. An answer the connection takes nothing of for
/// `--idle-timeout-s` is dropped, and its charge with it, while its client is still there.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unread_grpc_answer_is_dropped_after_the_idle_timeout_though_its_client_answers_pings() {
    let s = start(ServeConfig {
        max_answer_mb: 8,
        idle_timeout_s: 3,
        grpc_keepalive_interval_s: 1,
        ..super::harness::config(2, 8)
    })
    .await;
    let hash = large_result_hash(s.http).await;
    let (mut held, statuses) = unread_grpc_answers(s.grpc, &hash, 6).await;
    assert!(
        statuses.iter().any(|s| s.as_deref() == Some("8")),
        "the unread answers never filled the budget"
    );
    // the unread calls stay open (their clients answer pings) while a call reads its answer
    let mut client = s.grpc_client().await;
    let request = by_hash(&hash, &["path", "reference_path"]);
    // the idle timeout is 3 s: 15 s of tries, of which the first is refused
    let tries = tries_until_answered(&mut client, &request, 150, Duration::from_millis(100)).await;
    assert_eq!(
        tries.first(),
        Some(&tonic::Code::ResourceExhausted),
        "the unread answers did not hold the budget"
    );
    assert_eq!(
        tries.last(),
        Some(&tonic::Code::Ok),
        "the unread answers still held the budget 12 s after the idle timeout"
    );
    // their clients are still connected: each can open another call
    for (sender, _) in &mut held {
        bounded("a held connection is still open", sender.clone().ready())
            .await
            .unwrap();
    }
    drop(held);
    s.stop().await;
}

/// A gRPC client that takes its answer steadily but slowly (it opens the stream's flow-control
/// window 16 KiB at a time, 100 ms apart) never lets the stall rule fire. Once the answer has
/// waited on it for the idle timeout plus what `--min-answer-rate-kib-s` allows for what it
/// took, the answer is dropped, its stream ends without an OK, and
/// `raceline_grpc_answers_slow_total` counts it. (The rate is set far above what the client
/// takes, so that only the rule, not the machine's speed, decides.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_grpc_answer_taken_more_slowly_than_the_minimum_rate_is_dropped() {
    let s = start(far_above_the_minimum_answer_rate(4)).await;
    let before = metric(s.http, "raceline_grpc_answers_slow_total")
        .await
        .unwrap_or(0.0);
    let hash = large_result_hash(s.http).await;
    let (_client, response, status) = unread_grpc_answer(s.grpc, &hash).await;
    assert_eq!(status, None, "refused at once");
    let mut body = response.into_body();
    let (taken, status) = bounded("the answer, taken slowly", async {
        let mut taken = 0;
        while let Some(data) = body.data().await {
            let Ok(data) = data else {
                return (taken, None);
            };
            tokio::time::sleep(Duration::from_millis(100)).await;
            taken += data.len();
            let _ = body.flow_control().release_capacity(data.len());
        }
        let trailers = body.trailers().await.ok().flatten();
        let status = trailers.and_then(|t| t.get("grpc-status").cloned());
        (taken, status.map(|s| s.to_str().unwrap().to_string()))
    })
    .await;
    assert_ne!(
        status.as_deref(),
        Some("0"),
        "the whole answer was taken: {taken} bytes"
    );
    assert_eq!(
        metric(s.http, "raceline_grpc_answers_slow_total").await,
        Some(before + 1.0)
    );
    s.stop().await;
}

/// An error's message quotes the offending input, and its field names it: a request of
/// megabytes made an answer three times its size (a 4 MiB unknown key: a 12 MiB 400, outside
/// every memory budget) and, on gRPC, metadata its clients refuse. Both are cut now.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_error_quoting_megabytes_of_input_answers_a_bounded_message_on_both_listeners() {
    use raceline::server::proto;
    use raceline::server::{MAX_FIELD_BYTES, MAX_MESSAGE_BYTES};
    let s = start(patient(1)).await;
    let key = "k".repeat(1 << 20);
    let body = format!("{{\"{key}\": 1}}").into_bytes();
    let reply = bounded(
        "a 1 MiB unknown key",
        request_with(
            s.http,
            "POST",
            "/v1/optimize",
            &[("content-type", "application/json")],
            body,
        ),
    )
    .await;
    assert_eq!(reply.status, StatusCode::BAD_REQUEST);
    assert!(
        reply.body.len() < MAX_MESSAGE_BYTES + MAX_FIELD_BYTES + 200,
        "{} bytes",
        reply.body.len()
    );
    let doc = reply.json();
    let (message, field) = (
        doc["error"]["message"].as_str().unwrap(),
        doc["error"]["field"].as_str().unwrap(),
    );
    assert!(
        message.len() <= MAX_MESSAGE_BYTES && message.ends_with("..."),
        "{message}"
    );
    assert!(
        field.len() <= MAX_FIELD_BYTES && field.starts_with("kkk"),
        "{field}"
    );

    let mut client = s.grpc_client().await;
    let status = bounded(
        "a 20 000-character CSV line",
        client.optimize(proto::OptimizeRequest {
            track: Some(proto::Track {
                csv: Some("x".repeat(20_000)),
                ..Default::default()
            }),
            ..Default::default()
        }),
    )
    .await
    .unwrap_err();
    assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().len() <= MAX_MESSAGE_BYTES,
        "{} bytes",
        status.message().len()
    );
    s.stop().await;
}

/// The levels of the lines `child` logs, until one at `until_level` or two seconds without a
/// line.
async fn logged_levels(child: &Child, until_level: &str) -> Vec<String> {
    let Child { logs, .. } = child;
    let mut levels = Vec::new();
    let mut quiet = 0;
    bounded("the log lines", async {
        while quiet < 100 && !levels.iter().any(|l| l == until_level) {
            match logs.try_recv() {
                Ok(line) => {
                    let log: Value = serde_json::from_str(&line).unwrap_or_default();
                    levels.push(log["level"].as_str().unwrap_or("").to_string());
                    quiet = 0;
                }
                Err(_) => {
                    quiet += 1;
                    tokio::time::sleep(Duration::from_millis(20)).await;
                }
            }
        }
    })
    .await;
    levels
}

/// `serve -v` logs at debug (a connection the header timeout closes is a debug line),
/// without it at info; an empty `RUST_LOG` is no filter at all, not one that drops every line.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_serve_log_level_follows_v_and_an_empty_rust_log_filters_nothing() {
    for (verbose, debug) in [(true, true), (false, false)] {
        let mut args = vec!["--header-timeout-s", "1"];
        if verbose {
            args.push("-v");
        }
        let child = spawn_serve_logging(&args, "").await;
        assert_eq!(get(child.http, "/healthz").await.status, StatusCode::OK);
        let mut silent = connect(child.http).await;
        read_until_closed(&mut silent, "a connection that sends nothing").await;
        let levels = logged_levels(&child, "DEBUG").await;
        assert!(levels.iter().any(|l| l == "INFO"), "{args:?}: {levels:?}");
        assert_eq!(
            levels.iter().any(|l| l == "DEBUG"),
            debug,
            "{args:?}: {levels:?}"
        );
        drop(silent);
    }
}

/// The real binary's `/metrics` carries the standard process series, sampled at each
/// scrape: the file descriptors count the connections clients hold open (and drop again when
/// they close), beside the resident memory and the start time an operator sets against the
/// container's limits.
#[cfg(target_os = "linux")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_count_the_open_connections_in_the_process_file_descriptors() {
    use super::harness::metric;
    const HELD: usize = 40;
    let child = spawn_serve(&[]).await;
    let fds = || metric(child.http, "process_open_fds");
    let before = fds().await.expect("process_open_fds");
    let resident = metric(child.http, "process_resident_memory_bytes").await;
    assert!(resident.is_some_and(|b| b > 1e6), "{resident:?}");
    let started = metric(child.http, "process_start_time_seconds")
        .await
        .unwrap();
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64();
    // ticks of 10 ms, and a boot time in whole seconds
    assert!(
        started <= now + 1.0 && started > now - BOUND.as_secs_f64() - 60.0,
        "{started} {now}"
    );
    let cpu = metric(child.http, "process_cpu_seconds_total").await;
    assert!(cpu.is_some_and(|c| c >= 0.0), "{cpu:?}");

    let mut held = Vec::new();
    for _ in 0..HELD {
        let mut c = connect(child.http).await;
        c.write_all(b"GET /healthz HTTP/1.1\r\n").await.unwrap();
        held.push(c);
    }
    // the server accepts them as it gets to them: each scrape is a fresh sample
    bounded("the held connections counted", async {
        while fds().await.unwrap() < before + HELD as f64 {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await;
    drop(held);
    bounded("the closed connections no longer counted", async {
        while fds().await.unwrap() >= before + HELD as f64 {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await;
}

/// A cgroup v1 memory cgroup of its own, removed on drop: `None` where this machine does not
/// let the tests make one (no v1 memory controller, or not root).
struct MemoryCgroup(std::path::PathBuf);

impl MemoryCgroup {
    fn new(limit_bytes: u64) -> Option<MemoryCgroup> {
        let dir = std::path::Path::new("/sys/fs/cgroup/memory")
            .join(format!("raceline-test-{}", std::process::id()));
        std::fs::create_dir(&dir).ok()?;
        let cgroup = MemoryCgroup(dir);
        std::fs::write(
            cgroup.0.join("memory.limit_in_bytes"),
            limit_bytes.to_string(),
        )
        .ok()?;
        Some(cgroup)
    }
}

impl Drop for MemoryCgroup {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir(&self.0);
    }
}

/// The log lines `raceline serve args` writes before its startup line, run in `cgroup`.
async fn startup_lines_in(cgroup: &MemoryCgroup, args: &[&str]) -> Vec<String> {
    let into = format!("echo $$ > {}/cgroup.procs", cgroup.0.display());
    let child = spawn_child(&mut serve_command_after(&into, args)).await;
    child.startup.clone()
}

/// Started inside a 512 MiB memory cgroup with the default budgets (640 MiB together), the
/// real binary warns that full budgets would get it killed, naming each flag; with budgets
/// that fit, it does not. Runs where the machine lets a test make a cgroup v1 memory cgroup
/// (root), and says so where it does not.
#[cfg(target_os = "linux")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn budgets_beyond_the_memory_cgroups_limit_are_warned_of_at_startup() {
    let Some(cgroup) = MemoryCgroup::new(512 << 20) else {
        eprintln!("skipped: no cgroup v1 memory cgroup can be made here");
        return;
    };
    let lines = startup_lines_in(&cgroup, &[]).await;
    let warning = lines
        .iter()
        .find(|l| l.contains("\"WARN\"") && l.contains("memory limit"))
        .unwrap_or_else(|| panic!("no warning: {lines:?}"));
    for part in [
        "--cache-mb 256",
        "--max-answer-mb 256",
        "--max-buffered-mb 64",
        "of 512 MiB",
    ] {
        assert!(warning.contains(part), "{part}: {warning}");
    }
    let fitting = startup_lines_in(&cgroup, &["--cache-mb", "128", "--max-answer-mb", "128"]).await;
    assert!(
        !fitting.iter().any(|l| l.contains("memory limit")),
        "{fitting:?}"
    );
}

/// Text log lines into a pipe or a file carry no terminal colour codes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn text_log_lines_into_a_pipe_carry_no_colour_codes() {
    use std::io::BufRead;
    let mut process = std::process::Command::new(env!("CARGO_BIN_EXE_raceline"))
        .args(["serve", "--http", "127.0.0.1:0", "--grpc", "127.0.0.1:0"])
        .env("RUST_LOG", "info")
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let stdout = process.stdout.take().unwrap();
    let line = bounded(
        "the startup log line",
        tokio::task::spawn_blocking(move || {
            std::io::BufReader::new(stdout)
                .lines()
                .map_while(Result::ok)
                .find(|l| l.contains("raceline serving"))
        }),
    )
    .await
    .unwrap()
    .expect("a startup line");
    let _ = process.kill();
    let _ = process.wait();
    assert!(!line.contains('\x1b'), "{line:?}");
}

/// The connection task of [`raw_grpc_connection`]: it ends when the connection does.
type H2Connection = tokio::task::JoinHandle<Result<(), h2::Error>>;

/// A raw HTTP/2 connection to the gRPC listener whose client grants the server `window`
/// bytes per stream for its answers (0: the server may send no answer's data at all), and
/// its running connection task.
async fn raw_grpc_connection(
    addr: SocketAddr,
    window: u32,
) -> (h2::client::SendRequest<bytes::Bytes>, H2Connection) {
    let tcp = connect(addr).await;
    let (client, connection) = bounded(
        "the handshake",
        h2::client::Builder::new()
            .initial_window_size(window)
            .handshake::<_, bytes::Bytes>(tcp),
    )
    .await
    .unwrap();
    (client, tokio::spawn(connection))
}

/// The head of a gRPC call to `path`, as a raw HTTP/2 client sends it.
fn grpc_call_head(path: &str) -> axum::http::Request<()> {
    axum::http::Request::builder()
        .method("POST")
        .uri(format!("http://raceline{path}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(())
        .unwrap()
}

/// A call to `path` on `client` whose body is `data` and goes on (the stream is left open
/// unless `end`): its response future and its send half, which the caller keeps.
async fn raw_grpc_call(
    client: &h2::client::SendRequest<bytes::Bytes>,
    path: &str,
    data: Vec<u8>,
    end: bool,
) -> (h2::client::ResponseFuture, h2::SendStream<bytes::Bytes>) {
    let mut client = bounded("a stream", client.clone().ready()).await.unwrap();
    let (response, mut send) = client.send_request(grpc_call_head(path), false).unwrap();
    send.send_data(bytes::Bytes::from(data), end).unwrap();
    (response, send)
}

/// The 5-byte prefix of an uncompressed gRPC message of `length` bytes.
fn grpc_prefix(length: u32) -> Vec<u8> {
    let mut prefix = vec![0u8];
    prefix.extend_from_slice(&length.to_be_bytes());
    prefix
}

/// The `grpc-status` a call's answer carries in its head: `None` for an answer on its way
/// (its status comes in the trailers), `Some` for a refusal.
async fn head_status(response: h2::client::ResponseFuture) -> Option<String> {
    let response = bounded("the answer's head", response).await.unwrap();
    response
        .headers()
        .get("grpc-status")
        .map(|v| v.to_str().unwrap().to_string())
}

/// tonic's decoder reserves a message's declared length as soon as its 5-byte prefix is in,
/// so that is what the prefix is charged against `--max-buffered-mb`, with the call's state:
/// a call that declares 900 000 bytes and sends none of them holds 900 005 + 16 KiB, and a
/// second that declares 200 000 is refused at once. (Charged by the bytes that had arrived,
/// the first held 5 bytes and the second waited for its message.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_grpc_message_is_charged_its_declared_length_once_its_prefix_arrives() {
    let s = start(ServeConfig {
        max_body_mb: 1,
        max_buffered_mb: 1,
        ..patient(1)
    })
    .await;
    let (client, _) = raw_grpc_connection(s.grpc, 65_535).await;
    let path = "/raceline.v1.Raceline/Optimize";
    let (_first, _held) = raw_grpc_call(&client, path, grpc_prefix(900_000), false).await;
    let charged = 900_005 + ServeConfig::GRPC_CALL_STATE_BYTES;
    bounded(
        "the first call's declared length charged",
        until(|| s.state.buffered_bytes() == charged),
    )
    .await;
    let (second, _open) = raw_grpc_call(&client, path, grpc_prefix(200_000), false).await;
    assert_eq!(head_status(second).await.as_deref(), Some("8"));
    assert_eq!(s.state.buffered_bytes(), charged);
    s.stop().await;
}

/// Each gRPC call in progress holds its own state (its stream, tasks, headers, the decoder's
/// buffer: 10.3 kB measured), which no budget counted: 64 000 calls that each sent a prefix
/// and stalled held 662 MB under a 64 MiB body budget. Each call now takes
/// `ServeConfig::GRPC_CALL_STATE_BYTES` of `--max-buffered-mb` before its route runs: with
/// 1 MiB, 63 stalled calls fit and the 64th and later are refused at once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stalled_grpc_calls_are_refused_once_their_state_fills_the_body_budget() {
    let s = start(ServeConfig {
        max_body_mb: 1,
        max_buffered_mb: 1,
        ..patient(1)
    })
    .await;
    let per_call = ServeConfig::GRPC_CALL_STATE_BYTES + 5 + 10;
    let fit = (1 << 20) / per_call;
    let counted = r#"raceline_grpc_calls_refused_total{budget="buffered"}"#;
    let before = metric(s.http, counted).await.unwrap_or(0.0);
    let mut calls = Vec::new();
    for c in 0..2 {
        let (client, _) = raw_grpc_connection(s.grpc, 65_535).await;
        for _ in 0..40 {
            // a message of 10 bytes declared, none of it sent
            let call = raw_grpc_call(
                &client,
                "/raceline.v1.Raceline/Optimize",
                grpc_prefix(10),
                false,
            );
            calls.push(call.await);
        }
        if c == 0 {
            bounded(
                "the first connection's calls charged",
                until(|| s.state.buffered_bytes() == 40 * per_call),
            )
            .await;
        }
    }
    bounded(
        "the calls that fit charged",
        until(|| s.state.buffered_bytes() == fit * per_call),
    )
    .await;
    // the second connection's answers, each waited for 2 s at once: a refusal comes at once
    let mut answers = tokio::task::JoinSet::new();
    let mut open = Vec::new();
    for (response, send) in calls.drain(40..) {
        answers.spawn(tokio::time::timeout(Duration::from_secs(2), response));
        open.push(send);
    }
    let mut refused = 0;
    while let Some(answered) = answers.join_next().await {
        if let Ok(response) = answered.unwrap() {
            let status = response.unwrap().headers().get("grpc-status").cloned();
            assert_eq!(status.unwrap(), "8");
            refused += 1;
        }
    }
    assert_eq!(refused, 80 - fit, "{} calls held", 80 - refused);
    // counted (other tests may refuse calls meanwhile: the counter is the process's)
    let after = metric(s.http, counted).await.unwrap_or(0.0);
    assert!(after >= before + refused as f64, "{before} → {after}");
    drop((calls, open));
    s.stop().await;
}

/// A gRPC answer is charged its call's state against `--max-answer-mb` until the client has
/// taken it, health and reflection answers too, so a client that grants the server no window
/// (it never takes an answer's data) holds at most the budget: with 1 MiB, 64 health answers
/// wait and the rest are refused. (Uncharged, 64 000 such answers held 475 MB.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_answers_a_client_never_takes_are_charged_their_calls_state() {
    let s = start(ServeConfig {
        max_answer_mb: 1,
        ..patient(1)
    })
    .await;
    let fit = (1 << 20) / ServeConfig::GRPC_CALL_STATE_BYTES;
    let counted = r#"raceline_grpc_calls_refused_total{budget="answers"}"#;
    let before = metric(s.http, counted).await.unwrap_or(0.0);
    let (mut statuses, mut held, mut clients) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..2 {
        let (client, _) = raw_grpc_connection(s.grpc, 0).await;
        for _ in 0..40 {
            // an empty HealthCheckRequest, the whole call
            let (response, send) = raw_grpc_call(
                &client,
                "/grpc.health.v1.Health/Check",
                grpc_prefix(0),
                true,
            )
            .await;
            statuses.push(head_status(response).await);
            held.push(send);
        }
        clients.push(client);
    }
    let waiting = statuses.iter().filter(|s| s.is_none()).count();
    let refused = statuses
        .iter()
        .filter(|s| s.as_deref() == Some("8"))
        .count();
    assert_eq!((waiting, refused), (fit, 80 - fit), "{statuses:?}");
    assert_eq!(
        s.state.answer_bytes_held(),
        fit * ServeConfig::GRPC_CALL_STATE_BYTES
    );
    let after = metric(s.http, counted).await.unwrap_or(0.0);
    assert!(after >= before + refused as f64, "{before} → {after}");
    drop((held, clients));
    s.stop().await;
}

/// The gRPC listener grants each connection, and each call, `ServeConfig::GRPC_WINDOW_BYTES`
/// of flow-control window, so that what 1 024 connections may send before any call reads it
/// is bounded and counted in the memory warning (at hyper's 1 MiB, 1 000 connections pushing
/// calls as fast as their windows allowed held 233 MB beyond the body budget). Read from the
/// server's own SETTINGS and connection WINDOW_UPDATE frames.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_grpc_listener_grants_each_connection_and_call_its_documented_window() {
    let s = start(patient(1)).await;
    let mut tcp = connect(s.grpc).await;
    tcp.write_all(H2_HANDSHAKE).await.unwrap();
    let (mut stream_window, mut connection_window) = (None, None);
    bounded("the server's SETTINGS and WINDOW_UPDATE", async {
        while stream_window.is_none() || connection_window.is_none() {
            let Frame {
                kind,
                flags,
                stream,
                payload,
            } = read_frame(&mut tcp).await.expect("a frame");
            match kind {
                // SETTINGS, not its ACK: SETTINGS_INITIAL_WINDOW_SIZE is 0x4 (HTTP/2's
                // default, 65 535, when absent)
                0x4 if flags & 0x1 == 0 => {
                    let initial = payload
                        .chunks(6)
                        .find(|p| p[..2] == [0, 4])
                        .map_or(65_535, |p| u32::from_be_bytes([p[2], p[3], p[4], p[5]]));
                    stream_window = Some(initial);
                }
                // WINDOW_UPDATE of the connection: its window starts at 65 535
                0x8 if stream == 0 => {
                    let increment =
                        u32::from_be_bytes([payload[0], payload[1], payload[2], payload[3]]);
                    connection_window = Some(65_535 + increment);
                }
                _ => {}
            }
        }
    })
    .await;
    assert_eq!(stream_window, Some(ServeConfig::GRPC_WINDOW_BYTES));
    assert_eq!(connection_window, Some(ServeConfig::GRPC_WINDOW_BYTES));
    s.stop().await;
}

/// An HTTP/2 frame as read off the wire.
struct Frame {
    kind: u8,
    flags: u8,
    stream: u32,
    payload: Vec<u8>,
}

/// The next frame `from` sends, or `None` once it is closed.
async fn read_frame(from: &mut (impl AsyncReadExt + Unpin)) -> Option<Frame> {
    let mut head = [0u8; 9];
    from.read_exact(&mut head).await.ok()?;
    let length = u32::from_be_bytes([0, head[0], head[1], head[2]]) as usize;
    let mut payload = vec![0u8; length];
    from.read_exact(&mut payload).await.ok()?;
    Some(Frame {
        kind: head[3],
        flags: head[4],
        stream: u32::from_be_bytes([head[5], head[6], head[7], head[8]]) & 0x7fff_ffff,
        payload,
    })
}

/// A client that opens calls and resets them at once ("rapid reset", CVE-2023-44487) has its
/// connection closed once `ServeConfig::GRPC_MAX_PENDING_RESETS` such calls wait for the
/// server, and the listener answers the next client. (With a bound of 1 000 the connection
/// takes all 200 resets and stays open.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_grpc_client_resetting_calls_faster_than_they_are_taken_up_loses_its_connection() {
    let s = start(patient(1)).await;
    let (mut client, connection) = raw_grpc_connection(s.grpc, 65_535).await;
    for _ in 0..200 {
        let Ok(ready) = bounded("a stream", client.clone().ready()).await else {
            break;
        };
        client = ready;
        let head = grpc_call_head("/raceline.v1.Raceline/Optimize");
        let Ok((_response, mut send)) = client.send_request(head, false) else {
            break;
        };
        send.send_reset(h2::Reason::CANCEL);
    }
    // the client keeps its end open: only the server can end the connection
    let closed = bounded("the connection's end", connection).await.unwrap();
    drop(client);
    let error = closed.expect_err("the connection took every reset");
    // the server's GOAWAY, or, when the client's next frames meet the closed socket before
    // it reads that GOAWAY, the broken pipe of the close (seen once in stop 37's test runs)
    let closed_by_server = error.reason() == Some(h2::Reason::ENHANCE_YOUR_CALM)
        || error.get_io().is_some_and(|e| {
            matches!(
                e.kind(),
                std::io::ErrorKind::BrokenPipe | std::io::ErrorKind::ConnectionReset
            )
        });
    assert!(closed_by_server, "{error}");
    assert_eq!(grpc_health(s.grpc).await, SERVING);
    s.stop().await;
}

/// ("MadeYouReset", CVE-2025-8671) A client that makes the server reset its calls, each with
/// a frame the protocol forbids (here a WINDOW_UPDATE that overflows the call's window), has its connection
/// closed once `ServeConfig::GRPC_MAX_LOCAL_RESETS` such resets are reached, and the
/// listener answers the next client. Raw frames: no HTTP/2 library sends a forbidden one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_grpc_client_making_the_server_reset_its_calls_loses_its_connection() {
    let s = start(patient(1)).await;
    let tcp = connect(s.grpc).await;
    // a call's HEADERS, HPACK without indexing: :method POST (2+1 static), :scheme http (6),
    // :path, content-type and te as literals
    let mut block = vec![0x83, 0x86];
    let mut literal = |name: &[u8], value: &[u8]| {
        block.push(0x00);
        block.push(name.len() as u8);
        block.extend_from_slice(name);
        block.push(value.len() as u8);
        block.extend_from_slice(value);
    };
    literal(b":path", b"/raceline.v1.Raceline/Optimize");
    literal(b"content-type", b"application/grpc");
    literal(b"te", b"trailers");
    let frame = |kind: u8, flags: u8, stream: u32, payload: &[u8]| {
        let mut f = (payload.len() as u32).to_be_bytes()[1..].to_vec();
        f.extend_from_slice(&[kind, flags]);
        f.extend_from_slice(&stream.to_be_bytes());
        f.extend_from_slice(payload);
        f
    };
    let calls = 2 * ServeConfig::GRPC_MAX_LOCAL_RESETS as u32;
    let mut out = H2_HANDSHAKE.to_vec();
    for call in 0..calls {
        let stream = 2 * call + 1;
        out.extend(frame(0x1, 0x4, stream, &block)); // HEADERS, END_HEADERS
                                                     // a WINDOW_UPDATE that takes the call's send window past 2^31 - 1
        out.extend(frame(0x8, 0x0, stream, &0x7fff_ffffu32.to_be_bytes()));
    }
    let exchange = tokio::spawn(async move {
        let (mut read, mut write) = tcp.into_split();
        let _ = write.write_all(&out).await;
        // the frames the server sends until it closes: (type, error code of a GOAWAY)
        let mut resets = 0;
        let mut goaway = None;
        while let Some(Frame { kind, payload, .. }) = read_frame(&mut read).await {
            match kind {
                0x3 => resets += 1,
                0x7 => {
                    goaway = Some(u32::from_be_bytes([
                        payload[4], payload[5], payload[6], payload[7],
                    ]))
                }
                _ => {}
            }
        }
        (resets, goaway)
    });
    let (resets, goaway) = bounded("the connection's end", exchange).await.unwrap();
    // ENHANCE_YOUR_CALM (with a bound of 100 000 the server resets each call and no GOAWAY
    // comes)
    assert_eq!(goaway, Some(0xb), "{resets} resets");
    assert_eq!(grpc_health(s.grpc).await, SERVING);
    s.stop().await;
}
