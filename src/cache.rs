//! The result cache: content-addressed, bounded by bytes, single-flight.
//!
//! **Key.** blake3 over a canonical binary encoding of the *checked* inputs — every track
//! point's `f64` bits in order, every vehicle and option parameter (enums by name, absent
//! optionals tagged), a tag for the kind of job and [`ALGORITHM_VERSION`] — so equal inputs hit,
//! different inputs never collide (short of a blake3 collision), and a new algorithm never
//! serves stale results. Output selection (`include`) is not part of the key: it filters an
//! entry. What an optimization's speed stage filled for it is ([`crate::pipeline::Detail`]:
//! a result without the paths answers fewer parts, so it is another entry).
//!
//! **Entries.** A value is stored once behind an [`Arc`] and shared by every hit; its size
//! ([`Weighted::weight_bytes`]) counts against the byte budget, and the least recently used
//! entries are evicted to make room. A value larger than the whole budget is returned but
//! not stored.
//!
//! **Single flight.** The first request for a missing key computes it; identical requests that
//! arrive meanwhile wait for that computation ([`Lookup::Joined`]) instead of starting their
//! own. Errors are handed to the waiters but never stored. If the computing request is
//! cancelled (its client went away), a waiter takes over.

use std::collections::{BTreeMap, HashMap};
use std::future::Future;
use std::sync::{Arc, Mutex, MutexGuard};

use tokio::sync::watch;

use crate::options::{Options, OptionsParams};
use crate::pipeline::{Detail, Evaluand};
use crate::solution::SplineDoc;
use crate::track::{Line, Track, TrackPoint};
use crate::vehicle::Vehicle;

/// Version of the numerical algorithm, part of every key: bump it when the same input would
/// give a different result.
pub const ALGORITHM_VERSION: &str =
    concat!("raceline/", env!("CARGO_PKG_VERSION"), "/algorithm-12");

/// A 32-byte blake3 digest.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Digest(pub [u8; 32]);

impl Digest {
    /// The digest written by [`Digest::to_hex`], if `hex` is one.
    pub fn from_hex(hex: &str) -> Option<Digest> {
        let bytes = hex.as_bytes();
        if bytes.len() != 64 {
            return None;
        }
        let mut out = [0u8; 32];
        for (i, pair) in bytes.chunks(2).enumerate() {
            let text = std::str::from_utf8(pair).ok()?;
            out[i] = u8::from_str_radix(text, 16).ok()?;
        }
        Some(Digest(out))
    }

    /// Lower-case hex, 64 characters.
    pub fn to_hex(self) -> String {
        self.0.iter().map(|b| format!("{b:02x}")).collect()
    }
}

/// Canonical encoder: fixed-width little-endian numbers, length-prefixed strings, explicit
/// tags for optionals, so two different inputs never encode to the same bytes. The bytes
/// gather in a buffer that the hasher takes in large pieces (an update per 8-byte number
/// cost ~0.2 ms per Monza track; the digest is the same, blake3 being a stream).
struct Canonical {
    hasher: blake3::Hasher,
    buf: Vec<u8>,
}

/// [`Canonical`]'s buffer size before it is hashed.
const CANONICAL_BUFFER: usize = 1 << 16;

