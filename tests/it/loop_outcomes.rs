//! Each solver outcome (`SolverStatus`) reached end to end through `optimize` by a constructed
//! case, and checked against what it tells the user about the line. The stopping rule itself
//! is driven by constructed dense checks in `iterate.rs`'s unit tests; these pin that the loop
//! reaches every outcome on real input. The real-track cases are measured ones (README).

use raceline::solution::{SolverStatus, LIMIT_TOLERANCE_M};
use raceline::{optimize, Options, OptionsParams, Problem, Solution, Track, Vehicle};

use super::fixtures::{annulus, load, tracks_dir};

fn solve(track: Track, options: OptionsParams) -> (Solution, OptionsParams) {
    let sol = optimize(&Problem {
        track,
        vehicle: Vehicle::default(),
        options: Options::new(options.clone()).unwrap(),
    })
    .unwrap();
    (sol, options)
}

/// The relative change of each accepted step.
fn changes(sol: &Solution) -> Vec<f64> {
    sol.solver
        .objective_history
        .windows(2)
        .map(|w| (w[0] - w[1]) / w[0])
        .collect()
}

/// What `status` promises about `sol`, solved under `options`.
fn assert_means(label: &str, (sol, options): &(Solution, OptionsParams)) {
    let s = &sol.solver;
    let steps = changes(sol);
    let violation = sol.max_track_limit_violation_m;
    let every_iteration_accepted = steps.len() == s.iterations;
    match s.status {
        SolverStatus::Converged => {
            assert!(violation <= LIMIT_TOLERANCE_M, "{label}: {violation}");
            assert!(
                steps.iter().any(|r| r.abs() < options.tolerance),
                "{label}: no step below the tolerance in {steps:?}"
            );
        }
        SolverStatus::NoDescent => {
            assert!(violation <= LIMIT_TOLERANCE_M, "{label}: {violation}");
            assert!(
                !every_iteration_accepted,
                "{label}: every iteration took a step"
            );
        }
        SolverStatus::StalledRepair { excess_m } | SolverStatus::RepairUnfinished { excess_m } => {
            assert!(excess_m > LIMIT_TOLERANCE_M, "{label}: {excess_m}");
            assert_eq!(
                excess_m, violation,
                "{label}: the excursion is the violation"
            );
            if matches!(s.status, SolverStatus::RepairUnfinished { .. }) {
                assert!(s.iterations >= options.iterations, "{label}");
            }
        }
        SolverStatus::MaxIterations => {
            assert!(s.iterations >= options.iterations, "{label}");
            assert!(every_iteration_accepted, "{label}: {steps:?}");
            assert!(
                steps.iter().all(|r| r.abs() >= options.tolerance),
                "{label}: a step below the tolerance in {steps:?}"
            );
        }
    }
}

fn circle() -> Track {
    annulus(60.0, 6.0, 6.0, 4.0, 0.3)
}

#[test]
fn a_circle_converges_onto_its_outer_edge() {
    let case = solve(circle(), OptionsParams::default());
    assert_eq!(case.0.solver.status, SolverStatus::Converged);
    assert_means("circle", &case);
}

#[test]
fn with_no_tolerance_the_circle_ends_with_no_descent() {
    // nothing is small enough to converge on: the loop goes on until no step length lowers
    // ∫κ² ds at all
    let case = solve(
        circle(),
        OptionsParams {
            tolerance: 0.0,
            ..Default::default()
        },
    );
    assert_eq!(case.0.solver.status, SolverStatus::NoDescent);
    assert_means("circle, tolerance 0", &case);
}

#[test]
fn the_iteration_cap_before_the_objective_settles_is_max_iterations() {
    let case = solve(
        circle(),
        OptionsParams {
            tolerance: 0.0,
            iterations: 2,
            ..Default::default()
        },
    );
    assert_eq!(case.0.solver.status, SolverStatus::MaxIterations);
    assert_means("circle, 2 iterations", &case);
}

#[test]
fn repairs_that_stop_shrinking_the_excursion_end_as_a_stalled_repair() {
    let Some(dir) = tracks_dir() else { return };
    // 380 control points on Suzuka settle 1.15 cm outside
    let case = solve(
        load(&dir.join("Suzuka.csv")),
        OptionsParams {
            control_points: Some(380),
            ..Default::default()
        },
    );
    assert!(
        matches!(case.0.solver.status, SolverStatus::StalledRepair { .. }),
        "{:?}",
        case.0.solver.status
    );
    assert_means("Suzuka, 380 control points", &case);
}

#[test]
fn the_cap_during_a_repair_that_still_shrinks_is_repair_unfinished() {
    let Some(dir) = tracks_dir() else { return };
    // Moscow Raceway at 390 control points and a cap of one iteration is still 21 cm outside
    // when its four repair iterations end (with the default cap it ends inside)
    let case = solve(
        load(&dir.join("MoscowRaceway.csv")),
        OptionsParams {
            control_points: Some(390),
            iterations: 1,
            ..Default::default()
        },
    );
    assert!(
        matches!(case.0.solver.status, SolverStatus::RepairUnfinished { .. }),
        "{:?}",
        case.0.solver.status
    );
    assert_means("Moscow Raceway, 390 control points, 1 iteration", &case);
}

#[test]
fn every_outcome_on_the_real_tracks_means_what_it_says() {
    let Some(dir) = tracks_dir() else { return };
    for name in ["Monza", "Austin", "Hockenheim", "Sakhir", "Budapest"] {
        for options in [
            OptionsParams::default(),
            OptionsParams {
                control_points: Some(102),
                ..Default::default()
            },
        ] {
            let case = solve(load(&dir.join(format!("{name}.csv"))), options);
            let label = format!(
                "{name}, {} control points",
                case.0.spline.control_points.len()
            );
            assert_means(&label, &case);
        }
    }
}
