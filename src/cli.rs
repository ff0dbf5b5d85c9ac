//! The command-line adapter: parse flags into the core's checked types, call
//! [`raceline::optimize`] or [`raceline::evaluate`], render the result. Like the REST and gRPC
//! adapters it validates nothing itself: raw values are overlaid on the core's defaults
//! ([`VehicleParams::default`], [`OptionsParams::default`]) and checked by [`Vehicle::new`] and
//! [`Options::new`], so the CLI cannot drift from the service.
//!
//! Exit codes: 0 on success, 2 for invalid input (bad flags, bad track or line files), 1 for
//! everything else (unreadable files, infeasible tracks, solver failures).

use std::fmt::{self, Display, Write as _};
use std::io::Write as _;
use std::path::{Path as FsPath, PathBuf};
use std::process::ExitCode;

use std::marker::PhantomData;

use clap::{Arg, ArgAction, Args, Parser, Subcommand};
use raceline::clock::Clock;
use raceline::geometry::TrackGeometry;
use raceline::metrics::Metrics;
use raceline::options::EvaluateParams;
use raceline::render::{self, MapOptions, ProfileOptions};
use raceline::schema::{Field, Kind, Params};
use raceline::server::ServeConfig;
use raceline::solution::{Path, SplineDoc, Timings};
use raceline::{
    Error, Evaluand, Evaluation, Line, Options, OptionsParams, Problem, Solution, Track, Vehicle,
    VehicleParams,
};
use serde::Serialize;
use serde_json::{Map, Value};
use tracing::info;

use raceline::demo::demo_track;

/// Spline-based minimum-curvature racing lines.
#[derive(Debug, Parser)]
#[command(name = "raceline", version, about, long_about = None)]
pub struct Cli {
    /// more log output: -v info, -vv debug, -vvv trace, on stderr; `serve` logs on stdout,
    /// from info: -v debug, -vv trace (a non-empty RUST_LOG overrides).
    #[arg(short, long, action = ArgAction::Count, global = true)]
    pub verbose: u8,
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Optimize a minimum-curvature line on a track and print its metrics next to the
    /// reference (centre) line's.
    Optimize(OptimizeArgs),
    /// Evaluate a given closed line: resample, velocity profile, metrics, and with --track the
    /// track-limit check.
    Evaluate(EvaluateArgs),
    /// Serve REST (HTTP) and gRPC until SIGTERM or Ctrl-C, draining in-flight jobs.
    Serve(ServeArgs),
    /// Optimize one track for many vehicles (a grid of --vary axes) and write a CSV table of
    /// their metrics; a progress bar on a terminal.
    Sweep(SweepArgs),
}

/// `raceline sweep`.
#[derive(Debug, Args)]
pub struct SweepArgs {
    /// Track file, as for `optimize`; the built-in demo circuit when omitted.
    #[arg(value_name = "TRACK.csv|TRACK.json")]
    pub track: Option<PathBuf>,
    /// the track is an open road segment, as for `optimize`.
    #[arg(long)]
    pub open: bool,
    /// a grid axis, repeatable: a vehicle number field and its values, NAME=FROM:TO:STEP (to
    /// inclusive) or NAME=V1,V2,…; the axes run in the vehicle's field order, the last
    /// fastest.
    #[arg(long, value_name = "NAME=FROM:TO:STEP", required = true)]
    pub vary: Vec<String>,
    /// the most variants the grid may have.
    #[arg(long, value_name = "N", default_value_t = raceline::sweep::DEFAULT_MAX_VARIANTS)]
    pub max_variants: usize,
    /// The base vehicle.
    #[command(flatten)]
    pub vehicle: VehicleArgs,
    /// Optimizer options.
    #[command(flatten)]
    pub options: OptionsArgs,
    /// write the table here instead of to standard output.
    #[arg(long, value_name = "FILE.csv")]
    pub out: Option<PathBuf>,
}

/// `raceline serve`: every flag also reads an environment variable; unset ones keep
/// [`ServeConfig::default`].
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// HTTP listen address.
    #[arg(long, value_name = "ADDR", env = ServeConfig::ENV_HTTP,
          default_value = ServeConfig::DEFAULT_HTTP)]
    pub http: String,
    /// gRPC listen address.
    #[arg(long, value_name = "ADDR", env = ServeConfig::ENV_GRPC,
          default_value = ServeConfig::DEFAULT_GRPC)]
    pub grpc: String,
    /// worker threads running jobs [default: the available cores].
    #[arg(long, value_name = "N", env = ServeConfig::ENV_WORKERS)]
    pub workers: Option<usize>,
    /// jobs that may wait for a worker; beyond it a new request gets 503 (a request whose
    /// first job was admitted is not refused later: its next jobs wait ahead of new ones)
    /// [default: 2 × workers].
    #[arg(long, value_name = "N", env = ServeConfig::ENV_QUEUE)]
    pub queue: Option<usize>,
    /// deadline of a request's computation once its first job runs, ms (every job of it, a
    /// lap-time request's starts included, ends by then); below --drain-timeout-s, so that a
    /// request started just before SIGTERM can finish.
    #[arg(long, value_name = "MS", env = ServeConfig::ENV_JOB_TIMEOUT_MS,
          default_value_t = ServeConfig::DEFAULT_JOB_TIMEOUT_MS)]
    pub job_timeout_ms: u64,
    /// result cache budget, MiB; 0 disables it.
    #[arg(long, value_name = "MIB", env = ServeConfig::ENV_CACHE_MB,
          default_value_t = ServeConfig::DEFAULT_CACHE_MB)]
    pub cache_mb: usize,
    /// largest request body, MiB.
    #[arg(long, value_name = "MIB", env = ServeConfig::ENV_MAX_BODY_MB,
          default_value_t = ServeConfig::DEFAULT_MAX_BODY_MB)]
    pub max_body_mb: usize,
    /// the most stations (line length / step) of one job; beyond it a request is a 400
    /// naming options.step_m.
    #[arg(long, value_name = "N", env = ServeConfig::ENV_MAX_STATIONS,
          default_value_t = raceline::pipeline::DEFAULT_MAX_STATIONS)]
    pub max_stations: usize,
    /// the most variants of one sweep; beyond it a sweep is a 400 naming vary or variants.
    #[arg(long, value_name = "N", env = ServeConfig::ENV_MAX_SWEEP_VARIANTS,
          default_value_t = raceline::sweep::DEFAULT_MAX_VARIANTS)]
    pub max_sweep_variants: usize,
    /// deadline of one sweep, s: past it the sweep answers its next variant with a
    /// deadline_exceeded error and ends.
    #[arg(long, value_name = "S", env = ServeConfig::ENV_SWEEP_TIMEOUT_S,
          default_value_t = ServeConfig::DEFAULT_SWEEP_TIMEOUT_S)]
    pub sweep_timeout_s: u64,
    /// sweeps running at once; beyond it a sweep gets 503 and Retry-After.
    #[arg(long, value_name = "N", env = ServeConfig::ENV_MAX_SWEEPS,
          default_value_t = ServeConfig::DEFAULT_MAX_SWEEPS)]
    pub max_sweeps: usize,
    /// answers being sent at once, MiB (gRPC: their messages; REST: the bytes of the parts
    /// they send, shared; sweeps: their answers until taken); beyond it an answer is refused
    /// with 503 / RESOURCE_EXHAUSTED, and a sweep ends with that error after a job timeout's
    /// wait.
    #[arg(long, value_name = "MIB", env = ServeConfig::ENV_MAX_ANSWER_MB,
          default_value_t = ServeConfig::DEFAULT_MAX_ANSWER_MB)]
    pub max_answer_mb: usize,
    /// one JSON object per log line.
    #[arg(long, env = ServeConfig::ENV_LOG_JSON)]
    pub log_json: bool,
    /// REST: seconds for a request head to arrive, from the connection's start or its first
    /// byte; then the connection is closed.
    #[arg(long, value_name = "S", env = ServeConfig::ENV_HEADER_TIMEOUT_S,
          default_value_t = ServeConfig::DEFAULT_HEADER_TIMEOUT_S)]
    pub header_timeout_s: u64,
    /// seconds for a request body to arrive after its head (REST and gRPC); then 408.
    #[arg(long, value_name = "S", env = ServeConfig::ENV_BODY_TIMEOUT_S,
          default_value_t = ServeConfig::DEFAULT_BODY_TIMEOUT_S)]
    pub body_timeout_s: u64,
    /// seconds a kept-alive connection may idle (REST: between requests or with an answer
    /// not read; gRPC: nothing read, pings included) and a gRPC answer may go unread.
    #[arg(long, value_name = "S", env = ServeConfig::ENV_IDLE_TIMEOUT_S,
          default_value_t = ServeConfig::DEFAULT_IDLE_TIMEOUT_S)]
    pub idle_timeout_s: u64,
    /// KiB/s: an answer its client takes more slowly than this on average, while the answer
    /// waits on it, is cut once that waiting exceeds the idle timeout plus what this rate
    /// would have taken (REST: the connection closed; gRPC: the stream reset).
    #[arg(long, value_name = "KIB_S", env = ServeConfig::ENV_MIN_ANSWER_RATE_KIB_S,
          default_value_t = ServeConfig::DEFAULT_MIN_ANSWER_RATE_KIB_S)]
    pub min_answer_rate_kib_s: u64,
    /// open connections per listener; beyond, new ones are closed at once (REST: 503).
    #[arg(long, value_name = "N", env = ServeConfig::ENV_MAX_CONNECTIONS,
          default_value_t = ServeConfig::DEFAULT_MAX_CONNECTIONS)]
    pub max_connections: usize,
    /// request body bytes buffered at once over all requests, MiB; beyond, 503.
    #[arg(long, value_name = "MIB", env = ServeConfig::ENV_MAX_BUFFERED_MB,
          default_value_t = ServeConfig::DEFAULT_MAX_BUFFERED_MB)]
    pub max_buffered_mb: usize,
    /// gRPC: seconds for a new connection to send the HTTP/2 preface; then it is closed.
    #[arg(long, value_name = "S", env = ServeConfig::ENV_GRPC_HANDSHAKE_TIMEOUT_S,
          default_value_t = ServeConfig::DEFAULT_GRPC_HANDSHAKE_TIMEOUT_S)]
    pub grpc_handshake_timeout_s: u64,
    /// gRPC: concurrent streams (calls) per connection.
    #[arg(long, value_name = "N", env = ServeConfig::ENV_GRPC_MAX_STREAMS,
          default_value_t = ServeConfig::DEFAULT_GRPC_MAX_STREAMS)]
    pub grpc_max_streams: u32,
    /// gRPC: seconds between HTTP/2 keep-alive pings.
    #[arg(long, value_name = "S", env = ServeConfig::ENV_GRPC_KEEPALIVE_INTERVAL_S,
          default_value_t = ServeConfig::DEFAULT_GRPC_KEEPALIVE_INTERVAL_S)]
    pub grpc_keepalive_interval_s: u64,
    /// gRPC: seconds for a keep-alive ping's answer; then the connection is closed.
    #[arg(long, value_name = "S", env = ServeConfig::ENV_GRPC_KEEPALIVE_TIMEOUT_S,
          default_value_t = ServeConfig::DEFAULT_GRPC_KEEPALIVE_TIMEOUT_S)]
    pub grpc_keepalive_timeout_s: u64,
    /// seconds after SIGTERM to finish the jobs in flight; then every connection is closed
    /// and the process exits, whatever clients do.
    #[arg(long, value_name = "S", env = ServeConfig::ENV_DRAIN_TIMEOUT_S,
          default_value_t = ServeConfig::DEFAULT_DRAIN_TIMEOUT_S)]
    pub drain_timeout_s: u64,
}