impl Canonical {
    fn new(domain: &str) -> Canonical {
        let mut c = Canonical {
            hasher: blake3::Hasher::new(),
            buf: Vec::with_capacity(CANONICAL_BUFFER),
        };
        c.str(ALGORITHM_VERSION);
        c.str(domain);
        c
    }
    fn bytes(&mut self, b: &[u8]) {
        if self.buf.len() + b.len() > CANONICAL_BUFFER {
            self.hasher.update(&self.buf);
            self.buf.clear();
        }
        if b.len() > CANONICAL_BUFFER {
            self.hasher.update(b);
        } else {
            self.buf.extend_from_slice(b);
        }
    }
    fn u64(&mut self, v: u64) {
        self.bytes(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.u64(v.to_bits());
    }
    fn str(&mut self, s: &str) {
        self.u64(s.len() as u64);
        self.bytes(s.as_bytes());
    }
    // The encoders below destructure every input struct without `..` or hash its whole serde
    // form: a field added to the core's inputs is part of the key without an edit here.
    fn track(&mut self, track: &Track) {
        // `Track`'s fields are private: its accessors are the whole of its state.
        self.u64(u64::from(track.is_closed()));
        let points = track.points();
        self.u64(points.len() as u64);
        for &TrackPoint {
            x_m,
            y_m,
            w_tr_right_m,
            w_tr_left_m,
        } in points
        {
            for v in [x_m, y_m, w_tr_right_m, w_tr_left_m] {
                self.f64(v);
            }
        }
    }
    /// A request section by its serde form: every field the struct has is in it, so the key
    /// cannot forget one (serde_json prints each f64 exactly, in the declaration order).
    fn serialized<T: serde::Serialize>(&mut self, value: &T) {
        match serde_json::to_vec(value) {
            Ok(bytes) => {
                self.u64(bytes.len() as u64);
                self.bytes(&bytes);
            }
            // unreachable for plain data; a key that cannot be made must not collide
            Err(e) => self.str(&format!("unserializable: {e}")),
        }
    }
    fn vehicle(&mut self, vehicle: &Vehicle) {
        self.serialized(vehicle.params());
    }
    fn spline(&mut self, spline: &SplineDoc) {
        let SplineDoc {
            degree,
            periodic,
            knots,
            control_points,
        } = spline;
        self.u64(*degree as u64);
        self.u64(u64::from(*periodic));
        self.u64(knots.len() as u64);
        for k in knots {
            self.f64(*k);
        }
        self.u64(control_points.len() as u64);
        for [x, y] in control_points {
            self.f64(*x);
            self.f64(*y);
        }
    }
    /// The options as resolved on `track`: a default step and the same step given explicitly
    /// are one key.
    fn options(&mut self, options: &Options, track: &Track) {
        let resolved = OptionsParams {
            step_m: Some(options.step_m(track)),
            ..options.params().clone()
        };
        self.serialized(&resolved);
    }
    fn finish(mut self) -> Digest {
        self.hasher.update(&self.buf);
        Digest(*self.hasher.finalize().as_bytes())
    }
}

/// A checked track with its [`track_hash`], hashed once: every key of a request reads the
/// digest instead of hashing the points again (the digest stands for them: a blake3 of the
/// track's canonical encoding).
#[derive(Debug, Clone, Copy)]
pub struct HashedTrack<'a> {
    track: &'a Track,
    hash: Digest,
}

