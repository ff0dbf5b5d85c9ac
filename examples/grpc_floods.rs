//! Measure what gRPC calls that never finish make `raceline serve` hold, over loopback only,
//! bounded in count and time (the numbers of `docs/hostile-clients.md`, stop 36). It starts
//! BINARY with its defaults, opens CONNECTIONS raw HTTP/2 connections with CALLS calls each,
//! holds them for 15 s, and prints the server's peak resident memory and what the calls were
//! answered. Three floods:
//!
//! - `push DECLARED BYTES`: each call's message prefix declares DECLARED bytes, and the call
//!   sends BYTES of its body as fast as the server's flow-control windows allow;
//! - `stall`: each call declares a 100-byte message, sends 50 bytes of it, and stalls;
//! - `unread`: each call is a whole health check, on a connection that grants the server no
//!   window, so no answer's data can be sent;
//! - `reset` ("rapid reset", CVE-2023-44487): each of CONNECTIONS connections opens calls and
//!   resets each at once, reconnecting whenever the server closes it, for 10 s (CALLS is
//!   ignored); every second it prints the resets sent, the reconnections, the server's CPU
//!   and what `/healthz` and a gRPC health check on fresh connections answered (within 2 s)
//!   and when.
//!
//! `cargo build --release && cargo run --release --example grpc_floods -- BINARY
//! CONNECTIONS CALLS push|stall|unread [DECLARED BYTES]`; `ulimit -n` must allow
//! CONNECTIONS sockets in both processes.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use bytes::Bytes;
use tokio::net::TcpStream;

#[path = "common/probes.rs"]
mod probes;
#[path = "common/served.rs"]
mod served;
use probes::{grpc_health, healthz};
use served::Served;

/// How long the calls are held.
const HOLD: Duration = Duration::from_secs(15);
/// The most connections and calls this tool opens, whatever it is asked.
const MAX_CONNECTIONS: usize = 1_024;
const MAX_CALLS: usize = 64;

#[derive(Clone, Copy)]
enum Flood {
    Push { declared: u32, bytes: usize },
    Stall,
    Unread,
}

impl Flood {
    fn path(self) -> &'static str {
        match self {
            Flood::Unread => "/grpc.health.v1.Health/Check",
            _ => "/raceline.v1.Raceline/Optimize",
        }
    }

    /// The call's body: a message prefix and what follows of it, and whether it ends there.
    fn body(self) -> (Vec<u8>, bool) {
        let (declared, bytes, end) = match self {
            Flood::Push { declared, bytes } => (declared, bytes, false),
            Flood::Stall => (100, 55, false),
            Flood::Unread => (0, 5, true),
        };
        let mut body = vec![0u8];
        body.extend_from_slice(&declared.to_be_bytes());
        body.resize(bytes.max(5), b'x');
        (body, end)
    }

    /// The window this client grants the server for each call's answer.
    fn window(self) -> u32 {
        match self {
            Flood::Unread => 0,
            _ => 1 << 20,
        }
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "BINARY CONNECTIONS CALLS push|stall|unread|reset [DECLARED BYTES]";
    let number = |i: usize| -> usize { args.get(i).and_then(|a| a.parse().ok()).expect(usage) };
    let (binary, connections, calls) = (args.first().expect(usage).clone(), number(1), number(2));
    let flood = match args.get(3).map(String::as_str) {
        Some("push") => Flood::Push {
            declared: number(4) as u32,
            bytes: number(5),
        },
        Some("stall") => Flood::Stall,
        Some("unread") => Flood::Unread,
        Some("reset") => {
            let server = Served::start(&binary, &[]);
            let runtime = tokio::runtime::Runtime::new().expect("a runtime");
            let connections = connections.min(MAX_CONNECTIONS);
            return runtime.block_on(rapid_reset(&server, connections));
        }
        _ => panic!("{usage}"),
    };
    let (connections, calls) = (connections.min(MAX_CONNECTIONS), calls.min(MAX_CALLS));
    let server = Served::start(&binary, &[]);
    eprintln!(
        "# {binary} serving: REST {} gRPC {}",
        server.http, server.grpc
    );
    let pid = server.child.id();
    let runtime = tokio::runtime::Runtime::new().expect("a runtime");
    let (sent, answers) = runtime.block_on(run(server.grpc, connections, calls, flood, pid));
    let peak = status_kib(pid, "VmHWM");
    drop(server);
    println!(
        "{binary}: {connections} connections × {calls} calls, {}: peak resident {} MiB; \
         {} MB sent; answers {answers:?}",
        args[3..].join(" "),
        peak >> 10,
        sent >> 20
    );
}