impl ServeArgs {
    /// The service configuration: flags (or their environment variables) over the defaults.
    pub fn config(&self) -> ServeConfig {
        let mut c = ServeConfig::default();
        if let Some(w) = self.workers {
            c.workers = w;
            c.queue = 2 * w;
        }
        if let Some(q) = self.queue {
            c.queue = q;
        }
        c.json_logs = self.log_json;
        ServeConfig {
            http: self.http.clone(),
            grpc: self.grpc.clone(),
            cache_mb: self.cache_mb,
            max_body_mb: self.max_body_mb,
            job_timeout_ms: self.job_timeout_ms,
            header_timeout_s: self.header_timeout_s,
            body_timeout_s: self.body_timeout_s,
            idle_timeout_s: self.idle_timeout_s,
            min_answer_rate_kib_s: self.min_answer_rate_kib_s,
            max_connections: self.max_connections,
            max_buffered_mb: self.max_buffered_mb,
            grpc_handshake_timeout_s: self.grpc_handshake_timeout_s,
            grpc_max_streams: self.grpc_max_streams,
            grpc_keepalive_interval_s: self.grpc_keepalive_interval_s,
            grpc_keepalive_timeout_s: self.grpc_keepalive_timeout_s,
            drain_timeout_s: self.drain_timeout_s,
            max_stations: self.max_stations,
            max_sweep_variants: self.max_sweep_variants,
            sweep_timeout_s: self.sweep_timeout_s,
            max_sweeps: self.max_sweeps,
            max_answer_mb: self.max_answer_mb,
            ..c
        }
    }
}

/// `raceline optimize`.
#[derive(Debug, Args)]
pub struct OptimizeArgs {
    /// Track file: TUM CSV (`# x_m,y_m,w_tr_right_m,w_tr_left_m`, or x,y,total width) or JSON
    /// (`{"points": [...]}`); the built-in demo circuit when omitted.
    #[arg(value_name = "TRACK.csv|TRACK.json")]
    pub track: Option<PathBuf>,
    /// the track is an open road segment (it does not close): clamped spline, end points and
    /// headings held, QSS from --start-speed-mps (a JSON track says `"closed": false`).
    #[arg(long)]
    pub open: bool,
    /// Vehicle limits.
    #[command(flatten)]
    pub vehicle: VehicleArgs,
    /// Optimizer options.
    #[command(flatten)]
    pub options: OptionsArgs,
    /// Output format.
    #[command(flatten)]
    pub output: OutputArgs,
    /// also draw the track map as SVG: edges, reference line, racing line coloured by speed,
    /// control points and a speed scale.
    #[arg(long, value_name = "FILE.svg")]
    pub svg: Option<PathBuf>,
    /// also draw speed and curvature against distance as SVG, reference vs optimized.
    #[arg(long, value_name = "FILE.svg")]
    pub svg_profile: Option<PathBuf>,
}

/// `raceline evaluate`.
#[derive(Debug, Args)]
pub struct EvaluateArgs {
    /// The closed line: CSV with x_m and y_m named in a `#` header, or x, y in the first two
    /// columns; or a spline as JSON (a result document of `optimize --json`, whose `spline`
    /// is taken, or a bare `{degree, periodic, knots, control_points}`), possibly edited.
    #[arg(value_name = "LINE.csv|SPLINE.json")]
    pub line: PathBuf,
    /// A track file to check the line's limits against (as for `optimize`).
    #[arg(long, value_name = "TRACK.csv|TRACK.json")]
    pub track: Option<PathBuf>,
    /// Vehicle limits.
    #[command(flatten)]
    pub vehicle: VehicleArgs,
    /// Resampling step along the line.
    #[command(flatten)]
    pub options: EvaluateOptionArgs,
    /// Output format.
    #[command(flatten)]
    pub output: OutputArgs,
    /// also draw speed and curvature against distance as SVG (with --compare, for both lines).
    #[arg(long, value_name = "FILE.svg")]
    pub svg_profile: Option<PathBuf>,
    /// a second closed line (same CSV forms as LINE), evaluated the same way and drawn
    /// against the first in --svg-profile.
    #[arg(long, value_name = "OTHER.csv", requires = "svg_profile")]
    pub compare: Option<PathBuf>,
}

/// The flags of one request section (`vehicle`, `options`), generated from its schema table
/// ([`Params::FIELDS`]): one `--name` per field (`--limit`, repeatable, for `limits`), with
/// its unit, bound and default in the help, each value parsed as the field's kind says
/// ([`Field::parse_text`]) and the set ones decoded into `P` by the same serde path as a REST
/// body. Every flag unset keeps `P::default()`.
#[derive(Debug, Clone, PartialEq)]
pub struct Flags<P> {
    values: Map<String, Value>,
    section: PhantomData<P>,
}

impl<P> Default for Flags<P> {
    fn default() -> Self {
        Flags {
            values: Map::new(),
            section: PhantomData,
        }
    }
}

/// The CLI's name of a field: kebab-case, `limit` for `limits`.
fn flag_name(field: &Field) -> String {
    raceline::schema::text_name(field).replace('_', "-")
}

fn value_name(kind: &Kind) -> String {
    match kind {
        Kind::Number { unit, .. } if *unit == "fraction" => "FRACTION".into(),
        Kind::Number { unit, .. } => unit.to_uppercase(),
        Kind::Count { .. } => "N".into(),
        Kind::Choice(names) => names.join("|"),
        Kind::Section => "START:END".into(),
        Kind::Limits { .. } => "START:END:LEFT:RIGHT".into(),
        Kind::Spline => "RESULT.json".into(),
    }
}

fn flag(field: &'static Field, default: Option<&Value>) -> Arg {
    let mut notes = String::new();
    if let Some(bound) = field.bound() {
        notes.push_str(&format!(" [{bound}]"));
    }
    match default {
        Some(Value::String(name)) => notes.push_str(&format!(" [default: {name}]")),
        Some(v @ Value::Number(_)) => notes.push_str(&format!(" [default: {v}]")),
        _ => {}
    }
    let arg = Arg::new(field.name)
        .long(flag_name(field))
        .value_name(value_name(&field.kind))
        .help(format!("{}{notes}", field.summary()))
        .long_help(format!("{}{notes}", field.text()))
        .allow_hyphen_values(true)
        .value_parser(move |text: &str| match field.kind {
            // `--objective lap-time` as well as the wire's `lap_time`
            Kind::Choice(_) => field.parse_text(&text.replace('-', "_")),
            _ => field.parse_text(text),
        });
    if matches!(field.kind, Kind::Limits { .. }) {
        arg.action(ArgAction::Append)
    } else {
        arg.action(ArgAction::Set)
    }
}

impl<P: Params> clap::Args for Flags<P> {
    fn augment_args(cmd: clap::Command) -> clap::Command {
        let defaults = P::defaults();
        P::FIELDS
            .iter()
            .fold(cmd, |cmd, f| cmd.arg(flag(f, defaults.get(f.name))))
    }
    fn augment_args_for_update(cmd: clap::Command) -> clap::Command {
        Self::augment_args(cmd)
    }
}

impl<P: Params> clap::FromArgMatches for Flags<P> {
    fn from_arg_matches(matches: &clap::ArgMatches) -> Result<Self, clap::Error> {
        let mut values = Map::new();
        for field in P::FIELDS {
            let Ok(Some(given)) = matches.try_get_many::<Value>(field.name) else {
                continue;
            };
            let given: Vec<Value> = given.cloned().collect();
            let value = match field.kind {
                Kind::Limits { .. } => Value::Array(given),
                _ => given.into_iter().next_back().unwrap_or(Value::Null),
            };
            values.insert(field.name.to_string(), value);
        }
        Ok(Flags {
            values,
            section: PhantomData,
        })
    }
    fn update_from_arg_matches(&mut self, matches: &clap::ArgMatches) -> Result<(), clap::Error> {
        *self = Self::from_arg_matches(matches)?;
        Ok(())
    }
}

