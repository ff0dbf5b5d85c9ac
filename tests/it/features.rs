//! What only a spline can do (issue 4): section optimization, custom limits, evaluating a
//! (possibly edited) spline.

use raceline::demo::demo_track;
use raceline::geometry::TrackGeometry;
use raceline::options::{LimitOverride, Section};
use raceline::reference;
use raceline::solution::{SolverStatus, SplineDoc, LIMIT_TOLERANCE_M};
use raceline::spline::{Knots, Spline};
use raceline::{evaluate_spline, optimize, Error, Options, OptionsParams, Problem, Vehicle};

fn problem(options: OptionsParams) -> Problem {
    Problem {
        track: demo_track(),
        vehicle: Vehicle::default(),
        options: Options::new(options).unwrap(),
    }
}

fn spline(doc: &SplineDoc) -> Spline {
    Spline::new(Knots::new(doc.knots.clone()), doc.control_points.clone())
}

/// ∫κ² du·|T'| over the parameter interval, by the midpoint rule every 0.1 m.
fn k2_between(s: &Spline, (ua, ub): (f64, f64)) -> f64 {
    let n = ((ub - ua) / 0.1).ceil() as usize;
    let h = (ub - ua) / n as f64;
    (0..n)
        .map(|i| {
            let c = s.eval(ua + (i as f64 + 0.5) * h);
            c.curvature().powi(2) * c.speed() * h
        })
        .sum()
}

// the demo's hairpin complex (stations along the centre-line fit)
const SECTION: Section = Section {
    s_start_m: 2300.0,
    s_end_m: 2800.0,
};

#[test]
fn a_section_run_moves_only_its_control_points_and_lowers_curvature_inside() {
    let opts = OptionsParams {
        section: Some(SECTION),
        ..Default::default()
    };
    let p = problem(opts);
    let base = reference::build(&p.track, &p.options, &raceline::clock::Clock::new(None)).unwrap();
    let free = base.free_in(&SECTION);
    assert!(free.iter().any(|&f| f) && free.iter().any(|&f| !f));
    let sol = optimize(&p).unwrap();
    super::fixtures::assert_fixed_points_stay(&sol.spline.control_points, &base.spline.ctrl, &free);
    let range = base.u_range(&SECTION);
    let (before, after) = (
        k2_between(&base.spline, range),
        k2_between(&spline(&sol.spline), range),
    );
    assert!(
        after < 0.8 * before,
        "∫κ² in the section {before} → {after}"
    );
    assert!(sol.max_track_limit_violation_m < 0.05);
}

#[test]
fn a_section_of_yesterdays_line_rejoins_it_with_c2_continuity() {
    let full = optimize(&problem(OptionsParams::default())).unwrap();
    let opts = OptionsParams {
        section: Some(SECTION),
        initial_spline: Some(full.spline.clone()),
        ..Default::default()
    };
    let p = problem(opts);
    let base = reference::build(&p.track, &p.options, &raceline::clock::Clock::new(None)).unwrap();
    let free = base.free_in(&SECTION);
    let sol = optimize(&p).unwrap();
    super::fixtures::assert_fixed_points_stay(
        &sol.spline.control_points,
        &full.spline.control_points,
        &free,
    );
    let range = base.u_range(&SECTION);
    let (before, after) = (
        k2_between(&spline(&full.spline), range),
        k2_between(&spline(&sol.spline), range),
    );
    assert!(after <= before * (1.0 + 1e-3), "{before} → {after}");
    // C² at every knot, the joins between free and fixed control points included
    let s = spline(&sol.spline);
    for &t in &sol.spline.knots {
        let (a, b) = (s.eval(t - 1e-7), s.eval(t + 1e-7));
        for d in 0..2 {
            assert!((a.p[d] - b.p[d]).abs() < 1e-6);
            assert!((a.d1[d] - b.d1[d]).abs() < 1e-6);
            assert!((a.d2[d] - b.d2[d]).abs() < 1e-6, "T'' jumps at knot {t}");
        }
    }
}

