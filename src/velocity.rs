//! The quasi-steady-state velocity profile (FORMULATION.md §7).
//!
//! On stations `s_j` with curvature `κ_j` and segment lengths `Δs_j = s_{j+1} − s_j`:
//!
//! - speed limit `v_lim,j = min(v_max, sqrt(a_y,lim(κ_j) / |κ_j|))`, where `a_y,lim` is the
//!   left limit for `κ ≥ 0` and the right limit otherwise ([`Vehicle::lat_limit_mps2`]);
//! - longitudinal acceleration left over by the lateral load, for a limit `a_x,lim`:
//!   ellipse `a_x,avail = a_x,lim · sqrt(max(0, 1 − (v² |κ| / a_y,lim)²))`, diamond
//!   `a_x,avail = a_x,lim · max(0, 1 − v² |κ| / a_y,lim)`;
//! - forward pass `v_{j+1} = min(v_lim,{j+1}, sqrt(w))` with `w` from the trapezoidal rule
//!   on `v²`: `w = v_j² + Δs_j (a_acc,avail(v_j, κ_j) + a_acc,avail(sqrt(w), κ_{j+1}))`,
//!   solved in closed form; backward pass the same from `j` to `j − 1` over `Δs_{j−1}` with
//!   `a_brake`; the profile is the pointwise minimum of both. (FORMULATION.md §7 writes the
//!   explicit rule `v_j² + 2 a_avail(v_j, κ_j) Δs_j`, which is first order in the station
//!   spacing and ~0.5% slow at 3 m; see [`reachable_mps`].)
//! - `a_x,j = (v_{j+1}² − v_j²) / (2 Δs_j)`, segment time `Δt_j = 2 Δs_j / (v_j + v_{j+1})`
//!   (exact for constant acceleration), lap time `Σ Δt_j`.
//!
//! On a closed line both passes start at the bottleneck (the station with the smallest
//! `v_lim`) at its limit speed and go once around the loop. Both passes only ever rise above
//! that speed or are capped by limits that are at least as high, so the lap ends at the speed
//! it started with: one lap from the bottleneck is already periodic. Each pass runs as two
//! chains side by side, split at a slow station opposite the bottleneck, and corrected where
//! the split guessed the speed there too high: the same numbers, at twice the chains
//! (`closed_passes`).

use crate::vehicle::{Traction, Vehicle};

/// A velocity profile on the stations of a line ([`closed_profile`], [`open_profile`]).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Profile {
    /// Speed at each station, m/s.
    pub vx_mps: Vec<f64>,
    /// Longitudinal acceleration from station j to j+1 (wrapping), m/s².
    pub ax_mps2: Vec<f64>,
    /// Lap time, s.
    pub lap_time_s: f64,
}

/// Steady-state speed limit at curvature `kappa_radpm`:
/// `min(v_max, sqrt(a_y,lim(κ) / |κ|))` (`v_max` on a straight).
pub fn speed_limit_mps(kappa_radpm: f64, vehicle: &Vehicle) -> f64 {
    let v_max = vehicle.params().v_max_mps;
    let k = kappa_radpm.abs();
    if k > 0.0 {
        v_max.min((vehicle.lat_limit_mps2(kappa_radpm) / k).sqrt())
    } else {
        v_max
    }
}

/// Longitudinal acceleration available at speed `v_mps` on curvature `kappa_radpm` for the
/// longitudinal limit `a_x_lim_mps2` (acceleration or braking magnitude), with `r = v² |κ| /
/// a_y,lim`: ellipse `a_x,lim · sqrt(max(0, 1 − r²))`, diamond `a_x,lim · max(0, 1 − r)`.
pub fn available_long_accel_mps2(
    a_x_lim_mps2: f64,
    v_mps: f64,
    kappa_radpm: f64,
    vehicle: &Vehicle,
) -> f64 {
    available_at_load(
        a_x_lim_mps2,
        v_mps,
        lateral_load(kappa_radpm, vehicle),
        vehicle.params().traction,
    )
}