impl<P: Params> Flags<P> {
    /// The flags overlaid on `P::default()`, decoded but unchecked; a spline flag's file is
    /// read.
    pub fn params(&self) -> Result<P, Failure> {
        let mut values = self.values.clone();
        for field in P::FIELDS.iter().filter(|f| f.kind == Kind::Spline) {
            if let Some(Value::String(path)) = values.get(field.name) {
                let path = PathBuf::from(path);
                let doc = serde_json::to_value(load_spline(&path)?).map_err(|e| {
                    Failure::in_file(&path, Error::invalid("spline", e.to_string()))
                })?;
                values.insert(field.name.to_string(), doc);
            }
        }
        raceline::schema::decode_section::<P>(Some(Value::Object(values))).map_err(Failure::from)
    }
}

/// Vehicle flags ([`VehicleParams::FIELDS`]).
pub type VehicleArgs = Flags<VehicleParams>;
/// Optimizer flags ([`OptionsParams::FIELDS`]).
pub type OptionsArgs = Flags<OptionsParams>;
/// `evaluate`'s option flags ([`EvaluateParams::FIELDS`]).
pub type EvaluateOptionArgs = Flags<EvaluateParams>;

/// Output flags shared by both subcommands.
#[derive(Debug, Clone, Default, PartialEq, Args)]
pub struct OutputArgs {
    /// print the whole result as pretty JSON on stdout instead of the table.
    #[arg(long)]
    pub json: bool,
    /// also write the line as TUM raceline CSV (`# s_m,x_m,y_m,psi_rad,kappa_radpm,vx_mps,ax_mps2`).
    #[arg(long, value_name = "FILE.csv")]
    pub out: Option<PathBuf>,
}

impl OptimizeArgs {
    /// The checked problem: the track file (or the demo circuit), vehicle and options.
    pub fn problem(&self) -> Result<Problem, Failure> {
        problem_of(
            self.track.as_deref(),
            self.open,
            &self.vehicle,
            &self.options,
        )
    }
}

/// The checked problem of `optimize` and `sweep`: the track file (or the demo circuit), open
/// or not, the vehicle and the options.
fn problem_of(
    track: Option<&std::path::Path>,
    open: bool,
    vehicle: &VehicleArgs,
    options: &OptionsArgs,
) -> Result<Problem, Failure> {
    let vehicle = Vehicle::new(vehicle.params()?).map_err(Failure::from)?;
    let options = Options::new(options.params()?).map_err(Failure::from)?;
    let track = match track {
        Some(path) => load_track(path)?,
        None => {
            info!("no track given: using the built-in demo circuit");
            demo_track()
        }
    };
    let track = if open {
        track.into_closed(false).map_err(Failure::from)?
    } else {
        track
    };
    Ok(Problem {
        track,
        vehicle,
        options,
    })
}

/// What `evaluate` takes, checked.
#[derive(Debug)]
pub struct EvaluateInputs {
    /// The line.
    pub line: Evaluand,
    /// The track, if one was given.
    pub track: Option<Track>,
    /// The vehicle.
    pub vehicle: Vehicle,
    /// The resampling step, m.
    pub step_m: f64,
    /// The line to compare with, if one was given.
    pub compare: Option<Line>,
}

/// Read a spline document: a result document's `spline`, or a bare spline.
pub fn load_spline(path: &FsPath) -> Result<SplineDoc, Failure> {
    let text = read(path)?;
    let value: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| Failure::in_file(path, Error::invalid("spline", format!("not JSON: {e}"))))?;
    let doc = value.get("spline").cloned().unwrap_or(value);
    serde_json::from_value(doc)
        .map_err(|e| Failure::in_file(path, Error::invalid("spline", e.to_string())))
}

fn is_json(path: &FsPath) -> bool {
    path.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("json"))
}

impl EvaluateArgs {
    /// Read and check the line, the optional track, the vehicle and the step (checked by
    /// [`Options::new`] like `optimize`'s, so both accept the same range).
    pub fn inputs(&self) -> Result<EvaluateInputs, Failure> {
        let vehicle = Vehicle::new(self.vehicle.params()?).map_err(Failure::from)?;
        let options = self.options.params()?;
        options.check_bounds().map_err(Failure::from)?;
        let line = if is_json(&self.line) {
            Evaluand::Spline(load_spline(&self.line)?)
        } else {
            Evaluand::Points(load_line(&self.line)?)
        };
        let track = self.track.as_deref().map(load_track).transpose()?;
        let step_m = raceline::pipeline::evaluate_step_m(options.step_m, &line, track.as_ref());
        let compare = self.compare.as_deref().map(load_line).transpose()?;
        Ok(EvaluateInputs {
            line,
            track,
            vehicle,
            step_m,
            compare,
        })
    }
}

/// Why a command failed; [`Failure::exit_code`] maps it to the process exit code.
#[derive(Debug)]
pub enum Failure {
    /// A file could not be read or written.
    Io {
        /// `read` or `write`.
        action: &'static str,
        /// The file.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// The core rejected the input or could not solve it.
    Core {
        /// The file the error is about, if any.
        file: Option<PathBuf>,
        /// The core's error.
        error: Error,
    },
    /// The result could not be rendered (a bug in the core's result, e.g. ragged path columns).
    Output(String),
}

impl From<render::RenderError> for Failure {
    fn from(error: render::RenderError) -> Failure {
        match error {
            render::RenderError::Input(error) => Failure::from(error),
            drawing @ render::RenderError::Drawing { .. } => Failure::Output(drawing.to_string()),
        }
    }
}

impl From<Error> for Failure {
    fn from(error: Error) -> Failure {
        Failure::Core { file: None, error }
    }
}

impl Failure {
    fn in_file(path: &FsPath, error: Error) -> Failure {
        Failure::Core {
            file: Some(path.to_path_buf()),
            error,
        }
    }

    /// 2 for invalid input, 1 for everything else (one exhaustive match over the core's errors).
    pub fn exit_code(&self) -> u8 {
        match self {
            Failure::Io { .. } | Failure::Output(_) => 1,
            Failure::Core { error, .. } => match error {
                Error::InvalidInput { .. } => 2,
                Error::Infeasible { .. }
                | Error::Solver { .. }
                | Error::DeadlineExceeded { .. } => 1,
            },
        }
    }
}

impl Display for Failure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Failure::Io {
                action,
                path,
                source,
            } => {
                write!(f, "cannot {action} {}: {source}", path.display())
            }
            Failure::Core {
                file: Some(path),
                error,
            } => write!(f, "{}: {error}", path.display()),
            Failure::Core { file: None, error } => write!(f, "{error}"),
            Failure::Output(message) => write!(f, "{message}"),
        }
    }
}

/// Run a parsed command line: print the result, or `error: <message>` on stderr.
pub fn run(cli: Cli) -> ExitCode {
    let outcome = match &cli.command {
        Command::Optimize(args) => optimize(args),
        Command::Evaluate(args) => evaluate(args),
        Command::Serve(args) => serve(args, cli.verbose),
        Command::Sweep(args) => sweep(args),
    };
    match outcome {
        Ok(()) => ExitCode::SUCCESS,
        Err(failure) => {
            // Ignore a failing stderr: there is nowhere left to report to.
            let _ = writeln!(std::io::stderr(), "error: {failure}");
            ExitCode::from(failure.exit_code())
        }
    }
}

/// `raceline serve`: a configuration that cannot work is invalid input (exit code 2).
fn serve(args: &ServeArgs, verbose: u8) -> Result<(), Failure> {
    let config = ServeConfig {
        log_verbosity: verbose,
        ..args.config()
    };
    config
        .check()
        .map_err(|e| Failure::from(Error::invalid(e.flag, e.message)))?;
    raceline::server::serve_main(config).map_err(|e| Failure::Output(format!("cannot serve: {e}")))
}

fn optimize(args: &OptimizeArgs) -> Result<(), Failure> {
    let problem = args.problem()?;
    info!(points = problem.track.points().len(), "optimizing");
    let line = line_stage_side_by_side(&problem, &[])?;
    let solution = raceline::pipeline::speed_stage(&problem, &line, None)?;
    let written = write_out(args.output.out.as_deref(), &solution.path)?;
    let pictures = optimize_pictures(args, &problem, &solution)?;
    if args.output.json {
        print(&to_json(&solution)?)
    } else {
        print(&(solution_report(&solution, written.as_deref()) + &pictures))
    }
}

/// `problem`'s line stage ([`raceline::pipeline::line_stage_from`] of `curvature`, the line
/// stages of its curvature problems or fewer), each lap-time start on a thread of its own:
/// the same line, in the time of the slowest start on a machine with a core per start.
fn line_stage_side_by_side(
    problem: &Problem,
    curvature: &[&raceline::pipeline::LineStage],
) -> raceline::Result<raceline::pipeline::LineStage> {
    use raceline::pipeline::{chosen_start, line_stage_from, start_line_stage, start_problems};
    let budget = raceline::pipeline::Budget::default();
    let problems = start_problems(problem);
    let Some((own, further)) = problems.split_first().filter(|(_, f)| !f.is_empty()) else {
        return line_stage_from(problem, curvature, None, &budget);
    };
    std::thread::scope(|scope| {
        let handles: Vec<_> = further
            .iter()
            .enumerate()
            .map(|(k, start)| {
                let curvature = curvature.get(k + 1).copied();
                scope.spawn(move || start_line_stage(start, curvature, None, &budget))
            })
            .collect();
        // the request's own start on this thread
        let first = start_line_stage(own, curvature.first().copied(), None, &budget);
        let further = handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
            })
            .collect();
        chosen_start(problem, first, further, None)
    })
}

