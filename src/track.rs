//! Track input: TUM's CSV (`# x_m,y_m,w_tr_right_m,w_tr_left_m`, or 3 columns x, y, total
//! width split evenly) and the same data as JSON. [`Track::new`] is the only way to get a
//! checked track. Also [`Line`]: a closed x/y line from another tool, for `evaluate`.
//!
//! Conventions (FORMULATION.md §1): points in driving order, first point not repeated (a
//! closing point equal to the first is dropped), widths measured along the local normal,
//! left/right relative to the driving direction.
//!
//! The CSV reader is deliberately lenient about layout and strict about content: lines that
//! start with `#` are comments (the last one that names the columns is the header), blank
//! lines are skipped, fields may be separated by `,`, `, ` or `;` (whitespace when neither
//! occurs), CRLF endings and a trailing separator are accepted; a row with the wrong number of
//! fields or a field that is not a number is an error naming its line number and text.
//! Self-crossing lines (Suzuka's figure-8) are valid: nothing here assumes a simple polygon.

use serde::{Deserialize, Serialize};

use crate::error::{num, Error, FieldPath, Result};

/// Two points closer than this, m, count as the same point: a closing point this close to the
/// first is dropped, and consecutive points this close are an error.
pub const MIN_POINT_SPACING_M: f64 = 1e-6;

/// The fewest points a closed track or line may have (after dropping a closing duplicate).
pub const MIN_POINTS: usize = 5;

/// A track whose tightest corners (the 1st percentile of the centre line's radius of
/// curvature) are at least this tight is full size: its length scale is 1, m.
pub const FULL_SIZE_RADIUS_M: f64 = 8.0;

/// The smallest length scale (a 1:100 model), so that scaled defaults stay in range.
pub const MIN_LENGTH_SCALE: f64 = 0.01;

/// Largest `|x|` or `|y|` of a point, m (10 000 km: projected coordinates such as UTM fit).
/// Coordinates are metres.
pub const MAX_COORDINATE_M: f64 = 1e7;

/// Longest centre line (or line) through the points, m: a circuit or road segment of at most
/// 100 km.
pub const MAX_LENGTH_M: f64 = 100_000.0;

/// Largest width to either side of the centre line, m: a track is at most 1 km wide.
pub const MAX_HALF_WIDTH_M: f64 = 500.0;

/// The most points a track or line may have.
pub const MAX_POINTS: usize = 100_000;

/// One raw track point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrackPoint {
    /// x on the centre line, m.
    pub x_m: f64,
    /// y on the centre line, m.
    pub y_m: f64,
    /// Distance to the right edge along the normal, m.
    pub w_tr_right_m: f64,
    /// Distance to the left edge along the normal, m.
    pub w_tr_left_m: f64,
}

/// A checked track: closed (a circuit, the default) or open (a road segment).
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    points: Vec<TrackPoint>,
    closed: bool,
    scale: f64,
    /// Length of the centre polyline, m (derived from the points once).
    length_m: f64,
}

fn closed_default() -> bool {
    true
}

/// The JSON document `{"points": [...], "closed": true}`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TrackDoc {
    points: Vec<TrackPoint>,
    #[serde(default = "closed_default")]
    closed: bool,
}

impl Track {
    /// Check `points` (field names in errors are `track.points[i].<name>`).
    ///
    /// Every number must be finite and both widths > 0; a last point within
    /// [`MIN_POINT_SPACING_M`] of the first is dropped; then at least [`MIN_POINTS`] must
    /// remain and no two consecutive points (last → first included) may be closer than
    /// [`MIN_POINT_SPACING_M`].
    pub fn new(points: Vec<TrackPoint>) -> Result<Track> {
        Track::with_closed(points, true)
    }

    /// An open track (a road segment that does not close): the same checks as
    /// [`Track::new`], except that the last point is never dropped and may lie anywhere.
    pub fn new_open(points: Vec<TrackPoint>) -> Result<Track> {
        Track::with_closed(points, false)
    }

