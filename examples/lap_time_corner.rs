//! Draws the lap-time line against the minimum-curvature line over the corner where they
//! differ most (`docs/lap-time-corner.svg`: the curvature line is the grey reference, the
//! lap-time line is coloured by speed) and both speed and curvature profiles over the lap
//! (`docs/lap-time-profile.svg`), and prints where that corner is.
//! `cargo run --release --example lap_time_corner [-- TRACK [OUT_DIR]]` (default Norisring, docs).
//!
//! Reads `RACELINE_TRACKS` (default `../shared/tracks`).

use std::path::PathBuf;

use raceline::clock::Clock;
use raceline::geometry::TrackGeometry;
use raceline::options::Objective;
use raceline::render::{profile_svg, track_map_svg, MapOptions, ProfileOptions};
use raceline::solution::Path;
use raceline::{optimize, Options, OptionsParams, Problem, Track, Vehicle};

// where the shared real-track data lives, as the tests find it
#[path = "../tests/it/data_dirs.rs"]
mod data_dirs;

/// Half the side of the window drawn around the corner, m.
const WINDOW_M: f64 = 160.0;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let name = args.first().map_or("Norisring", String::as_str);
    let out = args.get(1).map_or_else(
        || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("docs"),
        PathBuf::from,
    );
    let tracks = data_dirs::tracks();
    let track = Track::from_csv(
        &std::fs::read_to_string(tracks.join(format!("{name}.csv"))).expect("the track file"),
    )
    .expect("a track");
    let solve = |objective| {
        optimize(&Problem {
            track: track.clone(),
            vehicle: Vehicle::default(),
            options: Options::new(OptionsParams {
                objective,
                ..Default::default()
            })
            .unwrap(),
        })
        .expect("an optimized line")
    };
    let (curv, lap) = (solve(Objective::Curvature), solve(Objective::LapTime));

    // the station of the lap-time line farthest from the curvature line
    let nearest = |x: f64, y: f64, p: &Path| {
        p.x_m
            .iter()
            .zip(&p.y_m)
            .map(|(a, b)| (a - x).hypot(b - y))
            .fold(f64::INFINITY, f64::min)
    };
    let (far, apart) = (0..lap.path.x_m.len())
        .map(|j| (j, nearest(lap.path.x_m[j], lap.path.y_m[j], &curv.path)))
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap();
    let (cx, cy) = (lap.path.x_m[far], lap.path.y_m[far]);
    let inside = |x: f64, y: f64| (x - cx).abs() <= WINDOW_M && (y - cy).abs() <= WINDOW_M;
    let crop = |p: &Path| {
        let keep: Vec<usize> = (0..p.x_m.len())
            .filter(|&j| inside(p.x_m[j], p.y_m[j]))
            .collect();
        let pick = |v: &[f64]| keep.iter().map(|&j| v[j]).collect::<Vec<f64>>();
        Path {
            s_m: pick(&p.s_m),
            x_m: pick(&p.x_m),
            y_m: pick(&p.y_m),
            psi_rad: pick(&p.psi_rad),
            kappa_radpm: pick(&p.kappa_radpm),
            vx_mps: pick(&p.vx_mps),
            ax_mps2: pick(&p.ax_mps2),
            n_m: pick(&p.n_m),
        }
    };
    let corner = Track::new_open(
        track
            .points()
            .iter()
            .filter(|p| inside(p.x_m, p.y_m))
            .copied()
            .collect(),
    )
    .expect("the corner's track points");
    let title = format!(
        "{name} at s = {:.0} m: lap_time (by speed) vs curvature (grey), {apart:.1} m apart",
        lap.path.s_m[far]
    );
    let edges = TrackGeometry::new(&corner, &Clock::new(None)).expect("the corner's edges");
    let map = track_map_svg(
        &edges,
        &crop(&curv.path),
        &crop(&lap.path),
        None,
        &MapOptions {
            width_px: 900,
            height_px: 900,
            title,
        },
    )
    .expect("the corner map");
    let profile = profile_svg(
        ("lap_time", &lap.path),
        Some(("curvature", &curv.path)),
        &ProfileOptions {
            title: format!(
                "{name}: lap_time {:.3} s vs curvature {:.3} s",
                lap.metrics.lap_time_s, curv.metrics.lap_time_s
            ),
            ..Default::default()
        },
    )
    .expect("the profile");
    std::fs::write(out.join("lap-time-corner.svg"), map).unwrap();
    std::fs::write(out.join("lap-time-profile.svg"), profile).unwrap();
    println!(
        "{name}: the lines are {apart:.2} m apart at s = {:.0} m (x {cx:.0}, y {cy:.0}); lap {:.3} s (lap_time) vs {:.3} s (curvature)",
        lap.path.s_m[far], lap.metrics.lap_time_s, curv.metrics.lap_time_s
    );
}
