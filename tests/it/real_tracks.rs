//! The developer set of real circuits (`../shared/tracks`) and TUM's lines on them
//! (`../shared/peer`): the acceptance bars of issue 2, checked track by track.

use std::path::Path;

use raceline::solution::SolverStatus;
use raceline::{evaluate, optimize, Line, Options, Problem, Solution, Track, Vehicle};

use super::data_dirs::{peer_line, F1TENTH_CENTRE_LINE, F1TENTH_COPIES, F1TENTH_RACELINE};
use super::fixtures::{
    annulus, assert_inside_and_faster, load, peer_circuits, peer_dir, rel, tracks_dir, tracks_in,
};

/// Every circuit (Suzuka's figure-8 included, which also pinned a NaN from a dense-check
/// run of a single coarse sample): inside the limits on the dense check within the 1 cm
/// tolerance, a finished or usable line (no repair left outside: Austin and Budapest ended
/// `stalled_repair` 1.1 and 1.2 cm outside while a stale cut stood where the line left), and
/// faster than its centre line.
#[test]
fn every_circuit_ends_inside_its_limits_and_beats_its_centre_line_with_banded_qps() {
    let Some(dir) = tracks_dir() else { return };
    let all = tracks_in(&dir, ".csv");
    assert!(
        all.len() >= 20,
        "expected the 20 circuits, found {}",
        all.len()
    );
    for (name, track) in all {
        let sol = optimize(&Problem {
            track,
            vehicle: Vehicle::default(),
            options: Options::default(),
        })
        .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_inside_and_faster(&name, &sol, raceline::solution::LIMIT_TOLERANCE_M);
        assert!(
            !matches!(
                sol.solver.status,
                SolverStatus::StalledRepair { .. } | SolverStatus::RepairUnfinished { .. }
            ),
            "{name}: {:?}",
            sol.solver.status
        );
        assert!(
            sol.metrics.kappa_sq_integral < sol.reference.metrics.kappa_sq_integral,
            "{name}"
        );
        // the banded interior-point method solves every QP of a real circuit: Clarabel is
        // only the fallback
        assert_eq!(sol.solver.qp_fallbacks, 0, "{name}: {:?}", sol.solver);
    }
}