    /// [`Track::new`] or [`Track::new_open`].
    pub fn with_closed(mut points: Vec<TrackPoint>, closed: bool) -> Result<Track> {
        check_point_count("track", points.len())?;
        for (i, p) in points.iter().enumerate() {
            let fields = [
                ("x_m", p.x_m),
                ("y_m", p.y_m),
                ("w_tr_right_m", p.w_tr_right_m),
                ("w_tr_left_m", p.w_tr_left_m),
            ];
            for (name, value) in fields {
                if !value.is_finite() {
                    return Err(Error::not_finite(
                        FieldPath::root("track").key("points").index(i).key(name),
                        value,
                    ));
                }
            }
            for (name, value) in &fields[..2] {
                check_coordinate(|| format!("track.points[{i}].{name}"), *value)?;
            }
            for (name, value) in &fields[2..] {
                if *value <= 0.0 {
                    return Err(Error::invalid(
                        FieldPath::root("track").key("points").index(i).key(name),
                        format!("must be > 0 m, got {value}"),
                    ));
                }
            }
        }
        let mut xy: Vec<[f64; 2]> = points.iter().map(|p| [p.x_m, p.y_m]).collect();
        let kept = if closed {
            closed_point_count("track", &xy)?
        } else {
            open_point_count("track", &xy)?
        };
        points.truncate(kept);
        xy.truncate(kept);
        // the length first: a track in millimetres is named as such, not by its widths
        let length_m = check_length("track", &xy, closed)?;
        for (i, p) in points.iter().enumerate() {
            for (name, value) in [
                ("w_tr_right_m", p.w_tr_right_m),
                ("w_tr_left_m", p.w_tr_left_m),
            ] {
                if value > MAX_HALF_WIDTH_M {
                    return Err(Error::invalid(
                        FieldPath::root("track").key("points").index(i).key(name),
                        format!(
                            "must be at most {MAX_HALF_WIDTH_M} m (a track is at most 1 km wide; \
                             widths are metres), got {}",
                            num(value)
                        ),
                    ));
                }
            }
        }
        let scale = length_scale(&xy, closed);
        Ok(Track {
            points,
            closed,
            scale,
            length_m,
        })
    }

    /// The track's length scale σ ∈ [0.01, 1]: 1 for a full-size circuit, below 1 for a
    /// scaled-down one, at or above its model scale (the F1TENTH copy of Monza, scaled by
    /// 0.077, has 0.19: its tightest corners are judged against 8 m, not against Monza's own).
    /// The defaults that are lengths (station step, control-point spacing, the adaptive knots'
    /// spacings and windows) are multiplied by it, so a small track gets a resolution on the
    /// order of its corners instead of a full-size circuit's. See [`length_scale`].
    pub fn length_scale(&self) -> f64 {
        self.scale
    }

    /// The length of the centre polyline through the points (closing segment included when
    /// closed), m.
    pub fn centre_length_m(&self) -> f64 {
        self.length_m
    }

    /// Whether the track is a closed circuit.
    pub fn is_closed(&self) -> bool {
        self.closed
    }

    /// The same points as an open road segment (or closed again).
    pub fn into_closed(self, closed: bool) -> Result<Track> {
        Track::with_closed(self.points, closed)
    }

    /// Parse TUM CSV text (4 columns, or 3 with total width); errors name the line number.
    ///
    /// Rows are `x_m,y_m,w_tr_right_m,w_tr_left_m`, or `x_m,y_m,w_total_m` with the total
    /// width split evenly into right and left; every row must have the same form as the first.
    /// Validation errors of [`Track::new`] also say which CSV line holds the point.
    pub fn from_csv(text: &str) -> Result<Track> {
        let mut points = Vec::new();
        let mut line_of_point = Vec::new();
        let mut columns = None;
        for (line_no, raw) in numbered_lines(text) {
            let Some(fields) = data_fields(raw) else {
                continue;
            };
            let wrong_count = |expected: &str| {
                Error::invalid(
                    "track.csv",
                    format!("line {line_no}: expected {expected}, got {:?}", raw.trim()),
                )
            };
            let n =
                match (columns, fields.len()) {
                    (None, n @ (3 | 4)) => n,
                    (None, _) => return Err(wrong_count(
                        "4 numbers (x_m,y_m,w_tr_right_m,w_tr_left_m) or 3 (x_m,y_m,total width)",
                    )),
                    (Some(n), m) if n == m => n,
                    (Some(4), _) => {
                        return Err(wrong_count(
                            "4 numbers (x_m,y_m,w_tr_right_m,w_tr_left_m) like the first data row",
                        ))
                    }
                    (Some(_), _) => {
                        return Err(wrong_count(
                            "3 numbers (x_m,y_m,total width) like the first data row",
                        ))
                    }
                };
            columns = Some(n);
            let mut v = [0.0; 4];
            for (slot, field) in v.iter_mut().zip(&fields) {
                *slot = parse_number("track.csv", line_no, field, raw, points.is_empty())?;
            }
            let (right, left) = if n == 4 {
                (v[2], v[3])
            } else {
                (0.5 * v[2], 0.5 * v[2])
            };
            points.push(TrackPoint {
                x_m: v[0],
                y_m: v[1],
                w_tr_right_m: right,
                w_tr_left_m: left,
            });
            line_of_point.push(line_no);
        }
        Track::new(points).map_err(|e| with_csv_line(e, &line_of_point))
    }