impl<'a> HashedTrack<'a> {
    /// `track` and its [`track_hash`].
    pub fn new(track: &'a Track) -> HashedTrack<'a> {
        HashedTrack {
            track,
            hash: track_hash(track),
        }
    }

    /// `track` with its [`track_hash`] when known (a store keyed by it gave the track), else
    /// hashed now.
    pub fn known(track: &'a Track, hash: Option<Digest>) -> HashedTrack<'a> {
        match hash {
            Some(hash) => HashedTrack { track, hash },
            None => HashedTrack::new(track),
        }
    }

    /// The [`track_hash`].
    pub fn hash(&self) -> Digest {
        self.hash
    }
}

impl Canonical {
    fn hashed(&mut self, t: &HashedTrack<'_>) {
        self.bytes(&t.hash.0);
    }
}

/// Cache key of an optimization's line stage ([`crate::pipeline::LineStage`]): the track, what
/// the line reads of the vehicle ([`crate::pipeline::line_reads`]) and the options.
pub fn line_key(track: &HashedTrack<'_>, vehicle: &Vehicle, options: &Options) -> Digest {
    use crate::pipeline::{line_reads, LineReads};
    let mut c = Canonical::new("line stage");
    c.hashed(track);
    match line_reads(vehicle, options) {
        LineReads::Clearance(m) => c.f64(m),
        LineReads::Vehicle(v) => {
            c.f64(v.clearance_m());
            c.vehicle(v);
        }
    }
    c.options(options, track.track);
    c.finish()
}

/// Hash of a checked track's points alone: what a load balancer routes on for cache affinity.
pub fn track_hash(track: &Track) -> Digest {
    let mut c = Canonical::new("track");
    c.track(track);
    c.finish()
}

/// Key of a request's bytes: its route, its query's pairs (after the answer format was taken
/// out) and its body, as received. The same bytes on the same route are the same request, so
/// they name the same result ([`crate::cache`]'s answers by request, in the service).
pub fn request_key(route: &str, query: &[(String, String)], body: &[u8]) -> Digest {
    let mut c = Canonical::new("request");
    c.str(route);
    c.u64(query.len() as u64);
    for (k, v) in query {
        c.str(k);
        c.str(v);
    }
    c.u64(body.len() as u64);
    c.bytes(body);
    c.finish()
}

/// Hash of a checked line's points alone.
pub fn line_hash(line: &Line) -> Digest {
    let mut c = Canonical::new("line");
    let points = line.points();
    c.u64(points.len() as u64);
    for [x, y] in points {
        c.f64(*x);
        c.f64(*y);
    }
    c.finish()
}

/// Cache key of an optimization whose speed stage filled the members `detail` names.
pub fn optimize_key(
    track: &HashedTrack<'_>,
    vehicle: &Vehicle,
    options: &Options,
    detail: Detail,
) -> Digest {
    let mut c = Canonical::new("optimize");
    c.hashed(track);
    c.vehicle(vehicle);
    c.options(options, track.track);
    for member in detail.members() {
        c.u64(u64::from(member));
    }
    c.finish()
}

/// Hash of a spline document: degree, periodicity, knots and control points (f64 bits).
pub fn spline_hash(doc: &SplineDoc) -> Digest {
    let mut c = Canonical::new("spline");
    c.spline(doc);
    c.finish()
}

/// Hash of what an evaluation evaluates: [`line_hash`] or [`spline_hash`].
pub fn evaluand_hash(what: &Evaluand) -> Digest {
    match what {
        Evaluand::Points(line) => line_hash(line),
        Evaluand::Spline(doc) => spline_hash(doc),
    }
}

/// Cache key of an evaluation.
pub fn evaluate_key(
    what: &Evaluand,
    track: Option<&Track>,
    vehicle: &Vehicle,
    step_m: f64,
) -> Digest {
    let mut c = Canonical::new("evaluate");
    c.str(&evaluand_hash(what).to_hex());
    match track {
        None => c.u64(0),
        Some(t) => {
            c.u64(1);
            c.track(t);
        }
    }
    c.vehicle(vehicle);
    c.f64(step_m);
    c.finish()
}

/// A cached value's size in bytes, as charged against the budget.
pub trait Weighted {
    /// Approximate heap size, bytes.
    fn weight_bytes(&self) -> usize;
}

/// How a lookup was served.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lookup {
    /// Found in the cache.
    Hit,
    /// Computed by this request.
    Miss,
    /// Waited for an identical request's computation (single flight).
    Joined,
}

impl Lookup {
    /// `hit` or `miss` for the `x-raceline-cache` header: a joined request did not compute,
    /// so it is a hit.
    pub fn header_value(self) -> &'static str {
        match self {
            Lookup::Hit | Lookup::Joined => "hit",
            Lookup::Miss => "miss",
        }
    }
    /// `hit`, `miss` or `joined`, for metrics.
    pub fn as_str(self) -> &'static str {
        match self {
            Lookup::Hit => "hit",
            Lookup::Miss => "miss",
            Lookup::Joined => "joined",
        }
    }
}

type Shared<V, E> = Option<Result<Arc<V>, E>>;

enum Slot<V, E> {
    Ready {
        value: Arc<V>,
        weight: usize,
        last_used: u64,
    },
    Pending(watch::Receiver<Shared<V, E>>),
}

struct Inner<V, E> {
    slots: HashMap<Digest, Slot<V, E>>,
    /// The stored (ready) slots by their last use, oldest first: eviction takes the first
    /// in O(log n), not by scanning every slot under the lock.
    by_use: BTreeMap<u64, Digest>,
    bytes: usize,
    clock: u64,
}

impl<V, E> Inner<V, E> {
    /// Mark the stored value for `key` as used now and return it, if there is one.
    fn touch(&mut self, key: &Digest) -> Option<Arc<V>> {
        self.clock += 1;
        let now = self.clock;
        match self.slots.get_mut(key) {
            Some(Slot::Ready {
                value, last_used, ..
            }) => {
                self.by_use.remove(last_used);
                *last_used = now;
                self.by_use.insert(now, *key);
                Some(Arc::clone(value))
            }
            _ => None,
        }
    }