/// The circuit `name` of `dir` optimized with the default vehicle and `options`.
fn optimize_circuit(dir: &Path, name: &str, options: raceline::OptionsParams) -> Solution {
    optimize(&Problem {
        track: load(&dir.join(format!("{name}.csv"))),
        vehicle: Vehicle::default(),
        options: Options::new(options).unwrap(),
    })
    .unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// The line of `circuit` with a ±2 m range over its first 3 km holds the range.
fn assert_two_metre_range_held(dir: &Path, circuit: &str) {
    let sol = optimize_circuit(
        dir,
        circuit,
        raceline::OptionsParams {
            limits: vec![raceline::options::LimitOverride {
                s_start_m: 0.0,
                s_end_m: 3000.0,
                left_m: 2.0,
                right_m: -2.0,
            }],
            ..Default::default()
        },
    );
    let custom = sol.max_custom_limit_violation_m.unwrap();
    assert!(
        custom <= raceline::solution::LIMIT_TOLERANCE_M,
        "{circuit}: custom limit left by {custom} m: {:?}",
        sol.solver.status
    );
}

/// A custom limit's cuts are not lost to the edges' cuts beside them: on Mexico City a cut of
/// the range was once taken for a duplicate of an edge's cut 0.2 m away, which held nothing
/// of the range, and the line ended 8.3 cm outside it (`stalled_repair`).
#[test]
fn a_custom_limit_beside_the_edges_cuts_is_held_on_mexico_city() {
    let Some(dir) = tracks_dir() else { return };
    assert_two_metre_range_held(&dir, "MexicoCity");
}

/// A repair that finds the line outside at a place no cut has held yet goes on: on Yas
/// Marina the fourth check once found the range left by 1.8 cm at 1518 m, after the third
/// had found the line 1.1 cm inside its clearance elsewhere, and the stall rule, comparing
/// only the sizes, ended the run there (`stalled_repair`).
#[test]
fn a_fresh_excursion_after_a_repair_is_repaired_on_yas_marina() {
    let Some(dir) = tracks_dir() else { return };
    assert_two_metre_range_held(&dir, "YasMarina");
}

/// An excursion beside a cut that held the line, but away from every cut of the check
/// before, is repaired: under `free_xy` Budapest, Spa and Yas Marina once ended
/// `stalled_repair` 1.8, 1.5 and 2.2 cm outside, the stall rule taking any earlier cut
/// within 10 m for the same place. Now each converges inside.
#[test]
fn an_excursion_beside_an_older_cut_is_repaired_under_free_xy() {
    let Some(dir) = tracks_dir() else { return };
    for circuit in ["Budapest", "Spa", "YasMarina"] {
        let sol = optimize_circuit(
            &dir,
            circuit,
            raceline::OptionsParams {
                parameterization: raceline::options::Parameterization::FreeXy,
                ..Default::default()
            },
        );
        assert!(
            sol.max_track_limit_violation_m <= raceline::solution::LIMIT_TOLERANCE_M,
            "{circuit}: {} m, {:?}",
            sol.max_track_limit_violation_m,
            sol.solver.status
        );
        assert_eq!(sol.solver.status, SolverStatus::Converged, "{circuit}");
    }
}

/// `circuit` optimized with `options` and one custom range over `s_start_m..s_end_m`,
/// `left_m` to `right_m` from the centre line.
fn with_range(
    dir: &Path,
    circuit: &str,
    range: (f64, f64, f64, f64),
    options: raceline::OptionsParams,
) -> raceline::Result<Solution> {
    optimize(&range_problem(dir, circuit, range, options))
}

/// A 0.3 m range that Hockenheim's spline of 152 control points can keep only with steps of
/// 10⁵ m and more (its fit is 0.34 m off the centre line): the interior point stalled on the QP,
/// and the answer was a solver failure (an internal error, "not worth retrying"). Solved
/// again with every step within ten track widths, the rows are infeasible: the answer says
/// so, and what to change.
#[test]
fn a_range_the_rows_hold_only_far_off_is_infeasible_not_a_solver_failure() {
    let Some(dir) = tracks_dir() else { return };
    let range = (2781.0, 3158.0, 2.2, 1.9);
    match with_range(&dir, "Hockenheim", range, Default::default()) {
        Err(raceline::Error::Infeasible { message }) => assert!(
            message.contains("InsufficientProgress, and PrimalInfeasible with every step within")
                && message.contains("use more control points"),
            "{message}"
        ),
        other => panic!("expected infeasible, got {other:?}"),
    }
}

/// A track a little narrower than the car says by how much: Sakhir is 11.796 m wide near
/// s = 2592 m, and a 2 m car with 4.9 m margins needs 11.8 m. The message once printed both
/// to the centimetre, "11.80 m wide … needs 11.80 m".
#[test]
fn a_track_a_millimetre_narrower_than_the_car_says_so_to_the_millimetre() {
    let Some(dir) = tracks_dir() else { return };
    let options = raceline::OptionsParams::default();
    let vehicle = Vehicle::new(raceline::VehicleParams {
        margin_m: 4.9,
        ..Default::default()
    })
    .unwrap();
    let problem = Problem {
        track: load(&dir.join("Sakhir.csv")),
        vehicle,
        options: Options::new(options).unwrap(),
    };
    match optimize(&problem) {
        Err(raceline::Error::Infeasible { message }) => assert!(
            message.starts_with("the track is 11.796 m wide near s = 2592 m")
                && message.contains("the vehicle needs 11.8 m"),
            "{message}"
        ),
        other => panic!("expected infeasible, got {other:?}"),
    }
}

/// Edges that cross are said to cross, not printed as a negative width: on a circle of
/// radius 50 m whose inner width is 120 m the inner edge folds across the centre line, and
/// the message had read "the track is -1.243 m wide near s = 0 m".
#[test]
fn a_track_whose_edges_cross_says_they_cross_not_a_negative_width() {
    // 100 points
    let problem = Problem {
        track: annulus(50.0, 5.0, 120.0, std::f64::consts::PI, 0.0),
        vehicle: Vehicle::default(),
        options: Options::new(raceline::OptionsParams::default()).unwrap(),
    };
    match optimize(&problem) {
        Err(raceline::Error::Infeasible { message }) => assert!(
            message.starts_with(
                "the track's edges cross near s = 0 m of the centre line (they overlap by \
                 1.243 m"
            ) && message.ends_with("the vehicle needs 2 m (vehicle_width_m + 2 margin_m)"),
            "{message}"
        ),
        other => panic!("expected infeasible, got {:?}", other.map(|s| s.metrics)),
    }
}

/// A further lap-time start whose QP the interior point stalls on is left out, not the
/// job's failure: on Yas Marina with a 0.4 m range, the start at 222 control points (1.2
/// times the default) once ended the whole job with `InsufficientProgress`. Solved again
/// within the step bound its rows are infeasible, so the start is left out like any other
/// infeasible start, listed with its error, and the answer comes from the other two, inside
/// the range.
#[test]
fn a_lap_time_start_whose_qp_stalls_is_left_out_not_the_jobs_failure() {
    let Some(dir) = tracks_dir() else { return };
    let range = (1452.0, 1911.0, -0.63, -1.03);
    let own = with_range(
        &dir,
        "YasMarina",
        range,
        raceline::OptionsParams {
            control_points: Some(222),
            ..Default::default()
        },
    );
    assert!(
        matches!(&own, Err(raceline::Error::Infeasible { message })
            if message.contains("InsufficientProgress, and PrimalInfeasible")),
        "{own:?}"
    );
    let lap_time = raceline::OptionsParams {
        objective: raceline::options::Objective::LapTime,
        ..Default::default()
    };
    let sol = with_range(&dir, "YasMarina", range, lap_time).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        sol.solver.lap_time_starts.len(),
        2,
        "{:?}",
        sol.solver.lap_time_starts
    );
    let left = &sol.solver.lap_time_starts_left_out;
    assert!(
        matches!(left.as_slice(), [l] if l.control_points == 222 && l.error == "infeasible"
            && l.message.contains("InsufficientProgress, and PrimalInfeasible")),
        "{left:?}"
    );
    let custom = sol.max_custom_limit_violation_m.unwrap();
    assert!(
        custom <= raceline::solution::LIMIT_TOLERANCE_M,
        "{custom} m"
    );
}

