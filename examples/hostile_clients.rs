//! Measure `raceline serve` under hostile clients, over loopback only, bounded in count and
//! time (the numbers of `docs/hostile-clients.md`):
//!
//! 1. **flood**: `--sockets` half-open connections (default 20 000: a partial request head
//!    each, or nothing for gRPC), spread over holder processes of 5 000 so that no process
//!    needs more file descriptors than `ulimit -n`; meanwhile `/healthz` and gRPC health are
//!    probed on fresh connections every 250 ms, and what they answered is printed per second;
//! 2. **drain**: 900 REST partial heads, 1 000 gRPC connections without the HTTP/2 preface,
//!    50 stalled bodies and 40 jobs queued behind one worker; then SIGTERM, and the time until
//!    the process exits, and what the queued jobs were answered.
//!
//! `cargo build --release && cargo run --release --example hostile_clients -- [BINARY]
//! [--old] [--sockets N] [--target rest|grpc]`. `BINARY` defaults to
//! `target/release/raceline`; `--old` passes only the flags a binary from before the
//! connection limits knows (and waits at most 40 s for its drain).

use std::io::{BufRead, BufReader, Write};
use std::net::SocketAddr;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

#[path = "common/probes.rs"]
mod probes;
#[path = "common/served.rs"]
mod served;
use probes::{grpc_health, healthz};
use served::Served as Server;

/// Sockets per holder process: well below the 20 000 descriptors a process may hold here.
const PER_HOLDER: usize = 5_000;
/// The most sockets this tool opens, whatever it is asked.
const MAX_SOCKETS: usize = 30_000;
/// How long a holder keeps its sockets at most.
const HOLD_S: u64 = 120;

const PARTIAL_HEAD: &[u8] = b"GET /healthz HTTP/1.1\r\nhost: raceline\r\n";
const STALLED_BODY: &[u8] =
    b"POST /v1/optimize HTTP/1.1\r\nhost: raceline\r\ncontent-length: 100\r\n\r\n{";

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.first().map(String::as_str) == Some("--hold") {
        return hold(&args[1..]);
    }
    let (mut old, mut sockets, mut target, mut binary) = (false, 20_000, "rest".to_string(), None);
    let mut rest = args.iter();
    while let Some(arg) = rest.next() {
        match arg.as_str() {
            "--old" => old = true,
            "--sockets" => {
                sockets = rest
                    .next()
                    .and_then(|n| n.parse().ok())
                    .expect("--sockets N")
            }
            "--target" => target = rest.next().expect("--target rest|grpc").clone(),
            other => binary = Some(other.to_string()),
        }
    }
    let sockets = sockets.min(MAX_SOCKETS);
    let binary = binary.unwrap_or_else(|| "target/release/raceline".into());
    let runtime = tokio::runtime::Runtime::new().expect("a runtime");
    runtime.block_on(async {
        let server = start(&binary, old);
        println!(
            "# {binary} serving: REST {} gRPC {}",
            server.http, server.grpc
        );
        flood(&server, sockets, &target).await;
        drain(server, old).await;
    });
}

// ---- the server ---------------------------------------------------------------------------

/// `BINARY serve` as this tool runs it: one worker, a long queue.
fn start(binary: &str, old: bool) -> Server {
    let mut args = vec!["--workers", "1", "--queue", "64"];
    if !old {
        args.extend(["--job-timeout-ms", "20000"]);
    }
    Server::start(binary, &args)
}

// ---- holders: child processes keeping sockets open ----------------------------------------

/// `--hold ADDR N MODE`: open N sockets to ADDR, send MODE's bytes, print `connected OK
/// FAILED`, then every 250 ms `closed N` (sockets the server has closed), until stdin closes
/// or HOLD_S passes.
fn hold(args: &[String]) {
    let addr: SocketAddr = args[0].parse().expect("ADDR");
    let n: usize = args[1].parse().expect("N");
    let payload: &'static [u8] = match args[2].as_str() {
        "head" => PARTIAL_HEAD,
        "body" => STALLED_BODY,
        _ => b"",
    };
    let runtime = tokio::runtime::Runtime::new().expect("a runtime");
    runtime.block_on(async move {
        let closed = Arc::new(AtomicUsize::new(0));
        let reporter = {
            let closed = Arc::clone(&closed);
            tokio::spawn(async move {
                loop {
                    println!("closed {}", closed.load(Ordering::Relaxed));
                    let _ = std::io::stdout().flush();
                    tokio::time::sleep(Duration::from_millis(250)).await;
                }
            })
        };
        let gate = Arc::new(tokio::sync::Semaphore::new(256));
        let mut connecting = tokio::task::JoinSet::new();
        for _ in 0..n {
            let (closed, gate) = (Arc::clone(&closed), Arc::clone(&gate));
            connecting.spawn(async move {
                let permit = gate.acquire_owned().await.expect("open");
                let connect =
                    tokio::time::timeout(Duration::from_secs(30), TcpStream::connect(addr));
                let Ok(Ok(mut stream)) = connect.await else {
                    return false;
                };
                drop(permit);
                let _ = stream.write_all(payload).await;
                tokio::spawn(async move {
                    let mut buf = [0u8; 1024];
                    while let Ok(n) = stream.read(&mut buf).await {
                        if n == 0 {
                            break;
                        }
                    }
                    closed.fetch_add(1, Ordering::Relaxed);
                });
                true
            });
        }
        let (mut ok, mut failed) = (0, 0);
        while let Some(connected) = connecting.join_next().await {
            if connected.unwrap_or(false) {
                ok += 1;
            } else {
                failed += 1;
            }
        }
        println!("connected {ok} {failed}");
        let stdin_closed = tokio::task::spawn_blocking(|| {
            let mut line = String::new();
            while std::io::stdin().read_line(&mut line).unwrap_or(0) > 0 {}
        });
        tokio::select! {
            _ = stdin_closed => {}
            () = tokio::time::sleep(Duration::from_secs(HOLD_S)) => {}
        }
        reporter.abort();
    });
}

