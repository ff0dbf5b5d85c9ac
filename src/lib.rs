//! raceline
