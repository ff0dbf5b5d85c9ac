//! Fixtures made here, and where the shared real-track data lives.

use std::path::PathBuf;

use raceline::{Track, TrackPoint};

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

fn shared(var: &str, sub: &str) -> Option<PathBuf> {
    let dir = std::env::var_os(var).map(PathBuf::from).unwrap_or_else(|| {
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../shared")
            .join(sub)
    });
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

/// The real tracks (`RACELINE_TRACKS`, default `../shared/tracks`); `None` outside CI when
/// they are absent, so a fresh clone's tests still run.
pub fn tracks_dir() -> Option<PathBuf> {
    shared("RACELINE_TRACKS", "tracks")
}

/// TUM's lines on the same tracks (`RACELINE_PEER`, default `../shared/peer`).
pub fn peer_dir() -> Option<PathBuf> {
    shared("RACELINE_PEER", "peer")
}

/// Relative difference `a / b − 1`.
pub fn rel(a: f64, b: f64) -> f64 {
    a / b - 1.0
}