/// `raceline sweep`: the grid's variants in order, one line stage per group of variants the
/// line reads alike ([`raceline::sweep::line_groups`]), the line stages and then the speed
/// stages on every core, with a progress bar over each on a terminal.
fn sweep(args: &SweepArgs) -> Result<(), Failure> {
    use raceline::pipeline::{speed_stage_of, Detail, LineStage};
    use raceline::sweep::{axis_text, grid, grid_variants, line_groups};
    let base = problem_of(
        args.track.as_deref(),
        args.open,
        &args.vehicle,
        &args.options,
    )?;
    let axes = args
        .vary
        .iter()
        .map(|t| axis_text(t))
        .collect::<raceline::Result<Vec<_>>>()
        .map_err(Failure::from)?;
    let axes = grid(axes, args.max_variants).map_err(Failure::from)?;
    let variants = grid_variants(base.vehicle.params(), &axes).map_err(Failure::from)?;
    let vehicles = &variants.vehicles;
    info!(variants = vehicles.len(), "sweeping");
    // one line stage per group, its problem its first variant's; under the lap-time
    // objective each continues from the curvature lines (one per start) of its clearance,
    // computed once per clearance. The first variant's line error is the sweep's, as on the
    // service, so its line comes first and alone; a later group's is the error of each of
    // its variants, and the sweep goes on
    let group_of = line_groups(vehicles, &base.options);
    let mut problems: Vec<Problem> = Vec::new();
    for (i, v) in vehicles.iter().enumerate() {
        if group_of[i] == problems.len() {
            problems.push(Problem {
                vehicle: v.clone(),
                ..base.clone()
            });
        }
    }
    let (own, others) = problems
        .split_first()
        .ok_or_else(|| Failure::from(raceline::sweep::no_variants("vary")))?;
    let first_starts = clearance_starts(own);
    let first = first_starts
        .as_ref()
        .map_err(Clone::clone)
        .and_then(|starts| line_stage_side_by_side(own, &starts.iter().collect::<Vec<_>>()))
        .map_err(Failure::from)?;
    let bar = |len: usize, what: &'static str| {
        let bar = indicatif::ProgressBar::new(len as u64);
        if let Ok(style) = indicatif::ProgressStyle::with_template("{msg} {wide_bar} {pos}/{len}") {
            bar.set_style(style);
        }
        bar.set_message(what);
        bar
    };
    // the other clearances' curvature lines, then the other groups' lines
    let lines = bar(others.len(), "line stages");
    let clearance = |p: &Problem| p.vehicle.clearance_m();
    let mut clearances: Vec<f64> = Vec::new();
    for m in others.iter().map(clearance) {
        if m != clearance(own) && !clearances.contains(&m) {
            clearances.push(m);
        }
    }
    let other_starts = on_every_core(&clearances, |&m| {
        let problem = others.iter().find(|p| clearance(p) == m);
        problem.map_or(Ok(Vec::new()), clearance_starts)
    });
    let starts_of = |p: &Problem| {
        let m = clearance(p);
        clearances
            .iter()
            .position(|&c| c == m)
            .map_or(&first_starts, |k| &other_starts[k])
    };
    let later = on_every_core(others, |problem| {
        let line = starts_of(problem)
            .as_ref()
            .map_err(Clone::clone)
            .and_then(|starts| {
                line_stage_side_by_side(problem, &starts.iter().collect::<Vec<_>>())
            });
        lines.inc(1);
        line
    });
    lines.finish_and_clear();
    let groups: Vec<raceline::Result<LineStage>> =
        std::iter::once(Ok(first)).chain(later).collect();
    let speeds = bar(vehicles.len(), "variants");
    let indices: Vec<usize> = (0..vehicles.len()).collect();
    let results = on_every_core(&indices, |&i| {
        let r = groups[group_of[i]]
            .as_ref()
            .map_err(Clone::clone)
            .and_then(|stage| speed_stage_of(&base, &vehicles[i], stage, None, Detail::METRICS));
        speeds.inc(1);
        r.map(|s| s.metrics)
    });
    speeds.finish_and_clear();
    let table = sweep_table(&variants, &results);
    match &args.out {
        Some(path) => std::fs::write(path, table).map_err(|source| Failure::Io {
            action: "write",
            path: path.clone(),
            source,
        }),
        None => print(&table),
    }
}

/// `f` of each of `items`, in their order, computed on a thread per available core, each
/// taking the next item left; a panic in `f` is the caller's (a bug), as on one thread.
fn on_every_core<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let next = AtomicUsize::new(0);
    let mut done: Vec<(usize, R)> = std::thread::scope(|scope| {
        let workers: Vec<_> = (0..threads.min(items.len()))
            .map(|_| {
                let (next, f) = (&next, &f);
                scope.spawn(move || {
                    let mut done = Vec::new();
                    loop {
                        let k = next.fetch_add(1, Ordering::Relaxed);
                        let Some(item) = items.get(k) else { break done };
                        done.push((k, f(item)));
                    }
                })
            })
            .collect();
        workers
            .into_iter()
            .flat_map(|w| w.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .collect()
    });
    done.sort_by_key(|(k, _)| *k);
    done.into_iter().map(|(_, r)| r).collect()
}

/// The curvature lines a lap-time sweep's groups of `problem`'s clearance continue from,
/// one per start ([`raceline::pipeline::curvature_problems`]; none under the curvature
/// objective). A start's curvature error that a lap-time job leaves out
/// ([`raceline::pipeline::start_left_out`]) ends the list there: the line stage runs that
/// start again and leaves it out, as `optimize` does, and the starts after it their own
/// curvature loops.
fn clearance_starts(problem: &Problem) -> raceline::Result<Vec<raceline::pipeline::LineStage>> {
    use raceline::pipeline::{curvature_problems, line_stage, start_left_out, Budget};
    let mut lines = Vec::new();
    for c in curvature_problems(problem).iter() {
        match line_stage(c, None, &Budget::default()) {
            Ok(line) => lines.push(line),
            Err(e) if start_left_out(&e) => break,
            Err(e) => return Err(e),
        }
    }
    Ok(lines)
}

/// The sweep's CSV: `index`, the varied fields, the metrics (by name), `error_code` and
/// `error`: a failed variant's [`raceline::Error::code`] (REST's `error.code`) and its
/// message, quoted (RFC 4180), both empty on a row with metrics.
fn sweep_table(
    variants: &raceline::sweep::Variants,
    results: &[raceline::Result<raceline::metrics::Metrics>],
) -> String {
    use std::fmt::Write as _;
    let names: Vec<String> = match serde_json::to_value(raceline::metrics::Metrics::default()) {
        Ok(serde_json::Value::Object(m)) => m.keys().cloned().collect(),
        _ => Vec::new(),
    };
    let mut out = String::from("index");
    for f in variants
        .varied
        .iter()
        .map(|s| s.to_string())
        .chain(names.clone())
    {
        out.push(',');
        out.push_str(&f);
    }
    out.push_str(",error_code,error\n");
    for (i, (v, r)) in variants.vehicles.iter().zip(results).enumerate() {
        let params = serde_json::to_value(v.params()).unwrap_or_default();
        let _ = write!(out, "{i}");
        for f in &variants.varied {
            let _ = write!(out, ",{}", params[*f]);
        }
        match r {
            Ok(m) => {
                let m = serde_json::to_value(m).unwrap_or_default();
                for n in &names {
                    let _ = write!(out, ",{}", m[n.as_str()]);
                }
                out.push_str(",,\n");
            }
            Err(e) => {
                out.push_str(&",".repeat(names.len()));
                let message = e.to_string().replace('"', "\"\"");
                let _ = writeln!(out, ",{},\"{message}\"", e.code());
            }
        }
    }
    out
}

/// Draw the pictures `optimize` was asked for; returns the report lines naming them.
fn optimize_pictures(
    args: &OptimizeArgs,
    problem: &Problem,
    solution: &Solution,
) -> Result<String, Failure> {
    if args.svg.is_none() && args.svg_profile.is_none() {
        return Ok(String::new());
    }
    let reference = raceline::pipeline::reference_path(problem)?;
    let name = args
        .track
        .as_deref()
        .map_or_else(|| "demo circuit".to_string(), file_stem);
    let mut report = String::new();
    if let Some(file) = &args.svg {
        // the command line has no job deadline
        let geo = TrackGeometry::new(&problem.track, &Clock::new(None))?;
        let width_px = MapOptions::default().width_px;
        let opts = MapOptions {
            width_px,
            height_px: render::fitted_height_px(&geo, width_px),
            title: format!(
                "{name}: minimum-curvature line, lap {:.2} s (centre line {:.2} s)",
                solution.metrics.lap_time_s, solution.reference.metrics.lap_time_s
            ),
        };
        let svg = render::track_map_svg(
            &geo,
            &reference,
            &solution.path,
            Some(&solution.spline.control_points),
            &opts,
        )?;
        report += &write_picture("map written to", file, &svg)?;
    }
    if let Some(file) = &args.svg_profile {
        let opts = ProfileOptions {
            title: format!("{name}: speed and curvature, reference vs optimized"),
            ..ProfileOptions::default()
        };
        let svg = render::profile_svg(
            ("reference (centre line)", &reference),
            Some(("optimized", &solution.path)),
            &opts,
        )?;
        report += &write_picture("profile written to", file, &svg)?;
    }
    Ok(report)
}