/// A `/proc/PID/status` field in KiB.
fn status_kib(pid: u32, field: &str) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| {
            l.strip_prefix(field)?
                .trim_start_matches(':')
                .split_whitespace()
                .next()?
                .parse()
                .ok()
        })
        .unwrap_or(0)
}

type Tally = Arc<Mutex<BTreeMap<String, usize>>>;

fn count(tally: &Tally, what: String) {
    *tally.lock().expect("the tally").entry(what).or_default() += 1;
}

/// Open the connections and their calls, hold them for [`HOLD`], then drop them all: the
/// bytes sent and what each call was answered within the hold.
async fn run(
    grpc: SocketAddr,
    connections: usize,
    calls: usize,
    flood: Flood,
    pid: u32,
) -> (u64, BTreeMap<String, usize>) {
    let sent = Arc::new(AtomicU64::new(0));
    let tally: Tally = Arc::default();
    let mut tasks = tokio::task::JoinSet::new();
    for _ in 0..connections {
        let (sent, tally) = (Arc::clone(&sent), Arc::clone(&tally));
        tasks.spawn(async move {
            let Ok(tcp) = TcpStream::connect(grpc).await else {
                return count(&tally, "connect failed".into());
            };
            let handshake = h2::client::Builder::new()
                .initial_window_size(flood.window())
                .handshake::<_, Bytes>(tcp);
            let Ok((client, connection)) = handshake.await else {
                return count(&tally, "handshake failed".into());
            };
            tokio::spawn(connection);
            let mut streams = tokio::task::JoinSet::new();
            for _ in 0..calls {
                let Ok(mut ready) = client.clone().ready().await else {
                    return count(&tally, "connection closed".into());
                };
                let Ok((response, send)) = ready.send_request(grpc_request(flood), false) else {
                    count(&tally, "refused stream".into());
                    continue;
                };
                streams.spawn(call(
                    response,
                    send,
                    flood,
                    Arc::clone(&sent),
                    Arc::clone(&tally),
                ));
            }
            tokio::time::sleep(HOLD).await;
            streams.abort_all();
        });
    }
    let mut peak = 0;
    for _ in 0..HOLD.as_millis() / 250 {
        tokio::time::sleep(Duration::from_millis(250)).await;
        peak = peak.max(status_kib(pid, "VmRSS"));
    }
    tasks.abort_all();
    while tasks.join_next().await.is_some() {}
    let answers = tally.lock().expect("the tally").clone();
    (sent.load(Ordering::Relaxed), answers)
}

/// One call: send its body as the windows allow, and note its answer's `grpc-status` (in
/// its head: a refusal), `answer` (an answer on its way), or how it ended.
async fn call(
    response: h2::client::ResponseFuture,
    mut send: h2::SendStream<Bytes>,
    flood: Flood,
    sent: Arc<AtomicU64>,
    tally: Tally,
) {
    let (body, end) = flood.body();
    let mut left = Bytes::from(body);
    let push = async {
        while !left.is_empty() {
            send.reserve_capacity(left.len());
            match std::future::poll_fn(|cx| send.poll_capacity(cx)).await {
                Some(Ok(0)) => continue,
                Some(Ok(room)) => {
                    let chunk = left.split_to(room.min(left.len()));
                    let n = chunk.len() as u64;
                    if send.send_data(chunk, end && left.is_empty()).is_err() {
                        return "reset while sending".to_string();
                    }
                    sent.fetch_add(n, Ordering::Relaxed);
                }
                _ => return "reset while sending".to_string(),
            }
        }
        std::future::pending().await
    };
    let answer = async {
        match response.await {
            Ok(head) => match head.headers().get("grpc-status") {
                Some(status) => format!("grpc-status {}", status.to_str().unwrap_or("?")),
                None => "answer".to_string(),
            },
            Err(e) => format!(
                "reset: {}",
                e.reason().map_or("-".into(), |r| r.to_string())
            ),
        }
    };
    let what = tokio::select! {
        what = push => what,
        what = answer => what,
    };
    count(&tally, what);
    // keep the stream open until the hold ends
    std::future::pending::<()>().await;
    drop(send);
}

