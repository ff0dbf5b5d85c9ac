//! `loadgen`: a bounded load test of `raceline serve` over loopback.
//!
//! Starts the service in-process on `127.0.0.1:0` (so it never sends a packet off the
//! machine), reads real tracks from `RACELINE_TRACKS` (default `../shared/tracks`, every
//! `*.csv`), and drives REST and gRPC through phases:
//!
//! 1. **cost** — one request at a time: misses (unique options) against hits (a cached key),
//!    to compare their latencies;
//! 2. **misses** — `2 × workers` clients, every request a miss: throughput against the pool's
//!    bound `workers / pipeline time`;
//! 3. **mixed** — half hits, half misses, REST and gRPC alternating;
//! 4. **overload** — many more clients than `workers + queue`: the excess must be shed with
//!    503 / `RESOURCE_EXHAUSTED` (at a request's first job, never after its work ran: the
//!    pipeline runs of the phase are its served requests) and the p99 of what is served stay
//!    bounded.
//!
//! Every phase is bounded in time and in request count. Exits non-zero on any lost request
//! (transport error, no answer), unexpected status (anything but 200, or 503 / resource
//! exhausted in the overload phase) or overload request refused after its work ran. `--quick` runs a short version for CI (well under 60 s).
//!
//! Usage: `cargo run --release --example loadgen -- [--quick] [--seconds S] [--workers N]
//! [--queue N] [--max-requests N]`.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use bytes::Bytes;
use http_body_util::{BodyExt, Full};
use hyper_util::client::legacy::Client;
use hyper_util::rt::TokioExecutor;
use raceline::server::proto::raceline_client::RacelineClient;
use raceline::server::{proto, AppState, ServeConfig};
use tokio::net::TcpListener;

// where the shared real-track data lives, as the tests find it
#[path = "../tests/it/data_dirs.rs"]
mod data_dirs;

/// Settings from the command line.
#[derive(Debug, Clone)]
struct Settings {
    quick: bool,
    seconds: f64,
    workers: usize,
    queue: usize,
    max_requests: usize,
    tracks_dir: PathBuf,
}

fn parse_args() -> Result<Settings, String> {
    let workers = ServeConfig::available_cores();
    let mut s = Settings {
        quick: false,
        seconds: 8.0,
        workers,
        queue: 2 * workers,
        max_requests: 200_000,
        tracks_dir: data_dirs::tracks(),
    };
    let mut args = std::env::args().skip(1);
    let mut seconds = None;
    while let Some(a) = args.next() {
        let mut value = |name: &str| args.next().ok_or_else(|| format!("{name} needs a value"));
        match a.as_str() {
            "--quick" => s.quick = true,
            "--seconds" => seconds = Some(value("--seconds")?.parse::<f64>().map_err(|e| format!("--seconds: {e}"))?),
            "--workers" => s.workers = value("--workers")?.parse().map_err(|e| format!("--workers: {e}"))?,
            "--queue" => s.queue = value("--queue")?.parse().map_err(|e| format!("--queue: {e}"))?,
            "--max-requests" => s.max_requests = value("--max-requests")?.parse().map_err(|e| format!("--max-requests: {e}"))?,
            "--tracks" => s.tracks_dir = PathBuf::from(value("--tracks")?),
            "-h" | "--help" => return Err("usage: loadgen [--quick] [--seconds S] [--workers N] [--queue N] [--max-requests N] [--tracks DIR]".into()),
            other => return Err(format!("unknown argument {other:?}; see --help")),
        }
    }
    s.seconds = seconds
        .unwrap_or(if s.quick { 3.0 } else { 10.0 })
        .clamp(0.5, 120.0);
    Ok(s)
}

/// One track, pre-encoded for both wires so the client spends little CPU per request.
struct Fixture {
    name: String,
    json_points: String,
    proto: proto::Track,
}