/// The request's own start may be the one left out: on Yas Marina with a 0.3 m range at
/// 2360–2734 m, no line of the default 185 control points keeps it, nor one of 167; one of
/// 222 (1.2 times the default, a count the starts try) does. The job answered `infeasible`
/// although one of its own starts fits; now that start answers, and the other two are
/// listed. (`a_lap_time_request_answers_from_a_further_start_as_the_library_does` holds
/// REST to this answer.)
#[test]
fn a_lap_time_job_answers_from_a_further_start_when_its_own_start_has_no_line() {
    let Some(dir) = tracks_dir() else { return };
    let sol = optimize(&own_start_left_out(&dir)).unwrap_or_else(|e| panic!("{e}"));
    let ran: Vec<usize> = sol
        .solver
        .lap_time_starts
        .iter()
        .map(|s| s.control_points)
        .collect();
    assert_eq!(ran, [222]);
    let left: Vec<(usize, &str)> = sol
        .solver
        .lap_time_starts_left_out
        .iter()
        .map(|l| (l.control_points, l.error.as_str()))
        .collect();
    assert_eq!(left, [(185, "infeasible"), (167, "infeasible")]);
    let custom = sol.max_custom_limit_violation_m.unwrap();
    assert!(
        custom <= raceline::solution::LIMIT_TOLERANCE_M,
        "{custom} m"
    );
}

