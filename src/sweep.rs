//! Sweeps: one track and options, many vehicles. A sweep's variants are a grid (the
//! cartesian product of value lists of the vehicle's number fields) or an explicit list of
//! vehicles, each a change to a base vehicle, checked like any vehicle before work starts.
//!
//! Order: a grid's axes run in the schema's field order ([`VehicleParams::FIELDS`]), the
//! first slowest and the last fastest, whatever order the request names them in; a list
//! keeps its order. Variant `i` of a sweep is the `i`-th of that order on every wire.
//!
//! Which variants share a line: [`crate::pipeline::line_reads`], applied to a sweep's
//! variants by [`LineGroups`] (the CLI's and the service's sweeps alike).

use std::ops::RangeInclusive;

use serde_json::{Map, Value};

use crate::error::{Error, Result};
use crate::options::Options;
use crate::pipeline::line_reads;
use crate::schema::{decode_section, Kind, Params};
use crate::vehicle::{Vehicle, VehicleParams};

/// Default bound on the variants of one sweep (`raceline serve --max-sweep-variants`, and
/// the CLI's `sweep`).
pub const DEFAULT_MAX_VARIANTS: usize = 100_000;

/// The accepted range of `--max-sweep-variants`.
pub const MAX_VARIANTS_RANGE: RangeInclusive<usize> = 1..=10_000_000;

/// The values of one grid axis: a list, or `from` to `to` (inclusive, within a millionth of
/// a step) by `step`.
#[derive(Debug, Clone, PartialEq)]
pub enum Values {
    /// These values, in this order.
    List(Vec<f64>),
    /// `from, from + step, …` up to `to`.
    Range {
        /// First value.
        from: f64,
        /// Last value (reached when `to − from` is a whole number of steps).
        to: f64,
        /// Increment, > 0.
        step: f64,
    },
}

/// A grid axis: a number field of the vehicle and its values.
#[derive(Debug, Clone, PartialEq)]
pub struct Axis {
    /// The field's name ([`VehicleParams::FIELDS`]).
    pub name: &'static str,
    /// Its values, in order.
    pub values: Vec<f64>,
}

/// The checked variants of a sweep, in order, and the fields a grid varies.
#[derive(Debug, Clone, PartialEq)]
pub struct Variants {
    /// Each variant's vehicle.
    pub vehicles: Vec<Vehicle>,
    /// The fields the variants set: a grid's axes, or every field any listed variant names,
    /// in schema order.
    pub varied: Vec<&'static str>,
}

/// The vehicle fields a grid may vary: its number fields, in schema order.
pub fn number_fields() -> Vec<&'static str> {
    VehicleParams::FIELDS
        .iter()
        .filter(|f| matches!(f.kind, Kind::Number { .. }))
        .map(|f| f.name)
        .collect()
}

/// Round away the float noise of `from + k·step` (`12 + 3·0.1` is `12.3`, not
/// `12.300000000000001`): to 12 decimals, far below any bound's resolution.
fn tidy(x: f64) -> f64 {
    let r = (x * 1e12).round() / 1e12;
    if r.is_finite() {
        r
    } else {
        x
    }
}

impl Values {
    /// How many values, refused past `max` (before any is made). `field` names it in errors.
    fn count(&self, field: &str, max: usize) -> Result<usize> {
        let n = match self {
            Values::List(v) => {
                if let Some((i, &x)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
                    return Err(Error::not_finite(format!("{field}[{i}]"), x));
                }
                v.len()
            }
            &Values::Range { from, to, step } => {
                for (part, x) in [("from", from), ("to", to), ("step", step)] {
                    if !x.is_finite() {
                        return Err(Error::not_finite(format!("{field}.{part}"), x));
                    }
                }
                if step <= 0.0 {
                    return Err(Error::invalid(
                        field,
                        format!("step must be > 0, got {step}"),
                    ));
                }
                if to < from {
                    return Err(Error::invalid(
                        field,
                        format!("to ({to}) must be at least from ({from})"),
                    ));
                }
                let steps = ((to - from) / step + 1e-6).floor();
                if steps >= 1e15 {
                    usize::MAX
                } else {
                    steps as usize + 1
                }
            }
        };
        if n == 0 {
            return Err(Error::invalid(field, "needs at least one value"));
        }
        if n > max {
            return Err(too_many(field, n, max));
        }
        Ok(n)
    }