/// How long the `reset` flood runs.
const RESET_FOR: Duration = Duration::from_secs(10);

/// The `reset` flood: `connections` clients opening and resetting calls as fast as they can,
/// and a line a second of what the server did meanwhile.
async fn rapid_reset(server: &Served, connections: usize) {
    let (resets, reconnects) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    let end = tokio::time::Instant::now() + RESET_FOR;
    let grpc = server.grpc;
    let mut tasks = tokio::task::JoinSet::new();
    for _ in 0..connections {
        let (resets, reconnects) = (Arc::clone(&resets), Arc::clone(&reconnects));
        tasks.spawn(async move {
            while tokio::time::Instant::now() < end {
                let Ok(tcp) = TcpStream::connect(grpc).await else {
                    tokio::time::sleep(Duration::from_millis(10)).await;
                    continue;
                };
                let Ok((mut client, connection)) = h2::client::handshake(tcp).await else {
                    continue;
                };
                tokio::spawn(connection);
                reconnects.fetch_add(1, Ordering::Relaxed);
                while tokio::time::Instant::now() < end {
                    let Ok(ready) = client.clone().ready().await else {
                        break;
                    };
                    client = ready;
                    let Ok((_, mut send)) = client.send_request(grpc_request(Flood::Stall), false)
                    else {
                        break;
                    };
                    send.send_reset(h2::Reason::CANCEL);
                    resets.fetch_add(1, Ordering::Relaxed);
                    tokio::task::yield_now().await;
                }
            }
        });
    }
    let pid = server.child.id();
    let started = std::time::Instant::now();
    let (mut resets_before, mut cpu_before) = (0, cpu_ticks(pid));
    let mut before = started;
    while started.elapsed() < RESET_FOR {
        tokio::time::sleep(Duration::from_secs(1)).await;
        let (healthz, health) = tokio::join!(timed(healthz(server.http)), timed(grpc_health(grpc)));
        let (sent, cpu, now) = (
            resets.load(Ordering::Relaxed),
            cpu_ticks(pid),
            std::time::Instant::now(),
        );
        // a probe may take up to 2 s: rates are over the time since the last line
        let per_s = |n: u64| n as f64 / (now - before).as_secs_f64();
        println!(
            "t={:>4.1} s  resets sent {:>7.0}/s  connections so far {:>6}  server CPU {:>3.0}% \
             of a core  /healthz {}  gRPC health {}",
            started.elapsed().as_secs_f64(),
            per_s(sent - resets_before),
            reconnects.load(Ordering::Relaxed),
            per_s(cpu - cpu_before),
            healthz,
            health
        );
        (resets_before, cpu_before, before) = (sent, cpu, now);
    }
    tasks.abort_all();
}

/// A gRPC request head for `flood`'s path.
fn grpc_request(flood: Flood) -> axum::http::Request<()> {
    axum::http::Request::builder()
        .method("POST")
        .uri(format!("http://raceline{}", flood.path()))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(())
        .expect("a request")
}

/// The process's user and system CPU time, in clock ticks (1/100 s here).
fn cpu_ticks(pid: u32) -> u64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    let fields: Vec<&str> = stat
        .rsplit(')')
        .next()
        .unwrap_or("")
        .split_whitespace()
        .collect();
    let field = |i: usize| {
        fields
            .get(i)
            .and_then(|v| v.parse::<u64>().ok())
            .unwrap_or(0)
    };
    field(11) + field(12)
}

/// What `probe` answered and how long it took.
async fn timed(probe: impl std::future::Future<Output = String>) -> String {
    let start = std::time::Instant::now();
    let answer = probe.await;
    format!("{answer} in {:.1} ms", start.elapsed().as_secs_f64() * 1e3)
}