/// The problem of [`a_lap_time_job_answers_from_a_further_start_when_its_own_start_has_no_line`]:
/// Yas Marina, its range, three lap-time iterations and no refinement (shared with the
/// service's test).
pub fn own_start_left_out(dir: &Path) -> Problem {
    let lap_time = raceline::OptionsParams {
        objective: raceline::options::Objective::LapTime,
        lap_time_iterations: 3,
        lap_time_refine_iterations: 0,
        ..Default::default()
    };
    range_problem(dir, "YasMarina", (2360.0, 2734.0, 0.11, -0.19), lap_time)
}

/// `circuit` (of the tracks folder) under one custom range and `options`: the problem
/// [`with_range`] optimizes.
pub fn range_problem(
    dir: &Path,
    circuit: &str,
    (s_start_m, s_end_m, left_m, right_m): (f64, f64, f64, f64),
    options: raceline::OptionsParams,
) -> Problem {
    Problem {
        track: load(&dir.join(format!("{circuit}.csv"))),
        vehicle: Vehicle::default(),
        options: Options::new(raceline::OptionsParams {
            limits: vec![raceline::options::LimitOverride {
                s_start_m,
                s_end_m,
                left_m,
                right_m,
            }],
            ..options
        })
        .unwrap(),
    }
}

/// Repairs stop once they stop shrinking the excursion: 200 control points on Monza once
/// spent six more iterations at 1.1 cm, each adding cuts around the same edge vertex. Since
/// a stale cut gives way to the cut at the line, Monza at 200 ends inside; Suzuka at 380
/// control points still settles 1.15 cm outside (of the 20 circuits at 80 to 400 control
/// points in steps of 10, capped at 1 and 6 iterations, one run in 1 316 ends so; 25 did).
#[test]
fn stalled_repairs_stop_with_the_excursion_reported() {
    let Some(dir) = tracks_dir() else { return };
    let sol = optimize_circuit(
        &dir,
        "Suzuka",
        raceline::OptionsParams {
            control_points: Some(380),
            ..Default::default()
        },
    );
    // the excursion is reported twice: in the status, and as the dense check's violation
    assert_eq!(
        sol.solver.status,
        SolverStatus::StalledRepair {
            excess_m: sol.max_track_limit_violation_m
        }
    );
    assert!(
        sol.solver.iterations <= 5,
        "{} iterations, history {:?}",
        sol.solver.iterations,
        sol.solver.objective_history
    );
    assert!(
        sol.max_track_limit_violation_m <= 0.02,
        "{}",
        sol.max_track_limit_violation_m
    );
}

fn peer_json(dir: &Path, name: &str) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join(name).join("peer.json")).unwrap())
        .unwrap()
}

/// Our evaluation of TUM's own line against TUM's QSS of it (`peer.json`), on every circuit:
/// faster on each, since TUM's recursion is the explicit rule that our trapezoidal one
/// replaced (0.5% slow at 3 m stations), by at most 0.65%; Norisring by at most 1.0%, where
/// TUM's own spline puts 0.080 rad/m on a hairpin whose points bend at 0.070
/// (docs/evaluate-fidelity.md).
#[test]
fn our_qss_of_tums_line_is_a_little_faster_than_tums_own_on_every_circuit() {
    let (Some(peer), Some(_)) = (peer_dir(), tracks_dir()) else {
        return;
    };
    for name in peer_circuits(&peer) {
        let line =
            Line::from_csv(&std::fs::read_to_string(peer_line(&peer, &name)).unwrap()).unwrap();
        let ev = evaluate(&line, None, &Vehicle::default(), 3.0).unwrap();
        let theirs = peer_json(&peer, &name)["standard"]["iqp"]["lap_time_s"]
            .as_f64()
            .unwrap();
        let bound = if name == "Norisring" { 1.0e-2 } else { 6.5e-3 };
        let r = rel(ev.metrics.lap_time_s, theirs);
        assert!(
            r < 0.0 && r > -bound,
            "{name}: {} vs TUM's {theirs} ({:+.3}%)",
            ev.metrics.lap_time_s,
            100.0 * r
        );
    }
}