    /// Store `value` of `weight` bytes under `key` (no slot there), used now.
    fn store(&mut self, key: Digest, value: Arc<V>, weight: usize) {
        self.clock += 1;
        let last_used = self.clock;
        self.bytes += weight;
        self.by_use.insert(last_used, key);
        self.slots.insert(
            key,
            Slot::Ready {
                value,
                weight,
                last_used,
            },
        );
    }

    /// Remove the slot for `key`, keeping the byte count and the use order.
    fn remove(&mut self, key: &Digest) -> Option<Slot<V, E>> {
        let slot = self.slots.remove(key)?;
        if let Slot::Ready {
            weight, last_used, ..
        } = &slot
        {
            self.bytes -= weight;
            self.by_use.remove(last_used);
        }
        Some(slot)
    }
}

/// A byte-bounded, least-recently-used, single-flight cache.
pub struct Cache<V, E> {
    inner: Mutex<Inner<V, E>>,
    capacity_bytes: usize,
}

impl<V, E> std::fmt::Debug for Cache<V, E> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (entries, bytes) = self.usage();
        f.debug_struct("Cache")
            .field("entries", &entries)
            .field("bytes", &bytes)
            .field("capacity_bytes", &self.capacity_bytes)
            .finish()
    }
}

impl<V, E> Cache<V, E> {
    /// An empty cache holding at most `capacity_bytes` of values.
    pub fn new(capacity_bytes: usize) -> Cache<V, E> {
        Cache {
            inner: Mutex::new(Inner {
                slots: HashMap::new(),
                by_use: BTreeMap::new(),
                bytes: 0,
                clock: 0,
            }),
            capacity_bytes,
        }
    }

    fn lock(&self) -> MutexGuard<'_, Inner<V, E>> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// (stored entries, stored bytes).
    pub fn usage(&self) -> (usize, usize) {
        let inner = self.lock();
        (inner.by_use.len(), inner.bytes)
    }
}

impl<V, E> Cache<V, E> {
    /// The stored value for `key`, if there is one (not one being computed).
    pub fn get(&self, key: &Digest) -> Option<Arc<V>> {
        self.lock().touch(key)
    }
}

impl<V, E> Cache<V, E> {
    /// Drop the stored value for `key`, if there is one (a value being computed stays):
    /// what eviction does to it.
    pub fn evict(&self, key: &Digest) {
        let mut inner = self.lock();
        if matches!(inner.slots.get(key), Some(Slot::Ready { .. })) {
            inner.remove(key);
        }
    }
}

impl Weighted for crate::pipeline::LineStage {
    fn weight_bytes(&self) -> usize {
        crate::pipeline::LineStage::weight_bytes(self)
    }
}

/// A checked track as stored by hash: its points and flag.
impl Weighted for Track {
    fn weight_bytes(&self) -> usize {
        std::mem::size_of_val(self.points()) + 64
    }
}

/// How many times [`Cache::get_or_compute_unless`] passes over a joined computation's error
/// to compute (or join) again: a few flights in a row, never a loop.
pub const REJOINS: usize = 3;

impl<V: Weighted, E: Clone> Cache<V, E> {
    /// The value for `key`: a stored one, the result of an identical computation in flight,
    /// or `compute()`'s, which is then stored if it succeeded.
    pub async fn get_or_compute<F, Fut>(
        &self,
        key: Digest,
        compute: F,
    ) -> (Result<Arc<V>, E>, Lookup)
    where
        F: FnOnce() -> Fut,
        Fut: Future<Output = Result<V, E>>,
    {
        self.get_or_compute_unless(key, compute, |_| false).await
    }