    fn expand(&self, n: usize) -> Vec<f64> {
        match self {
            Values::List(v) => v.clone(),
            &Values::Range { from, step, .. } => {
                (0..n).map(|k| tidy(from + k as f64 * step)).collect()
            }
        }
    }
}

fn too_many(field: &str, n: usize, max: usize) -> Error {
    let n = if n == usize::MAX {
        format!("more than {max}")
    } else {
        n.to_string()
    };
    Error::invalid(
        field,
        format!("{n} variants; at most {max} in one sweep (the server's --max-sweep-variants): split the sweep"),
    )
}

/// The axes of a grid, `(field name, values)` in any order: each a number field of the
/// vehicle, at most once, with at most `max` variants in all. Errors name `vary.<field>`.
pub fn grid(axes: Vec<(String, Values)>, max: usize) -> Result<Vec<(Axis, usize)>> {
    let numbers = number_fields();
    let mut out: Vec<(usize, Axis, usize)> = Vec::new();
    let mut total: usize = 1;
    for (name, values) in axes {
        let field = format!("vary.{name}");
        let Some(order) = VehicleParams::FIELDS.iter().position(|f| f.name == name) else {
            return Err(Error::invalid(
                field,
                format!(
                    "unknown vehicle field `{name}`; a grid varies {}",
                    numbers.join(", ")
                ),
            ));
        };
        let name = VehicleParams::FIELDS[order].name;
        if !numbers.contains(&name) {
            return Err(Error::invalid(
                field,
                format!("`{name}` is not a number; list it in `variants` to vary it"),
            ));
        }
        if out.iter().any(|(_, a, _)| a.name == name) {
            return Err(Error::invalid(field, "named twice"));
        }
        let n = values.count(&field, max)?;
        total = total.saturating_mul(n);
        if total > max {
            return Err(too_many("vary", total, max));
        }
        out.push((
            order,
            Axis {
                name,
                values: values.expand(n),
            },
            n,
        ));
    }
    if out.is_empty() {
        return Err(Error::invalid(
            "vary",
            format!("names no field; vary any of {}", numbers.join(", ")),
        ));
    }
    out.sort_by_key(|(order, _, _)| *order);
    Ok(out.into_iter().map(|(_, a, n)| (a, n)).collect())
}

/// One axis as the CLI writes it: `NAME=FROM:TO:STEP` or `NAME=V1,V2,…`.
pub fn axis_text(text: &str) -> Result<(String, Values)> {
    let field = "vary";
    let Some((name, spec)) = text.split_once('=') else {
        return Err(Error::invalid(
            field,
            format!("{text:?}: write NAME=FROM:TO:STEP or NAME=V1,V2,…"),
        ));
    };
    let number = |s: &str| {
        s.trim().parse::<f64>().map_err(|_| {
            Error::invalid(
                format!("vary.{name}"),
                format!("{s:?} is not a number (in {text:?})"),
            )
        })
    };
    let values = match spec.split(':').collect::<Vec<_>>()[..] {
        [from, to, step] => Values::Range {
            from: number(from)?,
            to: number(to)?,
            step: number(step)?,
        },
        [list] => Values::List(list.split(',').map(number).collect::<Result<_>>()?),
        _ => {
            return Err(Error::invalid(
                format!("vary.{name}"),
                format!("{spec:?}: write FROM:TO:STEP or V1,V2,…"),
            ))
        }
    };
    Ok((name.trim().to_string(), values))
}

/// The base vehicle's fields as a JSON object, for variants to change.
fn base_object(base: &VehicleParams) -> Map<String, Value> {
    match serde_json::to_value(base) {
        Ok(Value::Object(map)) => map,
        _ => Map::new(),
    }
}

