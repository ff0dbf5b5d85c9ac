//! The built-in demo circuit: a synthetic closed track of the project's own making, used by
//! `raceline optimize` when no track file is given. No measured data is involved: the centre
//! line is a chain of straights and circular arcs laid out in code, sampled every ~5 m.
//!
//! Layout (counter-clockwise, ~3.9 km): a long main straight heading east, a 90° left-hander,
//! a right-left-right chicane, a fast 90° sweeper onto the back straight, a pair of 200 m
//! radius esses, a left-hander heading south, a 25 m radius hairpin at the end of a spur that
//! sticks out to the west, and a final left-hander onto the main straight. The lengths of the
//! main straight and the southbound straight are solved so that the loop closes exactly.

use std::f64::consts::TAU;

use crate::{Track, TrackPoint};

/// One piece of the centre line.
#[derive(Clone, Copy)]
enum Piece {
    /// A straight of the given length, m.
    Straight(f64),
    /// A straight whose length is solved for closure (two of them, in non-parallel directions).
    Closing,
    /// A circular arc: radius in m, turning angle in degrees (positive = left).
    Arc(f64, f64),
}

use Piece::{Arc, Closing, Straight};

/// The layout, starting at the origin heading east (+x). Turning angles sum to +360°.
const LAYOUT: &[Piece] = &[
    Closing, // main straight, east
    Arc(50.0, 90.0),
    Straight(300.0),
    Arc(30.0, -45.0), // chicane
    Arc(30.0, 90.0),
    Arc(30.0, -45.0),
    Straight(200.0),
    Arc(120.0, 90.0), // sweeper onto the back straight, west
    Straight(250.0),
    Arc(200.0, -45.0), // esses
    Arc(200.0, 45.0),
    Straight(200.0),
    Arc(60.0, 90.0),
    Closing,          // southbound straight
    Arc(40.0, -90.0), // spur out to the west
    Straight(250.0),
    Arc(25.0, 180.0), // hairpin
    Straight(250.0),
    Arc(40.0, -90.0),
    Straight(150.0),
    Arc(70.0, 90.0),
];

/// Point spacing of the demo track, m.
const SPACING_M: f64 = 5.0;

/// A pose on the centre line: position and heading (rad, from +x, counter-clockwise).
#[derive(Clone, Copy)]
struct Pose {
    x: f64,
    y: f64,
    psi: f64,
}

impl Pose {
    /// Advance by arc length `s` on a piece of constant curvature `kappa` (1/m, left > 0).
    fn advance(self, s: f64, kappa: f64) -> Pose {
        let psi = self.psi + kappa * s;
        if kappa == 0.0 {
            Pose {
                x: self.x + s * self.psi.cos(),
                y: self.y + s * self.psi.sin(),
                psi,
            }
        } else {
            Pose {
                x: self.x + (psi.sin() - self.psi.sin()) / kappa,
                y: self.y - (psi.cos() - self.psi.cos()) / kappa,
                psi,
            }
        }
    }
}

/// (length m, curvature 1/m) of each piece, with the closing straights set to `closing`.
fn pieces(closing: [f64; 2]) -> Vec<(f64, f64)> {
    let mut next_closing = closing.into_iter();
    LAYOUT
        .iter()
        .map(|piece| match *piece {
            Straight(length) => (length, 0.0),
            Closing => (next_closing.next().unwrap_or(0.0), 0.0),
            Arc(radius, angle_deg) => (
                radius * angle_deg.abs().to_radians(),
                angle_deg.signum() / radius,
            ),
        })
        .collect()
}

/// The lengths of the two closing straights that bring the loop back to the origin: with
/// both at zero the loop ends at `e`; straight k moves the end by `l_k t_k` (its unit
/// tangent), so solve `l_1 t_1 + l_2 t_2 = −e` by Cramer's rule.
fn closing_lengths() -> [f64; 2] {
    let mut pose = Pose {
        x: 0.0,
        y: 0.0,
        psi: 0.0,
    };
    let mut tangents = Vec::new();
    for (piece, (length, kappa)) in LAYOUT.iter().zip(pieces([0.0, 0.0])) {
        if matches!(piece, Closing) {
            tangents.push([pose.psi.cos(), pose.psi.sin()]);
        }
        pose = pose.advance(length, kappa);
    }
    let (t1, t2) = (tangents[0], tangents[1]);
    let det = t1[0] * t2[1] - t1[1] * t2[0];
    let (bx, by) = (-pose.x, -pose.y);
    [
        (bx * t2[1] - by * t2[0]) / det,
        (t1[0] * by - t1[1] * bx) / det,
    ]
}