#[test]
fn custom_limits_hold_on_a_dense_check_and_bad_ranges_are_rejected() {
    let limit = LimitOverride {
        s_start_m: 2300.0,
        s_end_m: 2800.0,
        left_m: 1.0,
        right_m: -1.0,
    };
    let p = problem(OptionsParams {
        limits: vec![limit],
        ..Default::default()
    });
    let free = optimize(&problem(OptionsParams::default())).unwrap();
    let sol = optimize(&p).unwrap();
    let base = reference::build(&p.track, &p.options, &raceline::clock::Clock::new(None)).unwrap();
    let (ua, ub) = base.u_range(&limit.section());
    let geo = TrackGeometry::new(&p.track, &raceline::clock::Clock::new(None)).unwrap();
    let (s, s_free) = (spline(&sol.spline), spline(&free.spline));
    let mut worst_free = 0.0f64;
    for i in 0..=((ub - ua) / 0.25) as usize {
        let u = ua + i as f64 * 0.25;
        let n = geo.offset(s.eval(u).p, geo.hint(u)).0;
        assert!(
            (-1.0 - 0.01..=1.0 + 0.01).contains(&n),
            "offset {n} at u = {u}"
        );
        worst_free = worst_free.max(geo.offset(s_free.eval(u).p, geo.hint(u)).0.abs());
    }
    assert!(
        worst_free > 2.0,
        "the free line must want to leave the range for the test to mean anything"
    );
    assert!(sol.max_custom_limit_violation_m.unwrap() <= 0.01);
    assert!(sol.metrics.lap_time_s > free.metrics.lap_time_s);

    let empty = OptionsParams {
        limits: vec![LimitOverride {
            left_m: -1.0,
            right_m: 1.0,
            ..limit
        }],
        ..Default::default()
    };
    match Options::new(empty) {
        Err(Error::InvalidInput { field, reason }) => {
            let message = reason.to_string();
            assert_eq!(field.as_str(), "options.limits[0]");
            assert!(message.contains("empty range"), "{message}");
        }
        other => panic!("{other:?}"),
    }
    let outside = problem(OptionsParams {
        limits: vec![LimitOverride {
            left_m: 40.0,
            right_m: 30.0,
            ..limit
        }],
        ..Default::default()
    });
    match optimize(&outside) {
        Err(Error::InvalidInput { field, reason }) => {
            let message = reason.to_string();
            assert_eq!(field.as_str(), "options.limits[0]");
            assert!(
                message.contains("conflicts with the track edges"),
                "{message}"
            );
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn a_whole_lap_custom_limit_at_a_fine_step_is_repaired_not_stalled() {
    // the dense check's cuts hold the line where the stations' rows, made at the centre
    // line, do not: once a cut within 0.2 m of any such row was taken for its duplicate, so
    // at a 0.5 m step every cut was dropped, the next step was not a repair (it could not
    // raise ∫κ² ds), no length was admissible, and the line ended 2.8 m outside the range
    // and 1 m outside the track; at 1 m, 1.9 cm outside it
    for (half_width_m, step_m) in [(3.0, 0.5), (1.0, 1.0)] {
        let sol = optimize(&problem(OptionsParams {
            limits: vec![LimitOverride {
                s_start_m: 0.0,
                s_end_m: 3899.0,
                left_m: half_width_m,
                right_m: -half_width_m,
            }],
            step_m: Some(step_m),
            ..Default::default()
        }))
        .unwrap();
        let at = format!("±{half_width_m} m at a {step_m} m step");
        assert!(
            !matches!(sol.solver.status, SolverStatus::StalledRepair { .. }),
            "{at}: {:?}",
            sol.solver.status
        );
        let custom = sol.max_custom_limit_violation_m.unwrap();
        assert!(
            custom <= LIMIT_TOLERANCE_M,
            "{at}: custom limit left by {custom} m"
        );
        assert!(
            sol.max_track_limit_violation_m <= LIMIT_TOLERANCE_M,
            "{at}: track left by {} m",
            sol.max_track_limit_violation_m
        );
    }
}

#[test]
fn a_section_run_repairs_custom_limits_only_where_it_can_and_reports_the_whole_line() {
    // the demo's centre-line fit runs up to 11 cm left of the centre line over 2700–3899 m,
    // outside a range of [-2, 0] m there, and a section over 1500–2600 m cannot move it:
    // once the iterations tried to repair it and ended `stalled_repair`
    let sol = optimize(&problem(OptionsParams {
        section: Some(Section {
            s_start_m: 1500.0,
            s_end_m: 2600.0,
        }),
        limits: vec![LimitOverride {
            s_start_m: 2700.0,
            s_end_m: 3899.0,
            left_m: 0.0,
            right_m: -2.0,
        }],
        ..Default::default()
    }))
    .unwrap();
    assert!(
        !matches!(sol.solver.status, SolverStatus::StalledRepair { .. }),
        "{:?}",
        sol.solver.status
    );
    // the report measures the whole line: the fixed rest's excursion is there
    let custom = sol.max_custom_limit_violation_m.unwrap();
    assert!(custom > 0.1, "{custom}");
}

#[test]
fn a_custom_range_no_line_of_the_spline_keeps_is_infeasible_naming_the_custom_limits() {
    // uniform knots fit the demo's hairpins 1.7 m off the centre line: no line of theirs
    // keeps within ±1 m over 1000–2000 m (it does without the limit, and within ±3 m)
    let p = problem(OptionsParams {
        knots: raceline::options::KnotPlacement::Uniform,
        limits: vec![LimitOverride {
            s_start_m: 1000.0,
            s_end_m: 2000.0,
            left_m: 1.0,
            right_m: -1.0,
        }],
        ..Default::default()
    });
    match optimize(&p) {
        Err(Error::Infeasible { message }) => assert!(
            message.contains("within the 1 custom limit (")
                && message.contains("wider custom ranges"),
            "{message}"
        ),
        other => panic!("expected infeasible, got {other:?}"),
    }
}

#[test]
fn the_spline_round_trip_gives_the_same_metrics_and_edits_are_evaluated() {
    let p = problem(OptionsParams::default());
    let sol = optimize(&p).unwrap();
    let ev = evaluate_spline(&sol.spline, Some(&p.track), &p.vehicle, 3.0).unwrap();
    assert_eq!(ev.metrics, sol.metrics);
    assert!(
        (ev.max_track_limit_violation_m.unwrap() - sol.max_track_limit_violation_m).abs() < 1e-3
    );
    // re-discretized at another spacing: the same line; the QSS lap converges with the step
    // (measured on the demo, optimized at each step: 78.458 s at 3 m, 78.288 s at 1 m, 78.254 s at 0.5 m)
    let fine = evaluate_spline(&sol.spline, None, &p.vehicle, 1.0).unwrap();
    assert!((fine.metrics.lap_time_s / sol.metrics.lap_time_s - 1.0).abs() < 5e-3);
    assert!((fine.metrics.length_m / sol.metrics.length_m - 1.0).abs() < 1e-4);
    // drag one control point 3 m to the side: still a valid spline, a different line
    let mut edited = sol.spline.clone();
    edited.control_points[10][0] += 3.0;
    let ev2 = evaluate_spline(&edited, Some(&p.track), &p.vehicle, 3.0).unwrap();
    assert_ne!(ev2.metrics, sol.metrics);
    let mut broken = sol.spline.clone();
    broken.control_points.pop();
    assert!(matches!(
        evaluate_spline(&broken, None, &p.vehicle, 3.0),
        Err(Error::InvalidInput { .. })
    ));
}

/// An open road segment: clamped spline, its end points and headings held, QSS from a given
/// start speed (and to a given end speed).
fn check_open_segment(track: raceline::Track, label: &str) {
    let opts = OptionsParams {
        start_speed_mps: Some(40.0),
        end_speed_mps: Some(30.0),
        ..Default::default()
    };
    let p = Problem {
        track,
        vehicle: Vehicle::default(),
        options: Options::new(opts).unwrap(),
    };
    let sol = optimize(&p).unwrap_or_else(|e| panic!("{label}: {e}"));
    let reference = raceline::pipeline::reference_path(&p).unwrap();
    let (first, last) = (p.track.points()[0], *p.track.points().last().unwrap());
    let n = sol.path.x_m.len() - 1;
    assert!(!sol.spline.periodic);
    assert!(
        (sol.path.x_m[0] - first.x_m).abs() < 1e-9 && (sol.path.y_m[0] - first.y_m).abs() < 1e-9,
        "{label}: start moved"
    );
    assert!(
        (sol.path.x_m[n] - last.x_m).abs() < 1e-9 && (sol.path.y_m[n] - last.y_m).abs() < 1e-9,
        "{label}: end moved"
    );
    let m = reference.psi_rad.len() - 1;
    assert!(
        (sol.path.psi_rad[0] - reference.psi_rad[0]).abs() < 1e-9,
        "{label}: start heading"
    );
    assert!(
        (sol.path.psi_rad[n] - reference.psi_rad[m]).abs() < 1e-9,
        "{label}: end heading"
    );
    assert!((sol.path.vx_mps[0] - 40.0).abs() < 1e-9 && sol.path.vx_mps[n] <= 30.0 + 1e-9);
    assert!(
        sol.max_track_limit_violation_m < 0.05,
        "{label}: {}",
        sol.max_track_limit_violation_m
    );
    assert!(sol.metrics.kappa_sq_integral < sol.reference.metrics.kappa_sq_integral);
    assert!(sol.metrics.lap_time_s < sol.reference.metrics.lap_time_s);
    // the spline round trip holds for clamped splines too
    let ev = evaluate_spline(&sol.spline, Some(&p.track), &p.vehicle, 3.0).unwrap();
    assert!((ev.metrics.length_m - sol.metrics.length_m).abs() < 1e-9);
}

#[test]
fn an_open_segment_holds_its_end_points_and_headings() {
    let demo = demo_track();
    let cut = raceline::Track::new_open(demo.points()[150..450].to_vec()).unwrap();
    check_open_segment(cut, "demo 150..450");
}

#[test]
fn an_open_segment_of_spa_holds_its_end_points_and_headings() {
    let Some(dir) = super::fixtures::tracks_dir() else {
        return;
    };
    let spa =
        raceline::Track::from_csv(&std::fs::read_to_string(dir.join("Spa.csv")).unwrap()).unwrap();
    // 1.5 km through Eau Rouge and Raidillon (points 100..400 at 5 m)
    let cut = raceline::Track::new_open(spa.points()[100..400].to_vec()).unwrap();
    check_open_segment(cut, "Spa 100..400");
}