    /// Parse JSON `{"points": [{x_m, y_m, w_tr_right_m, w_tr_left_m}, ...]}`.
    ///
    /// Unknown fields are rejected; a malformed document is `invalid track: <serde's message>`.
    pub fn from_json(text: &str) -> Result<Track> {
        let doc: TrackDoc = serde_json::from_str(strip_bom(text))
            .map_err(|e| Error::invalid("track", e.to_string()))?;
        Track::with_closed(doc.points, doc.closed)
    }

    /// The checked points.
    pub fn points(&self) -> &[TrackPoint] {
        &self.points
    }
}

/// A checked closed line given as x/y points (first point not repeated).
#[derive(Debug, Clone, PartialEq)]
pub struct Line {
    points: Vec<[f64; 2]>,
}

impl Line {
    /// Check `points` (field names `line.points[i]`).
    ///
    /// Every coordinate finite; a last point within [`MIN_POINT_SPACING_M`] of the first is
    /// dropped; then at least [`MIN_POINTS`] must remain and no two consecutive points (last →
    /// first included) may be closer than [`MIN_POINT_SPACING_M`].
    pub fn new(mut points: Vec<[f64; 2]>) -> Result<Line> {
        check_point_count("line", points.len())?;
        for (i, p) in points.iter().enumerate() {
            for (name, value) in [("x_m", p[0]), ("y_m", p[1])] {
                if !value.is_finite() {
                    return Err(Error::not_finite(
                        FieldPath::root("line").key("points").index(i).key(name),
                        value,
                    ));
                }
                check_coordinate(|| format!("line.points[{i}]"), value)?;
            }
        }
        let kept = closed_point_count("line", &points)?;
        points.truncate(kept);
        check_length("line", &points, true)?;
        Ok(Line { points })
    }

    /// Parse a CSV whose `#` header names the columns (x_m, y_m picked by name), or without
    /// a header the first two columns.
    ///
    /// The header is the last `#` line that names both `x_m` and `y_m` (or `x` and `y`), so
    /// TUM's `# s_m,x_m,y_m,kappa_radpm,...`, a plain `# x_m,y_m` and f1tenth's racelines
    /// (two comment lines, then `# s_m; x_m; y_m; ...`) all work. A first row without a `#`
    /// whose fields are all non-numeric (such as `x,y,z`) is read as a header too. Columns
    /// other than x and y are ignored and need not be numbers.
    pub fn from_csv(text: &str) -> Result<Line> {
        let mut x_col = 0;
        let mut y_col = 1;
        let mut points = Vec::new();
        let mut line_of_point = Vec::new();
        for (line_no, raw) in numbered_lines(text) {
            let trimmed = raw.trim();
            if let Some(comment) = trimmed.strip_prefix('#') {
                if let Some((x, y)) = xy_columns(&split_fields(comment)) {
                    (x_col, y_col) = (x, y);
                }
                continue;
            }
            let Some(fields) = data_fields(raw) else {
                continue;
            };
            if points.is_empty() && fields.iter().all(|f| f.parse::<f64>().is_err()) {
                if let Some((x, y)) = xy_columns(&fields) {
                    (x_col, y_col) = (x, y);
                    continue;
                }
            }
            let needed = x_col.max(y_col) + 1;
            if fields.len() < needed {
                return Err(Error::invalid(
                    "line.csv",
                    format!(
                        "line {line_no}: expected at least {needed} columns (x in column {}, \
                         y in column {}), got {:?}",
                        x_col + 1,
                        y_col + 1,
                        trimmed
                    ),
                ));
            }
            let first = points.is_empty();
            let x = parse_number("line.csv", line_no, fields[x_col], raw, first)?;
            let y = parse_number("line.csv", line_no, fields[y_col], raw, first)?;
            points.push([x, y]);
            line_of_point.push(line_no);
        }
        Line::new(points).map_err(|e| with_csv_line(e, &line_of_point))
    }