    /// [`Cache::get_or_compute`], but an error of a computation this call joined for which
    /// `rejoin` holds (another request's deadline, where this one's has time left) is not
    /// taken: the call computes, or joins a newer computation, again, up to [`REJOINS`]
    /// times.
    pub async fn get_or_compute_unless<F, Fut, R>(
        &self,
        key: Digest,
        compute: F,
        rejoin: R,
    ) -> (Result<Arc<V>, E>, Lookup)
    where
        F: FnOnce() -> Fut,
        Fut: Future<Output = Result<V, E>>,
        R: Fn(&E) -> bool,
    {
        let mut compute = Some(compute);
        let mut rejoins = 0;
        loop {
            let step = {
                let mut inner = self.lock();
                match inner.touch(&key) {
                    Some(value) => Step::Hit(value),
                    // not stored: being computed, or absent
                    None => match inner.slots.get(&key) {
                        Some(Slot::Pending(rx)) => Step::Wait(rx.clone()),
                        _ => {
                            let (tx, rx) = watch::channel(None);
                            inner.slots.insert(key, Slot::Pending(rx));
                            Step::Lead(tx)
                        }
                    },
                }
            };
            match step {
                Step::Hit(value) => return (Ok(value), Lookup::Hit),
                Step::Lead(tx) => {
                    let Some(compute) = compute.take() else {
                        unreachable!("a request leads at most one computation")
                    };
                    let mut guard = PendingGuard {
                        cache: self,
                        key,
                        armed: true,
                    };
                    let result = compute().await.map(Arc::new);
                    guard.armed = false;
                    self.complete(key, &result);
                    tx.send_replace(Some(result.clone()));
                    return (result, Lookup::Miss);
                }
                Step::Wait(mut waiting) => {
                    let outcome = match waiting.wait_for(Option::is_some).await {
                        Ok(shared) => shared.clone(),
                        Err(_) => None,
                    };
                    match outcome {
                        Some(Err(e)) if rejoins < REJOINS && rejoin(&e) => rejoins += 1,
                        Some(result) => return (result, Lookup::Joined),
                        None => {}
                    }
                    // The computing request was cancelled before it finished, or its error
                    // is not this call's to take: try again, possibly computing ourselves.
                }
            }
        }
    }

    fn complete(&self, key: Digest, result: &Result<Arc<V>, E>) {
        let mut inner = self.lock();
        inner.remove(&key);
        let Ok(value) = result else { return };
        let weight = value.weight_bytes();
        if weight > self.capacity_bytes {
            return;
        }
        // the least recently used first
        while inner.bytes + weight > self.capacity_bytes {
            let Some((_, &victim)) = inner.by_use.first_key_value() else {
                break;
            };
            inner.remove(&victim);
        }
        inner.store(key, Arc::clone(value), weight);
    }
}

enum Step<V, E> {
    Hit(Arc<V>),
    Lead(watch::Sender<Shared<V, E>>),
    Wait(watch::Receiver<Shared<V, E>>),
}

/// Removes a pending slot whose computation was dropped half-way, so waiters retry.
struct PendingGuard<'a, V, E> {
    cache: &'a Cache<V, E>,
    key: Digest,
    armed: bool,
}

