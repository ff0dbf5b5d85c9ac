//! Criterion benchmarks of each stage and of the whole pipeline.
//!
//! Tracks come from `RACELINE_TRACKS` (default `../shared/tracks`); without them the
//! built-in demo circuit stands in. Run: `cargo bench --bench pipeline` (one core is enough;
//! criterion reports medians in `target/criterion`).

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use raceline::geometry::TrackGeometry;
use raceline::limits::{dense_check, station_rows, Hints};
use raceline::options::OptionsParams;
use raceline::qp::solve_to;
use raceline::{demo, optimize, reference, velocity, Options, Problem, Track, Vehicle};

// where the shared real-track data lives, as the tests find it
#[path = "../tests/it/data_dirs.rs"]
mod data_dirs;

fn track(name: &str) -> (String, Track) {
    let dir = data_dirs::tracks();
    match std::fs::read_to_string(dir.join(format!("{name}.csv"))) {
        Ok(text) => (
            name.to_string(),
            Track::from_csv(&text).expect("valid track"),
        ),
        Err(_) => {
            eprintln!(
                "{} not found: benchmarking the demo circuit instead",
                dir.join(name).display()
            );
            ("demo".to_string(), demo::demo_track())
        }
    }
}

fn problem(track: Track, options: OptionsParams) -> Problem {
    Problem {
        track,
        vehicle: Vehicle::default(),
        options: Options::new(options).unwrap(),
    }
}

/// The whole pipeline, fit to metrics, all iterations, on Monza with the defaults.
fn pipeline(c: &mut Criterion) {
    let (name, t) = track("Monza");
    let p = problem(t, OptionsParams::default());
    c.bench_function(&format!("pipeline/{name}/defaults"), |b| {
        b.iter(|| optimize(&p).unwrap())
    });
    let p102 = problem(
        p.track.clone(),
        OptionsParams {
            control_points: Some(102),
            ..Default::default()
        },
    );
    c.bench_function(&format!("pipeline/{name}/paper_102_control_points"), |b| {
        b.iter(|| optimize(&p102).unwrap())
    });
    let lap = problem(
        p.track.clone(),
        OptionsParams {
            objective: raceline::options::Objective::LapTime,
            ..Default::default()
        },
    );
    c.bench_function(&format!("pipeline/{name}/lap_time"), |b| {
        b.iter(|| optimize(&lap).unwrap())
    });
    // one start and no refinement: the lap-time loop alone, comparable with the runs
    // before the starts
    let lap_one = problem(
        p.track.clone(),
        OptionsParams {
            objective: raceline::options::Objective::LapTime,
            lap_time_starts: 1,
            lap_time_refine_iterations: 0,
            ..Default::default()
        },
    );
    c.bench_function(&format!("pipeline/{name}/lap_time_one_start"), |b| {
        b.iter(|| optimize(&lap_one).unwrap())
    });
}

/// Re-optimizing one corner of a previous result (Monza's first chicane, stations
/// 800–1300 m) against the full lap from the same start.
fn section(c: &mut Criterion) {
    let (name, t) = track("Monza");
    let full = optimize(&problem(t.clone(), OptionsParams::default())).unwrap();
    let again = problem(
        t.clone(),
        OptionsParams {
            initial_spline: Some(full.spline.clone()),
            ..Default::default()
        },
    );
    c.bench_function(&format!("section/{name}/full_lap_from_previous"), |b| {
        b.iter(|| optimize(&again).unwrap())
    });
    let corner = problem(
        t,
        OptionsParams {
            initial_spline: Some(full.spline.clone()),
            section: Some(raceline::options::Section {
                s_start_m: 800.0,
                s_end_m: 1300.0,
            }),
            ..Default::default()
        },
    );
    c.bench_function(&format!("section/{name}/one_corner_from_previous"), |b| {
        b.iter(|| optimize(&corner).unwrap())
    });
}