/// The lateral load per v² at curvature `kappa_radpm`, `|κ| / a_y,lim(κ)` (1/m²·s²): it does
/// not depend on the speed, so a QSS pass takes it once per station, off the chain through
/// the speeds (and off the divider the chain's roots share).
pub fn lateral_load(kappa_radpm: f64, vehicle: &Vehicle) -> f64 {
    kappa_radpm.abs() / vehicle.lat_limit_mps2(kappa_radpm)
}

/// The [`lateral_load`] of every station.
fn lateral_loads(kappa_radpm: &[f64], vehicle: &Vehicle) -> Vec<f64> {
    kappa_radpm
        .iter()
        .map(|&k| lateral_load(k, vehicle))
        .collect()
}

/// [`available_long_accel_mps2`] at the [`lateral_load`] `load`.
fn available_at_load(a_x_lim_mps2: f64, v_mps: f64, load: f64, traction: Traction) -> f64 {
    let r = v_mps * v_mps * load;
    match traction {
        Traction::Ellipse => a_x_lim_mps2 * (1.0 - r * r).max(0.0).sqrt(),
        Traction::Diamond => a_x_lim_mps2 * (1.0 - r).max(0.0),
    }
}

/// QSS profile on a closed line: stations `s_m` (increasing, `s_m[0] = 0`), curvature at each,
/// and the lap length (the segment from the last station back to the first is
/// `length_m - s_m[last]`).
///
/// # Panics
/// If `s_m` and `kappa_radpm` differ in length (a caller bug, not an input error).
pub fn closed_profile(
    s_m: &[f64],
    kappa_radpm: &[f64],
    length_m: f64,
    vehicle: &Vehicle,
) -> Profile {
    assert_eq!(s_m.len(), kappa_radpm.len(), "one curvature per station");
    let n = s_m.len();
    if n == 0 {
        return Profile::default();
    }
    let ds = closed_ds(s_m, length_m);
    let v_lim: Vec<f64> = kappa_radpm
        .iter()
        .map(|&k| speed_limit_mps(k, vehicle))
        .collect();
    let bottleneck = slowest(&v_lim);
    let split = split_station(&v_lim, bottleneck);
    let [forward, backward] = closed_passes(&v_lim, kappa_radpm, &ds, bottleneck, split, vehicle);

    let vx: Vec<f64> = forward
        .iter()
        .zip(&backward)
        .map(|(f, b)| f.min(*b))
        .collect();
    let (ax, lap_time_s) = accel_and_time(&vx, &ds, (0..n).map(|j| (j, (j + 1) % n)));
    Profile {
        vx_mps: vx,
        ax_mps2: ax,
        lap_time_s,
    }
}

/// QSS profile on an open segment of `M` stations: starts at `v_start_mps` (clipped to the
/// speed limit at the first station and to `[0, ∞)`), and, if given, must end at or below
/// `v_end_mps`. `ax_mps2` has `M` entries, the last repeating the one before (there is no
/// segment after the last station); `lap_time_s` is the time over the `M − 1` segments.
///
/// If the car cannot brake from `v_start_mps` in time for a corner ahead, the backward pass
/// lowers the start speed too: the profile is always within the limits.
///
/// # Panics
/// If `s_m` and `kappa_radpm` differ in length (a caller bug, not an input error).
pub fn open_profile(
    s_m: &[f64],
    kappa_radpm: &[f64],
    v_start_mps: f64,
    v_end_mps: Option<f64>,
    vehicle: &Vehicle,
) -> Profile {
    assert_eq!(s_m.len(), kappa_radpm.len(), "one curvature per station");
    let m = s_m.len();
    if m == 0 {
        return Profile::default();
    }
    let ds: Vec<f64> = s_m.windows(2).map(|w| w[1] - w[0]).collect();
    let v_lim: Vec<f64> = kappa_radpm
        .iter()
        .map(|&k| speed_limit_mps(k, vehicle))
        .collect();
    let p = vehicle.params();

    let mut forward = v_lim.clone();
    forward[0] = forward[0].min(v_start_mps.max(0.0));
    let mut backward = v_lim;
    if let Some(v_end) = v_end_mps {
        backward[m - 1] = backward[m - 1].min(v_end.max(0.0));
    }
    let forward_steps = (0..m - 1).map(|j| (j, j + 1, ds[j]));
    let backward_steps = (1..m).rev().map(|j| (j, j - 1, ds[j - 1]));
    sweep_both(
        [&mut forward, &mut backward],
        kappa_radpm,
        forward_steps.zip(backward_steps),
        [p.accel_mps2, p.brake_mps2],
        vehicle,
    );

    let vx: Vec<f64> = forward
        .iter()
        .zip(&backward)
        .map(|(f, b)| f.min(*b))
        .collect();
    let (mut ax, time_s) = accel_and_time(&vx, &ds, (0..m - 1).map(|j| (j, j + 1)));
    ax.push(ax.last().copied().unwrap_or(0.0));
    Profile {
        vx_mps: vx,
        ax_mps2: ax,
        lap_time_s: time_s,
    }
}