/// Holder processes and what they report.
struct Holders {
    children: Vec<Child>,
    connected: Arc<Mutex<Vec<(usize, usize)>>>,
    closed: Arc<Mutex<Vec<usize>>>,
}

impl Holders {
    fn spawn(addr: SocketAddr, total: usize, mode: &str) -> Holders {
        let exe = std::env::current_exe().expect("this example's path");
        let count = total.div_ceil(PER_HOLDER);
        let connected = Arc::new(Mutex::new(Vec::new()));
        let closed = Arc::new(Mutex::new(vec![0; count]));
        let children = (0..count)
            .map(|i| {
                let n = PER_HOLDER.min(total - i * PER_HOLDER);
                let mut child = Command::new(&exe)
                    .args(["--hold", &addr.to_string(), &n.to_string(), mode])
                    .stdin(Stdio::piped())
                    .stdout(Stdio::piped())
                    .spawn()
                    .expect("a holder");
                let lines = BufReader::new(child.stdout.take().expect("piped")).lines();
                let (connected, closed) = (Arc::clone(&connected), Arc::clone(&closed));
                std::thread::spawn(move || {
                    for line in lines.map_while(Result::ok) {
                        let words: Vec<&str> = line.split(' ').collect();
                        match words[..] {
                            ["connected", ok, failed] => connected
                                .lock()
                                .unwrap()
                                .push((ok.parse().unwrap(), failed.parse().unwrap())),
                            ["closed", n] => closed.lock().unwrap()[i] = n.parse().unwrap(),
                            _ => {}
                        }
                    }
                });
                child
            })
            .collect();
        Holders {
            children,
            connected,
            closed,
        }
    }

    /// (connected, failed) once every holder has finished connecting.
    fn connected(&self) -> Option<(usize, usize)> {
        let done = self.connected.lock().unwrap();
        (done.len() == self.children.len()).then(|| {
            done.iter()
                .fold((0, 0), |(a, b), (ok, failed)| (a + ok, b + failed))
        })
    }

    fn closed(&self) -> usize {
        self.closed.lock().unwrap().iter().sum()
    }
}

impl Drop for Holders {
    fn drop(&mut self) {
        for child in &mut self.children {
            drop(child.stdin.take());
            let _ = child.wait();
        }
    }
}

/// The file descriptors `pid` holds (Linux), or `?`.
fn open_fds(pid: u32) -> String {
    std::fs::read_dir(format!("/proc/{pid}/fd"))
        .map_or_else(|_| "?".into(), |dir| dir.count().to_string())
}

/// What the probes answered, counted per answer: `200×3 503×1`.
fn tally(answers: &[String]) -> String {
    let mut counts: Vec<(String, usize)> = Vec::new();
    for a in answers {
        match counts.iter_mut().find(|(k, _)| k == a) {
            Some((_, n)) => *n += 1,
            None => counts.push((a.clone(), 1)),
        }
    }
    let words: Vec<String> = counts.iter().map(|(k, n)| format!("{k}×{n}")).collect();
    words.join(" ")
}

// ---- the two phases -----------------------------------------------------------------------

