//! Fixtures made here, and where the shared real-track data lives.

use std::path::{Path, PathBuf};

use raceline::{Solution, Track, TrackPoint};

use super::data_dirs;

/// A closed circle of radius `r` with `w_right`/`w_left` widths, counter-clockwise (left is
/// the inside), points every ~`spacing` m, starting at angle `phase`.
pub fn annulus(r: f64, w_right: f64, w_left: f64, spacing: f64, phase: f64) -> Track {
    let n = (std::f64::consts::TAU * r / spacing).round() as usize;
    let pts = (0..n)
        .map(|i| {
            let a = phase + std::f64::consts::TAU * i as f64 / n as f64;
            TrackPoint {
                x_m: r * a.cos(),
                y_m: r * a.sin(),
                w_tr_right_m: w_right,
                w_tr_left_m: w_left,
            }
        })
        .collect();
    Track::new(pts).unwrap()
}

/// `track` rotated by `angle` about the origin and moved by `(dx, dy)`.
pub fn moved(track: &Track, angle: f64, dx: f64, dy: f64) -> Track {
    let (s, c) = angle.sin_cos();
    let pts = track
        .points()
        .iter()
        .map(|p| TrackPoint {
            x_m: c * p.x_m - s * p.y_m + dx,
            y_m: s * p.x_m + c * p.y_m + dy,
            ..*p
        })
        .collect();
    Track::new(pts).unwrap()
}

/// `track` starting at point `k` instead of 0.
pub fn shifted(track: &Track, k: usize) -> Track {
    let mut pts = track.points().to_vec();
    pts.rotate_left(k);
    Track::new(pts).unwrap()
}

/// `track` driven the other way: order reversed, left and right widths swapped.
pub fn reversed(track: &Track) -> Track {
    let pts = track
        .points()
        .iter()
        .rev()
        .map(|p| TrackPoint {
            w_tr_right_m: p.w_tr_left_m,
            w_tr_left_m: p.w_tr_right_m,
            ..*p
        })
        .collect();
    Track::new(pts).unwrap()
}

/// `dir`, the folder `var` names or its default, if it is there.
fn present(dir: PathBuf, var: &str) -> Option<PathBuf> {
    if dir.is_dir() {
        Some(dir)
    } else if std::env::var_os("CI").is_some() {
        panic!(
            "{} not found (set {var}); CI must run the real-track tests",
            dir.display()
        );
    } else {
        eprintln!("skipping: {} not found (set {var})", dir.display());
        None
    }
}

/// A track from rows `[x_m, y_m, w_tr_right_m, w_tr_left_m]`, checked (for `bounds` and
/// `fuzz`, which need the service).
#[cfg(feature = "service")]
pub fn track_from_rows(rows: &[[f64; 4]]) -> Result<Track, raceline::Error> {
    Track::new(
        rows.iter()
            .map(|&[x_m, y_m, w_tr_right_m, w_tr_left_m]| TrackPoint {
                x_m,
                y_m,
                w_tr_right_m,
                w_tr_left_m,
            })
            .collect(),
    )
}

/// The real tracks (`RACELINE_TRACKS`, default `../shared/tracks`); `None` outside CI when
/// they are absent, so a fresh clone's tests still run.
pub fn tracks_dir() -> Option<PathBuf> {
    present(data_dirs::tracks(), data_dirs::TRACKS_VAR)
}

/// TUM's lines on the same tracks (`RACELINE_PEER`, default `../shared/peer`).
pub fn peer_dir() -> Option<PathBuf> {
    present(data_dirs::peer(), data_dirs::PEER_VAR)
}

/// The circuits `peer` has TUM's iterative line for ([`data_dirs::peer_circuits`]): all
/// 20, or the peer set is incomplete and the test using it fails.
pub fn peer_circuits(peer: &Path) -> Vec<String> {
    let names = data_dirs::peer_circuits(peer);
    assert!(
        names.len() >= 20,
        "expected the 20 circuits, found {}",
        names.len()
    );
    names
}