/// Each stage on Monza: reference fit with adaptive knots and stations, the edge-matched
/// limit rows, one QP (the pipeline's first: the first iteration's first screened QP, built
/// by the pipeline's code and solved to its accuracy), the dense check, and the velocity
/// profile.
fn stages(c: &mut Criterion) {
    let (name, t) = track("Monza");
    let p = problem(t, OptionsParams::default());
    let m = p.vehicle.clearance_m();
    let clock = raceline::clock::Clock::new(None);
    c.bench_function(&format!("stage/{name}/fit"), |b| {
        b.iter(|| reference::build(&p.track, &p.options, &clock).unwrap())
    });
    let refl = reference::build(&p.track, &p.options, &clock).unwrap();
    let geo = TrackGeometry::new(&p.track, &clock).unwrap();
    let us: Vec<f64> = refl.stations.iter().step_by(2).map(|s| s.u).collect();
    c.bench_function(&format!("stage/{name}/limit_rows"), |b| {
        b.iter(|| station_rows(&refl.spline, &us, &geo, m, |u| u, &clock).unwrap())
    });
    // the pipeline's own first QP, solved to the accuracy the pipeline solves it to
    let (qp, accuracy) = raceline::pipeline::first_qp(&p).unwrap();
    c.bench_function(&format!("stage/{name}/qp_solve_{}_rows", qp.a.len()), |b| {
        b.iter(|| solve_to(&qp, None, accuracy))
    });
    // the same QP by Clarabel alone (the fallback): the banded method's gain, at one load
    c.bench_function(
        &format!("stage/{name}/qp_solve_{}_rows_clarabel", qp.a.len()),
        |b| b.iter(|| raceline::qp::solve::clarabel(&qp, None, accuracy)),
    );
    let sol = optimize(&p).unwrap();
    let spline = raceline::spline::Spline::new(
        raceline::spline::Knots::new(sol.spline.knots.clone()),
        sol.spline.control_points.clone(),
    );
    c.bench_function(&format!("stage/{name}/dense_check_final"), |b| {
        b.iter(|| dense_check(&spline, &geo, m, Hints::Parameter, &clock).unwrap())
    });
    let (s, k, len) = (&sol.path.s_m, &sol.path.kappa_radpm, sol.metrics.length_m);
    c.bench_function(&format!("stage/{name}/qss"), |b| {
        b.iter(|| velocity::closed_profile(s, k, len, &p.vehicle))
    });
    // the speed stage on a cached line stage, as a variant in acceleration limits runs it:
    // metrics only (a sweep's default) and the whole solution (a single optimize)
    use raceline::pipeline::{line_stage, speed_stage, speed_stage_of, Budget, Detail};
    let line = line_stage(&p, None, &Budget::default()).unwrap();
    c.bench_function(&format!("stage/{name}/speed_stage_metrics_only"), |b| {
        b.iter(|| speed_stage_of(&p, &p.vehicle, &line, None, Detail::METRICS).unwrap())
    });
    c.bench_function(&format!("stage/{name}/speed_stage_full"), |b| {
        b.iter(|| speed_stage(&p, &line, None).unwrap())
    });
}

/// Scaling with track length (Norisring 2.3 km, Monza 5.8 km, Spa 7.0 km) and with the
/// control-point count on Monza.
fn scaling(c: &mut Criterion) {
    let mut g = c.benchmark_group("scaling/length");
    for name in ["Norisring", "Monza", "Spa"] {
        let (label, t) = track(name);
        let p = problem(t, OptionsParams::default());
        g.bench_with_input(BenchmarkId::from_parameter(label), &p, |b, p| {
            b.iter(|| optimize(p).unwrap())
        });
    }
    g.finish();
    let mut g = c.benchmark_group("scaling/control_points");
    let (_, t) = track("Monza");
    for n in [100, 150, 200, 300] {
        let p = problem(
            t.clone(),
            OptionsParams {
                control_points: Some(n),
                ..Default::default()
            },
        );
        g.bench_with_input(BenchmarkId::from_parameter(n), &p, |b, p| {
            b.iter(|| optimize(p).unwrap())
        });
    }
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20).measurement_time(std::time::Duration::from_secs(4));
    targets = pipeline, stages, section, scaling
}
criterion_main!(benches);