/// Write an SVG picture; returns its report line.
fn write_picture(label: &str, file: &FsPath, svg: &str) -> Result<String, Failure> {
    std::fs::write(file, svg).map_err(|source| Failure::Io {
        action: "write",
        path: file.to_path_buf(),
        source,
    })?;
    info!(bytes = svg.len(), path = %file.display(), "picture written");
    Ok(format!("{}{}\n", pad(label, LABEL_WIDTH), file.display()))
}

fn file_stem(path: &FsPath) -> String {
    path.file_stem().map_or_else(
        || path.display().to_string(),
        |s| s.to_string_lossy().into_owned(),
    )
}

fn evaluate(args: &EvaluateArgs) -> Result<(), Failure> {
    let inputs = args.inputs()?;
    let evaluation = raceline::evaluate_any(
        &inputs.line,
        inputs.track.as_ref(),
        &inputs.vehicle,
        inputs.step_m,
    )?;
    let written = write_out(args.output.out.as_deref(), &evaluation.path)?;
    let mut pictures = String::new();
    if let Some(file) = &args.svg_profile {
        let name = file_stem(&args.line);
        let other = match (&inputs.compare, &args.compare) {
            (Some(line), Some(path)) => Some((
                file_stem(path),
                raceline::evaluate(line, inputs.track.as_ref(), &inputs.vehicle, inputs.step_m)?,
            )),
            _ => None,
        };
        let title = match &other {
            Some((other_name, _)) => format!("speed and curvature: {name} vs {other_name}"),
            None => format!("speed and curvature: {name}"),
        };
        let svg = render::profile_svg(
            (&name, &evaluation.path),
            other.as_ref().map(|(n, e)| (n.as_str(), &e.path)),
            &ProfileOptions {
                title,
                ..ProfileOptions::default()
            },
        )?;
        pictures += &write_picture("profile written to", file, &svg)?;
    }
    if args.output.json {
        print(&to_json(&evaluation)?)
    } else {
        print(&(evaluation_report(&evaluation, written.as_deref()) + &pictures))
    }
}

fn read(path: &FsPath) -> Result<String, Failure> {
    std::fs::read_to_string(path).map_err(|source| Failure::Io {
        action: "read",
        path: path.to_path_buf(),
        source,
    })
}

/// Read a closed line file (CSV with x_m, y_m).
fn load_line(path: &FsPath) -> Result<Line, Failure> {
    let text = read(path)?;
    let line = Line::from_csv(&text).map_err(|e| Failure::in_file(path, e))?;
    info!(points = line.points().len(), path = %path.display(), "line read");
    Ok(line)
}

/// Read a track file: JSON if it is named `*.json` or starts with `{`, TUM CSV otherwise.
pub fn load_track(path: &FsPath) -> Result<Track, Failure> {
    let text = read(path)?;
    let named_json = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("json"));
    let track = if named_json || text.trim_start().starts_with('{') {
        Track::from_json(&text)
    } else {
        Track::from_csv(&text)
    };
    let track = track.map_err(|e| Failure::in_file(path, e))?;
    info!(points = track.points().len(), path = %path.display(), "track read");
    Ok(track)
}

/// Write `path` to `out` as TUM CSV if asked; returns the file written.
fn write_out(out: Option<&FsPath>, path: &Path) -> Result<Option<PathBuf>, Failure> {
    let Some(file) = out else {
        return Ok(None);
    };
    let csv = path_csv(path)?;
    std::fs::write(file, csv).map_err(|source| Failure::Io {
        action: "write",
        path: file.to_path_buf(),
        source,
    })?;
    info!(stations = path.s_m.len(), path = %file.display(), "line written");
    Ok(Some(file.to_path_buf()))
}

/// The path in TUM's raceline CSV convention ([`Path::tum_csv`]).
pub fn path_csv(path: &Path) -> Result<String, Failure> {
    path.tum_csv().map_err(Failure::Output)
}

fn to_json(value: &impl Serialize) -> Result<String, Failure> {
    serde_json::to_string_pretty(value)
        .map(|mut text| {
            text.push('\n');
            text
        })
        .map_err(|e| Failure::Output(format!("cannot render the result as JSON: {e}")))
}

/// Write to stdout; a closed pipe (`raceline ... | head`) is not an error.
fn print(text: &str) -> Result<(), Failure> {
    let mut stdout = std::io::stdout().lock();
    match stdout
        .write_all(text.as_bytes())
        .and_then(|()| stdout.flush())
    {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(Failure::Io {
            action: "write",
            path: PathBuf::from("stdout"),
            source: e,
        }),
        _ => Ok(()),
    }
}

