//! Track input: TUM's CSV (`# x_m,y_m,w_tr_right_m,w_tr_left_m`, or 3 columns x, y, total
//! width split evenly) and the same data as JSON. [`Track::new`] is the only way to get a
//! checked track. Also [`Line`]: a closed x/y line from another tool, for `evaluate`.
//!
//! Conventions (FORMULATION.md §1): points in driving order, first point not repeated (a
//! closing point equal to the first is dropped), widths measured along the local normal,
//! left/right relative to the driving direction.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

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

/// A checked closed track.
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    points: Vec<TrackPoint>,
}

impl Track {
    /// Check `points` (field names in errors are `track.points[i].<name>`).
    pub fn new(points: Vec<TrackPoint>) -> Result<Track> {
        let _ = points;
        todo!()
    }
    /// Parse TUM CSV text (4 columns, or 3 with total width); errors name the line number.
    pub fn from_csv(text: &str) -> Result<Track> {
        let _ = text;
        todo!()
    }
    /// Parse JSON `{"points": [{x_m, y_m, w_tr_right_m, w_tr_left_m}, ...]}`.
    pub fn from_json(text: &str) -> Result<Track> {
        let _ = text;
        todo!()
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
    pub fn new(points: Vec<[f64; 2]>) -> Result<Line> {
        let _ = points;
        todo!()
    }
    /// Parse a CSV whose `#` header names the columns (x_m, y_m picked by name), or without
    /// a header the first two columns.
    pub fn from_csv(text: &str) -> Result<Line> {
        let _ = text;
        todo!()
    }
    /// The points.
    pub fn points(&self) -> &[[f64; 2]] {
        &self.points
    }
}