/// Relative difference `a / b − 1`.
pub fn rel(a: f64, b: f64) -> f64 {
    a / b - 1.0
}

/// `track` scaled by `k` about the origin, widths included (a model of it at 1:1/k).
pub fn scaled(track: &Track, k: f64) -> Track {
    let pts = track
        .points()
        .iter()
        .map(|p| TrackPoint {
            x_m: k * p.x_m,
            y_m: k * p.y_m,
            w_tr_right_m: k * p.w_tr_right_m,
            w_tr_left_m: k * p.w_tr_left_m,
        })
        .collect();
    Track::new(pts).unwrap()
}

/// A counter-clockwise rounded square (left is the inside): four straights of `side` m
/// joined by quarter circles of radius `r`, points every ~`spacing` m, `w_in` to the inside
/// edge and `w_out` to the outside. With `w_in > r` the inside edge, offset along the
/// normals, folds over itself in every corner.
pub fn rounded_square(side: f64, r: f64, w_in: f64, w_out: f64, spacing: f64) -> Track {
    use std::f64::consts::FRAC_PI_2;
    let ns = (side / spacing).round() as usize;
    let nc = (FRAC_PI_2 * r / spacing).round() as usize;
    let mut pts = Vec::new();
    let (mut x, mut y) = (0.0f64, 0.0f64);
    for q in 0..4 {
        let heading = q as f64 * FRAC_PI_2;
        let (dx, dy) = (heading.cos(), heading.sin());
        for i in 0..ns {
            let t = side * i as f64 / ns as f64;
            pts.push([x + t * dx, y + t * dy]);
        }
        (x, y) = (x + side * dx, y + side * dy);
        // the corner's centre is r to the left
        let (cx, cy) = (x - r * dy, y + r * dx);
        for i in 0..nc {
            let a = heading - FRAC_PI_2 + FRAC_PI_2 * i as f64 / nc as f64;
            pts.push([cx + r * a.cos(), cy + r * a.sin()]);
        }
        let a = heading;
        (x, y) = (cx + r * a.cos(), cy + r * a.sin());
    }
    let pts = pts
        .into_iter()
        .map(|[x_m, y_m]| TrackPoint {
            x_m,
            y_m,
            w_tr_right_m: w_out,
            w_tr_left_m: w_in,
        })
        .collect();
    Track::new(pts).unwrap()
}

/// A track file, or a panic naming it.
pub fn load(path: &Path) -> Track {
    Track::from_csv(&std::fs::read_to_string(path).unwrap())
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Every track file in `dir` whose name ends in `suffix`, named by the rest, sorted by name.
pub fn tracks_in(dir: &Path, suffix: &str) -> Vec<(String, Track)> {
    let mut out: Vec<(String, Track)> = std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| {
            let p = e.unwrap().path();
            let name = p.file_name()?.to_str()?.strip_suffix(suffix)?.to_string();
            Some((name, load(&p)))
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// The acceptance bar of a solved line: within `max_violation_m` of its limits on the dense
/// check and faster than its centre line.
pub fn assert_inside_and_faster(label: &str, sol: &Solution, max_violation_m: f64) {
    assert!(
        sol.max_track_limit_violation_m <= max_violation_m,
        "{label}: violation {}",
        sol.max_track_limit_violation_m
    );
    assert!(
        sol.metrics.lap_time_s < sol.reference.metrics.lap_time_s,
        "{label}: no faster than the centre line"
    );
}

/// Every control point that `free` marks fixed is bit for bit where it was in `base`.
pub fn assert_fixed_points_stay(got: &[[f64; 2]], base: &[[f64; 2]], free: &[bool]) {
    for (i, (c, c0)) in got.iter().zip(base).enumerate() {
        if !free[i] {
            assert_eq!(
                (c[0].to_bits(), c[1].to_bits()),
                (c0[0].to_bits(), c0[1].to_bits()),
                "control point {i} moved"
            );
        }
    }
}
