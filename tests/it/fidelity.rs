//! Issue 10, "evaluating a foreign line faithfully": a line given as points scores the lap
//! time of the curve the points were sampled from (docs/evaluate-fidelity.md).

use raceline::{evaluate, velocity, Line, Vehicle};

use super::curves::{ellipse, fourier, kappa, sample, table, true_lap_time, Curve};

/// Points sampled every 1.5 m and 3 m, evenly and ±40% unevenly, from curves with hairpins
/// and chicanes: `evaluate` at its default 3 m step scores each within 0.05% of the curve's
/// lap time.
#[test]
fn a_line_sampled_from_an_analytic_curve_evaluates_to_the_curves_lap_time() {
    let vehicle = Vehicle::default();
    for (name, curve) in [("ellipse", ellipse as Curve), ("fourier", fourier as Curve)] {
        let truth = true_lap_time(curve, &vehicle);
        let tab = table(curve, 100_000);
        for (h, jitter) in [(1.5, 0.0), (3.0, 0.0), (1.5, 0.8), (3.0, 0.8)] {
            let line = Line::new(sample(curve, &tab, h, jitter)).unwrap();
            let lap = evaluate(&line, None, &vehicle, 3.0)
                .unwrap()
                .metrics
                .lap_time_s;
            let rel = lap / truth - 1.0;
            assert!(
                rel.abs() < 5e-4,
                "{name}, points every {h} m (jitter {jitter}): {lap} s against {truth} s ({:+.3}%)",
                100.0 * rel
            );
        }
    }
}

/// The velocity profile alone: the true curvature at stations every 3 m gives the lap time of
/// the 1 cm sampling within 0.01% (the explicit rule of FORMULATION.md §7 was 0.46–0.58% slow).
#[test]
fn the_qss_at_three_metre_stations_matches_a_one_centimetre_sampling() {
    let vehicle = Vehicle::default();
    for (name, curve) in [("ellipse", ellipse as Curve), ("fourier", fourier as Curve)] {
        let truth = true_lap_time(curve, &vehicle);
        let tab = table(curve, 100_000);
        let m = (tab.length / 3.0).round() as usize;
        let s: Vec<f64> = (0..m).map(|j| j as f64 * tab.length / m as f64).collect();
        let k: Vec<f64> = s
            .iter()
            .map(|&sj| {
                let (_, d1, d2) = curve(tab.t_at(sj));
                kappa(d1, d2)
            })
            .collect();
        let lap = velocity::closed_profile(&s, &k, tab.length, &vehicle).lap_time_s;
        let rel = lap / truth - 1.0;
        assert!(
            rel.abs() < 1e-4,
            "{name}: {lap} s against {truth} s ({:+.4}%)",
            100.0 * rel
        );
    }
}