/// The segment lengths of a closed line: `Δs_j = s_{j+1} − s_j`, the last back to the start.
fn closed_ds(s_m: &[f64], length_m: f64) -> Vec<f64> {
    let n = s_m.len();
    (0..n)
        .map(|j| {
            if j + 1 < n {
                s_m[j + 1] - s_m[j]
            } else {
                length_m - s_m[j]
            }
        })
        .collect()
}

/// The bottleneck: the (first) station of the smallest speed limit.
fn slowest(v_lim: &[f64]) -> usize {
    (0..v_lim.len())
        .min_by(|&a, &b| v_lim[a].total_cmp(&v_lim[b]))
        .unwrap_or(0)
}

/// Laps shorter than this run each pass as one chain.
const SPLIT_MIN_STATIONS: usize = 64;

/// Where a closed lap's passes split in two: the slowest station in the half of the lap
/// opposite the bottleneck (a hairpin, where both passes usually arrive at the limit speed),
/// or none on a short lap.
fn split_station(v_lim: &[f64], bottleneck: usize) -> Option<usize> {
    let n = v_lim.len();
    if n < SPLIT_MIN_STATIONS {
        return None;
    }
    (n / 4..n - n / 4)
        .map(|d| (bottleneck + d) % n)
        .min_by(|&a, &b| v_lim[a].total_cmp(&v_lim[b]))
}

/// One chain of a QSS pass: the speed it carries at station `from`, the steps it has left,
/// and its direction (forward, with the acceleration limit, or backward, with braking).
struct Chain {
    v: f64,
    from: usize,
    left: usize,
    forward: bool,
}