/// The demo circuit: ~3.9 km, points every ~5 m, total width varying smoothly between 10 and
/// 12 m and slightly asymmetric, so that the fit, the limits and the QSS all have work to do.
pub fn demo_track() -> Track {
    let pieces = pieces(closing_lengths());
    let length_m: f64 = pieces.iter().map(|p| p.0).sum();
    let n = (length_m / SPACING_M).round() as usize;
    let mut points = Vec::with_capacity(n);
    let mut start = Pose {
        x: 0.0,
        y: 0.0,
        psi: 0.0,
    };
    let mut start_s = 0.0;
    let mut index = 0;
    for k in 0..n {
        let s = k as f64 * length_m / n as f64;
        while index + 1 < pieces.len() && s >= start_s + pieces[index].0 {
            start = start.advance(pieces[index].0, pieces[index].1);
            start_s += pieces[index].0;
            index += 1;
        }
        let p = start.advance(s - start_s, pieces[index].1);
        let u = s / length_m;
        points.push(TrackPoint {
            x_m: p.x,
            y_m: p.y,
            w_tr_right_m: 5.5 + 0.5 * (TAU * 3.0 * u).sin(),
            w_tr_left_m: 5.5 + 0.5 * (TAU * 2.0 * u + 1.0).cos(),
        });
    }
    Track::new(points).expect("the demo circuit is a valid track (see its unit tests)")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_turns_once_and_closes() {
        let total_deg: f64 = LAYOUT
            .iter()
            .map(|p| if let Arc(_, a) = p { *a } else { 0.0 })
            .sum();
        assert_eq!(total_deg, 360.0);
        let [a, b] = closing_lengths();
        assert!(a > 300.0 && b > 200.0, "closing straights {a} m and {b} m");
        let mut pose = Pose {
            x: 0.0,
            y: 0.0,
            psi: 0.0,
        };
        for (length, kappa) in pieces([a, b]) {
            pose = pose.advance(length, kappa);
        }
        assert!(pose.x.hypot(pose.y) < 1e-9);
    }

    #[test]
    fn demo_track_has_the_advertised_shape() {
        let track = demo_track();
        let p = track.points();
        let n = p.len();
        let mut length = 0.0;
        for i in 0..n {
            let (a, b) = (p[i], p[(i + 1) % n]);
            let d = (b.x_m - a.x_m).hypot(b.y_m - a.y_m);
            assert!(d > 4.5 && d < 5.1, "spacing {d} m at point {i}");
            length += d;
            let width = a.w_tr_right_m + a.w_tr_left_m;
            assert!(
                (10.0 - 1e-9..=12.0 + 1e-9).contains(&width),
                "width {width} m at point {i}"
            );
        }
        assert!((3000.0..4000.0).contains(&length), "length {length} m");
        // Counter-clockwise: positive signed area (shoelace).
        let area: f64 = (0..n)
            .map(|i| p[i].x_m * p[(i + 1) % n].y_m - p[(i + 1) % n].x_m * p[i].y_m)
            .sum();
        assert!(area > 0.0);
    }

    #[test]
    fn inner_widths_stay_below_the_corner_radii() {
        let smallest_radius = LAYOUT
            .iter()
            .filter_map(|p| if let Arc(r, _) = p { Some(*r) } else { None })
            .fold(f64::INFINITY, f64::min);
        let widest_side = demo_track()
            .points()
            .iter()
            .map(|p| p.w_tr_left_m.max(p.w_tr_right_m))
            .fold(0.0, f64::max);
        assert!(widest_side < 0.5 * smallest_radius);
    }
}