fn load_tracks(dir: &PathBuf, limit: usize) -> Result<Vec<Fixture>, String> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| {
            format!(
                "cannot read tracks from {}: {e}; set {}",
                dir.display(),
                data_dirs::TRACKS_VAR
            )
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "csv"))
        .collect();
    paths.sort();
    let mut out = Vec::new();
    for path in paths.into_iter().take(limit) {
        let text =
            std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        let track =
            raceline::Track::from_csv(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        let points = track.points();
        out.push(Fixture {
            name: path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default(),
            json_points: serde_json::to_string(points).map_err(|e| e.to_string())?,
            proto: proto::Track {
                points: points.iter().map(proto::TrackPoint::from).collect(),
                closed: Some(track.is_closed()),
                ..Default::default()
            },
        });
    }
    if out.is_empty() {
        return Err(format!("no *.csv tracks in {}", dir.display()));
    }
    Ok(out)
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Api {
    Rest,
    Grpc,
}

/// What one request asks for: a track, and a variant — 0 is the shared (cached) key, any
/// other value a fresh one (a distinct `tolerance`, which keys differently at the same cost).
#[derive(Debug, Clone, Copy)]
struct Spec {
    api: Api,
    track: usize,
    variant: u64,
}

fn tolerance(variant: u64) -> f64 {
    1e-4 * (1.0 + variant as f64 * 1e-9)
}

#[derive(Debug, PartialEq)]
enum Outcome {
    Ok { pipeline_ms: f64 },
    Shed,
    Unexpected(String),
    Lost(String),
}

struct Target {
    http: SocketAddr,
    rest: Client<hyper_util::client::legacy::connect::HttpConnector, Full<Bytes>>,
    grpc: RacelineClient<tonic::transport::Channel>,
    fixtures: Vec<Fixture>,
}

impl Target {
    async fn send(&self, spec: Spec) -> Outcome {
        match spec.api {
            Api::Rest => self.send_rest(spec).await,
            Api::Grpc => self.send_grpc(spec).await,
        }
    }

    async fn send_rest(&self, spec: Spec) -> Outcome {
        let f = &self.fixtures[spec.track];
        let body = format!(
            r#"{{"track":{{"points":{}}},"options":{{"tolerance":{:e},"include":["metrics","timings_ms"]}}}}"#,
            f.json_points,
            tolerance(spec.variant)
        );
        let request = hyper::Request::post(format!("http://{}/v1/optimize", self.http))
            .header("content-type", "application/json")
            .body(Full::new(Bytes::from(body)));
        let Ok(request) = request else {
            return Outcome::Lost("could not build the request".into());
        };
        let response = match self.rest.request(request).await {
            Ok(r) => r,
            Err(e) => return Outcome::Lost(format!("rest: {e}")),
        };
        let status = response.status();
        let body = match response.into_body().collect().await {
            Ok(b) => b.to_bytes(),
            Err(e) => return Outcome::Lost(format!("rest body: {e}")),
        };
        match status.as_u16() {
            200 => {
                let doc: serde_json::Value = serde_json::from_slice(&body).unwrap_or_default();
                match doc["timings_ms"]["total"].as_f64() {
                    Some(ms) => Outcome::Ok { pipeline_ms: ms },
                    None => Outcome::Unexpected(format!(
                        "200 without timings: {}",
                        String::from_utf8_lossy(&body)
                    )),
                }
            }
            503 if body.windows(12).any(|w| w == b"\"overloaded\"") => Outcome::Shed,
            other => Outcome::Unexpected(format!(
                "rest {other} on {}: {}",
                f.name,
                String::from_utf8_lossy(&body)
            )),
        }
    }

    async fn send_grpc(&self, spec: Spec) -> Outcome {
        let f = &self.fixtures[spec.track];
        let request = proto::OptimizeRequest {
            track: Some(f.proto.clone()),
            vehicle: None,
            options: Some(proto::Options {
                tolerance: Some(tolerance(spec.variant)),
                include: vec!["metrics".into(), "timings_ms".into()],
                ..Default::default()
            }),
        };
        match self.grpc.clone().optimize(request).await {
            Ok(r) => match r.into_inner().timings_ms {
                Some(t) => Outcome::Ok {
                    pipeline_ms: t.total,
                },
                None => Outcome::Unexpected("grpc OK without timings".into()),
            },
            Err(s) if s.code() == tonic::Code::ResourceExhausted => Outcome::Shed,
            Err(s) if s.code() == tonic::Code::Unavailable && s.message().contains("transport") => {
                Outcome::Lost(format!("grpc: {s}"))
            }
            Err(s) => Outcome::Unexpected(format!(
                "grpc {:?} on {}: {}",
                s.code(),
                f.name,
                s.message()
            )),
        }
    }
}

/// Results of one phase.
#[derive(Default)]
struct Tally {
    latencies_ms: Vec<f64>,
    pipeline_ms: Vec<f64>,
    ok: usize,
    shed: usize,
    unexpected: Vec<String>,
    lost: Vec<String>,
    elapsed_s: f64,
}

impl Tally {
    fn requests(&self) -> usize {
        self.ok + self.shed + self.unexpected.len() + self.lost.len()
    }
    fn quantile(&self, q: f64) -> f64 {
        if self.latencies_ms.is_empty() {
            return f64::NAN;
        }
        let mut v = self.latencies_ms.clone();
        v.sort_by(f64::total_cmp);
        v[((v.len() - 1) as f64 * q).round() as usize]
    }
    fn mean(v: &[f64]) -> f64 {
        v.iter().sum::<f64>() / v.len().max(1) as f64
    }
}

/// Run `clients` concurrent loops until `seconds` pass or `budget` requests are sent.
async fn phase(
    target: &Arc<Target>,
    clients: usize,
    seconds: f64,
    budget: usize,
    shed_allowed: bool,
    next: Arc<dyn Fn(usize) -> Spec + Send + Sync>,
) -> Tally {
    let tally = Arc::new(Mutex::new(Tally::default()));
    let sent = Arc::new(AtomicUsize::new(0));
    let start = Instant::now();
    let stop_at = start + Duration::from_secs_f64(seconds);
    let tasks: Vec<_> = (0..clients)
        .map(|_| {
            let (target, tally, sent, next) = (
                Arc::clone(target),
                Arc::clone(&tally),
                Arc::clone(&sent),
                Arc::clone(&next),
            );
            tokio::spawn(async move {
                while Instant::now() < stop_at {
                    let i = sent.fetch_add(1, Ordering::SeqCst);
                    if i >= budget {
                        break;
                    }
                    let t0 = Instant::now();
                    let outcome = target.send(next(i)).await;
                    let ms = t0.elapsed().as_secs_f64() * 1e3;
                    let backoff = {
                        let mut t = tally.lock().unwrap();
                        match outcome {
                            Outcome::Ok { pipeline_ms } => {
                                t.ok += 1;
                                t.latencies_ms.push(ms);
                                t.pipeline_ms.push(pipeline_ms);
                                false
                            }
                            Outcome::Shed if shed_allowed => {
                                t.shed += 1;
                                true
                            }
                            Outcome::Shed => {
                                t.unexpected.push(
                                    "503 / RESOURCE_EXHAUSTED outside the overload phase".into(),
                                );
                                false
                            }
                            Outcome::Unexpected(m) => {
                                t.unexpected.push(m);
                                false
                            }
                            Outcome::Lost(m) => {
                                t.lost.push(m);
                                false
                            }
                        }
                    };
                    if backoff {
                        // A shed client backs off briefly, as Retry-After asks, instead of spinning.
                        tokio::time::sleep(Duration::from_millis(100)).await;
                    }
                }
            })
        })
        .collect();
    for t in tasks {
        if let Err(e) = t.await {
            tally
                .lock()
                .unwrap()
                .lost
                .push(format!("client task failed: {e}"));
        }
    }
    let mut t = std::mem::take(&mut *tally.lock().unwrap());
    t.elapsed_s = start.elapsed().as_secs_f64();
    t
}

fn report(name: &str, t: &Tally) {
    println!(
        "{name:<10} {:>7} req {:>7} ok {:>6} shed {:>4} unexpected {:>4} lost {:>9.1} req/s  p50 {:>8.2} ms  p99 {:>8.2} ms",
        t.requests(),
        t.ok,
        t.shed,
        t.unexpected.len(),
        t.lost.len(),
        t.ok as f64 / t.elapsed_s.max(1e-9),
        t.quantile(0.5),
        t.quantile(0.99),
    );
}

async fn run(settings: Settings) -> Result<bool, String> {
    let fixtures = load_tracks(&settings.tracks_dir, if settings.quick { 6 } else { 50 })?;
    let config = ServeConfig {
        workers: settings.workers,
        queue: settings.queue,
        ..ServeConfig::default()
    };
    let http = TcpListener::bind("127.0.0.1:0")
        .await
        .map_err(|e| e.to_string())?;
    let grpc = TcpListener::bind("127.0.0.1:0")
        .await
        .map_err(|e| e.to_string())?;
    let (http_addr, grpc_addr) = (
        http.local_addr().map_err(|e| e.to_string())?,
        grpc.local_addr().map_err(|e| e.to_string())?,
    );
    let state = AppState::new(&config);
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(raceline::server::serve(
        state.clone(),
        http,
        grpc,
        async move {
            let _ = stopped.await;
        },
    ));
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{grpc_addr}"))
        .map_err(|e| e.to_string())?
        .connect()
        .await
        .map_err(|e| e.to_string())?;
    let target = Arc::new(Target {
        http: http_addr,
        rest: Client::builder(TokioExecutor::new()).build_http(),
        grpc: RacelineClient::new(channel),
        fixtures,
    });
    let n_tracks = target.fixtures.len();
    println!(
        "loadgen: {} tracks from {}, {} workers, queue {}, {:.1} s per phase{}",
        n_tracks,
        settings.tracks_dir.display(),
        settings.workers,
        settings.queue,
        settings.seconds,
        if settings.quick { " (quick)" } else { "" }
    );
    let fresh = Arc::new(AtomicU64::new(1));
    let budget = settings.max_requests;
    let mut all_ok = true;
    let mut phases = Vec::new();

    // Warm-up: every track's shared key into the cache, on both APIs. A track the core
    // itself cannot solve (an error status that is not load shedding) is reported and left
    // out: this harness measures the service, not the solver.
    let mut usable = Vec::new();
    for (i, f) in target.fixtures.iter().enumerate() {
        let rest = target
            .send(Spec {
                api: Api::Rest,
                track: i,
                variant: 0,
            })
            .await;
        let grpc = target
            .send(Spec {
                api: Api::Grpc,
                track: i,
                variant: 0,
            })
            .await;
        match (&rest, &grpc) {
            (Outcome::Ok { .. }, Outcome::Ok { .. }) => usable.push(i),
            (Outcome::Lost(m), _) | (_, Outcome::Lost(m)) => {
                return Err(format!("warm-up lost a request on {}: {m}", f.name))
            }
            _ => println!("  leaving out {}: the core failed on it ({rest:?})", f.name),
        }
    }
    if usable.is_empty() {
        return Err("the core failed on every track".into());
    }
    let usable = Arc::new(usable);
    let pick = {
        let usable = Arc::clone(&usable);
        move |i: usize| usable[i % usable.len()]
    };
    let pick = Arc::new(pick);

    // Cost: one at a time, misses against hits, alternating the API.
    let f = Arc::clone(&fresh);
    let cost_n = if settings.quick { 24 } else { 120 }.min(budget);
    let p = Arc::clone(&pick);
    let misses = phase(
        &target,
        1,
        settings.seconds,
        cost_n,
        false,
        Arc::new(move |i| Spec {
            api: if i % 2 == 0 { Api::Rest } else { Api::Grpc },
            track: p(i),
            variant: f.fetch_add(1, Ordering::SeqCst),
        }),
    )
    .await;
    let p = Arc::clone(&pick);
    let hits = phase(
        &target,
        1,
        settings.seconds,
        cost_n * 4,
        false,
        Arc::new(move |i| Spec {
            api: if i % 2 == 0 { Api::Rest } else { Api::Grpc },
            track: p(i),
            variant: 0,
        }),
    )
    .await;
    phases.push(("miss-1", misses));
    phases.push(("hit-1", hits));

    // Miss throughput with enough clients to keep every worker busy.
    let f = Arc::clone(&fresh);
    let p = Arc::clone(&pick);
    let throughput = phase(
        &target,
        2 * settings.workers,
        settings.seconds,
        budget,
        false,
        Arc::new(move |i| Spec {
            api: if i % 2 == 0 { Api::Rest } else { Api::Grpc },
            track: p(i),
            variant: f.fetch_add(1, Ordering::SeqCst),
        }),
    )
    .await;
    phases.push(("misses", throughput));

    // Mixed: half hits.
    let f = Arc::clone(&fresh);
    let p = Arc::clone(&pick);
    let mixed = phase(
        &target,
        2 * settings.workers,
        settings.seconds,
        budget,
        false,
        Arc::new(move |i| Spec {
            api: if i % 3 == 0 { Api::Grpc } else { Api::Rest },
            track: p(i / 2),
            variant: if i % 2 == 0 {
                0
            } else {
                f.fetch_add(1, Ordering::SeqCst)
            },
        }),
    )
    .await;
    phases.push(("mixed", mixed));

    // Overload: far more clients than the pool admits.
    let f = Arc::clone(&fresh);
    let clients = 4 * (settings.workers + settings.queue) + 8;
    let p = Arc::clone(&pick);
    let runs_before = state.pipeline_runs();
    let overload = phase(
        &target,
        clients,
        settings.seconds,
        budget,
        true,
        Arc::new(move |i| Spec {
            api: if i % 2 == 0 { Api::Rest } else { Api::Grpc },
            track: p(i),
            variant: f.fetch_add(1, Ordering::SeqCst),
        }),
    )
    .await;
    // every served request was a miss, one pipeline run; a run beyond them is a request
    // refused after its work ran (its speed stage after its line), which must not happen
    let overload_runs = state.pipeline_runs() - runs_before;
    phases.push(("overload", overload));

    println!();
    for (name, t) in &phases {
        report(name, t);
        for m in t.unexpected.iter().take(5) {
            println!("    unexpected: {m}");
        }
        for m in t.lost.iter().take(5) {
            println!("    lost: {m}");
        }
        all_ok &= t.unexpected.is_empty() && t.lost.is_empty();
    }

    let get = |name: &str| phases.iter().find(|(n, _)| *n == name).map(|(_, t)| t);
    if let (Some(m1), Some(h1), Some(mt), Some(ov)) =
        (get("miss-1"), get("hit-1"), get("misses"), get("overload"))
    {
        let sequential_s = Tally::mean(&m1.pipeline_ms) / 1e3;
        let pipeline_s = Tally::mean(&mt.pipeline_ms) / 1e3;
        let bound = settings.workers as f64 / pipeline_s.max(1e-9);
        let achieved = mt.ok as f64 / mt.elapsed_s.max(1e-9);
        let cost_ratio = Tally::mean(&m1.latencies_ms) / Tally::mean(&h1.latencies_ms).max(1e-9);
        println!();
        println!(
            "mean pipeline time {:.1} ms alone, {:.1} ms with every worker busy → pool bound {:.1} req/s ({} workers)",
            sequential_s * 1e3,
            pipeline_s * 1e3,
            bound,
            settings.workers
        );
        println!(
            "miss throughput    {:.1} req/s = {:.0}% of the pool bound (target ≥ 80%)",
            achieved,
            100.0 * achieved / bound
        );
        println!(
            "hit vs miss        mean {:.2} ms vs {:.2} ms: hits {:.1}x cheaper (target ≥ 20x)",
            Tally::mean(&h1.latencies_ms),
            Tally::mean(&m1.latencies_ms),
            cost_ratio
        );
        println!(
            "overload           {} served, {} shed, served p99 {:.1} ms (bounded by the queue: ≤ ~{} pipeline times)",
            ov.ok,
            ov.shed,
            ov.quantile(0.99),
            (settings.queue / settings.workers.max(1)) + 1
        );
        let thrown_away = overload_runs.saturating_sub(ov.ok as u64);
        println!(
            "overload work      {overload_runs} pipeline runs for {} served: {thrown_away} thrown away (refused after they ran)",
            ov.ok
        );
        if thrown_away > 0 {
            println!("    unexpected: {thrown_away} requests refused after their work ran");
            all_ok = false;
        }
    }
    println!("pipeline runs on the server: {}", state.pipeline_runs());

    let _ = stop.send(());
    match server.await {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(format!("server failed: {e}")),
        Err(e) => return Err(format!("server task failed: {e}")),
    }
    Ok(all_ok)
}

fn main() -> ExitCode {
    let settings = match parse_args() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("loadgen: {e}");
            return ExitCode::from(2);
        }
    };
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            eprintln!("loadgen: cannot start the runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    match runtime.block_on(run(settings)) {
        Ok(true) => {
            println!("loadgen: ok (no lost request, no unexpected status, no work thrown away)");
            ExitCode::SUCCESS
        }
        Ok(false) => {
            println!("loadgen: FAILED (lost requests or unexpected statuses above)");
            ExitCode::FAILURE
        }
        Err(e) => {
            eprintln!("loadgen: {e}");
            ExitCode::FAILURE
        }
    }
}