/// Both passes of a closed lap from the bottleneck `b`, each once around (the bottleneck is
/// never rewritten), as `[forward, backward]`. With a `split` station `s`, each pass runs as
/// two chains side by side, one from `b` up to `s` and one from `s` (at its speed limit) on
/// to `b`: four chains of square roots hide each other's latency, where two did. The first
/// chain then reaches `s` with the pass's true speed there; if that is below the limit (the
/// second chain started too fast), the pass is stepped on from `s` until it meets the
/// second chain's speeds exactly: from there on they are the same numbers. So the passes are
/// bit for bit those of one chain each (tested).
fn closed_passes(
    v_lim: &[f64],
    kappa_radpm: &[f64],
    ds: &[f64],
    b: usize,
    split: Option<usize>,
    vehicle: &Vehicle,
) -> [Vec<f64>; 2] {
    let n = v_lim.len();
    let p = vehicle.params();
    let next = |j: usize| if j + 1 == n { 0 } else { j + 1 };
    let prev = |j: usize| if j == 0 { n - 1 } else { j - 1 };
    let mut out = [v_lim.to_vec(), v_lim.to_vec()];
    let load = lateral_loads(kappa_radpm, vehicle);
    let traction = p.traction;
    // one step of a chain: the next station's speed, written to its pass and carried on
    let step = |c: &mut Chain, out: &mut [Vec<f64>; 2]| {
        let (to, d, a, lane) = if c.forward {
            let to = next(c.from);
            (to, ds[c.from], p.accel_mps2, 0)
        } else {
            let to = prev(c.from);
            (to, ds[to], p.brake_mps2, 1)
        };
        let r = reachable_at_loads(c.v, [load[c.from], load[to]], d.max(0.0), a, traction);
        let v = v_lim[to].min(r);
        out[lane][to] = v;
        c.v = v;
        c.from = to;
        c.left -= 1;
    };
    let s = split.filter(|&s| s != b && n > 2);
    // forward: b → s (writes b+1 ..= s), s → b (writes s+1 ..= b−1); backward mirrored
    let up = s.map_or(n - 1, |s| (s + n - b) % n);
    let down = s.map_or(n - 1, |s| (b + n - s) % n);
    let chain = |v: f64, from: usize, left: usize, forward: bool| Chain {
        v,
        from,
        left,
        forward,
    };
    let mut chains = [
        chain(v_lim[b], b, up, true),
        chain(v_lim[b], b, down, false),
        chain(
            s.map_or(0.0, |s| v_lim[s]),
            s.unwrap_or(b),
            n - 1 - up,
            true,
        ),
        chain(
            s.map_or(0.0, |s| v_lim[s]),
            s.unwrap_or(b),
            n - 1 - down,
            false,
        ),
    ];
    // the four side by side while all have steps left, without a test per chain
    let common = chains.iter().map(|c| c.left).min().unwrap_or(0);
    {
        let [f1, b1, f2, b2] = &mut chains;
        for _ in 0..common {
            step(f1, &mut out);
            step(b1, &mut out);
            step(f2, &mut out);
            step(b2, &mut out);
        }
    }
    while chains.iter().any(|c| c.left > 0) {
        for c in &mut chains {
            if c.left > 0 {
                step(c, &mut out);
            }
        }
    }
    if let Some(s) = s {
        // each pass's second chain, corrected from its true speed at `s` where it differs
        for (lane, forward) in [(0, true), (1, false)] {
            let mut c = chain(out[lane][s], s, usize::MAX, forward);
            if c.v == v_lim[s] {
                continue;
            }
            loop {
                let to = if forward { next(c.from) } else { prev(c.from) };
                if to == b {
                    break;
                }
                let before = out[lane][to];
                step(&mut c, &mut out);
                if c.v == before {
                    break;
                }
            }
        }
    }
    out
}

/// The two passes of the QSS recurrence on an open segment (a closed lap's are
/// [`closed_passes`]), forward (`v[0]`, with `a_x_lim_mps2[0]`) and backward (`v[1]`, with
/// `a_x_lim_mps2[1]`), over `steps`, pairs of (from, to, Δs) of each:
/// `v[to] = min(v[to], reachable_mps(...))`, where `v` holds the speed limits on entry (and
/// the start speed at the first `from`). Each pass is a chain of square roots through the
/// speed it carries; run side by side, one pass's latency hides the other's (each computes
/// what it computes alone).
fn sweep_both(
    v: [&mut [f64]; 2],
    kappa_radpm: &[f64],
    steps: impl Iterator<Item = ((usize, usize, f64), (usize, usize, f64))>,
    a_x_lim_mps2: [f64; 2],
    vehicle: &Vehicle,
) {
    let [fwd, bwd] = v;
    let load = lateral_loads(kappa_radpm, vehicle);
    let traction = vehicle.params().traction;
    let reach = |v: &[f64], (from, to, ds): (usize, usize, f64), a: f64| {
        reachable_at_loads(v[from], [load[from], load[to]], ds.max(0.0), a, traction)
    };
    for (f, b) in steps {
        let (rf, rb) = (
            reach(fwd, f, a_x_lim_mps2[0]),
            reach(bwd, b, a_x_lim_mps2[1]),
        );
        fwd[f.1] = fwd[f.1].min(rf);
        bwd[b.1] = bwd[b.1].min(rb);
    }
}