/// The rows of the metrics table (the paper's Table I): label, value, decimals.
type Row = (&'static str, fn(&Metrics) -> f64, usize);

const METRIC_ROWS: [Row; 10] = [
    ("lap time (s)", |m| m.lap_time_s, 3),
    ("length (m)", |m| m.length_m, 1),
    ("avg speed (m/s)", |m| m.avg_speed_mps, 2),
    ("max speed (m/s)", |m| m.max_speed_mps, 2),
    ("min speed (m/s)", |m| m.min_speed_mps, 2),
    ("max lateral accel (m/s²)", |m| m.max_lat_accel_mps2, 2),
    ("max accel (m/s²)", |m| m.max_accel_mps2, 2),
    ("max brake (m/s²)", |m| m.max_brake_mps2, 2),
    ("∫κ² ds (rad²/m)", |m| m.kappa_sq_integral, 5),
    ("max |κ| (rad/m)", |m| m.max_abs_kappa_radpm, 5),
];

const LABEL_WIDTH: usize = 26;

/// Pad to `width` characters (not bytes: the labels hold `²`, `κ`, `∫`).
fn pad(text: &str, width: usize) -> String {
    let len = text.chars().count();
    format!("{text}{}", " ".repeat(width.saturating_sub(len)))
}

/// A metrics table with one column per `(heading, metrics)`, and with two columns a third
/// showing the first's change relative to the second, in percent.
pub fn metrics_table(columns: &[(&str, &Metrics)]) -> String {
    let mut out = pad("metric", LABEL_WIDTH);
    for (heading, _) in columns {
        let _ = write!(out, "{heading:>12}");
    }
    if columns.len() == 2 {
        out.push_str("      change");
    }
    out.push('\n');
    for (label, value, decimals) in METRIC_ROWS {
        out.push_str(&pad(label, LABEL_WIDTH));
        for (_, metrics) in columns {
            let _ = write!(out, "{:>12.*}", decimals, value(metrics));
        }
        if let [(_, a), (_, b)] = columns {
            let (a, b) = (value(a), value(b));
            if b != 0.0 && a.is_finite() && b.is_finite() {
                let _ = write!(out, "{:>+11.1}%", 100.0 * (a - b) / b);
            }
        }
        out.push('\n');
    }
    out
}

fn timings_line(t: &Timings) -> String {
    format!(
        "{}fit {:.1}, qp {:.1}, qss {:.1}, total {:.1}\n",
        pad("timings (ms)", LABEL_WIDTH),
        t.fit,
        t.qp,
        t.qss,
        t.total
    )
}

fn written_line(written: Option<&FsPath>, stations: usize) -> String {
    match written {
        Some(file) => {
            format!(
                "{}{} ({stations} stations)\n",
                pad("line written to", LABEL_WIDTH),
                file.display()
            )
        }
        None => String::new(),
    }
}

/// The readable report of `optimize`: the metrics table (optimized vs reference), the solver
/// summary, the track-limit check and the stage timings.
pub fn solution_report(solution: &Solution, written: Option<&FsPath>) -> String {
    let mut out = metrics_table(&[
        ("optimized", &solution.metrics),
        ("reference", &solution.reference.metrics),
    ]);
    let s = &solution.solver;
    out.push('\n');
    let _ = writeln!(
        out,
        "{}{} ({}) after {} iterations ({} QPs), {} variables, {} of {} limit rows",
        pad("solver", LABEL_WIDTH),
        s.status,
        s.objective,
        s.iterations,
        s.qp_count,
        s.variables,
        s.constraints,
        s.candidate_constraints
    );
    if !s.objective_history.is_empty() {
        let history: Vec<String> = s
            .objective_history
            .iter()
            .map(|v| format!("{v:.5}"))
            .collect();
        let _ = writeln!(
            out,
            "{}{}",
            pad("∫κ² ds per iteration", LABEL_WIDTH),
            history.join(" → ")
        );
    }
    if let (Some(first), Some(last)) = (s.lap_time_history_s.first(), s.lap_time_history_s.last()) {
        let _ = writeln!(
            out,
            "{}{first:.3} → {last:.3} s in {} accepted steps",
            pad("lap-time iterations", LABEL_WIDTH),
            s.lap_time_history_s.len() - 1
        );
    }
    // a start or the refinement: its control points, its lap and the lap it is ranked by,
    // and what became of it
    let run = |t: &raceline::solution::LapTimeStart, mark: &str| {
        format!(
            "{} control points {:.3} s ({:.3} s finer){mark}",
            t.control_points, t.lap_time_s, t.fine_lap_time_s
        )
    };
    if !s.lap_time_starts.is_empty() {
        let starts: Vec<String> = s
            .lap_time_starts
            .iter()
            .map(|t| run(t, if t.chosen { " (chosen)" } else { "" }))
            .collect();
        let _ = writeln!(
            out,
            "{}{}",
            pad("lap-time starts", LABEL_WIDTH),
            starts.join(", ")
        );
    }
    if !s.lap_time_starts_left_out.is_empty() {
        let left: Vec<String> = s
            .lap_time_starts_left_out
            .iter()
            .map(|l| format!("{} control points ({})", l.control_points, l.error))
            .collect();
        let _ = writeln!(
            out,
            "{}{}",
            pad("starts left out", LABEL_WIDTH),
            left.join(", ")
        );
    }
    if let Some(t) = &s.lap_time_refine {
        let mark = if t.chosen {
            " (answers)"
        } else {
            " (the start's own line answers)"
        };
        let _ = writeln!(
            out,
            "{}{}",
            pad("lap-time refine", LABEL_WIDTH),
            run(t, mark)
        );
    }
    if let Some(l) = &s.lap_time_refine_left_out {
        let _ = writeln!(
            out,
            "{}{} control points ({}), the start's own line answers",
            pad("refine left out", LABEL_WIDTH),
            l.control_points,
            l.error
        );
    }
    out.push_str(&track_limits_line(
        solution.max_track_limit_violation_m,
        solution.min_edge_distance_m,
    ));
    if let Some(v) = solution.max_custom_limit_violation_m {
        let _ = writeln!(
            out,
            "{}max violation {v:.3} m",
            pad("custom limits", LABEL_WIDTH)
        );
    }
    out.push_str(&timings_line(&solution.timings_ms));
    out.push_str(&written_line(written, solution.path.s_m.len()));
    out
}

/// The report's line of the track-limit check: the largest violation and the smallest
/// distance to an edge.
fn track_limits_line(violation_m: f64, distance_m: f64) -> String {
    format!(
        "{}max violation {violation_m:.3} m, min edge distance {distance_m:.3} m\n",
        pad("track limits", LABEL_WIDTH)
    )
}

/// The readable report of `evaluate`: the metrics table, the track-limit check when a track
/// was given, and the stage timings.
pub fn evaluation_report(evaluation: &Evaluation, written: Option<&FsPath>) -> String {
    let mut out = metrics_table(&[("line", &evaluation.metrics)]);
    out.push('\n');
    if let (Some(violation), Some(distance)) = (
        evaluation.max_track_limit_violation_m,
        evaluation.min_edge_distance_m,
    ) {
        out.push_str(&track_limits_line(violation, distance));
    }
    out.push_str(&timings_line(&evaluation.timings_ms));
    out.push_str(&written_line(written, evaluation.path.s_m.len()));
    out
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;
    use raceline::options::{KnotPlacement, Linearization, Parameterization};
    use raceline::solution::{Reference, SolverReport, SplineDoc};
    use raceline::vehicle::Traction;

    use super::*;

    fn parse(args: &[&str]) -> Cli {
        Cli::try_parse_from(std::iter::once("raceline").chain(args.iter().copied())).unwrap()
    }

    fn optimize_args(args: &[&str]) -> OptimizeArgs {
        match parse(&[&["optimize"], args].concat()).command {
            Command::Optimize(a) => a,
            Command::Evaluate(_) | Command::Serve(_) | Command::Sweep(_) => {
                unreachable!("parsed optimize")
            }
        }
    }

    /// A file in the temp dir, removed when dropped.
    struct TempFile(PathBuf);

    impl TempFile {
        fn new(name: &str, contents: &str) -> TempFile {
            let path =
                std::env::temp_dir().join(format!("raceline-cli-{}-{name}", std::process::id()));
            std::fs::write(&path, contents).unwrap();
            TempFile(path)
        }
        fn arg(&self) -> &str {
            self.0.to_str().unwrap()
        }
    }

    impl Drop for TempFile {
        fn drop(&mut self) {
            let _ = std::fs::remove_file(&self.0);
        }
    }

    const SQUARE: &str = "# x_m,y_m,w_tr_right_m,w_tr_left_m\n\
        0,0,5,5\n50,0,5,5\n100,0,5,5\n100,50,5,5\n100,100,5,5\n50,100,5,5\n0,100,5,5\n0,50,5,5\n";

    #[test]
    fn clap_definition_is_consistent() {
        Cli::command().debug_assert();
    }

    fn serve_args(args: &[&str]) -> ServeArgs {
        match parse(&[&["serve"], args].concat()).command {
            Command::Serve(a) => a,
            Command::Optimize(_) | Command::Evaluate(_) | Command::Sweep(_) => {
                unreachable!("parsed serve")
            }
        }
    }

    #[test]
    fn unset_serve_flags_keep_the_config_defaults_and_set_ones_reach_it() {
        assert_eq!(serve_args(&[]).config(), ServeConfig::default());
        let config = serve_args(&[
            "--header-timeout-s",
            "3",
            "--drain-timeout-s",
            "9",
            "--max-connections",
            "7",
        ])
        .config();
        assert_eq!(
            (
                config.header_timeout_s,
                config.drain_timeout_s,
                config.max_connections
            ),
            (3, 9, 7)
        );
    }

    #[test]
    fn a_serve_config_that_cannot_work_is_invalid_input_with_exit_code_2() {
        let failure = serve(&serve_args(&["--job-timeout-ms", "30000"]), 0).unwrap_err();
        assert_eq!(failure.exit_code(), 2);
        assert!(
            failure
                .to_string()
                .starts_with("invalid --job-timeout-ms: 30000 must be below --drain-timeout-s"),
            "{failure}"
        );
    }

    /// The README, read once by the tests of its tables.
    fn readme() -> String {
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md")).unwrap()
    }

    /// The rows of the README table whose header line is `header`, each as its cells.
    fn readme_table(readme: &str, header: &str) -> Vec<Vec<String>> {
        let start = readme
            .find(header)
            .unwrap_or_else(|| panic!("README.md has no table headed {header:?}"));
        readme[start..]
            .lines()
            .skip(2)
            .take_while(|l| l.starts_with('|'))
            .map(|l| {
                let cells = l.trim().trim_matches('|').split('|');
                cells.map(|c| c.trim().to_string()).collect()
            })
            .collect()
    }

    /// The `code spans` of a table cell, in order.
    fn code_spans(cell: &str) -> Vec<&str> {
        cell.split('`').skip(1).step_by(2).collect()
    }

    /// The README's table of service flags is written by hand: every flag must have its row,
    /// with its env var and clap's default (which is `ServeConfig`'s constant), and every row
    /// must name a flag there is.
    #[test]
    fn the_readme_lists_every_serve_flag_with_its_env_var_and_default() {
        let readme = readme();
        let rows = readme_table(&readme, "| flag | env var | default | meaning |");
        let cli = Cli::command();
        let serve = cli.find_subcommand("serve").unwrap();
        for arg in serve.get_arguments() {
            let Some(long) = arg.get_long() else { continue };
            let env = arg
                .get_env()
                .map(|e| e.to_string_lossy().into_owned())
                .unwrap_or_else(|| panic!("--{long} reads no environment variable"));
            let flag = format!("--{long}");
            let row = rows
                .iter()
                .find(|r| code_spans(&r[0]) == [flag.as_str()])
                .unwrap_or_else(|| panic!("README.md has no row for {flag}"));
            assert_eq!(row[1], format!("`{env}`"), "{row:?}");
            if let ([default], true) = (arg.get_default_values(), arg.get_action().takes_values()) {
                assert_eq!(
                    row[2].trim_matches('`'),
                    default.to_string_lossy(),
                    "{row:?}"
                );
            }
        }
        for row in &rows {
            for flag in code_spans(&row[0])
                .iter()
                .filter_map(|f| f.strip_prefix("--"))
            {
                assert!(
                    serve.get_arguments().any(|a| a.get_long() == Some(flag)),
                    "README.md lists --{flag}, which `raceline serve` does not take"
                );
            }
        }
    }

    /// Every field of `P` is a row of the README's vehicle and options table (`rows`: wire
    /// name to flag and default cell), under the flag the CLI makes of it and with its
    /// default; every row naming a field of `P`'s section names one there is.
    fn readme_holds_the_fields<P: Params>(rows: &std::collections::BTreeMap<String, [String; 2]>) {
        let defaults = P::defaults();
        let section = format!("{}.", P::SECTION);
        for name in rows.keys().filter_map(|n| n.strip_prefix(&section)) {
            assert!(
                P::field(name).is_some(),
                "README.md lists {section}{name}, which is no field"
            );
        }
        for field in P::FIELDS {
            let wire = format!("{section}{}", field.name);
            let Some([flag, default]) = rows.get(&wire) else {
                panic!("README.md's vehicle and options table leaves out {wire}");
            };
            assert_eq!(flag, &format!("--{}", flag_name(field)), "{wire}'s flag");
            match &defaults[field.name] {
                serde_json::Value::Number(n) => {
                    let readme = default.parse::<f64>().ok();
                    assert_eq!(readme, n.as_f64(), "{wire}'s default");
                }
                serde_json::Value::String(s) => assert_eq!(default, s, "{wire}'s default"),
                // a default the track decides (the station step, the control points) or
                // none: the README says it in words
                _ => assert!(
                    default.parse::<f64>().is_err(),
                    "{wire} has no fixed default, yet README.md gives {default}"
                ),
            }
        }
    }

    /// The README's table of vehicle and options fields is written by hand: every field of
    /// the schema must have its row, with the flag the CLI makes of it and its default.
    #[test]
    fn the_readme_lists_every_vehicle_and_option_field_with_its_flag_and_default() {
        let readme = readme();
        let mut rows = std::collections::BTreeMap::new();
        for row in readme_table(&readme, "| flag | JSON | default | meaning |") {
            // a flag's span may carry its value's form (`--section START:END`)
            let flags: Vec<&str> = code_spans(&row[0])
                .into_iter()
                .filter_map(|f| f.split_whitespace().next())
                .collect();
            // `vehicle.lat_left_mps2`, `lat_right_mps2` (the section carries over), or
            // `options.section: {…}` (the form after the name)
            let mut section = "";
            let names: Vec<String> = code_spans(&row[1])
                .into_iter()
                .map(|n| {
                    let n = n.split(':').next().unwrap_or(n);
                    if let Some((s, _)) = n.split_once('.') {
                        section = s;
                        n.to_string()
                    } else {
                        format!("{section}.{n}")
                    }
                })
                .collect();
            assert_eq!(flags.len(), names.len(), "a flag per name: {row:?}");
            // a default per name (`15, 15`), or one for all of the row's names
            let cell = row[2].replace('`', "");
            let defaults: Vec<&str> = cell.split(", ").collect();
            for (k, (flag, name)) in flags.iter().zip(names).enumerate() {
                let default = if defaults.len() == flags.len() {
                    defaults[k]
                } else {
                    &cell
                };
                rows.insert(name, [flag.to_string(), default.to_string()]);
            }
        }
        readme_holds_the_fields::<VehicleParams>(&rows);
        readme_holds_the_fields::<OptionsParams>(&rows);
    }

    #[test]
    fn unset_flags_keep_the_core_defaults_and_no_track_means_the_demo() {
        let problem = optimize_args(&[]).problem().unwrap();
        assert_eq!(problem.vehicle, Vehicle::default());
        assert_eq!(problem.options, Options::default());
        assert_eq!(problem.track, demo_track());
    }

    #[test]
    fn every_flag_reaches_the_problem() {
        let args = optimize_args(&[
            "--accel-mps2",
            "8",
            "--brake-mps2",
            "18",
            "--lat-left-mps2",
            "12",
            "--lat-right-mps2",
            "11",
            "--v-max-mps",
            "80",
            "--vehicle-width-m",
            "1.8",
            "--margin-m",
            "0.25",
            "--traction",
            "diamond",
            "--step-m",
            "2.5",
            "--control-points",
            "120",
            "--knots",
            "uniform",
            "--parameterization",
            "free_xy",
            "--linearization",
            "frozen",
            "--iterations",
            "4",
            "--tolerance",
            "1e-3",
            "--trust-region-m",
            "0.75",
        ]);
        let problem = args.problem().unwrap();
        let v = problem.vehicle.params();
        let expected = VehicleParams {
            accel_mps2: 8.0,
            brake_mps2: 18.0,
            lat_left_mps2: 12.0,
            lat_right_mps2: 11.0,
            v_max_mps: 80.0,
            vehicle_width_m: 1.8,
            margin_m: 0.25,
            traction: Traction::Diamond,
        };
        assert_eq!(v, &expected);
        let o = problem.options.params();
        let expected = OptionsParams {
            step_m: Some(2.5),
            control_points: Some(120),
            control_spacing_m: None,
            knots: KnotPlacement::Uniform,
            parameterization: Parameterization::FreeXy,
            linearization: Linearization::Frozen,
            iterations: 4,
            tolerance: 1e-3,
            trust_region_m: 0.75,
            ..OptionsParams::default()
        };
        assert_eq!(o, &expected);
        let spacing = optimize_args(&["--control-spacing-m", "40"])
            .options
            .params()
            .unwrap();
        assert_eq!(
            (spacing.control_points, spacing.control_spacing_m),
            (None, Some(40.0))
        );
    }

    #[test]
    fn out_of_range_values_are_invalid_input_with_exit_code_2() {
        let failure = optimize_args(&["--accel-mps2", "-3"])
            .problem()
            .unwrap_err();
        assert_eq!(failure.exit_code(), 2);
        assert_eq!(
            failure.to_string(),
            "invalid vehicle.accel_mps2: must be between 0.01 and 1000 m/s², got -3"
        );
        let failure = optimize_args(&["--step-m", "0"]).problem().unwrap_err();
        assert!(failure.to_string().contains("options.step_m") && failure.exit_code() == 2);
    }

    #[test]
    fn unknown_enum_values_and_both_control_flags_are_refused_with_exit_code_2() {
        let parse = |args: &[&str]| Cli::try_parse_from([&["raceline", "optimize"], args].concat());
        let e = parse(&["--traction", "circle"]).unwrap_err();
        assert_eq!(e.exit_code(), 2);
        assert!(
            e.to_string()
                .contains("unknown value \"circle\"; use one of ellipse, diamond"),
            "{e}"
        );
        assert!(parse(&["--knots", "random"]).is_err());
        // the exclusion is the core's (Options::new), as on the wires
        let failure = optimize_args(&["--control-points", "100", "--control-spacing-m", "50"])
            .problem()
            .unwrap_err();
        assert_eq!(failure.exit_code(), 2);
        assert!(failure.to_string().contains("not both"), "{failure}");
        assert_eq!(parse(&["--bogus"]).unwrap_err().exit_code(), 2);
    }

    /// A value of `field` other than its default, as a flag's text and as JSON.
    fn other_text(field: &Field, default: &Value) -> (String, Value) {
        match &field.kind {
            Kind::Number { range, .. } => {
                let r = range.clone().unwrap_or(0.0..=100.0);
                let v = r.start() + 0.37 * (r.end() - r.start());
                (v.to_string(), serde_json::json!(v))
            }
            Kind::Count { range } => {
                let n = (range.start() + range.end()) / 2;
                (n.to_string(), serde_json::json!(n))
            }
            Kind::Choice(names) => {
                let other = names
                    .iter()
                    .find(|n| Some(**n) != default.as_str())
                    .unwrap();
                (other.to_string(), serde_json::json!(other))
            }
            Kind::Section => (
                "10:200".into(),
                serde_json::json!({"s_start_m": 10.0, "s_end_m": 200.0}),
            ),
            Kind::Limits { .. } => (
                "10:200:1:-2".into(),
                serde_json::json!([{"s_start_m": 10.0, "s_end_m": 200.0, "left_m": 1.0, "right_m": -2.0}]),
            ),
            Kind::Spline => unreachable!("tested with a file below"),
        }
    }

    #[test]
    fn every_field_of_the_schema_is_a_flag_that_reaches_its_params() {
        // driven by the tables: a field added to the schema is a flag, and tested, unedited
        fn check<P: Params>(parse: impl Fn(&[&str]) -> P) {
            let defaults = P::defaults();
            for field in P::FIELDS {
                if field.kind == Kind::Spline {
                    continue;
                }
                let (text, value) = other_text(field, &defaults[field.name]);
                let flag = format!("--{}", flag_name(field));
                let params = serde_json::to_value(parse(&[flag.as_str(), text.as_str()])).unwrap();
                assert_eq!(params[field.name], value, "{flag} {text}");
            }
        }
        check::<VehicleParams>(|a| optimize_args(a).vehicle.params().unwrap());
        check::<OptionsParams>(|a| optimize_args(a).options.params().unwrap());
        check::<EvaluateParams>(|a| {
            let Command::Evaluate(e) =
                Cli::try_parse_from([&["raceline", "evaluate", "line.csv"], a].concat())
                    .unwrap()
                    .command
            else {
                panic!("not evaluate")
            };
            e.options.params().unwrap()
        });
        // the spline flag reads its file
        let doc = serde_json::json!({"degree": 3, "periodic": true,
            "knots": [0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0],
            "control_points": [[0,0],[10,0],[20,5],[20,15],[10,20],[0,20],[-10,15],[-10,5]]});
        let file = TempFile::new("spline.json", &doc.to_string());
        let path = file.0.to_str().unwrap();
        let params = optimize_args(&["--initial-spline", path])
            .options
            .params()
            .unwrap();
        assert_eq!(params.initial_spline.unwrap().knots.len(), 9);
    }

    #[test]
    fn reads_csv_and_json_track_files() {
        let csv = TempFile::new("square.csv", SQUARE);
        let from_csv = optimize_args(&[csv.arg()]).problem().unwrap().track;
        assert_eq!(from_csv.points().len(), 8);
        let doc = serde_json::json!({ "points": from_csv.points() }).to_string();
        let json = TempFile::new("square.json", &doc);
        assert_eq!(
            optimize_args(&[json.arg()]).problem().unwrap().track,
            from_csv
        );
        // Sniffed by content, too.
        let json_named_txt = TempFile::new("square-json.txt", &doc);
        assert_eq!(
            optimize_args(&[json_named_txt.arg()])
                .problem()
                .unwrap()
                .track,
            from_csv
        );
    }

    #[test]
    fn file_errors_name_the_file_and_map_to_exit_codes() {
        let missing = optimize_args(&["/nonexistent/track.csv"])
            .problem()
            .unwrap_err();
        assert_eq!(missing.exit_code(), 1);
        assert!(missing
            .to_string()
            .starts_with("cannot read /nonexistent/track.csv: "));
        let bad = TempFile::new("bad.csv", &SQUARE.replace("100,50,5,5", "100,5O,5,5"));
        let failure = optimize_args(&[bad.arg()]).problem().unwrap_err();
        assert_eq!(failure.exit_code(), 2);
        let message = failure.to_string();
        assert!(message.starts_with(bad.arg()), "{message}");
        assert!(
            message.contains("invalid track.csv: line 5: \"5O\" is not a number"),
            "{message}"
        );
    }

    #[test]
    fn evaluate_inputs_read_line_track_and_step() {
        let line = TempFile::new("line.csv", "# x_m,y_m\n0,0\n10,0\n10,10\n5,15\n0,10\n");
        let track = TempFile::new("eval-track.csv", SQUARE);
        let cli = parse(&[
            "evaluate",
            line.arg(),
            "--track",
            track.arg(),
            "--step-m",
            "1.5",
            "--v-max-mps",
            "50",
        ]);
        let Command::Evaluate(args) = cli.command else {
            unreachable!("parsed evaluate")
        };
        let inputs = args.inputs().unwrap();
        assert!(matches!(&inputs.line, Evaluand::Points(l) if l.points().len() == 5));
        assert_eq!(inputs.track.map(|t| t.points().len()), Some(8));
        assert_eq!(inputs.step_m, 1.5);
        assert_eq!(inputs.vehicle.params().v_max_mps, 50.0);
        let Command::Evaluate(args) = parse(&["evaluate", line.arg()]).command else {
            unreachable!()
        };
        let inputs = args.inputs().unwrap();
        assert_eq!(inputs.step_m, raceline::options::DEFAULT_STEP_M);
        assert!(inputs.track.is_none());
        let Command::Evaluate(args) = parse(&["evaluate", line.arg(), "--step-m", "-1"]).command
        else {
            unreachable!()
        };
        assert_eq!(args.inputs().unwrap_err().exit_code(), 2);
    }

    fn svg_root(file: &TempFile) -> String {
        let text = std::fs::read_to_string(&file.0).unwrap();
        let doc = roxmltree::Document::parse(&text).unwrap();
        let texts: Vec<&str> = doc.descendants().filter_map(|n| n.text()).collect();
        assert!(texts.iter().any(|t| t.contains("m/s")), "{texts:?}");
        doc.root_element().tag_name().name().to_string()
    }

    #[test]
    fn optimize_draws_the_map_and_the_profile() {
        let map = TempFile::new("map.svg", "");
        let profile = TempFile::new("profile.svg", "");
        let args = optimize_args(&["--svg", map.arg(), "--svg-profile", profile.arg()]);
        optimize(&args).unwrap();
        assert_eq!(svg_root(&map), "svg");
        assert_eq!(svg_root(&profile), "svg");
        let text = std::fs::read_to_string(&profile.0).unwrap();
        assert!(text.contains("reference (centre line)") && text.contains("optimized"));
    }

    #[test]
    fn evaluate_compare_draws_both_lines_and_needs_a_profile_file() {
        let circle = |r: f64| {
            let mut csv = String::from("# x_m,y_m\n");
            for i in 0..60 {
                let t = std::f64::consts::TAU * f64::from(i) / 60.0;
                csv += &format!("{},{}\n", r * t.cos(), 0.6 * r * t.sin());
            }
            csv
        };
        let ours = TempFile::new("ours.csv", &circle(200.0));
        let theirs = TempFile::new("theirs.csv", &circle(190.0));
        let profile = TempFile::new("compare.svg", "");
        let cli = parse(&[
            "evaluate",
            ours.arg(),
            "--compare",
            theirs.arg(),
            "--svg-profile",
            profile.arg(),
        ]);
        let Command::Evaluate(args) = cli.command else {
            unreachable!("parsed evaluate")
        };
        evaluate(&args).unwrap();
        assert_eq!(svg_root(&profile), "svg");
        let text = std::fs::read_to_string(&profile.0).unwrap();
        let stem = |f: &TempFile| file_stem(&f.0);
        assert!(text.contains(&stem(&ours)) && text.contains(&stem(&theirs)));
        let without = Cli::try_parse_from([
            "raceline",
            "evaluate",
            ours.arg(),
            "--compare",
            theirs.arg(),
        ]);
        assert!(without.is_err(), "--compare without --svg-profile");
    }

    #[test]
    fn every_core_error_has_an_exit_code() {
        let codes: Vec<u8> = [
            Error::invalid("track", "x"),
            Error::Infeasible {
                message: "x".into(),
            },
            Error::Solver {
                message: "x".into(),
            },
            Error::DeadlineExceeded {
                elapsed_ms: 1.0,
                limit_ms: 1.0,
            },
        ]
        .into_iter()
        .map(|e| Failure::from(e).exit_code())
        .collect();
        assert_eq!(codes, [2, 1, 1, 1]);
    }

    fn sample_path() -> Path {
        Path {
            s_m: vec![0.0, 3.0],
            x_m: vec![1.0, 4.0],
            y_m: vec![2.0, 2.0],
            psi_rad: vec![-1.25, -1.25],
            kappa_radpm: vec![0.0, 0.01],
            vx_mps: vec![50.0, 51.0],
            ax_mps2: vec![8.5, -2.0],
            n_m: vec![0.0, 0.5],
        }
    }

    fn sample_metrics(lap_time_s: f64) -> Metrics {
        Metrics {
            lap_time_s,
            length_m: 4000.0,
            avg_speed_mps: 4000.0 / lap_time_s,
            max_speed_mps: 90.0,
            min_speed_mps: 20.0,
            max_lat_accel_mps2: 15.0,
            max_accel_mps2: 10.0,
            max_brake_mps2: 20.0,
            kappa_sq_integral: 0.25,
            max_abs_kappa_radpm: 0.05,
        }
    }

    #[test]
    fn path_csv_uses_tum_columns() {
        let csv = path_csv(&sample_path()).unwrap();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines[0], "# s_m,x_m,y_m,psi_rad,kappa_radpm,vx_mps,ax_mps2");
        assert_eq!(
            lines[2],
            "3.0000000,4.0000000,2.0000000,-1.2500000,0.0100000,51.0000000,-2.0000000"
        );
        assert_eq!(lines.len(), 3);
        // Our own line reader takes the x/y columns back by name.
        let mut ragged = sample_path();
        ragged.vx_mps.pop();
        let failure = path_csv(&ragged).unwrap_err();
        assert!(failure.to_string().contains("2 s_m values but 1 vx_mps"));
    }

    #[test]
    fn reports_show_both_lines_solver_limits_and_timings() {
        let solution = Solution {
            spline: SplineDoc {
                degree: 3,
                periodic: true,
                knots: vec![],
                control_points: vec![],
            },
            path: sample_path(),
            metrics: sample_metrics(80.0),
            reference: Reference {
                metrics: sample_metrics(100.0),
            },
            solver: SolverReport {
                status: raceline::solution::SolverStatus::Converged,
                qp_count: 7,
                qp_fallbacks: 0,
                iterations: 3,
                variables: 70,
                constraints: 55,
                candidate_constraints: 2600,
                objective: raceline::options::Objective::LapTime,
                objective_history: vec![0.5, 0.3, 0.25],
                lap_time_history_s: vec![81.0, 80.5, 80.25],
                qp_solve_ms: vec![1.0],
                reused: Vec::new(),
                lap_time_starts: Vec::new(),
                lap_time_starts_left_out: vec![raceline::solution::LeftOutStart {
                    control_points: 84,
                    error: "infeasible".into(),
                    message: "infeasible: …".into(),
                }],
                lap_time_refine: None,
                lap_time_refine_left_out: Some(raceline::solution::LeftOutStart {
                    control_points: 140,
                    error: "invalid_input".into(),
                    message: "invalid options.step_m: …".into(),
                }),
            },
            timings_ms: Timings {
                fit: 1.0,
                qp: 20.0,
                qss: 2.0,
                total: 23.5,
            },
            max_track_limit_violation_m: 0.0,
            min_edge_distance_m: 1.0,
            max_custom_limit_violation_m: None,
            track_limit_excursions: Vec::new(),
            reference_path: Path::default(),
        };
        let text = solution_report(&solution, Some(FsPath::new("out.csv")));
        assert!(text.contains("optimized   reference"), "{text}");
        let lap = text
            .lines()
            .find(|l| l.starts_with("lap time (s)"))
            .unwrap();
        assert!(lap.ends_with("80.000     100.000      -20.0%"), "{lap}");
        assert!(text.contains(
            "converged (lap_time) after 3 iterations (7 QPs), 70 variables, 55 of 2600 limit rows"
        ));
        assert!(
            text.contains("81.000 → 80.250 s in 2 accepted steps"),
            "{text}"
        );
        assert!(text.contains("0.50000 → 0.30000 → 0.25000"));
        assert!(text.contains("max violation 0.000 m, min edge distance 1.000 m"));
        assert!(text.contains("fit 1.0, qp 20.0, qss 2.0, total 23.5"));
        assert!(text.contains("out.csv (2 stations)"));
        // what gave no line, and why
        assert!(text.contains("starts left out           84 control points (infeasible)\n"));
        assert!(text.contains(
            "refine left out           140 control points (invalid_input), the start's own line \
             answers\n"
        ));
        // Labels with multi-byte characters line up with the others.
        let columns: Vec<usize> = text.lines().take(11).map(|l| l.chars().count()).collect();
        assert!(columns[1..].iter().all(|&c| c == columns[1]), "{text}");
        let json: serde_json::Value = serde_json::from_str(&to_json(&solution).unwrap()).unwrap();
        assert_eq!(json["solver"]["qp_count"], 7);

        let evaluation = Evaluation {
            path: sample_path(),
            metrics: sample_metrics(90.0),
            timings_ms: Timings::default(),
            max_track_limit_violation_m: Some(0.125),
            min_edge_distance_m: Some(0.875),
            track_limit_excursions: Vec::new(),
        };
        let text = evaluation_report(&evaluation, None);
        assert!(
            text.contains("max violation 0.125 m, min edge distance 0.875 m"),
            "{text}"
        );
        assert!(!text.contains("line written"));
        let no_track = Evaluation {
            max_track_limit_violation_m: None,
            min_edge_distance_m: None,
            ..evaluation
        };
        assert!(!evaluation_report(&no_track, None).contains("track limits"));
    }
}