async fn flood(server: &Server, sockets: usize, target: &str) {
    let (addr, mode) = match target {
        "grpc" => (server.grpc, "none"),
        _ => (server.http, "head"),
    };
    println!("\n## flood: {sockets} half-open sockets to the {target} listener ({mode})");
    println!(
        "t_s  connected(ok/failed)  closed_by_server  server_fds  /healthz            gRPC health"
    );
    let start = Instant::now();
    let holders = Holders::spawn(addr, sockets, mode);
    let (mut rest, mut grpc) = (Vec::new(), Vec::new());
    let mut second = 0;
    // When the flooded listener first answered again after every socket had connected, and
    // for how many seconds in a row it has since.
    let (mut healthy_again, mut healthy_seconds): (Option<f64>, u64) = (None, 0);
    while start.elapsed() < Duration::from_secs(45) {
        let (r, g) = tokio::join!(healthz(server.http), grpc_health(server.grpc));
        let connected = holders.connected();
        let flooded_ok = if target == "grpc" {
            g == "SERVING"
        } else {
            r == "200"
        };
        if connected.is_some() && flooded_ok && healthy_again.is_none() {
            healthy_again = Some(start.elapsed().as_secs_f64());
        }
        rest.push(r);
        grpc.push(g);
        if start.elapsed().as_secs() > second {
            second = start.elapsed().as_secs();
            let c = connected.map_or("connecting".into(), |(ok, f)| format!("{ok}/{f}"));
            let all_ok = |answers: &[String], good: &str| answers.iter().all(|a| a == good);
            let flooded_answers = if target == "grpc" { &grpc } else { &rest };
            let good = if target == "grpc" { "SERVING" } else { "200" };
            healthy_seconds = match (healthy_again, all_ok(flooded_answers, good)) {
                (Some(_), true) => healthy_seconds + 1,
                _ => 0,
            };
            println!(
                "{second:3}  {c:20}  {:16}  {:10}  {:18}  {}",
                holders.closed(),
                open_fds(server.child.id()),
                tally(&rest),
                tally(&grpc)
            );
            rest.clear();
            grpc.clear();
            if healthy_seconds >= 3 {
                break;
            }
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
    println!(
        "flood: {}; the {target} listener answered a fresh connection again at {}",
        holders
            .connected()
            .map_or("still connecting".into(), |(ok, f)| format!(
                "{ok} connected, {f} failed"
            )),
        healthy_again.map_or("never (within 45 s)".into(), |t| format!("t = {t:.1} s")),
    );
}

async fn drain(mut server: Server, old: bool) {
    println!("\n## drain: hostile clients holding on, 40 jobs queued, then SIGTERM");
    let heads = Holders::spawn(server.http, 900, "head");
    let prefaces = Holders::spawn(server.grpc, 1_000, "none");
    let bodies = Holders::spawn(server.http, 50, "body");
    let settle = Instant::now();
    while [&heads, &prefaces, &bodies]
        .iter()
        .any(|h| h.connected().is_none())
        && settle.elapsed() < Duration::from_secs(30)
    {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let jobs: Vec<_> = (0..40)
        .map(|i| {
            let addr = server.http;
            tokio::spawn(async move {
                let probe = async {
                    let mut stream = TcpStream::connect(addr).await.ok()?;
                    let step = 2.0 + f64::from(i) * 0.05;
                    let request = format!("GET /v1/optimize?step_m={step}&include=metrics HTTP/1.1\r\nhost: raceline\r\nconnection: close\r\n\r\n");
                    stream.write_all(request.as_bytes()).await.ok()?;
                    let mut head = [0u8; 12];
                    stream.read_exact(&mut head).await.ok()?;
                    Some(String::from_utf8_lossy(&head[9..12]).to_string())
                };
                tokio::time::timeout(Duration::from_secs(60), probe)
                    .await
                    .ok()
                    .flatten()
                    .unwrap_or_else(|| "cut".into())
            })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(100)).await;
    let sigterm = Instant::now();
    let _ = Command::new("kill")
        .args(["-TERM", &server.child.id().to_string()])
        .status();
    let limit = Duration::from_secs(if old { 40 } else { 60 });
    let exited = loop {
        if let Ok(Some(status)) = server.child.try_wait() {
            break Some(status);
        }
        if sigterm.elapsed() > limit {
            break None;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    };
    let elapsed = sigterm.elapsed().as_secs_f64();
    match exited {
        Some(status) => println!("drain: exited {elapsed:.2} s after SIGTERM ({status})"),
        None => println!("drain: still running {elapsed:.0} s after SIGTERM; killed"),
    }
    let _ = server.child.kill();
    // The holders report every 250 ms.
    tokio::time::sleep(Duration::from_millis(600)).await;
    let mut answers = Vec::new();
    for job in jobs {
        answers.push(job.await.unwrap_or_else(|_| "panicked".into()));
    }
    println!(
        "drain: the 40 queued jobs were answered {}",
        tally(&answers)
    );
    println!(
        "drain: closed (by the server or its exit): {} of 900 partial heads, {} of 1000 gRPC without preface, {} of 50 stalled bodies",
        heads.closed(),
        prefaces.closed(),
        bodies.closed()
    );
}