/// The speed reachable over `ds` from `v_from` at curvature `k_from` to a station of curvature
/// `k_to`, by the trapezoidal rule on `w = v²`, `dw/ds = 2 a_avail(w, κ)`:
/// `w_to = w_from + Δs (a_avail(w_from, κ_from) + a_avail(w_to, κ_to))`, solved in closed form
/// (a quadratic for the ellipse, linear for the diamond). The explicit rule
/// `w_to = w_from + 2 Δs a_avail(w_from, κ_from)` is first order: leaving an apex at its
/// lateral limit it has no acceleration for a whole step, and on a circuit at 3 m stations it
/// scored laps ~0.5% slower than the converged profile (docs/evaluate-fidelity.md).
pub fn reachable_mps(
    v_from: f64,
    k_from: f64,
    k_to: f64,
    ds: f64,
    a_x_lim_mps2: f64,
    vehicle: &Vehicle,
) -> f64 {
    reachable_at_loads(
        v_from,
        [lateral_load(k_from, vehicle), lateral_load(k_to, vehicle)],
        ds,
        a_x_lim_mps2,
        vehicle.params().traction,
    )
}

/// [`reachable_mps`] between stations of [`lateral_load`]s `[from, to]`.
fn reachable_at_loads(
    v_from: f64,
    loads: [f64; 2],
    ds: f64,
    a_x_lim_mps2: f64,
    traction: Traction,
) -> f64 {
    let c = v_from * v_from + ds * available_at_load(a_x_lim_mps2, v_from, loads[0], traction);
    let d = ds * a_x_lim_mps2;
    // the lateral load at `to` is w k
    let k = loads[1];
    let w = if k == 0.0 {
        c + d
    } else if c * k >= 1.0 {
        // at or past the lateral limit of `to` on `from`'s share alone: `to` adds nothing
        // (a_avail = 0 there) and its speed limit caps the result
        c
    } else {
        match traction {
            // w − c = d sqrt(1 − k²w²), w ≥ c: the larger root of
            // (1 + d²k²) w² − 2cw + c² − d² = 0
            // (the divisor's inverse does not depend on the speed: off the chain)
            Traction::Ellipse => {
                let dk2 = d * d * k * k;
                (c + d * (1.0 + dk2 - k * k * c * c).max(0.0).sqrt()) * (1.0 / (1.0 + dk2))
            }
            // w − c = d (1 − kw)
            Traction::Diamond => (c + d) * (1.0 / (1.0 + d * k)),
        }
    };
    w.max(0.0).sqrt()
}

/// `a_x` and the summed time over `segments` = (from, to) with `Δs = ds[from]`:
/// `a_x = (v_to² − v_from²) / (2 Δs)`, `Δt = 2 Δs / (v_from + v_to)`; a zero-length segment
/// (or one with both speeds zero) contributes no acceleration and no time.
fn accel_and_time(
    vx: &[f64],
    ds: &[f64],
    segments: impl Iterator<Item = (usize, usize)>,
) -> (Vec<f64>, f64) {
    let mut time_s = 0.0;
    let ax = segments
        .map(|(from, to)| {
            let (v0, v1, d) = (vx[from], vx[to], ds[from]);
            if d > 0.0 && v0 + v1 > 0.0 {
                time_s += 2.0 * d / (v0 + v1);
                (v1 * v1 - v0 * v0) / (2.0 * d)
            } else {
                0.0
            }
        })
        .collect();
    (ax, time_s)
}

