//! The minimum-curvature QP over the control points (FORMULATION.md §4–5).
//!
//! [`formulate`](mod@formulate) is pure: from the stations, the current control points and the candidate
//! track-limit rows it builds the sparse QP `min ½ Δzᵀ P Δz + qᵀ Δz  s.t.  A Δz ≤ b` in the
//! step `Δz = z − z^k`. [`solve()`] solves it: [`banded`] first, Clarabel when that one
//! hands it on.

pub mod banded;
pub mod formulate;
pub mod solve;

pub use formulate::{Dof, LimitRow, Linearized, Qp, Station};
pub use solve::{solve, solve_to, Accuracy, QpMethod, QpOutcome, QpStatus};