    /// The points.
    pub fn points(&self) -> &[[f64; 2]] {
        &self.points
    }

    /// The length of the closed polyline through the points, m.
    pub fn length_m(&self) -> f64 {
        polyline_length(&self.points, true)
    }
}

/// The length of the polyline through `xy`, closing segment included when `closed`, m.
pub(crate) fn polyline_length(xy: &[[f64; 2]], closed: bool) -> f64 {
    let n = xy.len();
    let segs = if closed { n } else { n.saturating_sub(1) };
    (0..segs).map(|i| distance(xy[i], xy[(i + 1) % n])).sum()
}

/// At most [`MAX_POINTS`] points (`what` is `track` or `line`).
fn check_point_count(what: &str, n: usize) -> Result<()> {
    if n > MAX_POINTS {
        return Err(Error::invalid(
            format!("{what}.points"),
            format!(
                "has {n} points, at most {MAX_POINTS} are accepted; sample the line more coarsely"
            ),
        ));
    }
    Ok(())
}

/// `|value| ≤` [`MAX_COORDINATE_M`]; `field` names the coordinate (made only for the error).
pub(crate) fn check_coordinate(field: impl FnOnce() -> String, value: f64) -> Result<()> {
    if value.abs() > MAX_COORDINATE_M {
        return Err(Error::invalid(
            field(),
            format!(
                "coordinate {} m is beyond ±{MAX_COORDINATE_M:e} m; coordinates are metres \
                 (shift the track near the origin, or convert it to metres)",
                num(value)
            ),
        ));
    }
    Ok(())
}

/// The polyline through `xy` (closed or open) is at most [`MAX_LENGTH_M`] long; the message
/// says how far apart the points are, so that a track in millimetres is recognized. Returns
/// the length.
fn check_length(what: &str, xy: &[[f64; 2]], closed: bool) -> Result<f64> {
    let n = xy.len();
    let segs = if closed { n } else { n - 1 };
    let length = polyline_length(xy, closed);
    if length > MAX_LENGTH_M {
        return Err(Error::invalid(
            format!("{what}.points"),
            format!(
                "the {what} is {:.1} km long with points {:.1} m apart on average; at most {:.0} km \
                 is accepted, and coordinates are metres (a track in millimetres is 1000 times too long)",
                length / 1e3,
                length / segs as f64,
                MAX_LENGTH_M / 1e3
            ),
        ));
    }
    Ok(length)
}

/// The number of points to keep of a closed point sequence (`what` is `track` or `line`):
/// all, or all but the last when it repeats the first; errors if fewer than [`MIN_POINTS`]
/// remain or two consecutive points coincide.
fn closed_point_count(what: &str, xy: &[[f64; 2]]) -> Result<usize> {
    let mut n = xy.len();
    let closing_dropped = n >= 2 && distance(xy[0], xy[n - 1]) < MIN_POINT_SPACING_M;
    if closing_dropped {
        n -= 1;
    }
    if n < MIN_POINTS {
        let note = if closing_dropped {
            " (after dropping the last point, which repeats the first)"
        } else {
            ""
        };
        return Err(Error::invalid(
            format!("{what}.points"),
            format!("a closed {what} needs at least {MIN_POINTS} points, got {n}{note}"),
        ));
    }
    for i in 0..n {
        let j = (i + 1) % n;
        let d = distance(xy[i], xy[j]);
        if d < MIN_POINT_SPACING_M {
            return Err(Error::invalid(
                format!("{what}.points[{j}]"),
                format!(
                    "is {d:e} m from {what}.points[{i}]; consecutive points must be at least \
                     {MIN_POINT_SPACING_M:e} m apart (remove the duplicate)"
                ),
            ));
        }
    }
    Ok(n)
}