#[cfg(test)]
mod tests {
    use std::f64::consts::{PI, TAU};

    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * b.abs().max(1.0)
    }

    /// Stations every `step` m on a circle of radius `r` (κ = ±1/r).
    fn circle(r: f64, n: usize, left: bool) -> (Vec<f64>, Vec<f64>, f64) {
        let length = TAU * r;
        let s = (0..n).map(|j| j as f64 * length / n as f64).collect();
        let k = if left { 1.0 / r } else { -1.0 / r };
        (s, vec![k; n], length)
    }

    /// A stadium: two straights of `straight` m joined by half circles of radius `r`,
    /// sampled every ~`step` m; returns stations, curvature, length.
    fn stadium(straight: f64, r: f64, step: f64) -> (Vec<f64>, Vec<f64>, f64) {
        let length = 2.0 * straight + TAU * r;
        let n = (length / step).round() as usize;
        let s: Vec<f64> = (0..n).map(|j| j as f64 * length / n as f64).collect();
        let kappa = s
            .iter()
            .map(|&si| {
                let t = si % (straight + PI * r);
                if t < straight {
                    0.0
                } else {
                    1.0 / r
                }
            })
            .collect();
        (s, kappa, length)
    }

    #[test]
    fn circle_oracle_speed_and_lap_time() {
        for (r, v_max) in [(50.0, 100.0), (2000.0, 100.0), (2000.0, 60.0)] {
            let car = Vehicle::with(|p| p.v_max_mps = v_max);
            let (s, k, length) = circle(r, 400, true);
            let profile = closed_profile(&s, &k, length, &car);
            let v = v_max.min((15.0 * r).sqrt());
            assert!(
                profile.vx_mps.iter().all(|&vj| close(vj, v, 1e-12)),
                "r = {r}"
            );
            assert!(profile.ax_mps2.iter().all(|a| a.abs() < 1e-9));
            assert!(close(profile.lap_time_s, TAU * r / v, 1e-12), "r = {r}");
        }
    }

    #[test]
    fn asymmetric_lateral_limits_pick_the_turn_side() {
        let car = Vehicle::with(|p| {
            p.lat_left_mps2 = 20.0;
            p.lat_right_mps2 = 5.0;
        });
        let (s, k, length) = circle(80.0, 200, true);
        let left = closed_profile(&s, &k, length, &car);
        assert!(close(left.vx_mps[7], (20.0f64 * 80.0).sqrt(), 1e-12));
        let (s, k, length) = circle(80.0, 200, false);
        let right = closed_profile(&s, &k, length, &car);
        assert!(close(right.vx_mps[7], (5.0f64 * 80.0).sqrt(), 1e-12));
        assert!(close(right.lap_time_s / left.lap_time_s, 2.0, 1e-12));
    }

    #[test]
    fn stadium_respects_the_longitudinal_limits() {
        let car = Vehicle::default();
        let (s, k, length) = stadium(800.0, 60.0, 2.0);
        let profile = closed_profile(&s, &k, length, &car);
        let p = car.params();
        let max_ax = profile.ax_mps2.iter().copied().fold(f64::MIN, f64::max);
        let min_ax = profile.ax_mps2.iter().copied().fold(f64::MAX, f64::min);
        assert!(
            max_ax <= p.accel_mps2 + 1e-9 && max_ax > 0.9 * p.accel_mps2,
            "{max_ax}"
        );
        assert!(
            min_ax >= -p.brake_mps2 - 1e-9 && min_ax < -0.9 * p.brake_mps2,
            "{min_ax}"
        );
        let v_corner = (15.0f64 * 60.0).sqrt();
        let v_top = profile.vx_mps.iter().copied().fold(0.0, f64::max);
        assert!(v_top > 2.0 * v_corner && v_top <= p.v_max_mps);
        for (j, (&v, &kj)) in profile.vx_mps.iter().zip(&k).enumerate() {
            assert!(v <= speed_limit_mps(kj, &car) + 1e-12, "station {j}");
        }
        // Braking takes a shorter distance than accelerating: the peak is past mid-straight.
        let peak = profile.vx_mps[..400]
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1));
        assert!(peak.unwrap().0 as f64 * 2.0 > 400.0);
    }

    #[test]
    fn diamond_is_slower_than_ellipse() {
        // Curvature that varies smoothly, so corners are entered and left under combined load
        // (on a stadium the car is at the corner limit or on a straight, and both agree).
        let length = 3000.0;
        let s: Vec<f64> = (0..1000).map(|j| j as f64 * 3.0).collect();
        let k: Vec<f64> = s
            .iter()
            .map(|x| 0.02 * (TAU * 4.0 * x / length).sin().powi(2))
            .collect();
        let ellipse = closed_profile(&s, &k, length, &Vehicle::default());
        let diamond = closed_profile(
            &s,
            &k,
            length,
            &Vehicle::with(|p| p.traction = Traction::Diamond),
        );
        assert!(diamond.lap_time_s > ellipse.lap_time_s);
        for (d, e) in diamond.vx_mps.iter().zip(&ellipse.vx_mps) {
            assert!(d <= &(e + 1e-12));
        }
        assert!(available_long_accel_mps2(10.0, 20.0, 0.02, &Vehicle::default()) > 0.0);
        let car = Vehicle::with(|p| p.traction = Traction::Diamond);
        assert!(close(
            available_long_accel_mps2(10.0, 10.0, 0.075, &car),
            5.0,
            1e-12
        ));
    }

    /// The passes split at any station are bit for bit the passes of one chain each: where
    /// the second chain starts at its limit speed and where it starts too fast (mid-straight,
    /// mid-corner), on a stadium and on a line of uneven curvature and spacing.
    #[test]
    fn split_passes_are_the_single_chain_passes_bit_for_bit() {
        let (s1, k1, l1) = stadium(300.0, 40.0, 3.0);
        // uneven: curvature of both signs and a varying station spacing
        let n = 500;
        let mut s2 = vec![0.0];
        for j in 1..n {
            s2.push(s2[j - 1] + 2.0 + (j as f64 * 0.37).sin());
        }
        let l2 = s2[n - 1] + 2.5;
        let k2: Vec<f64> = (0..n)
            .map(|j| 0.02 * (j as f64 * 0.05).sin() * (j as f64 * 0.013).cos().powi(3))
            .collect();
        for (s, k, length) in [(s1, k1, l1), (s2, k2, l2)] {
            for car in [Vehicle::default(), Vehicle::with(|p| p.brake_mps2 = 4.0)] {
                let n = s.len();
                let ds = closed_ds(&s, length);
                let v_lim: Vec<f64> = k.iter().map(|&k| speed_limit_mps(k, &car)).collect();
                let b = slowest(&v_lim);
                let one = closed_passes(&v_lim, &k, &ds, b, None, &car);
                let mut fixed_up = 0;
                for split in (0..n).step_by(7) {
                    let two = closed_passes(&v_lim, &k, &ds, b, Some(split), &car);
                    for lane in 0..2 {
                        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                        assert_eq!(bits(&two[lane]), bits(&one[lane]), "split {split}");
                    }
                    fixed_up += usize::from(one[0][split] < v_lim[split]);
                }
                assert!(
                    fixed_up > 0,
                    "some splits start their second chain too fast"
                );
            }
        }
    }

    #[test]
    fn closed_profile_is_periodic_under_a_cyclic_shift() {
        let (s, k, length) = stadium(500.0, 30.0, 2.5);
        let base = closed_profile(&s, &k, length, &Vehicle::default());
        let n = s.len();
        for shift in [1, 37, n / 2, n - 1] {
            let k_shifted: Vec<f64> = (0..n).map(|j| k[(j + shift) % n]).collect();
            let shifted = closed_profile(&s, &k_shifted, length, &Vehicle::default());
            assert!(
                close(shifted.lap_time_s, base.lap_time_s, 1e-12),
                "shift {shift}"
            );
            for j in 0..n {
                assert!(close(
                    shifted.vx_mps[j],
                    base.vx_mps[(j + shift) % n],
                    1e-12
                ));
            }
        }
        // Running the loop twice changes nothing: the lap end meets its start.
        let s2: Vec<f64> = (0..2 * n).map(|j| j as f64 * length / n as f64).collect();
        let k2: Vec<f64> = k.iter().chain(k.iter()).copied().collect();
        let twice = closed_profile(&s2, &k2, 2.0 * length, &Vehicle::default());
        assert!(close(twice.lap_time_s, 2.0 * base.lap_time_s, 1e-12));
    }

    #[test]
    fn open_profile_honours_start_and_end_speeds() {
        let car = Vehicle::default();
        let s: Vec<f64> = (0..201).map(|j| j as f64 * 2.0).collect();
        let k = vec![0.0; 201];
        let profile = open_profile(&s, &k, 10.0, Some(20.0), &car);
        assert_eq!(profile.vx_mps.len(), 201);
        assert_eq!(profile.ax_mps2.len(), 201);
        assert_eq!(profile.vx_mps[0], 10.0);
        assert!(close(profile.vx_mps[200], 20.0, 1e-12));
        assert_eq!(profile.ax_mps2[200], profile.ax_mps2[199]);
        // Accelerating from 10 m/s at 10 m/s²: v(s) = sqrt(100 + 20 s).
        assert!(close(
            profile.vx_mps[10],
            (100.0f64 + 20.0 * 20.0).sqrt(),
            1e-12
        ));
        let free = open_profile(&s, &k, 200.0, None, &car);
        assert_eq!(free.vx_mps[0], 100.0);
        assert!(free.vx_mps.iter().all(|&v| v == 100.0));
        assert!(close(free.lap_time_s, 4.0, 1e-12));
    }

    #[test]
    fn open_profile_brakes_for_a_corner_ahead() {
        let car = Vehicle::default();
        let s: Vec<f64> = (0..101).map(|j| j as f64).collect();
        let k: Vec<f64> = (0..101)
            .map(|j| if j >= 80 { 1.0 / 30.0 } else { 0.0 })
            .collect();
        let profile = open_profile(&s, &k, 100.0, None, &car);
        let v_corner = (15.0f64 * 30.0).sqrt();
        assert!(close(profile.vx_mps[80], v_corner, 1e-12));
        assert!(
            profile.vx_mps[0] < 100.0,
            "cannot brake from 100 m/s in 80 m at 20 m/s²"
        );
        assert!(profile.ax_mps2.iter().all(|&a| a >= -20.0 - 1e-9));
    }

    /// The closed form solves the trapezoidal rule it stands for, `w − c = Δs a_avail(w, κ_to)`
    /// with `c = v² + Δs a_avail(v, κ_from)`, for both traction models, and is capped by
    /// nothing but that equation (the passes cap it by the speed limit).
    #[test]
    fn a_step_solves_the_trapezoidal_rule_for_both_traction_models() {
        for car in [
            Vehicle::default(),
            Vehicle::with(|p| p.traction = Traction::Diamond),
        ] {
            for (v, k_from, k_to, ds) in [
                (20.0, 1.0 / 30.0, 1.0 / 40.0, 3.0),
                (15.0, 1.0 / 15.0, -1.0 / 60.0, 1.5),
                (40.0, 0.0, 0.004, 3.0),
                (60.0, 0.001, 0.0, 5.0),
            ] {
                let a = 10.0;
                let w = reachable_mps(v, k_from, k_to, ds, a, &car).powi(2);
                let c = v * v + ds * available_long_accel_mps2(a, v, k_from, &car);
                let rhs = ds * available_long_accel_mps2(a, w.sqrt(), k_to, &car);
                assert!(
                    close(w - c, rhs, 1e-9),
                    "{v} {k_from} {k_to}: {} vs {rhs}",
                    w - c
                );
                assert!(w > c);
            }
        }
    }

    #[test]
    fn empty_and_single_station_inputs_do_not_panic() {
        let car = Vehicle::default();
        assert_eq!(closed_profile(&[], &[], 0.0, &car).lap_time_s, 0.0);
        assert_eq!(open_profile(&[], &[], 1.0, None, &car).vx_mps.len(), 0);
        let one = closed_profile(&[0.0], &[0.0], 100.0, &car);
        assert!(close(one.lap_time_s, 1.0, 1e-12));
        let one = open_profile(&[0.0], &[0.0], 5.0, None, &car);
        assert_eq!(
            (one.vx_mps.clone(), one.ax_mps2.clone(), one.lap_time_s),
            (vec![5.0], vec![0.0], 0.0)
        );
    }
}