/// `changes` applied to `base`, checked as a vehicle; an error names the field under
/// `prefix` (`vary.accel_mps2`, `variants[3].accel_mps2`) and the variant.
fn variant(
    base: &Map<String, Value>,
    changes: impl IntoIterator<Item = (String, Value)>,
    prefix: &str,
    index: usize,
) -> Result<Vehicle> {
    let mut object = base.clone();
    object.extend(changes);
    decode_section::<VehicleParams>(Some(Value::Object(object)))
        .and_then(Vehicle::new)
        .map_err(|e| {
            let field = match e.field().and_then(|f| f.strip_prefix("vehicle.")) {
                Some(rest) => format!("{prefix}.{rest}"),
                None => prefix.to_string(),
            };
            let reason = match &e {
                Error::InvalidInput { reason, .. } => reason.to_string(),
                other => other.to_string(),
            };
            Error::invalid(field, format!("variant {index}: {reason}"))
        })
}

/// A sweep's line groups, found variant by variant: variants whose line reads them alike
/// ([`line_reads`]) share one line stage. Groups are numbered in the order of their first
/// variants, so the first variant's is 0, and a variant starts a new group exactly when its
/// number is the count of groups met before it. The one grouping of the CLI's and the
/// service's sweeps ([`line_groups`] for all variants at once); the service asks chunk by
/// chunk, so a sweep the deadline ends early compares no more than it ran.
#[derive(Debug, Default)]
pub struct LineGroups {
    /// The first variant of each group, by number.
    first: Vec<usize>,
}

impl LineGroups {
    /// The group of `vehicles[i]` under `options`, of those met so far (`O(groups)`
    /// comparisons); asked again for the same variant, the same group.
    pub fn of(&mut self, vehicles: &[Vehicle], i: usize, options: &Options) -> usize {
        let reads = line_reads(&vehicles[i], options);
        let found = self
            .first
            .iter()
            .position(|&f| line_reads(&vehicles[f], options) == reads);
        found.unwrap_or_else(|| {
            self.first.push(i);
            self.first.len() - 1
        })
    }
}

/// The line group of each of `vehicles` under `options` ([`LineGroups`]), in order.
pub fn line_groups(vehicles: &[Vehicle], options: &Options) -> Vec<usize> {
    let mut groups = LineGroups::default();
    (0..vehicles.len())
        .map(|i| groups.of(vehicles, i, options))
        .collect()
}

/// Every variant of the grid `axes` ([`grid`]) on `base`, in the module's order.
pub fn grid_variants(base: &VehicleParams, axes: &[(Axis, usize)]) -> Result<Variants> {
    let base = base_object(base);
    let total: usize = axes.iter().map(|(_, n)| n).product();
    let mut vehicles = Vec::with_capacity(total);
    let mut index = vec![0usize; axes.len()];
    for i in 0..total {
        // mixed-radix digits of i, the last axis fastest
        let mut rest = i;
        for (k, (_, n)) in axes.iter().enumerate().rev() {
            index[k] = rest % n;
            rest /= n;
        }
        let changes = axes.iter().zip(&index).map(|((axis, _), &j)| {
            (
                axis.name.to_string(),
                serde_json::Number::from_f64(axis.values[j]).map_or(Value::Null, Value::Number),
            )
        });
        vehicles.push(variant(&base, changes, "vary", i)?);
    }
    Ok(Variants {
        vehicles,
        varied: axes.iter().map(|(a, _)| a.name).collect(),
    })
}

/// The refusal of a sweep with no variant, naming `field` (`variants`, or `vary` where the
/// variants come from a grid).
pub fn no_variants(field: &'static str) -> Error {
    Error::invalid(field, "a sweep needs at least one variant")
}