/// An open line keeps every point: at least [`MIN_POINTS`], consecutive ones distinct.
fn open_point_count(what: &str, xy: &[[f64; 2]]) -> Result<usize> {
    let n = xy.len();
    if n < MIN_POINTS {
        return Err(Error::invalid(
            format!("{what}.points"),
            format!("an open {what} needs at least {MIN_POINTS} points, got {n}"),
        ));
    }
    for i in 0..n - 1 {
        let d = distance(xy[i], xy[i + 1]);
        if d < MIN_POINT_SPACING_M {
            return Err(Error::invalid(
                format!("{what}.points[{}]", i + 1),
                format!(
                    "is {d:e} m from {what}.points[{i}]; consecutive points must be at least \
                     {MIN_POINT_SPACING_M:e} m apart (remove the duplicate)"
                ),
            ));
        }
    }
    Ok(n)
}

/// The length scale of a centre line (closed or open): `min(1, r₁ / FULL_SIZE_RADIUS_M)`,
/// clamped to [`MIN_LENGTH_SCALE`], where `r₁` is the 1st percentile of the radius of the
/// circle through points `i − k, i, i + k` (k = max(2, N/500), so the chords span a few
/// sample spacings whatever the density; the circle is exact on a circular arc).
///
/// A tight corner is what sets the resolution a line needs. The 20 TUM circuits have
/// r₁ = 12.7–27.7 m (Berlin's street circuit 11 m), their 1:13 F1TENTH copies 0.9–2.5 m: the
/// full-size ones all get 1, so their defaults are the documented ones exactly.
pub fn length_scale(xy: &[[f64; 2]], closed: bool) -> f64 {
    let n = xy.len();
    let k = (n / 500).max(2);
    let range = if closed {
        0..n
    } else {
        k.min(n)..n.saturating_sub(k)
    };
    let mut radii: Vec<f64> = range
        .map(|i| {
            let (a, b, c) = (xy[(i + n - k) % n], xy[i], xy[(i + k) % n]);
            let cross = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
            let chords = distance(a, b) * distance(b, c) * distance(c, a);
            if cross.abs() > 0.0 {
                chords / (2.0 * cross.abs())
            } else {
                f64::INFINITY
            }
        })
        .collect();
    if radii.len() < 10 {
        return 1.0;
    }
    let q = radii.len() / 100;
    let (_, r1, _) = radii.select_nth_unstable_by(q, f64::total_cmp);
    (*r1 / FULL_SIZE_RADIUS_M).clamp(MIN_LENGTH_SCALE, 1.0)
}