impl<V, E> Drop for PendingGuard<'_, V, E> {
    fn drop(&mut self) {
        if self.armed {
            let mut inner = self.cache.inner.lock().unwrap_or_else(|e| e.into_inner());
            if matches!(inner.slots.get(&self.key), Some(Slot::Pending(_))) {
                inner.slots.remove(&self.key);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    struct Blob(usize);
    impl Weighted for Blob {
        fn weight_bytes(&self) -> usize {
            self.0
        }
    }

    fn key(i: u8) -> Digest {
        Digest([i; 32])
    }

    /// A valid value of `field` other than its default, by its kind.
    fn other_value(field: &crate::schema::Field, default: &serde_json::Value) -> serde_json::Value {
        use crate::schema::Kind;
        use serde_json::json;
        match &field.kind {
            Kind::Number { range, .. } => {
                let r = range.clone().unwrap_or(0.0..=100.0);
                json!(r.start() + 0.37 * (r.end() - r.start()))
            }
            Kind::Count { range } => json!((range.start() + range.end()) / 2),
            Kind::Choice(names) => {
                let other = names.iter().find(|n| Some(**n) != default.as_str());
                json!(other.copied().unwrap_or_default())
            }
            Kind::Section => json!({"s_start_m": 10.0, "s_end_m": 200.0}),
            Kind::Limits { .. } => {
                json!([{"s_start_m": 10.0, "s_end_m": 200.0, "left_m": 1.0, "right_m": -1.0}])
            }
            Kind::Spline => {
                let n = 12;
                let cps: Vec<[f64; 2]> = (0..n)
                    .map(|i| {
                        let a = i as f64 * std::f64::consts::TAU / n as f64;
                        [100.0 * a.cos(), 100.0 * a.sin()]
                    })
                    .collect();
                let knots: Vec<f64> = (0..=n).map(|i| i as f64 * 52.0).collect();
                json!({"degree": 3, "periodic": true, "knots": knots, "control_points": cps})
            }
        }
    }

    /// A circle of radius 100 m, 10 m wide.
    fn circle() -> Track {
        Track::new(
            (0..40)
                .map(|i| {
                    let a = i as f64 * std::f64::consts::TAU / 40.0;
                    TrackPoint {
                        x_m: 100.0 * a.cos(),
                        y_m: 100.0 * a.sin(),
                        w_tr_right_m: 5.0,
                        w_tr_left_m: 5.0,
                    }
                })
                .collect(),
        )
        .unwrap()
    }

    #[test]
    fn every_field_of_the_vehicle_and_the_options_changes_the_key() {
        use crate::schema::{decode_section, Params};
        use crate::vehicle::VehicleParams;
        let track = circle();
        let key = |v: VehicleParams, p: OptionsParams| {
            optimize_key(
                &HashedTrack::new(&track),
                &Vehicle::new(v).unwrap(),
                &Options::new(p).unwrap(),
                Detail::ALL,
            )
        };
        let base = key(VehicleParams::default(), OptionsParams::default());
        assert_eq!(
            base,
            key(VehicleParams::default(), OptionsParams::default())
        );
        // driven by the schema's tables: a field added to either is covered here unedited
        let defaults = OptionsParams::defaults();
        for field in OptionsParams::FIELDS {
            let value = other_value(field, &defaults[field.name]);
            let p: OptionsParams =
                decode_section(Some(serde_json::json!({ field.name: value }))).unwrap();
            assert_ne!(
                key(VehicleParams::default(), p),
                base,
                "options.{}",
                field.name
            );
        }
        let defaults = VehicleParams::defaults();
        for field in VehicleParams::FIELDS {
            let value = other_value(field, &defaults[field.name]);
            let v: VehicleParams =
                decode_section(Some(serde_json::json!({ field.name: value }))).unwrap();
            assert_ne!(
                key(v, OptionsParams::default()),
                base,
                "vehicle.{}",
                field.name
            );
        }
        // a default step and the same step given are one key
        let given = OptionsParams {
            step_m: Some(Options::default().step_m(&track)),
            ..Default::default()
        };
        assert_eq!(key(VehicleParams::default(), given), base);
        // a result with other members filled is another entry
        let members = Detail::ALL.members();
        for i in 0..members.len() {
            let mut m = members;
            m[i] = false;
            let detail = Detail {
                path: m[0],
                reference: m[1],
                reference_path: m[2],
                spline: m[3],
            };
            let other = optimize_key(
                &HashedTrack::new(&track),
                &Vehicle::default(),
                &Options::default(),
                detail,
            );
            assert_ne!(other, base, "detail member {i}");
        }
    }

    /// The curvature line a lap-time request starts from is keyed by what the curvature
    /// objective reads: every option declared `only "lap_time"` leaves its key alone, and
    /// every other option changes it. Driven by the schema's table, so an option added there
    /// is covered unedited.
    #[test]
    fn only_the_options_the_curvature_objective_reads_key_a_lap_time_requests_curvature_line() {
        use crate::pipeline::{curvature_problem, Problem};
        use crate::schema::{decode_section, Params};
        let track = circle();
        let curvature_key = |mut options: serde_json::Value| {
            options["objective"] = serde_json::json!("lap_time");
            let problem = Problem {
                track: track.clone(),
                vehicle: Vehicle::default(),
                options: Options::new(decode_section(Some(options)).unwrap()).unwrap(),
            };
            let curvature = curvature_problem(&problem).unwrap();
            line_key(
                &HashedTrack::new(&curvature.track),
                &curvature.vehicle,
                &curvature.options,
            )
        };
        let base = curvature_key(serde_json::json!({}));
        let defaults = OptionsParams::defaults();
        let mut lap_time_only = 0;
        for field in OptionsParams::FIELDS
            .iter()
            .filter(|f| f.name != "objective")
        {
            let value = other_value(field, &defaults[field.name]);
            let key = curvature_key(serde_json::json!({ field.name: value }));
            assert_eq!(
                field.only == Some("lap_time"),
                field.text().starts_with("With the lap-time objective"),
                "options.{}: its declaration and its documentation say the same",
                field.name
            );
            if field.only == Some("lap_time") {
                lap_time_only += 1;
                assert_eq!(
                    key, base,
                    "options.{} is read only by the lap-time loop",
                    field.name
                );
            } else {
                assert_ne!(
                    key, base,
                    "options.{} shapes the curvature line",
                    field.name
                );
            }
        }
        assert!(
            lap_time_only >= 3,
            "the lap-time loop's own options are declared so"
        );
        let objectives = crate::options::Objective::NAMES;
        assert!(OptionsParams::FIELDS
            .iter()
            .all(|f| f.only.is_none_or(|o| objectives.contains(&o))));
    }

    #[tokio::test]
    async fn second_lookup_hits_the_same_arc() {
        let cache: Cache<Blob, ()> = Cache::new(100);
        let (a, la) = cache
            .get_or_compute(key(1), || async { Ok(Blob(10)) })
            .await;
        let (b, lb) = cache
            .get_or_compute(key(1), || async { panic!("must not recompute") })
            .await;
        assert_eq!((la, lb), (Lookup::Miss, Lookup::Hit));
        assert!(Arc::ptr_eq(&a.unwrap(), &b.unwrap()));
        assert_eq!(cache.usage(), (1, 10));
    }

    #[tokio::test]
    async fn evicts_least_recently_used_to_stay_within_bytes() {
        let cache: Cache<Blob, ()> = Cache::new(25);
        for i in 1..=2 {
            let _ = cache
                .get_or_compute(key(i), || async { Ok(Blob(10)) })
                .await;
        }
        let _ = cache
            .get_or_compute(key(1), || async { Ok(Blob(10)) })
            .await; // touch 1
        let _ = cache
            .get_or_compute(key(3), || async { Ok(Blob(10)) })
            .await; // evicts 2
        assert_eq!(cache.usage(), (2, 20));
        let (_, l1) = cache
            .get_or_compute(key(1), || async { Ok(Blob(10)) })
            .await;
        let (_, l2) = cache
            .get_or_compute(key(2), || async { Ok(Blob(10)) })
            .await;
        assert_eq!((l1, l2), (Lookup::Hit, Lookup::Miss));
        let (_, big) = cache
            .get_or_compute(key(9), || async { Ok(Blob(1000)) })
            .await;
        assert_eq!(big, Lookup::Miss);
        assert!(cache.usage().1 <= 25);
    }

    /// Eviction follows the last use, whichever call used an entry (`get`, a hit of
    /// `get_or_compute`), over many entries; `evict` and the counts stay consistent with it.
    #[tokio::test]
    async fn eviction_takes_the_least_recently_used_of_many() {
        let cache: Cache<Blob, ()> = Cache::new(1000);
        for i in 0..100 {
            let _ = cache
                .get_or_compute(key(i), || async { Ok(Blob(10)) })
                .await;
        }
        assert_eq!(cache.usage(), (100, 1000));
        // use the even entries again, half of them each way
        for i in (0..100).step_by(2) {
            if i % 4 == 0 {
                assert!(cache.get(&key(i)).is_some());
            } else {
                let (_, lookup) = cache
                    .get_or_compute(key(i), || async { Ok(Blob(10)) })
                    .await;
                assert_eq!(lookup, Lookup::Hit);
            }
        }
        cache.evict(&key(1));
        assert_eq!(cache.usage(), (99, 990));
        // 50 new entries: 1 fits where 1 was, 49 evict the other odd ones, oldest first
        for i in 100..150 {
            let _ = cache
                .get_or_compute(key(i), || async { Ok(Blob(10)) })
                .await;
        }
        assert_eq!(cache.usage(), (100, 1000));
        for i in 0..100 {
            assert_eq!(cache.get(&key(i)).is_some(), i % 2 == 0, "entry {i}");
        }
    }

    #[tokio::test]
    async fn errors_are_shared_but_not_stored() {
        let cache: Cache<Blob, &'static str> = Cache::new(100);
        let (r, _) = cache.get_or_compute(key(1), || async { Err("nope") }).await;
        assert_eq!(r.err(), Some("nope"));
        let (r, l) = cache.get_or_compute(key(1), || async { Ok(Blob(1)) }).await;
        assert!(r.is_ok());
        assert_eq!(l, Lookup::Miss);
    }

    #[tokio::test]
    async fn concurrent_identical_lookups_compute_once() {
        let cache: Arc<Cache<Blob, ()>> = Arc::new(Cache::new(100));
        let runs = Arc::new(AtomicUsize::new(0));
        let (release, gate) = watch::channel(false);
        let tasks: Vec<_> = (0..8)
            .map(|_| {
                let (cache, runs, mut gate) = (Arc::clone(&cache), Arc::clone(&runs), gate.clone());
                tokio::spawn(async move {
                    cache
                        .get_or_compute(key(7), || async move {
                            runs.fetch_add(1, Ordering::SeqCst);
                            let _ = gate.wait_for(|open| *open).await;
                            Ok(Blob(1))
                        })
                        .await
                        .1
                })
            })
            .collect();
        tokio::task::yield_now().await;
        release.send_replace(true);
        let mut lookups = Vec::new();
        for t in tasks {
            lookups.push(t.await.unwrap());
        }
        assert_eq!(runs.load(Ordering::SeqCst), 1);
        assert_eq!(lookups.iter().filter(|l| **l == Lookup::Miss).count(), 1);
    }

    /// A joined computation's error that the waiter's `rejoin` holds (another request's
    /// deadline) is not its answer: it computes itself. A waiter that does not pass over it
    /// shares it, as before.
    #[tokio::test]
    async fn a_joined_error_the_waiter_passes_over_is_computed_again() {
        let cache: Arc<Cache<Blob, &'static str>> = Arc::new(Cache::new(100));
        let (release, gate) = watch::channel(false);
        let leader = {
            let (cache, mut gate) = (Arc::clone(&cache), gate.clone());
            tokio::spawn(async move {
                cache
                    .get_or_compute(key(9), || async move {
                        let _ = gate.wait_for(|open| *open).await;
                        Err("late")
                    })
                    .await
            })
        };
        tokio::task::yield_now().await;
        let waiter = |passes_over: bool| {
            let cache = Arc::clone(&cache);
            tokio::spawn(async move {
                cache
                    .get_or_compute_unless(
                        key(9),
                        || async { Ok(Blob(3)) },
                        move |e| passes_over && *e == "late",
                    )
                    .await
            })
        };
        let (again, shares) = (waiter(true), waiter(false));
        tokio::task::yield_now().await;
        release.send_replace(true);
        let (led, l) = leader.await.unwrap();
        assert_eq!((led.err(), l), (Some("late"), Lookup::Miss));
        let (shared, l) = shares.await.unwrap();
        assert_eq!((shared.err(), l), (Some("late"), Lookup::Joined));
        let (own, l) = again.await.unwrap();
        assert_eq!(l, Lookup::Miss);
        assert!(own.is_ok());
    }

    #[tokio::test]
    async fn a_cancelled_leader_hands_over_to_a_waiter() {
        let cache: Arc<Cache<Blob, ()>> = Arc::new(Cache::new(100));
        let leader = {
            let cache = Arc::clone(&cache);
            tokio::spawn(async move {
                cache
                    .get_or_compute(key(5), std::future::pending::<Result<Blob, ()>>)
                    .await
            })
        };
        tokio::task::yield_now().await;
        let waiter = {
            let cache = Arc::clone(&cache);
            tokio::spawn(async move {
                cache
                    .get_or_compute(key(5), || async { Ok(Blob(2)) })
                    .await
                    .1
            })
        };
        tokio::task::yield_now().await;
        leader.abort();
        assert_eq!(waiter.await.unwrap(), Lookup::Miss);
    }
}