/// Every listed variant (each a partial vehicle object) on `base`, in order, at most `max`.
pub fn list_variants(base: &VehicleParams, list: Vec<Value>, max: usize) -> Result<Variants> {
    if list.is_empty() {
        return Err(no_variants("variants"));
    }
    if list.len() > max {
        return Err(too_many("variants", list.len(), max));
    }
    let base = base_object(base);
    let mut vehicles = Vec::with_capacity(list.len());
    let mut named: Vec<&'static str> = Vec::new();
    for (i, item) in list.into_iter().enumerate() {
        let field = format!("variants[{i}]");
        let Value::Object(changes) = item else {
            return Err(Error::invalid(field, "must be an object of vehicle fields"));
        };
        for k in changes.keys() {
            if let Some(f) = VehicleParams::field(k) {
                if !named.contains(&f.name) {
                    named.push(f.name);
                }
            }
        }
        vehicles.push(variant(&base, changes, &field, i)?);
    }
    let varied = VehicleParams::FIELDS
        .iter()
        .map(|f| f.name)
        .filter(|n| named.contains(n))
        .collect();
    Ok(Variants { vehicles, varied })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn range(from: f64, to: f64, step: f64) -> Values {
        Values::Range { from, to, step }
    }

    /// Variants share a line group when their line reads them alike: under the curvature
    /// objective their clearance (not the acceleration), under the lap-time objective the
    /// whole vehicle; groups are numbered in the order of their first variants.
    #[test]
    fn variants_share_a_line_group_when_their_line_reads_them_alike() {
        let axes = grid(
            vec![
                ("accel_mps2".into(), Values::List(vec![8.0, 9.0])),
                ("vehicle_width_m".into(), Values::List(vec![2.5, 2.0])),
            ],
            100,
        )
        .unwrap();
        let vehicles = grid_variants(Vehicle::default().params(), &axes)
            .unwrap()
            .vehicles;
        assert_eq!(line_groups(&vehicles, &Options::default()), [0, 1, 0, 1]);
        let lap_time = Options::new(crate::options::OptionsParams {
            objective: crate::options::Objective::LapTime,
            ..Default::default()
        })
        .unwrap();
        assert_eq!(line_groups(&vehicles, &lap_time), [0, 1, 2, 3]);
    }

    #[test]
    fn a_range_includes_its_end_and_has_no_float_noise() {
        let axes = grid(vec![("lat_left_mps2".into(), range(12.0, 13.0, 0.1))], 100).unwrap();
        assert_eq!(axes[0].1, 11);
        assert_eq!(axes[0].0.values[3], 12.3);
        assert_eq!(*axes[0].0.values.last().unwrap(), 13.0);
    }

    #[test]
    fn grid_axes_run_in_schema_order_with_the_last_fastest() {
        let axes = grid(
            vec![
                ("lat_left_mps2".into(), Values::List(vec![12.0, 18.0])),
                ("accel_mps2".into(), Values::List(vec![8.0, 9.0, 10.0])),
            ],
            100,
        )
        .unwrap();
        let v = grid_variants(&VehicleParams::default(), &axes).unwrap();
        assert_eq!(v.varied, ["accel_mps2", "lat_left_mps2"]);
        let pairs: Vec<(f64, f64)> = v
            .vehicles
            .iter()
            .map(|x| (x.params().accel_mps2, x.params().lat_left_mps2))
            .collect();
        assert_eq!(
            pairs,
            [
                (8., 12.),
                (8., 18.),
                (9., 12.),
                (9., 18.),
                (10., 12.),
                (10., 18.)
            ]
        );
        // the fields a grid does not name keep the base's values
        assert!(v.vehicles.iter().all(|x| x.params().brake_mps2 == 20.0));
    }

    #[test]
    fn a_grid_over_the_bound_is_refused_before_it_is_made() {
        let err = grid(
            vec![
                ("accel_mps2".into(), range(1.0, 100.0, 1.0)),
                ("brake_mps2".into(), range(1.0, 100.0, 1.0)),
            ],
            9_999,
        )
        .unwrap_err();
        assert_eq!(err.field(), Some("vary"));
        assert!(
            err.to_string().contains("10000 variants; at most 9999"),
            "{err}"
        );
        // a range too long to count is refused on its own axis
        let err = grid(vec![("accel_mps2".into(), range(0.0, 1e300, 1e-300))], 10).unwrap_err();
        assert_eq!(err.field(), Some("vary.accel_mps2"));
        let err = grid(vec![("accel_mps2".into(), range(1.0, 11.0, 1.0))], 10).unwrap_err();
        assert!(err.to_string().contains("11 variants"), "{err}");
        let err = grid(vec![("accel_mps2".into(), range(0.0, 1e300, 1e-300))], 10).unwrap_err();
        assert_eq!(err.field(), Some("vary.accel_mps2"));
        assert!(err.to_string().contains("more than 10 variants"), "{err}");
    }

    #[test]
    fn a_variant_out_of_bounds_names_the_axis_and_the_variant() {
        let axes = grid(
            vec![("accel_mps2".into(), Values::List(vec![5.0, -1.0]))],
            10,
        )
        .unwrap();
        let err = grid_variants(&VehicleParams::default(), &axes).unwrap_err();
        assert_eq!(err.field(), Some("vary.accel_mps2"));
        assert!(err.to_string().contains("variant 1"), "{err}");
        let err = list_variants(
            &VehicleParams::default(),
            vec![
                serde_json::json!({"traction": "diamond"}),
                serde_json::json!({"wheels": 4}),
            ],
            10,
        )
        .unwrap_err();
        assert_eq!(err.field(), Some("variants[1].wheels"));
    }

    #[test]
    fn only_number_fields_of_the_vehicle_form_a_grid() {
        for (name, field) in [("traction", "vary.traction"), ("step_m", "vary.step_m")] {
            let err = grid(vec![(name.into(), Values::List(vec![1.0]))], 10).unwrap_err();
            assert_eq!(err.field(), Some(field));
        }
        assert_eq!(grid(vec![], 10).unwrap_err().field(), Some("vary"));
        let err = grid(vec![("accel_mps2".into(), range(3.0, 2.0, 1.0))], 10).unwrap_err();
        assert!(err.to_string().contains("at least from"), "{err}");
    }

    /// `nan` and `inf` parse as numbers on the command line (and a library caller can pass
    /// them): an axis refuses them by the value's place, in the words of every non-finite
    /// input, before a variant is made (a listed NaN was "expected a number, got null").
    #[test]
    fn a_non_finite_value_on_an_axis_is_refused_by_its_place() {
        for (text, field, value) in [
            ("accel_mps2=nan:12:1", "vary.accel_mps2.from", f64::NAN),
            ("accel_mps2=8:inf:1", "vary.accel_mps2.to", f64::INFINITY),
            (
                "accel_mps2=8:12:-inf",
                "vary.accel_mps2.step",
                f64::NEG_INFINITY,
            ),
            ("accel_mps2=9,nan", "vary.accel_mps2[1]", f64::NAN),
        ] {
            let err = grid(vec![axis_text(text).unwrap()], 100).unwrap_err();
            assert_eq!(err.field(), Some(field), "{text}: {err}");
            assert_eq!(
                err.to_string(),
                Error::not_finite(field, value).to_string(),
                "{text}"
            );
        }
        let err = grid(vec![axis_text("accel_mps2=9,nan").unwrap()], 100).unwrap_err();
        assert!(
            err.to_string().ends_with("must be finite, got NaN"),
            "{err}"
        );
    }

    #[test]
    fn the_cli_spells_a_range_or_a_list() {
        assert_eq!(
            axis_text("accel_mps2=8:12:0.5").unwrap(),
            ("accel_mps2".into(), range(8.0, 12.0, 0.5))
        );
        assert_eq!(
            axis_text("v_max_mps=80,90").unwrap(),
            ("v_max_mps".into(), Values::List(vec![80.0, 90.0]))
        );
        assert!(axis_text("accel_mps2").is_err());
        assert!(axis_text("accel_mps2=8:x:1").is_err());
    }

    #[test]
    fn listed_variants_keep_their_order_and_name_what_they_vary() {
        let v = list_variants(
            &VehicleParams::default(),
            vec![
                serde_json::json!({"traction": "diamond"}),
                serde_json::json!({"accel_mps2": 7.0}),
            ],
            10,
        )
        .unwrap();
        assert_eq!(v.varied, ["accel_mps2", "traction"]);
        assert_eq!(v.vehicles[1].params().accel_mps2, 7.0);
        assert_eq!(
            v.vehicles[1].params().traction,
            crate::vehicle::Traction::Ellipse
        );
    }
}