/// The quality bar: with the defaults, ∫κ² ds and lap time no more than 1% above those of
/// TUM's iterative minimum-curvature line, both through our own evaluation.
#[test]
fn defaults_are_within_one_percent_of_tums_iterative_line() {
    let (Some(peer), Some(tracks)) = (peer_dir(), tracks_dir()) else {
        return;
    };
    let mut failures = Vec::new();
    for name in peer_circuits(&peer) {
        let track = load(&tracks.join(format!("{name}.csv")));
        let ours = optimize(&Problem {
            track: track.clone(),
            vehicle: Vehicle::default(),
            options: Options::default(),
        })
        .unwrap();
        let line =
            Line::from_csv(&std::fs::read_to_string(peer_line(&peer, &name)).unwrap()).unwrap();
        let theirs = evaluate(&line, Some(&track), &Vehicle::default(), 3.0).unwrap();
        let dl = rel(ours.metrics.lap_time_s, theirs.metrics.lap_time_s);
        let dk = rel(
            ours.metrics.kappa_sq_integral,
            theirs.metrics.kappa_sq_integral,
        );
        if dl > 0.01 || dk > 0.01 {
            failures.push(format!(
                "{name}: lap {:+.2}%, ∫κ² {:+.2}%",
                dl * 100.0,
                dk * 100.0
            ));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

#[test]
fn every_shared_track_and_line_file_parses() {
    // RACELINE_TRACKS or ../shared/tracks; absent outside CI, a skip note; in CI, a failure
    let Some(dir) = tracks_dir() else { return };
    let read = |p: &str| std::fs::read_to_string(dir.join(p)).ok();
    if let Some(text) = read("Monza.csv") {
        assert_eq!(Track::from_csv(&text).unwrap().points().len(), 1159);
    }
    let copies = |file: &str| format!("{F1TENTH_COPIES}/{file}");
    if let Some(text) = read(&copies(&format!("Monza{F1TENTH_CENTRE_LINE}"))) {
        Track::from_csv(&text).unwrap();
    }
    if let Some(text) = read("racelines/Monza.csv") {
        assert_eq!(Line::from_csv(&text).unwrap().points().len(), 1152);
    }
    if let Some(text) = read(&copies(&format!("Monza{F1TENTH_RACELINE}"))) {
        let rows = text.lines().filter(|l| !l.starts_with('#')).count();
        assert_eq!(Line::from_csv(&text).unwrap().points().len(), rows - 1);
    }
    for entry in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.ends_with(".csv") {
            let track = read(&name).map(|text| Track::from_csv(&text));
            assert!(matches!(track, Some(Ok(_))), "{name}: {track:?}");
            let line = read(&format!("racelines/{name}")).map(|text| Line::from_csv(&text));
            assert!(line.is_none_or(|l| l.is_ok()), "racelines/{name}");
        }
    }
    for entry in std::fs::read_dir(dir.join(F1TENTH_COPIES))
        .into_iter()
        .flatten()
        .flatten()
    {
        let name = copies(&entry.file_name().to_string_lossy());
        if name.ends_with(F1TENTH_CENTRE_LINE) {
            assert!(
                read(&name).map(|t| Track::from_csv(&t).is_ok()) == Some(true),
                "{name}"
            );
        } else if name.ends_with(F1TENTH_RACELINE) {
            assert!(
                read(&name).map(|t| Line::from_csv(&t).is_ok()) == Some(true),
                "{name}"
            );
        }
    }
    if let Some(text) = read("extra/tumftm_global_racetrajectory_optimization/berlin_2018.csv") {
        assert_eq!(Track::from_csv(&text).unwrap().points().len(), 2366);
    }
    if let Some(text) = read("extra/spline_trajectory_optimization/lvms/tum_lvms_corrected.csv") {
        // No header, x,y,z,bank, last row repeating the first.
        assert_eq!(Line::from_csv(&text).unwrap().points().len(), 1637);
    }
    if let Some(text) = read("extra/spline_trajectory_optimization/mgkt/MGKT_CENTER_enu.csv") {
        assert_eq!(Line::from_csv(&text).unwrap().points().len(), 169);
    }
}