fn distance(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Lines with their 1-based numbers, after a leading UTF-8 byte-order mark (which some
/// spreadsheet exports write) is skipped; `str::lines` already strips `\n` and `\r\n`.
fn numbered_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    strip_bom(text)
        .lines()
        .enumerate()
        .map(|(i, line)| (i + 1, line))
}

/// `text` without a leading UTF-8 byte-order mark.
fn strip_bom(text: &str) -> &str {
    text.strip_prefix('\u{feff}').unwrap_or(text)
}

/// The fields of a data row, or `None` for a blank or `#` comment line.
fn data_fields(raw: &str) -> Option<Vec<&str>> {
    let trimmed = raw.trim();
    if trimmed.is_empty() || trimmed.starts_with('#') {
        None
    } else {
        Some(split_fields(trimmed))
    }
}

/// Split a row on `;` if it has one, else on `,`, else on whitespace; fields are trimmed and
/// one empty field after a trailing separator is dropped.
fn split_fields(row: &str) -> Vec<&str> {
    let row = row.trim();
    let mut fields: Vec<&str> = if row.contains(';') {
        row.split(';').map(str::trim).collect()
    } else if row.contains(',') {
        row.split(',').map(str::trim).collect()
    } else {
        row.split_whitespace().collect()
    };
    if fields.len() > 1 && fields.last() == Some(&"") {
        fields.pop();
    }
    fields
}

/// The x and y column indices named by a header: `x_m`/`y_m`, or else `x`/`y`.
fn xy_columns(names: &[&str]) -> Option<(usize, usize)> {
    let find = |name: &str| names.iter().position(|n| n.eq_ignore_ascii_case(name));
    match (find("x_m"), find("y_m")) {
        (Some(x), Some(y)) => Some((x, y)),
        _ => Some((find("x")?, find("y")?)),
    }
}

fn parse_number(field: &str, line_no: usize, text: &str, raw: &str, first: bool) -> Result<f64> {
    text.parse::<f64>().map_err(|_| {
        let hint = if first {
            " (header and comment lines must start with #)"
        } else {
            ""
        };
        Error::invalid(
            field,
            format!(
                "line {line_no}: {text:?} is not a number in {:?}{hint}",
                raw.trim()
            ),
        )
    })
}

/// Add "(csv line N)" to a point-validation error whose field is in a point
/// ([`FieldPath::point`]), so that a CSV user can find the row.
fn with_csv_line(error: Error, line_of_point: &[usize]) -> Error {
    let Error::InvalidInput { field, reason } = error else {
        return error;
    };
    match field.point().and_then(|i| line_of_point.get(i)) {
        Some(line_no) => Error::invalid(field, format!("{reason} (csv line {line_no})")),
        None => Error::InvalidInput { field, reason },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spline::fit::tests::circle;

    #[test]
    fn length_scale_is_the_tightest_radius_over_8_m_up_to_1() {
        assert_eq!(length_scale(&circle(200, 100.0), true), 1.0);
        assert!((length_scale(&circle(200, 2.0), true) - 0.25).abs() < 1e-9);
        // invariant to the sampling density (the circle through 3 points on it is exact)
        assert!((length_scale(&circle(3000, 2.0), true) - 0.25).abs() < 1e-9);
        assert_eq!(length_scale(&circle(100, 1e-4), true), MIN_LENGTH_SCALE);
        // too few points to tell: full size
        assert_eq!(length_scale(&circle(8, 1.0), true), 1.0);
    }

    /// A regular pentagon-ish closed square with 8 points, 4 columns.
    const SQUARE: &str = "# x_m,y_m,w_tr_right_m,w_tr_left_m\n\
        0,0,1,2\n10,0,1,2\n20,0,1,2\n20,10,1,2\n20,20,1,2\n10,20,1,2\n0,20,1,2\n0,10,1,2\n";

    fn message(e: Error) -> String {
        e.to_string()
    }

    #[test]
    fn reads_tum_four_columns() {
        let track = Track::from_csv(SQUARE).unwrap();
        assert_eq!(track.points().len(), 8);
        assert_eq!(
            track.points()[1],
            TrackPoint {
                x_m: 10.0,
                y_m: 0.0,
                w_tr_right_m: 1.0,
                w_tr_left_m: 2.0
            }
        );
    }

    #[test]
    fn three_columns_split_the_total_width_evenly() {
        let track = Track::from_csv("0,0,4\n10,0,4\n10,10,6\n5,15,4\n0,10,4\n").unwrap();
        assert_eq!(track.points().len(), 5);
        assert_eq!(track.points()[2].w_tr_right_m, 3.0);
        assert_eq!(track.points()[2].w_tr_left_m, 3.0);
    }

    #[test]
    fn accepts_semicolons_spaces_crlf_trailing_separators_and_blank_lines() {
        let a = Track::from_csv(SQUARE).unwrap();
        let semicolon = SQUARE.replace(',', ";");
        let spaced = SQUARE.replace(',', ", ");
        let crlf_trailing = SQUARE.replace('\n', ",\r\n\r\n");
        for text in [semicolon, spaced, crlf_trailing] {
            assert_eq!(Track::from_csv(&text).unwrap(), a, "{text:?}");
        }
    }

    #[test]
    fn closing_point_repeating_the_first_is_dropped() {
        let closed = format!("{SQUARE}0,0,1,2\n");
        assert_eq!(Track::from_csv(&closed).unwrap().points().len(), 8);
        let line = Line::new(vec![
            [0.0, 0.0],
            [1.0, 0.0],
            [2.0, 1.0],
            [1.0, 2.0],
            [0.0, 1.0],
            [0.0, 0.0],
        ])
        .unwrap();
        assert_eq!(line.points().len(), 5);
    }

    #[test]
    fn wrong_column_count_names_line_and_text() {
        let text = SQUARE.replace("20,10,1,2", "1.0,abc");
        let e = message(Track::from_csv(&text).unwrap_err());
        assert!(
            e.starts_with("invalid track.csv: line 5: expected 4 numbers"),
            "{e}"
        );
        assert!(e.contains("\"1.0,abc\""), "{e}");
        let e = message(Track::from_csv("1,2\n").unwrap_err());
        assert!(e.contains("line 1") && e.contains("or 3"), "{e}");
    }

    #[test]
    fn unparsable_number_names_line_and_value() {
        let text = SQUARE.replace("20,10,1,2", "20,1O,1,2");
        let err = Track::from_csv(&text).unwrap_err();
        assert_eq!(err.field(), Some("track.csv"));
        let e = message(err);
        assert!(e.contains("line 5") && e.contains("\"1O\""), "{e}");
    }

    #[test]
    fn header_without_hash_gets_a_hint() {
        let e = message(Track::from_csv("x_m,y_m,w_tr_right_m,w_tr_left_m\n").unwrap_err());
        assert!(
            e.contains("line 1") && e.contains("must start with #"),
            "{e}"
        );
    }

    #[test]
    fn non_finite_value_names_the_point() {
        let text = SQUARE.replace("20,10,1,2", "NaN,10,1,2");
        let err = Track::from_csv(&text).unwrap_err();
        assert_eq!(err.field(), Some("track.points[3].x_m"));
        assert_eq!(
            message(err),
            "invalid track.points[3].x_m: must be finite, got NaN (csv line 5)"
        );
        let mut points = Track::from_csv(SQUARE).unwrap().points().to_vec();
        points[6].w_tr_left_m = f64::INFINITY;
        let e = message(Track::new(points).unwrap_err());
        assert_eq!(
            e,
            "invalid track.points[6].w_tr_left_m: must be finite, got inf"
        );
    }

    #[test]
    fn non_positive_width_names_the_point_and_value() {
        let mut points = Track::from_csv(SQUARE).unwrap().points().to_vec();
        points[2].w_tr_right_m = -0.5;
        let e = message(Track::new(points.clone()).unwrap_err());
        assert_eq!(
            e,
            "invalid track.points[2].w_tr_right_m: must be > 0 m, got -0.5"
        );
        points[2].w_tr_right_m = 1.0;
        points[4].w_tr_left_m = 0.0;
        let e = message(Track::new(points).unwrap_err());
        assert!(
            e.starts_with("invalid track.points[4].w_tr_left_m: must be > 0 m, got 0"),
            "{e}"
        );
    }

    #[test]
    fn too_few_points_says_how_many() {
        let e = message(Track::from_csv("0,0,1,1\n1,0,1,1\n1,1,1,1\n0,1,1,1\n").unwrap_err());
        assert_eq!(
            e,
            "invalid track.points: a closed track needs at least 5 points, got 4"
        );
        let e = message(
            Line::new(vec![
                [0.0, 0.0],
                [1.0, 0.0],
                [1.0, 1.0],
                [0.0, 1.0],
                [0.0, 0.0],
            ])
            .unwrap_err(),
        );
        assert!(e.contains("got 4 (after dropping the last point"), "{e}");
    }

    #[test]
    fn consecutive_duplicates_name_both_indices() {
        let text = SQUARE.replace("20,10,1,2", "20,0,1,2");
        let e = message(Track::from_csv(&text).unwrap_err());
        assert!(
            e.starts_with("invalid track.points[3]: is 0e0 m from track.points[2];"),
            "{e}"
        );
        assert!(e.ends_with("(csv line 5)"), "{e}");
        // The wrap-around segment counts too, when the duplicate is not the first point.
        let e = message(
            Line::new(vec![
                [5.0, 5.0],
                [0.0, 0.0],
                [1.0, 0.0],
                [1.0, 1.0],
                [0.0, 1.0],
                [0.0, 1.0],
            ])
            .unwrap_err(),
        );
        assert!(
            e.starts_with("invalid line.points[5]: is 0e0 m from line.points[4]"),
            "{e}"
        );
    }

    #[test]
    fn self_crossing_figure_eight_is_valid() {
        let eight: Vec<[f64; 2]> = (0..40)
            .map(|k| {
                let t = std::f64::consts::TAU * k as f64 / 40.0;
                [100.0 * t.sin(), 50.0 * (2.0 * t).sin()]
            })
            .collect();
        assert_eq!(Line::new(eight).unwrap().points().len(), 40);
    }

    #[test]
    fn json_round_trip_and_unknown_fields() {
        let track = Track::from_csv(SQUARE).unwrap();
        let doc = serde_json::json!({ "points": track.points() }).to_string();
        assert_eq!(Track::from_json(&doc).unwrap(), track);
        let bad =
            r#"{"points": [{"x_m": 0, "y_m": 0, "w_tr_right_m": 1, "w_tr_left_m": 1, "z_m": 3}]}"#;
        let err = Track::from_json(bad).unwrap_err();
        assert_eq!(err.field(), Some("track"));
        assert!(err.to_string().contains("unknown field `z_m`"), "{err}");
        let err = Track::from_json(r#"{"pts": []}"#).unwrap_err();
        assert!(err.to_string().contains("unknown field `pts`"), "{err}");
        let five: Vec<_> = track.points()[..4].to_vec();
        let err = Track::from_json(&serde_json::json!({ "points": five }).to_string()).unwrap_err();
        assert!(err.to_string().contains("got 4"), "{err}");
    }

    #[test]
    fn line_without_header_takes_the_first_two_columns() {
        let line = Line::from_csv("0,0,9\n1,0,9\n2,1,9\n1,2,9\n0,1,9\n").unwrap();
        assert_eq!(line.points()[2], [2.0, 1.0]);
    }

    #[test]
    fn line_header_selects_columns_by_name() {
        let tum = "# s_m,x_m,y_m,kappa_radpm,vx_mps,ax_mps2,psi_rad\n\
            0,10,20,0,1,0,0\n1,11,20,0,1,0,0\n2,12,21,0,1,0,0\n3,11,22,0,1,0,0\n4,10,21,0,1,0,0\n";
        let line = Line::from_csv(tum).unwrap();
        assert_eq!(line.points()[0], [10.0, 20.0]);
        assert_eq!(line.points()[2], [12.0, 21.0]);
    }

    #[test]
    fn line_reads_f1tenth_semicolon_raceline() {
        // Two hash lines, then the header naming the columns; the first point is repeated.
        let f1tenth =
            "# 26815e17-1d5c-4ef3-9420-b0fa03b8fae9\n# 603fd3987364b09f9aacb70d1ed12c26\n\
            # s_m; x_m; y_m; psi_rad; kappa_radpm; vx_mps; ax_mps2\n\
            0.0;1.0;2.0;0;0;8;0\n0.2;1.2;2.0;0;0;8;0\n0.4;1.4;2.2;0;0;8;0\n\
            0.6;1.2;2.4;0;0;8;0\n0.8;1.0;2.2;0;0;8;0\n1.0;1.0;2.0;0;0;8;0\n";
        let line = Line::from_csv(f1tenth).unwrap();
        assert_eq!(line.points().len(), 5);
        assert_eq!(line.points()[1], [1.2, 2.0]);
    }

    #[test]
    fn line_reads_plain_header_and_trailing_commas() {
        let enu = "x,y,z\r\n0,0,0.1,\r\n1,0,0.1,\r\n2,1,0.1,\r\n1,2,0.1,\r\n0,1,0.1,\r\n";
        let line = Line::from_csv(enu).unwrap();
        assert_eq!(line.points()[2], [2.0, 1.0]);
    }

    #[test]
    fn line_errors_name_the_line() {
        let e = message(Line::from_csv("# s_m,x_m,y_m\n0,1,2\n1,2\n").unwrap_err());
        assert!(
            e.starts_with("invalid line.csv: line 3: expected at least 3 columns"),
            "{e}"
        );
        let e = message(Line::from_csv("# x_m,y_m\n0,1\n1,y\n").unwrap_err());
        assert!(e.contains("line 3: \"y\" is not a number"), "{e}");
        let e = message(Line::from_csv("0,0\n1,0\n2,1\ninf,2\n0,1\n").unwrap_err());
        assert_eq!(
            e,
            "invalid line.points[3].x_m: must be finite, got inf (csv line 4)"
        );
    }
}
